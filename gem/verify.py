"""``make verify``: every shipped scene on every engine, compared, with a report index.

1. regenerate both packings and check they equal the committed ones byte for byte;
2. validate the shipped scenes;
3. run each case on each engine (two at a time: the machines have two cores), each run
   a ``gemwb run`` subprocess under the engine's own time limit;
4. compare a fresh GEM run with the committed GEM reference at round-off tolerances
   (regression), and YADE and LIGGGHTS with the fresh GEM run at the method tolerances;
5. write ``reports/verify/README.md`` (summary table, links) and exit 1 on any failure.

Profiles: ``full`` (default: all five fcc14 paths and random141, full paths) and ``ci``
(a reduced set whose coverage the report states). ``--update-reference`` (``make
reference``) re-runs the cases into ``reference_runs/runs/`` instead of comparing.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "reference_runs" / "scenes"
PACKINGS = ROOT / "reference_runs" / "packings"
REFERENCE_RUNS = ROOT / "reference_runs" / "runs"
REPORT = ROOT / "reports" / "verify"
ENGINES = ("gem", "yade", "liggghts")


@dataclass(frozen=True)
class Case:
    name: str
    scene: str
    overrides: tuple[str, ...] = ()
    dem_overrides: tuple[str, ...] = ()   # extra settings for the DEM engines in this profile


FCC_MU = (-1.0, -0.5, 0.0, 0.5, 1.0)


def fcc_case(mu: float, dem=()):
    return Case(f"fcc14_mu{mu:+.1f}", "fcc14.toml", (f"loading.mu_sigma={mu}",), tuple(dem))


PROFILES: dict[str, dict] = {
    "full": {
        "cases": [fcc_case(m) for m in FCC_MU] + [Case("random141", "random141.toml")],
        "coverage": "all five fcc14 paths (μσ = −1, −0.5, 0, 0.5, 1) and random141, full paths, on gem, yade and liggghts",
    },
    "ci": {
        "cases": [fcc_case(-1.0), fcc_case(1.0), Case("random141", "random141.toml")],
        "coverage": "fcc14 μσ = −1 and +1 and random141 (full paths) on gem, yade and liggghts; "
                    "μσ = −0.5, 0, 0.5 only in the full profile",
    },
}


@dataclass
class RunResult:
    case: Case
    engine: str
    path: Path
    returncode: int
    wall_s: float
    log: str = ""


@dataclass
class Summary:
    rows: list = field(default_factory=list)
    failures: list = field(default_factory=list)


def log(msg: str) -> None:
    print(msg, flush=True)


def check_packings() -> list[str]:
    """The generator must still reproduce the committed packings byte for byte."""
    problems = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind, args in (("fcc14", []), ("random141", ["--seed", "1"])):
            out = Path(tmp) / f"{kind}.csv"
            r = subprocess.run([sys.executable, "-m", "gem", "pack", kind, *args, "-o", str(out)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                problems.append(f"gemwb pack {kind} failed: {r.stderr.strip()}")
            elif out.read_bytes() != (PACKINGS / f"{kind}.csv").read_bytes():
                problems.append(f"gemwb pack {kind} no longer reproduces reference_runs/packings/{kind}.csv")
            else:
                log(f"  packing {kind}: reproduced byte for byte")
    return problems


def check_scenes() -> list[str]:
    problems = []
    for scene in sorted(SCENES.glob("*.toml")):
        r = subprocess.run([sys.executable, "-m", "gem", "check", str(scene)], capture_output=True, text=True)
        if r.returncode != 0:
            problems.append(f"{scene.name}: {r.stderr.strip()}")
        else:
            log(f"  scene {scene.name}: valid")
    return problems


def run_one(case: Case, engine: str, out: Path) -> RunResult:
    args = [sys.executable, "-m", "gem", "run", str(SCENES / case.scene), "--engine", engine, "-o", str(out)]
    for o in case.overrides + (case.dem_overrides if engine != "gem" else ()):
        args += ["--set", o]
    t0 = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, env=dict(os.environ, CI=os.environ.get("CI", "1")))
    wall = time.perf_counter() - t0
    res = RunResult(case, engine, out, r.returncode, wall, (r.stdout + r.stderr).strip())
    status = "ok" if r.returncode == 0 else f"FAILED (exit {r.returncode})"
    log(f"  {case.name:>14} {engine:<8} {wall:7.1f} s  {status}  {r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ''}")
    if r.returncode != 0:
        log("    " + "\n    ".join(res.log.splitlines()[-15:]))
    return res


def run_all(cases, engines, root: Path, jobs: int = 2) -> list[RunResult]:
    root.mkdir(parents=True, exist_ok=True)
    work = [(c, e, root / c.name / e) for c in cases for e in engines]
    # longest first keeps both cores busy to the end
    order = {"liggghts": 0, "yade": 1, "gem": 2}
    work.sort(key=lambda w: (order[w[1]], w[0].scene != "random141.toml"))
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(lambda w: run_one(*w), work))


def compare_case(case: Case, fresh: dict, report_dir: Path, summary: Summary) -> None:
    from gem import compare
    from gem.rundir import read_run

    case_dir = report_dir / case.name
    if case_dir.exists():
        shutil.rmtree(case_dir)
    ref_dir = REFERENCE_RUNS / case.name / "gem"
    # 1. regression: the fresh GEM run against the committed GEM reference
    if "gem" in fresh and ref_dir.is_dir():
        committed = read_run(ref_dir)
        c = compare.compare_runs([committed, read_run(fresh["gem"])], reference=committed)
        compare.write_report(c, case_dir / "gem_regression")
        summary.failures += [f"{case.name} gem regression: {f}" for f in c.failures]
        log(f"  {case.name}: gem vs committed reference: {'PASS' if c.passed else 'FAIL'}")
    elif "gem" in fresh:
        summary.failures.append(f"{case.name}: no committed GEM reference in {ref_dir} (run `make reference`)")
    # 2. method comparison: DEM engines against the fresh GEM run
    runs = [read_run(fresh[e]) for e in ENGINES if e in fresh]
    c = compare.compare_runs(runs)
    compare.write_report(c, case_dir / "engines")
    summary.failures += [f"{case.name}: {f}" for f in c.failures]
    table = compare.summary_table(c)
    for row in table.to_dict("records"):
        row["case"] = case.name
        summary.rows.append(row)
    log(f"  {case.name}: engines: {'PASS' if c.passed else 'FAIL (' + str(len(c.failures)) + ')'}")


def write_index(report_dir: Path, profile: str, summary: Summary, results: list[RunResult], wall: float,
                setup_problems: list[str]) -> Path:
    import pandas as pd

    from gem.compare import md_table

    lines = ["# make verify", "",
             f"Profile **{profile}**: {PROFILES[profile]['coverage']}.", "",
             f"Verdict: **{'PASS' if not summary.failures else 'FAIL'}** — "
             f"{len(summary.failures)} failure(s); total wall time {wall:.0f} s on {os.cpu_count()} cores.", "",
             "Each case: the fresh GEM run against the committed reference (round-off tolerances; "
             "`<case>/gem_regression/report.md`) and YADE, LIGGGHTS against that GEM run (method tolerances, "
             "`reference_runs/tolerances.toml`; `<case>/engines/report.md`). The fcc14 cell is our reading of "
             "the paper's 14-sphere packing (an FCC unit cell, d = 2e-2 cm), an interpretation, not the paper's figure.", ""]
    if summary.rows:
        df = pd.DataFrame(summary.rows)
        cols = ["case", "engine", "stages", "pre-slip max rel. strain diff", "whole-path max rel. strain diff",
                "first slip stage", "first slip τoct/p", "last converged stage", "end τoct/p", "end reason",
                "wall s", "effort/stage", "verdict"]
        df = df[[c for c in cols if c in df.columns]]
        df["case"] = [f"[{c}]({c}/engines/report.md)" for c in df["case"]]
        lines += ["## Summary", "", md_table(df), ""]
    lines += ["## Runs", "", "| case | engine | exit | wall s |", "|---|---|---|---|"]
    lines += [f"| {r.case.name} | {r.engine} | {r.returncode} | {r.wall_s:.1f} |" for r in results]
    if setup_problems or summary.failures:
        lines += ["", "## Failures", ""] + [f"- {p}" for p in setup_problems + summary.failures]
    lines += ["", "Other reports: [speed against accuracy](../tradeoff/README.md), "
              "[extremes](../extremes.md), [paper figures](../paper/README.md)."]
    out = report_dir / "README.md"
    out.write_text("\n".join(lines) + "\n")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gem.verify")
    ap.add_argument("--profile", default="full", choices=sorted(PROFILES))
    ap.add_argument("--update-reference", action="store_true", help="re-run the cases into reference_runs/runs/")
    ap.add_argument("--engines", default=",".join(ENGINES))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--report", default=str(REPORT))
    args = ap.parse_args(argv)
    engines = [e for e in args.engines.split(",") if e]
    cases = PROFILES[args.profile]["cases"]
    t0 = time.perf_counter()
    if args.update_reference:
        results = run_all(cases, engines, REFERENCE_RUNS, args.jobs)
        bad = [r for r in results if r.returncode != 0]
        log(f"reference runs: {len(results) - len(bad)} written under {REFERENCE_RUNS}, {len(bad)} failed")
        return 1 if bad else 0
    log(f"make verify (profile {args.profile}): {len(cases)} cases x {len(engines)} engines")
    setup_problems = check_packings() + check_scenes()
    report_dir = Path(args.report)
    with tempfile.TemporaryDirectory(prefix="gem-verify-") as tmp:
        results = run_all(cases, engines, Path(tmp), args.jobs)
        summary = Summary()
        for r in results:
            if r.returncode != 0:
                summary.failures.append(f"{r.case.name} on {r.engine}: exit {r.returncode}: "
                                        + " | ".join(r.log.splitlines()[-3:]))
        report_dir.mkdir(parents=True, exist_ok=True)
        for case in cases:
            fresh = {r.engine: r.path for r in results if r.case == case and r.returncode == 0}
            if fresh:
                compare_case(case, fresh, report_dir, summary)
        wall = time.perf_counter() - t0
        index = write_index(report_dir, args.profile, summary, results, wall, setup_problems)
    failures = setup_problems + summary.failures
    log(f"report: {index}")
    if failures:
        log(f"make verify: FAIL ({len(failures)})")
        for f in failures:
            log(f"  {f}")
        return 1
    log(f"make verify: PASS in {wall:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
