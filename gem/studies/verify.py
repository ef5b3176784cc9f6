"""``make verify``: every shipped scene on every engine, compared, with a report index.

1. regenerate both packings and check they equal the committed ones byte for byte;
2. validate the shipped scenes;
3. run each case on each engine, one Dask task each (gem.studies.sweep: a LocalCluster of
   ``--workers`` processes, default one per core, or ``--scheduler ADDRESS``), each run
   under the engine's own time limit;
4. compare a fresh GEM run with the committed GEM reference at round-off tolerances
   (regression), and YADE and LIGGGHTS with the fresh GEM run at the method tolerances;
5. write ``reports/verify/README.md`` (summary table, links) and exit 1 on any failure.

Profiles: ``full`` (default: all five fcc14 paths and random141, full paths) and ``ci``
(a reduced set whose coverage the report states). ``--update-reference`` (``make
reference``) re-runs the cases into ``reference_runs/runs/`` instead of comparing.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from gem.core.constants import ENGINES, PAPER_MU_SIGMAS as FCC_MU
from gem.core.packing import regeneration_difference

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "reference_runs" / "scenes"
PACKINGS = ROOT / "reference_runs" / "packings"
REFERENCE_RUNS = ROOT / "reference_runs" / "runs"
REPORT = ROOT / "reports" / "verify"


@dataclass(frozen=True)
class Case:
    name: str
    scene: str
    overrides: tuple[str, ...] = ()
    dem_overrides: tuple[str, ...] = ()  # extra settings for the DEM engines in this profile


def fcc_case(mu: float, dem=()):
    return Case(f"fcc14_mu{mu:+.1f}", "fcc14.toml", (f"loading.mu_sigma={mu}",), tuple(dem))


# mixed control (docs/model.md, mixed control): εz raised by a strain increment while
# σx = σy = p0 are held; fcc14 past its peak (Δεz to the peak ~1.3e-3), random141 to the
# strain its stress path reaches; the FCC block along and past Thornton's plateau
MIXED = ("loading.path=triaxial", "loading.control=mixed")
# the block's contacts at slip stages only (output.contacts): its three engines' full contact
# tables were 77 MB of the committed reference runs, and the lattice metrics use the stages
BLOCK_CONTACTS = ("output.contacts=slip",)
EXTRA_CASES = [
    Case("fcc_block", "fcc_block.toml", BLOCK_CONTACTS),
    Case(
        "fcc_block_mixed",
        "fcc_block.toml",
        MIXED[1:] + ("loading.strain_increment=2e-5", "loading.max_stages=120") + BLOCK_CONTACTS,
    ),
    Case(
        "fcc14_mixed",
        "fcc14.toml",
        MIXED + ("loading.strain_increment=2e-5", "loading.max_stages=150"),
    ),
    # LIGGGHTS ramps the prescribed εz over several checks: applied in one 20-step jump it
    # left random141's sliding contacts 1e-3…1e-2 below the cap (Jaccard 0.805 against GEM;
    # ramped 0.990)
    Case(
        "random141_mixed",
        "random141.toml",
        MIXED[1:] + ("loading.strain_increment=1e-5", "loading.max_stages=300"),
    ),
]

PROFILES: dict[str, dict] = {
    "full": {
        "cases": [fcc_case(m) for m in FCC_MU]
        + [Case("random141", "random141.toml")]
        + EXTRA_CASES,
        "coverage": "all five fcc14 paths (μσ = −1, −0.5, 0, 0.5, 1), random141, the n = 3 FCC "
        "block, and mixed control on fcc14, random141 and the block, full paths, on gem, yade "
        "and liggghts",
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
    """The generator must still reproduce the committed packings: byte for byte with the
    BLAS kernels they were made with, to round-off on other CPUs
    (gem.core.packing.regeneration_difference)."""
    problems = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind, args in (
            ("fcc14", []),
            ("random141", ["--seed", "1"]),
            ("fcc_block", ["--cells", "3"]),
        ):
            out = Path(tmp) / f"{kind}.csv"
            r = subprocess.run(
                [sys.executable, "-m", "gem", "pack", kind, *args, "-o", str(out)],
                capture_output=True,
                text=True,
            )
            if r.returncode != 0:
                problems.append(f"gemwb pack {kind} failed: {r.stderr.strip()}")
            elif out.read_bytes() == (PACKINGS / f"{kind}.csv").read_bytes():
                log(f"  packing {kind}: reproduced byte for byte")
            elif why := regeneration_difference(out, PACKINGS / f"{kind}.csv"):
                problems.append(
                    f"gemwb pack {kind} no longer reproduces reference_runs/packings/{kind}.csv"
                    f" ({why})"
                )
            else:
                log(f"  packing {kind}: reproduced to round-off (this CPU's BLAS kernels)")
    return problems


def check_scenes() -> list[str]:
    problems = []
    for scene in sorted(SCENES.glob("*.toml")):
        r = subprocess.run(
            [sys.executable, "-m", "gem", "check", str(scene)], capture_output=True, text=True
        )
        if r.returncode != 0:
            problems.append(f"{scene.name}: {r.stderr.strip()}")
        else:
            log(f"  scene {scene.name}: valid")
    return problems


def run_all(
    cases, engines, root: Path, workers: int | None = None, scheduler: str | None = None
) -> list[RunResult]:
    """Every case on every engine, one sweep task each (gem.studies.sweep), into
    ``root/<case>/<engine>``; each run under its engine's own time limit."""
    from gem.studies.sweep import Point, run_points

    root.mkdir(parents=True, exist_ok=True)
    work = [(c, e) for c in cases for e in engines]
    # longest first keeps every worker busy to the end
    order = {"liggghts": 0, "yade": 1, "gem": 2}
    # (random141 is the longest case on every engine, GEM's included)
    work.sort(key=lambda w: (w[0].scene != "random141.toml", order.get(w[1], 3)))
    points = [
        Point(
            str(SCENES / c.scene),
            c.overrides + (c.dem_overrides if e != "gem" else ()),
            e,
            str((root / c.name / e).resolve()),
        )
        for c, e in work
    ]
    by_point = {p: w for p, w in zip(points, work)}

    def done(point, rec):
        case, engine = by_point[point]
        if rec["exit"] == 0:
            what = f"ok  {rec['n_stages']} stages, end: {rec['end_reason']} ({rec['end_detail']})"
        else:
            what = f"FAILED ({rec['status']})"
        log(f"  {case.name:>14} {engine:<8} {rec['wall_s']:7.1f} s  {what}")
        if rec["exit"] != 0 and rec.get("log"):
            log("    " + "\n    ".join(rec["log"].splitlines()[-15:]))

    recs = run_points(points, workers=workers, scheduler=scheduler, on_done=done)
    return [
        RunResult(
            c,
            e,
            Path(p.run_dir),
            r["exit"],
            r["wall_s"],
            "\n".join(x for x in (r.get("message", ""), r.get("log", "")) if x),
        )
        for (c, e), p, r in zip(work, points, recs)
    ]


def compare_case(case: Case, fresh: dict, report_dir: Path, summary: Summary) -> None:
    from gem.compare.metrics import compare_runs
    from gem.core.rundir import read_run
    from gem.report.markdown import summary_table, write_report

    case_dir = report_dir / case.name
    if case_dir.exists():
        shutil.rmtree(case_dir)
    ref_dir = REFERENCE_RUNS / case.name / "gem"
    # 1. regression: the fresh GEM run against the committed GEM reference
    if "gem" in fresh and ref_dir.is_dir():
        committed = read_run(ref_dir)
        c = compare_runs([committed, read_run(fresh["gem"])], reference=committed)
        write_report(c, case_dir / "gem_regression")
        summary.failures += [f"{case.name} gem regression: {f}" for f in c.failures]
        log(f"  {case.name}: gem vs committed reference: {'PASS' if c.passed else 'FAIL'}")
    elif "gem" in fresh:
        summary.failures.append(
            f"{case.name}: no committed GEM reference in {ref_dir} (run `make reference`)"
        )
    # 2. method comparison: DEM engines against the fresh GEM run
    runs = [read_run(fresh[e]) for e in ENGINES if e in fresh]
    c = compare_runs(runs)
    write_report(c, case_dir / "engines")
    summary.failures += [f"{case.name}: {f}" for f in c.failures]
    table = summary_table(c)
    for row in table.to_dict("records"):
        row["case"] = case.name
        summary.rows.append(row)
    log(f"  {case.name}: engines: {'PASS' if c.passed else 'FAIL (' + str(len(c.failures)) + ')'}")
    # 3. FCC blocks: every engine against the closed-form answers (docs/model.md, FCC blocks)
    if case.scene.startswith("fcc_block"):
        from gem.compare.tolerances import load_tolerances
        from gem.core.scene import load_scene
        from gem.report.lattice_figures import write_lattice_report

        scene = load_scene(SCENES / case.scene, list(case.overrides))
        bad = write_lattice_report(runs, scene, case_dir / "lattice", load_tolerances())
        summary.failures += [f"{case.name} lattice: {f}" for f in bad]
        log(f"  {case.name}: lattice formulas: {'PASS' if not bad else 'FAIL'}")


def write_index(
    report_dir: Path,
    profile: str,
    summary: Summary,
    results: list[RunResult],
    wall: float,
    setup_problems: list[str],
) -> Path:
    import pandas as pd

    from gem.report.markdown import md_table

    lines = [
        "# make verify",
        "",
        f"Profile **{profile}**: {PROFILES[profile]['coverage']}.",
        "",
        f"Verdict: **{'PASS' if not summary.failures else 'FAIL'}** — "
        f"{len(summary.failures)} failure(s); total wall time {wall:.0f} s "
        f"on {os.cpu_count()} cores.",
        "",
        "Each case: the fresh GEM run against the committed reference (round-off tolerances; "
        "`<case>/gem_regression/report.md`) and YADE, LIGGGHTS against that GEM run "
        "(method tolerances, `gem/compare/tolerances.toml`; `<case>/engines/report.md`). "
        "The fcc14 cell is our reading of the paper's 14-sphere packing "
        "(an FCC unit cell, d = 2e-2 cm), an interpretation, not the paper's figure.",
        "",
    ]
    if summary.rows:
        df = pd.DataFrame(summary.rows)
        cols = [
            "case",
            "engine",
            "stages",
            "pre-slip max rel. strain diff",
            "whole-path max rel. strain diff",
            "first slip stage",
            "first slip τoct/p",
            "last converged stage",
            "end τoct/p",
            "end reason",
            "wall s",
            "effort/stage",
            "verdict",
        ]
        df = df[[c for c in cols if c in df.columns]]
        df["case"] = [f"[{c}]({c}/engines/report.md)" for c in df["case"]]
        lines += ["## Summary", "", md_table(df), ""]
    lines += ["## Runs", "", "| case | engine | exit | wall s |", "|---|---|---|---|"]
    lines += [f"| {r.case.name} | {r.engine} | {r.returncode} | {r.wall_s:.1f} |" for r in results]
    if setup_problems or summary.failures:
        lines += ["", "## Failures", ""] + [f"- {p}" for p in setup_problems + summary.failures]
    lines += [
        "",
        "Other reports: [speed against accuracy](../tradeoff/README.md), "
        "[extremes](../extremes.md), [paper figures](../paper/README.md).",
    ]
    out = report_dir / "README.md"
    out.write_text("\n".join(lines) + "\n")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gem.studies.verify")
    ap.add_argument("--profile", default="full", choices=sorted(PROFILES))
    ap.add_argument(
        "--update-reference", action="store_true", help="re-run the cases into reference_runs/runs/"
    )
    ap.add_argument("--engines", default=",".join(ENGINES))
    from gem.studies.sweep import add_cluster_arguments

    add_cluster_arguments(ap)
    ap.add_argument(
        "--rundir",
        default=None,
        help="where the fresh runs go (default: a temporary directory; on a multi-machine "
        "cluster give a directory every worker can reach)",
    )
    ap.add_argument("--report", default=str(REPORT))
    args = ap.parse_args(argv)
    from gem.studies.sweep import engines_or_exit

    engines = engines_or_exit(ap, args)
    cases = PROFILES[args.profile]["cases"]
    t0 = time.perf_counter()
    if args.update_reference:
        results = run_all(cases, engines, REFERENCE_RUNS, args.workers, args.scheduler)
        bad = [r for r in results if r.returncode != 0]
        log(
            f"reference runs: {len(results) - len(bad)} written under {REFERENCE_RUNS}, "
            f"{len(bad)} failed"
        )
        return 1 if bad else 0
    log(f"make verify (profile {args.profile}): {len(cases)} cases x {len(engines)} engines")
    setup_problems = check_packings() + check_scenes()
    report_dir = Path(args.report)
    if args.rundir:
        Path(args.rundir).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="gem-verify-", dir=args.rundir) as tmp:
        results = run_all(cases, engines, Path(tmp), args.workers, args.scheduler)
        summary = Summary()
        for r in results:
            if r.returncode != 0:
                summary.failures.append(
                    f"{r.case.name} on {r.engine}: exit {r.returncode}: "
                    + " | ".join(r.log.splitlines()[-3:])
                )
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
