"""``make bench`` machinery on its smallest case (no timing is asserted: benchmarks are
never tests).

Problem: the 3×3×3 FCC block (172 spheres, fcc14's contact law, small displacement),
consolidated to p0 = 5 in 2 stages and sheared by 5 triaxial stages of Δσz = 0.06 on GEM
in a bench subprocess. Solution: the affine field, so Δεx/Δεz = −(kn − kt)/(3kn + kt)
= −0.0810810810810811 at every shear stage and εx = εy = εz after consolidation; the bench
checks both to FCC_RATIO_TOL and writes its report. A case beyond its time limit is
reported as such, not raised.
"""

from __future__ import annotations

import pandas as pd

from gem.studies import bench


def test_fcc_case_checks_the_affine_answer(tmp_path):
    rc = bench.main(["--cases", "fcc172", "--engines", "gem", "-o", str(tmp_path)])
    assert rc == 0
    df = pd.read_csv(tmp_path / "bench.csv")
    row = df[(df["label"] == "fcc172") & (df["engine"] == "gem")].iloc[0]
    assert row["status"] == "ok" and bool(row["check_ok"])
    assert row["n"] == 172 and row["shear_stages"] == 5
    assert "PASS" in (tmp_path / "README.md").read_text()
    assert (tmp_path / "time_per_stage.png").is_file()


def test_time_limit_is_reported_not_raised(tmp_path):
    case = bench.Case("fcc172", "fcc", 172, 2, 5, 0.5)
    r = bench.run_case(case, "gem", 0.5, 16.0, tmp_path)
    assert r.status == "time limit" and r.detail.startswith(">")
