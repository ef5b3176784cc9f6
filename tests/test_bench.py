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


def test_median_run_reports_the_middle_run_and_names_a_failed_repeat():
    """Three runs of one case at 3, 1 and 2 s per stage: the row is the 2 s run, and every
    run's s/stage is kept in order. A repeat that timed out is named in the detail; a case
    whose first run failed is that run (it was not repeated)."""

    def run(t, status="ok", detail=""):
        return bench.Result("c", "random", "gem", status, detail, time_per_stage_s=t)

    row = bench.median_run([run(3.0), run(1.0), run(2.0)])
    assert row.time_per_stage_s == 2.0
    assert row.extra["s_per_stage_runs"] == [3.0, 1.0, 2.0]
    row = bench.median_run([run(3.0), run(float("nan"), "time limit", "> 9 s"), run(1.0)])
    assert row.time_per_stage_s == 1.0 and "1 of 3 runs time limit: > 9 s" in row.detail
    failed = run(float("nan"), "failed", "exit 1")
    assert bench.median_run([failed]) is failed
