"""Figures (the paper's included) and markdown reports."""
