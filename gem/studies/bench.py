"""``make bench`` (= ``python -m gem.studies.bench``) → ``reports/bench/``. Not part of CI.

How GEM's cost grows with the number of spheres N, against its own floor and the DEM
engines, on a few stages of each size. Benchmarks, never tests.

Sizes (N ≈ 10², 10³, 10⁴, 10⁵), two families:

- ``random``: random141, random1k, random10k (committed scenes and packings), random100k
  (random10k's scene on a packing that ``--generate`` makes with ``gemwb pack random
  --n 100000 --seed 1`` into ``reports/bench/cache/``, before the budget's clock starts,
  and later benches reuse; without it and without a cached packing the case is skipped.
  The generation takes about 42 minutes on this machine, mostly the jamming DEM and the
  deflation, docs/decisions.md §11);
- ``fcc``: FCC blocks of n = 3, 6, 13, 29 cells (172, 1099, 9842, 102 690 spheres;
  :func:`gem.packings.lattice.fcc_block`, fcc14's contact law, small-displacement
  geometry). Their answer is exact: the affine field, so before slip the lateral-to-axial
  strain ratio is Δεx/Δεz = −(kn − kt)/(3kn + kt) at any n (docs/model.md, FCC blocks) and
  every size is a correctness check as well as a timing (:data:`FCC_RATIO_TOL`).

Each (case, engine) runs in its own subprocess (``--child``) under a time limit (per size,
and never beyond what is left of the bench budget ``--budget-s``, 15 min by default) and
an address-space limit (``--mem-gb``); a case that fails, runs out of time or of memory
is reported as such. Peak RSS is that subprocess's (``os.wait4`` rusage: the GEM process,
or the DEM engine process it waited for). GEM's cases up to 10⁴ spheres run ``--repeats``
times (3), the first before the DEM engines and the others after them, and the run with
the median time per stage is reported (two benches 27 minutes apart had measured every
GEM case 1.5–2× slower in the first, its DEM runs alike).

Path per case: isotropic consolidation to p0 in ``iso`` stages, then ``shear`` triaxial
stages (the scene's Δσz); time per stage and iterations per stage are over the shear
stages (the first stages from the touching state are consolidation work, reported apart).
GEM: time per Newton iteration split into evaluate / assembly / solve from
``meta["timing"]`` (written by the GEM engine; dense systems run Newton's loop compiled,
all three together, reported as "compiled loop"), and the floor measured in the same
subprocess by :func:`gem.engines.gem.measure_floor` (assembly + one factorisation and
solve of the first shear stage's reduced Jacobian with the library GEM chose).
YADE / LIGGGHTS (random family up to 10⁴): steps per shear stage × time per step, from
the per-stage clock of the run (YADE's own; for LIGGGHTS, which has none a deck can read,
the harness' stamp of each stage's marker line), checks and dumps included, start-up and
parsing excluded.

Writes ``bench.csv`` (one row per case and engine), ``README.md`` (tables, ratios
GEM : fastest DEM and GEM : floor, the FCC checks) and ``time_per_stage.png`` (log-log,
time per stage against N for the three engines), plus ``cases/*.json`` (raw results).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "reference_runs" / "scenes"
OUT = ROOT / "reports" / "bench"
FCC_RATIO_TOL = 1e-6  # relative: small-displacement GEM reproduces the affine ratio to
# round-off times the Newton tolerance (1e-10); 1e-6 leaves room for iterative solvers
FCC_CELLS = {"fcc172": 3, "fcc1k": 6, "fcc10k": 13, "fcc100k": 29}
DEM_ENGINES = ("yade", "liggghts")


@dataclass
class Case:
    label: str
    family: str  # random | fcc
    n_nominal: int
    iso: int  # consolidation stages
    shear: int  # shear stages
    limit_s: float  # wall-clock limit of one engine's subprocess
    dem: bool = False  # also run YADE and LIGGGHTS

    @property
    def size_class(self) -> int:
        return int(round(math.log10(self.n_nominal)))


CASES = [
    Case("random141", "random", 141, 2, 5, 120, dem=True),
    Case("fcc172", "fcc", 172, 2, 5, 120),
    Case("random1k", "random", 1000, 2, 5, 180, dem=True),
    Case("fcc1k", "fcc", 1099, 2, 5, 180),
    Case("random10k", "random", 10000, 2, 6, 240, dem=True),
    Case("fcc10k", "fcc", 9842, 2, 3, 300),
    Case("fcc100k", "fcc", 102690, 1, 1, 420),
    Case("random100k", "random", 100000, 1, 1, 420),
]


@dataclass
class Result:
    label: str
    family: str
    engine: str
    status: str = "ok"  # ok | incomplete | failed | time limit | out of memory | skipped
    # | not available
    detail: str = ""
    n: int = 0
    unknowns: int = 0
    stages: int = 0
    shear_stages: int = 0
    wall_s: float = math.nan
    consolidation_s: float = math.nan
    time_per_stage_s: float = math.nan
    median_stage_s: float = math.nan  # the first shear stage redistributes slips: an outlier
    iterations_per_stage: float = math.nan
    time_per_iteration_s: float = math.nan
    evaluate_per_iteration_s: float = math.nan
    assemble_per_iteration_s: float = math.nan
    solve_per_iteration_s: float = math.nan
    loop_per_iteration_s: float = math.nan  # the compiled Newton loop (dense systems)
    factorizations: float = math.nan
    linear_solver: str = ""
    floor_s: float = math.nan
    floor_detail: str = ""
    steps_per_stage: float = math.nan
    time_per_step_s: float = math.nan
    peak_rss_mb: float = math.nan
    check: str = ""
    check_ok: bool | None = None
    extra: dict = field(default_factory=dict)


# ------------------------------------------------------------------------ scenes


def _cache() -> Path:
    return OUT / "cache"


def random100k_packing(generate: bool, say) -> Path | None:
    """The on-demand 10⁵ packing, cached in reports/bench/cache/ (with its generation time
    and the generator's summary line in random100k.json); None if it is not cached and
    ``generate`` is false, or if the generator failed (its output is then shown)."""
    path = _cache() / "random100k.csv"
    if path.is_file():
        return path
    if not generate:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    say("generating random100k (gemwb pack random --n 100000 --seed 1; minutes) ...")
    partial = path.with_suffix(".partial.csv")
    t0 = time.perf_counter()
    cmd = ["pack", "random", "--n", "100000", "--seed", "1", "-o", str(partial)]
    done = subprocess.run([sys.executable, "-m", "gem", *cmd], capture_output=True, text=True)
    if done.returncode != 0 or not partial.is_file():
        print(f"bench: random100k generation failed:\n{done.stdout}{done.stderr}", file=sys.stderr)
        partial.unlink(missing_ok=True)
        return None
    info = {
        "generation_s": round(time.perf_counter() - t0, 1),
        "command": "gemwb " + " ".join(cmd[:-1] + ["reports/bench/cache/random100k.csv"]),
        "summary": done.stdout.strip().splitlines(),
    }
    (path.with_suffix(".json")).write_text(json.dumps(info, indent=1) + "\n")
    partial.replace(path)
    return path


def scene_for(case: Case, engine: str, workdir: Path):
    """The scene a case runs (a TOML written into workdir so a subprocess can load it)."""
    from gem.core.scene import read_toml, scene_from_dict, to_toml

    if case.family == "fcc":
        from gem.core.packing import write_packing
        from gem.packings.lattice import fcc_block

        pk = fcc_block(FCC_CELLS[case.label])
        write_packing(pk, workdir / f"{case.label}.csv")
        raw = {
            "name": case.label,
            "description": f"FCC block of {FCC_CELLS[case.label]}^3 cells (bench)",
            "packing": {"file": f"{case.label}.csv"},
            "contact": {"kn": 142.2, "kt": 99.54, "friction_deg": 25.0},
            "loading": {"p0": 5.0, "path": "triaxial", "increment": 0.06},
            "gem": {"geometry": "small"},
        }
    else:
        name = "random10k" if case.label == "random100k" else case.label
        raw = read_toml(SCENES / f"{name}.toml")
        if case.label == "random100k":
            raw["packing"]["file"] = str(_cache() / "random100k.csv")
        else:
            raw["packing"]["file"] = str((SCENES / raw["packing"]["file"]).resolve())
        raw["name"] = case.label
    p0 = raw["loading"]["p0"]
    raw["loading"]["iso_increment"] = p0 / case.iso
    raw["loading"]["max_stages"] = case.shear
    raw.setdefault("output", {})["contacts"] = "auto"
    timeout = max(case.limit_s * 2, 60.0)  # the bench's own limit acts first
    if engine == "gem":
        raw.setdefault("gem", {})["timeout_s"] = timeout
        # whole stages: the bench measures the stage solve itself; gem.path_tolerance
        # re-solves a stage in pieces for accuracy, which the trade-off measures (at the
        # default 0.002 random10k did not finish within the 240 s limit)
        raw["gem"]["path_tolerance"] = 0.0
    else:
        raw.setdefault(engine, {})["timeout_s"] = timeout
    path = workdir / f"{case.label}.{engine}.toml"
    path.write_text(to_toml(raw))
    return scene_from_dict(raw, path)


# ---------------------------------------------------------------------- the child


def fcc_ratio_check(stages, kn: float, kt: float) -> tuple[str, bool]:
    """Δεx/Δεz over the shear stages against −(kn − kt)/(3kn + kt), and εx = εy = εz after
    consolidation; relative tolerance FCC_RATIO_TOL."""
    iso = stages[stages["phase"] == "isotropic"]
    sh = stages[stages["phase"] == "shear"]
    if len(iso) == 0 or len(sh) == 0:
        return "no shear stage reached", False
    e0 = iso.iloc[-1]
    exact = -(kn - kt) / (3 * kn + kt)
    dex = sh["ex"].to_numpy() - e0["ex"]
    dez = sh["ez"].to_numpy() - e0["ez"]
    ratio = dex / dez
    err = float(max(abs(ratio / exact - 1.0)))
    iso_spread = float(max(abs(e0["ex"] - e0["ez"]), abs(e0["ey"] - e0["ez"])) / abs(e0["ez"]))
    ok = err <= FCC_RATIO_TOL and iso_spread <= FCC_RATIO_TOL
    text = (
        f"dex/dez = {ratio[-1]:.15g} vs exact {exact:.15g} (max rel. error {err:.2e} over "
        f"{len(sh)} shear stages), isotropic ex=ey=ez to {iso_spread:.1e}; "
        f"tolerance {FCC_RATIO_TOL:g}: {'PASS' if ok else 'FAIL'}"
    )
    return text, ok


def measure_floor(scene) -> tuple[float, str]:
    from gem.engines.gem import measure_floor as floor_fn

    f = floor_fn(scene)
    total = float(f["assemble_s"] + f["factor_s"] + f["solve_s"])
    return total, (
        f"assemble {f['assemble_s']:.3g} s + factor {f['factor_s']:.3g} s + solve "
        f"{f['solve_s']:.3g} s ({f['library']}, {f['n_unknowns']} unknowns, {f['nnz']} nnz)"
    )


def run_child(case: Case, engine: str, workdir: Path) -> Result:
    """Run one case on one engine (in this process) and measure it."""
    import numpy as np
    import pandas as pd

    from gem.core.rundir import read_run
    from gem.engines import run

    res = Result(case.label, case.family, engine)
    scene = scene_for(case, engine, workdir)
    t0 = time.perf_counter()
    run_dir = run(scene, engine, workdir / f"run-{engine}", progress=False)
    res.wall_s = time.perf_counter() - t0
    r = read_run(run_dir)
    st, meta = r.stages, r.meta
    res.n = int(meta.get("n_spheres", 0))
    res.stages = len(st)
    sh = st[st["phase"] == "shear"]
    res.shear_stages = len(sh)
    wall = st["wall_s"].to_numpy(float)
    iso_rows = int((st["phase"] == "isotropic").sum())
    res.consolidation_s = float(wall[iso_rows - 1]) if iso_rows else math.nan
    if len(sh):
        res.time_per_stage_s = float(
            (wall[-1] - (wall[iso_rows - 1] if iso_rows else 0.0)) / len(sh)
        )
        durations = np.diff(np.r_[wall[iso_rows - 1] if iso_rows else 0.0, wall[iso_rows:]])
        res.median_stage_s = float(np.median(durations))
    if engine == "gem":
        its = sh["iterations"].to_numpy(float)
        res.iterations_per_stage = float(its.mean()) if len(its) else math.nan
        # per iteration over the shear stages (what a stage costs once consolidated)
        if res.iterations_per_stage > 0:
            res.time_per_iteration_s = res.time_per_stage_s / res.iterations_per_stage
        timing = meta.get("timing")
        total_it = meta.get("total_iterations") or (timing or {}).get("iterations")
        if timing:  # totals over the whole run (consolidation included)
            n_it = max(int(timing.get("iterations", total_it or 1)), 1)
            res.evaluate_per_iteration_s = timing["evaluate_s"] / n_it
            res.assemble_per_iteration_s = timing["assemble_s"] / n_it
            res.solve_per_iteration_s = timing["solve_s"] / n_it
            res.loop_per_iteration_s = timing.get("newton_loop_s", 0.0) / n_it
            res.factorizations = float(timing.get("factorizations", math.nan))
        else:
            res.detail = "timing split: not available (meta.timing missing)"
        res.linear_solver = str(meta.get("settings", {}).get("linear_solver", ""))
        res.unknowns = int(meta.get("model", {}).get("n_unknowns", 0) or 0)
        try:
            res.floor_s, res.floor_detail = measure_floor(scene)
        except Exception as exc:  # the floor is a measurement, not the run: report it
            res.floor_detail = f"floor: failed ({type(exc).__name__}: {exc})"[:300]
        if case.family == "fcc":
            c = scene.data["contact"]
            res.check, res.check_ok = fcc_ratio_check(st, c["kn"], c["kt"])
    else:
        # the run's clock per stage (wall_s column; LIGGGHTS: the harness' stamps, see
        # gem.engines.dem.run_subprocess): start-up and the parse are not part of a stage;
        # time per stage = steps per stage x time per step
        steps = sh["steps"].to_numpy(float)
        res.steps_per_stage = float(steps.mean()) if len(steps) else math.nan
        if res.steps_per_stage > 0:
            res.time_per_step_s = res.time_per_stage_s / res.steps_per_stage
    res.extra = {"end_reason": meta.get("end_reason", ""), "load": os.getloadavg()}
    if res.shear_stages < case.shear:
        res.status = "incomplete"
        res.detail = (res.detail + "; " if res.detail else "") + (
            f"{res.shear_stages}/{case.shear} shear stages ({meta.get('end_reason', '')}: "
            f"{str(meta.get('end_detail', ''))[:120]})"
        )
    del pd
    return res


# --------------------------------------------------------------------- the parent


def _limit_memory(gb: float):
    def set_limit():
        b = int(gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (b, b))

    return set_limit


def run_case(case: Case, engine: str, limit_s: float, mem_gb: float, workdir: Path) -> Result:
    """One (case, engine) in a subprocess under a time and memory limit; never raises."""
    out = workdir / f"{case.label}.{engine}.json"
    argv = [sys.executable, "-m", "gem.studies.bench", "--child", case.label, engine]
    argv += ["--workdir", str(workdir), "--result", str(out)]
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "2"), CI="1")
    log = workdir / f"{case.label}.{engine}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            argv,
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
            preexec_fn=_limit_memory(mem_gb),
        )
    deadline = time.monotonic() + limit_s
    status, usage, timed_out = None, None, False
    while status is None:
        pid, status_, usage_ = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            status, usage = status_, usage_
            break
        if time.monotonic() > deadline:
            timed_out = True
            os.killpg(proc.pid, signal.SIGKILL)
            _, status, usage = os.wait4(proc.pid, 0)
            break
        time.sleep(0.2)
    proc.returncode = os.waitstatus_to_exitcode(status)
    rss_mb = usage.ru_maxrss / 1024.0 if usage else math.nan
    if timed_out:
        return Result(
            case.label, case.family, engine, "time limit", f"> {limit_s:.0f} s", peak_rss_mb=rss_mb
        )
    if proc.returncode != 0 or not out.is_file():
        # the report gets the child's last line (its error), not a traceback
        lines = [t for t in log.read_text(errors="replace").splitlines() if t.strip()]
        last = lines[-1].strip() if lines else "no output"
        memory = any(k in last for k in ("MemoryError", "Cannot allocate", "PARDISO error -2"))
        return Result(
            case.label,
            case.family,
            engine,
            "out of memory" if memory else "failed",
            f"exit {proc.returncode}: {last[:300]}",
            peak_rss_mb=rss_mb,
        )
    d = json.loads(out.read_text())
    d.update(peak_rss_mb=rss_mb)
    return Result(**d)


REPEAT_UP_TO = 10_000  # GEM cases up to this N run --repeats times (fcc100k once: a minute)


def median_run(runs: list[Result]) -> Result:
    """One GEM case's runs as one row: the run with the median s/stage (the lower of two),
    every run's s/stage in ``extra["s_per_stage_runs"]``. A case whose first run is not ok
    is that run (it is not repeated); a repeat that is not ok is named in the detail."""
    first = runs[0]
    if first.status != "ok":
        return first
    ok = sorted((r for r in runs if r.status == "ok"), key=lambda r: r.time_per_stage_s)
    chosen = ok[(len(ok) - 1) // 2]
    chosen.extra = dict(chosen.extra, s_per_stage_runs=[r.time_per_stage_s for r in runs])
    bad = [r for r in runs if r.status != "ok"]
    if bad:
        note = f"{len(bad)} of {len(runs)} runs {bad[0].status}: {bad[0].detail}"
        chosen.detail = (chosen.detail + "; " if chosen.detail else "") + note[:200]
    return chosen


def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, spec)


def _null_for_nan(value):
    if isinstance(value, dict):
        return {k: _null_for_nan(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_null_for_nan(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _generation_lines(info) -> list[str]:
    """The cached random100k packing's provenance: its command, generation time and the
    generator's summary line."""
    if not info:
        return []
    return [
        f"random100k's packing (cached): `{info.get('command', '')}`, generated in "
        f"{info.get('generation_s', math.nan):.0f} s — {' '.join(info.get('summary', [])[:1])}",
        "",
    ]


def write_report(results: list[Result], out: Path, meta: dict) -> None:
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    (out / "cases").mkdir(exist_ok=True)
    for r in results:
        # not measured (a failed or skipped case, a GEM-only column of a DEM case): null,
        # not NaN (which is no JSON)
        (out / "cases" / f"{r.label}.{r.engine}.json").write_text(
            json.dumps(_null_for_nan(asdict(r)), indent=1, default=str, allow_nan=False) + "\n"
        )
    df = pd.DataFrame([{k: v for k, v in asdict(r).items() if k != "extra"} for r in results])
    df.to_csv(out / "bench.csv", index=False)
    lines = [
        "# GEM bench: cost against N (`make bench`)",
        "",
        f"Run {meta['start']} – {meta['end']} on {meta['host']} ({os.cpu_count()} cores), "
        f"load average at start {meta['load_start']}, at end {meta['load_end']}; budget "
        f"{meta['budget_s']:.0f} s, memory limit {meta['mem_gb']:g} GB per case. Timings are "
        "wall-clock and noisy when the machine is shared: compare ratios within this run.",
        "",
        *_generation_lines(meta.get("random100k_generation")),
        "## GEM",
        "",
        "s/stage (mean, median), it/stage, s/it: over the shear stages (the first of them "
        "redistributes the slips of the consolidation: the median is the steady stage); "
        "evaluate / assembly / solve: s per iteration over the whole run (meta.timing), and "
        "compiled loop: the three together where Newton's loop runs compiled (dense systems); "
        "consolidation: wall time to p0. Cases up to 10⁴ spheres run several times (the "
        "first before the DEM engines, the others after them): the row is the run with the "
        "median s/stage, and *runs* gives every run's s/stage.",
        "",
        "| case | N | status | stages (shear) | consolidation s | s/stage | median s/stage | "
        "runs (s/stage) | it/stage | s/it | evaluate | assembly | solve | compiled loop | "
        "floor (s) | GEM:floor per it | peak RSS MB | solver |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if r.engine != "gem":
            continue
        ratio = r.time_per_iteration_s / r.floor_s if r.floor_s == r.floor_s else math.nan
        lines.append(
            f"| {r.label} | {r.n or '–'} | {r.status}{': ' + r.detail if r.detail else ''} | "
            f"{r.stages} ({r.shear_stages}) | {_fmt(r.consolidation_s)} | "
            f"{_fmt(r.time_per_stage_s)} | {_fmt(r.median_stage_s)} | "
            f"{', '.join(_fmt(v) for v in r.extra.get('s_per_stage_runs', [])) or '–'} | "
            f"{_fmt(r.iterations_per_stage)} | {_fmt(r.time_per_iteration_s)} | "
            f"{_fmt(r.evaluate_per_iteration_s)} | {_fmt(r.assemble_per_iteration_s)} | "
            f"{_fmt(r.solve_per_iteration_s)} | {_fmt(r.loop_per_iteration_s)} | "
            f"{_fmt(r.floor_s)} | {_fmt(ratio)} | "
            f"{_fmt(r.peak_rss_mb, '.0f')} | {r.linear_solver or '–'} |"
        )
    floors = [f"- {r.label}: {r.floor_detail}" for r in results if r.floor_detail]
    if floors:
        lines += ["", "Floor (same subprocess, first shear stage):", ""] + floors
    checks = [f"- {r.label}: {r.check}" for r in results if r.check]
    if checks:
        lines += ["", "FCC blocks against the exact affine answer (small displacement):", ""]
        lines += checks
    lines += [
        "",
        "## DEM (steps per shear stage × time per step)",
        "",
        "| case | engine | N | status | steps/stage | s/step | s/stage | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if r.engine == "gem":
            continue
        lines.append(
            f"| {r.label} | {r.engine} | {r.n or '–'} | "
            f"{r.status}{': ' + r.detail if r.detail else ''} | {_fmt(r.steps_per_stage)} | "
            f"{_fmt(r.time_per_step_s)} | {_fmt(r.time_per_stage_s)} | "
            f"{_fmt(r.peak_rss_mb, '.0f')} |"
        )
    lines += ["", "## GEM : fastest DEM (time per shear stage)", ""]
    for r in results:
        if r.engine != "gem" or r.status != "ok":
            continue
        dem = [d for d in results if d.label == r.label and d.engine != "gem" and d.status == "ok"]
        dem = [d for d in dem if d.time_per_stage_s == d.time_per_stage_s]
        if dem:
            best = min(dem, key=lambda d: d.time_per_stage_s)
            ratio = r.time_per_stage_s / best.time_per_stage_s
            lines.append(
                f"- {r.label}: GEM {_fmt(r.time_per_stage_s)} s : {best.engine} "
                f"{_fmt(best.time_per_stage_s)} s = {_fmt(ratio)}"
            )
    lines += ["", "![time per stage](time_per_stage.png)", ""]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    plot(results, out / "time_per_stage.png")


def plot(results: list[Result], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    styles = {"gem": ("o", "C0"), "yade": ("s", "C1"), "liggghts": ("^", "C2")}
    for engine, (marker, colour) in styles.items():
        for family, line in (("random", "-"), ("fcc", ":")):
            pts = [
                (r.n, r.time_per_stage_s)
                for r in results
                if r.engine == engine
                and r.family == family
                and r.status == "ok"
                and r.n
                and r.time_per_stage_s == r.time_per_stage_s
                and r.time_per_stage_s > 0
            ]
            if pts:
                pts.sort()
                ax.plot(*zip(*pts), line, marker=marker, color=colour, label=f"{engine} ({family})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("spheres N")
    ax.set_ylabel("wall time per shear stage (s)")
    ax.grid(True, which="both", alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", nargs=2, metavar=("CASE", "ENGINE"), help=argparse.SUPPRESS)
    ap.add_argument("--workdir", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    ap.add_argument("-o", "--output", default=str(OUT))
    ap.add_argument("--cases", help="comma-separated case labels (default: all)")
    ap.add_argument("--max-n", type=int, default=200000, help="skip cases above this N")
    ap.add_argument("--engines", default="gem,yade,liggghts")
    ap.add_argument("--budget-s", type=float, default=840.0, help="whole bench (default 14 min)")
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="runs of each GEM case up to 10⁴ spheres (the median is reported)",
    )
    ap.add_argument("--mem-gb", type=float, default=16.0, help="address-space limit per case")
    ap.add_argument(
        "--generate",
        action="store_true",
        help="generate random100k's packing first if it is not cached (about 42 min; "
        "docs/decisions.md §11)",
    )
    args = ap.parse_args(argv)
    cases = {c.label: c for c in CASES}
    if args.child:
        case, engine = cases[args.child[0]], args.child[1]
        res = run_child(case, engine, Path(args.workdir))
        Path(args.result).write_text(json.dumps(asdict(res), default=float) + "\n")
        return 0
    quiet = not sys.stderr.isatty() or bool(os.environ.get("CI"))
    say = (lambda m: None) if quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    unknown = [c for c in (args.cases or "").split(",") if c and c not in cases]
    if unknown:
        ap.error(f"--cases = {unknown[0]!r}: unknown case (choose {', '.join(cases)})")
    chosen = [cases[c] for c in args.cases.split(",") if c] if args.cases else CASES
    chosen = [c for c in chosen if c.n_nominal <= args.max_n]
    from gem.studies.sweep import engines_or_exit

    engines = engines_or_exit(ap, args)
    from gem.engines import adapter

    if args.generate and any(c.label == "random100k" for c in chosen):
        # before the budget's clock starts: input preparation, not a measurement
        random100k_packing(True, say)
    generation = _cache() / "random100k.json"
    t_start = time.monotonic()
    meta = {
        "start": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "host": os.uname().nodename,
        "load_start": " ".join(f"{v:.1f}" for v in os.getloadavg()),
        "budget_s": args.budget_s,
        "mem_gb": args.mem_gb,
        "random100k_generation": (
            json.loads(generation.read_text()) if generation.is_file() else None
        ),
    }
    results = []
    with tempfile.TemporaryDirectory(prefix="gem-bench-") as tmp:
        # GEM over every size first (the point of the bench), then the DEM engines with
        # what is left of the budget, then GEM's repeats (REPEAT_UP_TO): apart in time, so
        # that a slow spell of the machine does not fall on every run of a case
        plan = [(e, c, 0) for e in engines for c in chosen]
        if "gem" in engines:
            plan += [
                ("gem", c, k)
                for k in range(1, max(1, args.repeats))
                for c in chosen
                if c.n_nominal <= REPEAT_UP_TO
            ]
        gem_runs: dict[str, list[Result]] = {}

        def keep(r: Result) -> None:  # a GEM run joins its case's runs (median_run)
            (gem_runs.setdefault(r.label, []) if r.engine == "gem" else results).append(r)

        for engine, case, k in plan:
            if engine != "gem" and not case.dem:
                continue
            if k and gem_runs[case.label][0].status != "ok":
                continue  # a case that failed is reported, not repeated
            if engine != "gem" and not adapter(engine).available():
                results.append(
                    Result(
                        case.label,
                        case.family,
                        engine,
                        "not available",
                        f"{engine} not installed",
                    )
                )
                continue
            if case.label == "random100k" and random100k_packing(args.generate, say) is None:
                keep(
                    Result(
                        case.label,
                        case.family,
                        engine,
                        "skipped",
                        "packing not generated: run with --generate (gemwb pack random "
                        "--n 100000 --seed 1, about 42 min; cached in reports/bench/cache)",
                    )
                )
                continue
            left = args.budget_s - (time.monotonic() - t_start)
            if left < 10:
                if not k:
                    keep(Result(case.label, case.family, engine, "skipped", "bench budget used up"))
                continue
            limit = min(case.limit_s, left)
            say(
                f"[{time.monotonic() - t_start:6.0f} s] {case.label} on {engine} "
                f"{'(repeat ' + str(k) + ') ' if k else ''}(limit {limit:.0f} s) ..."
            )
            work = Path(tmp) / f"{case.label}-{engine}-{k}"
            work.mkdir()
            r = run_case(case, engine, limit, args.mem_gb, work)
            keep(r)
            say(
                f"         {r.status} {r.detail[:100]} "
                f"s/stage {_fmt(r.time_per_stage_s)}, peak {_fmt(r.peak_rss_mb, '.0f')} MB"
                + (f"; {r.check}" if r.check else "")
            )
        results = [median_run(gem_runs[c.label]) for c in chosen if c.label in gem_runs] + results
    meta["end"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    meta["load_end"] = " ".join(f"{v:.1f}" for v in os.getloadavg())
    write_report(results, Path(args.output), meta)
    bad = [r for r in results if r.check_ok is False]
    for r in bad:
        print(f"FCC check failed: {r.label}: {r.check}", file=sys.stderr)
    print(f"bench: {len(results)} runs -> {args.output}/README.md")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
