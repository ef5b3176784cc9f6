"""The extremes matrix (SPEC §6, issue 7): every case, every engine, one clear outcome.

Rows are variations of fcc14 (μσ = 0): stiffness ratios, friction angles, stiffness
scale, a 100× increment, loading past the peak, touching / barely separated contacts and
degenerate input; plus "model only what a scene requires" rows that measure what modelling
more than a scene needs costs (rotational DOFs without friction, updated geometry at
1e-4 strains, free boundary rotations). Each cell is the outcome — converged, a reported
loss of stability at τoct/p = …, exit 2 with the message, or an engine error with its
log line — and the time. A cell whose output holds a NaN is a failure of the workbench.

``python -m gem.extremes [--engines gem,yade,liggghts] [-o reports/extremes.md]``
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FCC14 = ROOT / "reference_runs" / "scenes" / "fcc14.toml"
BASE = ("loading.mu_sigma=0.0",)
KN, KT, P0, D = 142.2, 99.54, 5.0, 0.02


@dataclass
class Row:
    name: str
    what: str
    overrides: tuple = ()
    packing: str | None = None      # name of a packing builder below (degenerate inputs)
    group: str = "extremes"
    dem_overrides: tuple = ()


def _stiffness(scale_kn_p0d: float):
    s = scale_kn_p0d * P0 * D / KN
    return (f"contact.kn={KN * s!r}", f"contact.kt={KT * s!r}")


ROWS = [
    Row("kt/kn = 1e-6", "tangential springs nearly absent", (f"contact.kt={KN * 1e-6!r}",)),
    Row("kt/kn = 0.01", "soft tangential springs", (f"contact.kt={KN * 0.01!r}",)),
    Row("kt/kn = 1", "tangential as stiff as normal", (f"contact.kt={KN!r}",)),
    Row("kt/kn = 10", "tangential stiffer than normal", (f"contact.kt={KN * 10!r}",)),
    Row("friction 0°", "frictionless", ("contact.friction_deg=0.0",)),
    Row("friction 1e-3°", "almost frictionless", ("contact.friction_deg=0.001",)),
    Row("friction 45°", "rough", ("contact.friction_deg=45.0",)),
    Row("friction 89°", "nearly no sliding", ("contact.friction_deg=89.0",)),
    Row("kn/(p0·d) = 10", "very soft springs (overlaps 10 % of d)", _stiffness(10.0)),
    Row("kn/(p0·d) = 1e6", "very stiff springs (overlaps 1e-6 of d)", _stiffness(1e6)),
    Row("increment ×100", "Δσz = 6 (100× the scene's), μσ = −1", ("loading.increment=6.0", "loading.mu_sigma=-1.0")),
    Row("past the peak", "the scene's path to 2000 stages (μσ = −1)", ("loading.mu_sigma=-1.0",)),
    Row("exactly touching", "fcc14 as shipped: all 36 contacts at zero overlap", ()),
    Row("barely separated", "every centre distance ×(1 + 1e-6): gaps of 1e-6·d", (), packing="separated"),
    Row("coincident centres", "sphere 13 placed on sphere 12", (), packing="coincident"),
    Row("zero radius", "sphere 3 with radius 0", (), packing="zero_radius"),
    Row("floating internal sphere", "an extra internal sphere (r = 0.1 d) in the empty octahedral hole", (), packing="floating"),
    Row("rotations, frictionless", "GEM keeps rotational DOFs although friction is 0 (gem.rotations = always)",
        ("contact.friction_deg=0.0", "gem.rotations=always"), group="model"),
    Row("small displacement", "small-displacement analysis where strains are ~1e-4 (μσ = −1)",
        ("gem.geometry=small", "loading.mu_sigma=-1.0"), group="model"),
    Row("updated geometry", "updated geometry, same path (the reference)", ("loading.mu_sigma=-1.0",), group="model"),
    Row("free boundary rotation", "boundary spheres free to rotate (μσ = −1)",
        ("boundary.rotation=free", "loading.mu_sigma=-1.0"), group="model"),
]


def build_packing(kind: str, out: Path) -> Path:
    from gem.packing import Packing, fcc14, to_csv_text

    p = fcc14(D)
    pos, radius, boundary = p.pos.copy(), p.radius.copy(), p.boundary.copy()
    if kind == "separated":
        pos *= 1 + 1e-6
    elif kind == "coincident":
        pos[13] = pos[12]
    elif kind == "zero_radius":
        radius[3] = 0.0
    elif kind == "floating":
        pos = np.vstack([pos, [0.0, 0.0, 0.0]])
        radius = np.r_[radius, 0.1 * D]
        boundary = np.r_[boundary, False]
    path = out / f"{kind}.csv"
    text = to_csv_text(Packing(pos=pos, radius=np.where(radius > 0, radius, 1.0), boundary=boundary))
    if kind == "zero_radius":  # to_csv_text is for valid packings: write the bad value by hand
        lines = text.splitlines()
        cells = lines[4].split(",")
        cells[4] = "0.0"
        lines[4] = ",".join(cells)
        text = "\n".join(lines) + "\n"
    path.write_text(text)
    return path


def scene_file(row: Row, tmp: Path) -> Path:
    if row.packing is None:
        return FCC14
    csv = build_packing(row.packing, tmp)
    text = FCC14.read_text().replace('file = "../packings/fcc14.csv"', f'file = "{csv.name}"')
    path = tmp / f"{row.packing}.toml"
    path.write_text(text)
    return path


@dataclass
class Cell:
    outcome: str
    seconds: float
    ok: bool = True          # False: the workbench misbehaved (NaN, traceback)
    stages: int = 0
    extra: dict = field(default_factory=dict)


def _has_nan(run_dir: Path) -> bool:
    import gzip

    for name in ("stages.csv", "meta.json"):
        txt = (run_dir / name).read_text().lower()
        if "nan" in txt.replace("nanosec", "") or "inf," in txt:
            return True
    with gzip.open(run_dir / "contacts.csv.gz", "rt") as fh:
        return "nan" in fh.read().lower()


def describe(run) -> tuple[str, int]:
    st, m = run.stages, run.meta
    n = len(st)
    reason = m.get("end_reason", "?")
    if reason == "loss_of_stability":
        if n == 0:
            return f"loss of stability before stage 1 ({m.get('end_detail', '')[:90]})", 0
        return f"loss of stability at τoct/p = {st['stress_ratio'].iloc[-1]:.4g} (stage {int(st['stage'].iloc[-1])})", n
    if reason in ("stage_not_reached", "strain_runaway"):
        if not n:
            return f"{reason.replace('_', ' ')}: no stage recorded", 0
        last = f"τoct/p = {st['stress_ratio'].iloc[-1]:.4g} (stage {int(st['stage'].iloc[-1])})"
        return f"{reason.replace('_', ' ')} after {last}", n
    slips = int(st["n_slip_onsets"].sum()) if n else 0
    return f"converged: {reason.replace('_', ' ')}, {n} stages, {slips} slip onsets, last τoct/p = {st['stress_ratio'].iloc[-1]:.4g}", n


def run_cell(row: Row, engine: str, tmp: Path, timeout_s: float) -> Cell:
    from gem.api import run
    from gem.errors import BadInput, EngineError
    from gem.scene import load_scene

    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(dir=tmp))
    try:
        overrides = list(BASE) + list(row.overrides)
        if engine != "gem":
            overrides += [f"{engine}.timeout_s={timeout_s!r}"] + list(row.dem_overrides)
        else:
            overrides += [f"gem.timeout_s={timeout_s!r}"]
        scene = load_scene(scene_file(row, work), overrides)
        if engine != "gem" and any(o.startswith("gem.") for o in row.overrides):
            return Cell("— (a GEM setting)", 0.0)
        r = run(scene, engine, work / "run", progress=False)
        text, n = describe(r)
        nan = _has_nan(r.path)
        extra = {"wall_s": r.meta.get("wall_s"), "effort": int(r.stages.filter(["iterations", "steps"]).sum().sum()) if n else 0,
                 "last_gamma": float(r.stages["gamma_oct"].iloc[-1]) if n else math.nan,
                 "stages": r.stages}
        return Cell(("NaN IN OUTPUT; " if nan else "") + text, time.perf_counter() - t0, ok=not nan, stages=n, extra=extra)
    except BadInput as exc:
        return Cell(f"exit 2: {exc}", time.perf_counter() - t0)
    except EngineError as exc:
        tail = [ln for ln in exc.log_tail.splitlines() if "ERROR" in ln or "Error" in ln][-1:] or exc.log_tail.splitlines()[-1:]
        return Cell(f"engine error: {exc}" + (f" — log: {tail[0].strip()[:160]}" if tail else ""), time.perf_counter() - t0)
    except Exception as exc:  # a traceback here is a workbench bug: record it, never hide it
        return Cell(f"WORKBENCH ERROR {type(exc).__name__}: {exc}", time.perf_counter() - t0, ok=False)


def model_costs(cells: dict) -> list[str]:
    """What modelling more than the scene needs changes and costs (GEM rows of group 'model')."""
    out = []
    ref = cells.get(("updated geometry", "gem"))
    for name in ("small displacement", "free boundary rotation"):
        c = cells.get((name, "gem"))
        if ref and c and c.stages and ref.stages:
            a, b = ref.extra["stages"], c.extra["stages"]
            n = min(len(a), len(b))
            pre = (a["n_sliding"].iloc[:n] == 0) & (b["n_sliding"].iloc[:n] == 0)
            ga, gb = a["gamma_oct"].iloc[:n][pre].to_numpy(), b["gamma_oct"].iloc[:n][pre].to_numpy()
            diff = float(np.abs(ga - gb).max() / np.abs(ga).max()) if len(ga) else math.nan
            out.append(f"- **{name}** vs updated geometry (GEM, μσ = −1): pre-slip γoct differs by {diff:.2e} of its "
                       f"max; {len(b)} vs {len(a)} stages; {c.extra['effort']} vs {ref.extra['effort']} Newton iterations; "
                       f"{c.seconds:.1f} s vs {ref.seconds:.1f} s.")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gem.extremes")
    ap.add_argument("--engines", default="gem,yade,liggghts")
    ap.add_argument("-o", "--output", default=str(ROOT / "reports" / "extremes.md"))
    ap.add_argument("--timeout", type=float, default=900.0, help="per cell")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    engines = [e for e in args.engines.split(",") if e]
    cells = {}
    with tempfile.TemporaryDirectory(prefix="gem-extremes-") as tmp:
        work = [(row, e) for row in ROWS for e in engines]
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for (row, e), cell in zip(work, pool.map(lambda w: run_cell(w[0], w[1], Path(tmp), args.timeout), work)):
                cells[(row.name, e)] = cell
                print(f"{row.name:>26} {e:<8} {cell.seconds:7.1f} s  {cell.outcome[:150]}", flush=True)
    lines = ["# Extremes matrix", "",
             "fcc14 (μσ = 0 unless the row says otherwise; our FCC reading of the paper's 14-sphere cell, "
             "d = 2e-2 cm), every engine, one outcome per cell: converged, a reported loss of stability, "
             "exit 2 with the message, or an engine error with its log line; the time in seconds. "
             f"Per-cell time limit {args.timeout:g} s. Generated by `python -m gem.extremes` "
             f"(engines: {', '.join(engines)}).", ""]
    for group, title in (("extremes", "## Extremes"), ("model", "## Model only what a scene requires")):
        lines += [title, "", "| case | what | " + " | ".join(engines) + " |", "|---|---|" + "---|" * len(engines)]
        for row in [r for r in ROWS if r.group == group]:
            cs = [cells[(row.name, e)] for e in engines]
            lines.append(f"| {row.name} | {row.what} | " + " | ".join(
                f"{c.outcome.replace('|', '/')} ({c.seconds:.1f} s)" for c in cs) + " |")
        lines.append("")
    lines += model_costs(cells)
    bad = [k for k, c in cells.items() if not c.ok]
    if bad:
        lines += ["", "**Workbench failures:** " + ", ".join(f"{r} on {e}" for r, e in bad)]
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
