"""Studies built on the engines and the comparison: verify, paper, tradeoff, extremes, bench."""
