"""The extremes matrix (docs/model.md §11, issue 7): every case, every engine, one clear outcome.

Rows are variations of fcc14 (μσ = 0): stiffness ratios, friction angles, stiffness
scale, a 100× increment, loading past the peak, touching / barely separated contacts and
degenerate input; random141 from a start that is not rigid under its first load; plus
"model only what a scene requires" rows that measure what modelling
more than a scene needs costs (rotational DOFs without friction, updated geometry at
1e-4 strains, free boundary rotations). Each cell is the outcome — converged, a reported
loss of stability at τoct/p = …, exit 2 with the message, or an engine error with its
log line — and the time. A cell whose output holds a NaN is a failure of the workbench.

``python -m gem.studies.extremes [--engines gem,yade,liggghts] [-o reports/extremes.md]``
"""

from __future__ import annotations

import argparse
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gem.core.constants import PAPER_KN as KN, PAPER_KT as KT

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "reference_runs" / "scenes"
FCC14 = SCENES / "fcc14.toml"
BASE = ("loading.mu_sigma=0.0",)
P0, D = 5.0, 0.02


@dataclass
class Row:
    name: str
    what: str
    overrides: tuple = ()
    packing: str | None = None  # name of a packing builder below (degenerate inputs)
    group: str = "extremes"
    dem_overrides: tuple = ()
    scene: str = "fcc14.toml"  # in reference_runs/scenes; BASE applies to fcc14 only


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
    Row(
        "friction 45°, unstable left",
        "rough, GEM leaving equilibria damped motion would not stay at (gem.unstable = leave)",
        ("contact.friction_deg=45.0", "gem.unstable=leave"),
    ),
    Row("friction 89°", "nearly no sliding", ("contact.friction_deg=89.0",)),
    Row("kn/(p0·d) = 10", "very soft springs (overlaps 10 % of d)", _stiffness(10.0)),
    Row("kn/(p0·d) = 1e6", "very stiff springs (overlaps 1e-6 of d)", _stiffness(1e6)),
    Row(
        "increment ×100",
        "Δσz = 6 (100× the scene's), μσ = −1",
        ("loading.increment=6.0", "loading.mu_sigma=-1.0"),
    ),
    Row("past the peak", "the scene's path to 2000 stages (μσ = −1)", ("loading.mu_sigma=-1.0",)),
    Row("exactly touching", "fcc14 as shipped: all 36 contacts at zero overlap", ()),
    Row(
        "barely separated",
        "every centre distance ×(1 + 1e-6): gaps of 1e-6·d",
        (),
        packing="separated",
    ),
    Row("coincident centres", "sphere 13 placed on sphere 12", (), packing="coincident"),
    Row("zero radius", "sphere 3 with radius 0", (), packing="zero_radius"),
    Row(
        "floating internal sphere",
        "an extra internal sphere (r = 0.1 d) in the empty octahedral hole",
        (),
        packing="floating",
    ),
    Row(
        "loose start",
        "random141 with kn = 3000: its first load steps a third as deep, so the packing as "
        "given is not rigid under them and snaps through (stage 2) until near pairs close",
        ("contact.kn=3000.0",),
        scene="random141.toml",
    ),
    Row(
        "unloading start",
        "random141 consolidated in steps of 0.0035, a sixth of the shipped: its first target is "
        "below the 0.008 its overlaps carry as given, so the packing unloads toward jamming "
        "(about 100 of 266 contacts open) before it is loaded to p0",
        ("loading.iso_increment=0.0035",),
        scene="random141.toml",
    ),
    Row(
        "rotations, frictionless",
        "GEM keeps rotational DOFs although friction is 0 (gem.rotations = always)",
        ("contact.friction_deg=0.0", "gem.rotations=always"),
        group="model",
    ),
    Row(
        "small displacement",
        "small-displacement analysis where strains are ~1e-4 (μσ = −1)",
        ("gem.geometry=small", "loading.mu_sigma=-1.0"),
        group="model",
    ),
    Row(
        "updated geometry",
        "updated geometry, same path (the reference)",
        ("loading.mu_sigma=-1.0",),
        group="model",
    ),
    Row(
        "free boundary rotation",
        "boundary spheres free to rotate (μσ = −1)",
        ("boundary.rotation=free", "loading.mu_sigma=-1.0"),
        group="model",
    ),
]


def build_packing(kind: str, out: Path) -> Path:
    from gem.core.packing import Packing, to_csv_text
    from gem.packings.lattice import fcc14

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
    text = to_csv_text(
        Packing(pos=pos, radius=np.where(radius > 0, radius, 1.0), boundary=boundary)
    )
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
        return SCENES / row.scene
    csv = build_packing(row.packing, tmp)
    text = FCC14.read_text().replace('file = "../packings/fcc14.csv"', f'file = "{csv.name}"')
    path = tmp / f"{row.packing}.toml"
    path.write_text(text)
    return path


@dataclass
class Cell:
    outcome: str
    seconds: float
    ok: bool = True  # False: the workbench misbehaved (NaN, traceback)
    stages: int = 0
    extra: dict = field(default_factory=dict)


def _has_nan(run_dir: Path) -> bool:
    for name in ("stages.csv", "meta.json"):
        txt = (run_dir / name).read_text().lower()
        if "nan" in txt.replace("nanosec", "") or "inf," in txt:
            return True
    from gem.core.rundir import read_contacts

    c = read_contacts(run_dir)
    return bool(len(c)) and not np.isfinite(c.select_dtypes("number").to_numpy(float)).all()


def describe(run) -> tuple[str, int]:
    st, m = run.stages, run.meta
    n = len(st)
    reason = m.get("end_reason", "?")
    if reason in ("loss_of_stability", "peak", "no_equilibrium"):  # GEM's end classes
        what = reason.replace("_", " ")
        if n == 0:
            return f"{what} before stage 1 ({m.get('end_detail', '')[:90]})", 0
        return (
            f"{what} at τoct/p = {st['stress_ratio'].iloc[-1]:.4g} "
            f"(stage {int(st['stage'].iloc[-1])})",
            n,
        )
    if reason in ("stage_not_reached", "strain_runaway"):
        if not n:
            return f"{reason.replace('_', ' ')}: no stage recorded", 0
        last = f"τoct/p = {st['stress_ratio'].iloc[-1]:.4g} (stage {int(st['stage'].iloc[-1])})"
        return f"{reason.replace('_', ' ')} after {last}", n
    slips = int(st["n_slip_onsets"].sum()) if n else 0
    return (
        f"converged: {reason.replace('_', ' ')}, {n} stages, {slips} slip onsets, "
        f"last τoct/p = {st['stress_ratio'].iloc[-1]:.4g}",
        n,
    )


def cell_point(row: Row, engine: str, tmp: Path, timeout_s: float):
    """The sweep point of one cell (its scene written under ``tmp``), or the finished
    :class:`Cell` when the cell does not apply to ``engine``."""
    from gem.studies.sweep import Point

    if engine != "gem" and any(o.startswith("gem.") for o in row.overrides):
        return Cell("— (a GEM setting)", 0.0)
    work = Path(tempfile.mkdtemp(dir=tmp))
    overrides = list(BASE if row.scene == "fcc14.toml" else ()) + list(row.overrides)
    if engine != "gem":
        overrides += [f"{engine}.timeout_s={timeout_s!r}"] + list(row.dem_overrides)
    else:
        overrides += [f"gem.timeout_s={timeout_s!r}"]
    return Point(str(scene_file(row, work).resolve()), tuple(overrides), engine)


def inspect_cell(run) -> dict:
    """Runs in the sweep task while the run directory exists: outcome text, NaN check, and
    the contacts and sliding contacts of every stage."""
    text, n = describe(run)
    st = run.stages
    # contacts and sliding contacts per stage (branch_note): not among the sweep's columns
    statuses = st[["stage", "n_contacts", "n_sliding"]].to_numpy().tolist() if n else []
    return {"outcome": text, "nan": _has_nan(run.path), "statuses": statuses}


def cell_from(rec: dict) -> Cell:
    """The cell of one sweep summary."""
    import pandas as pd

    seconds = rec.get("task_s", rec.get("wall_s", 0.0))
    if rec["exit"] == 0:
        stages = pd.DataFrame(rec["stages"])
        n = rec["n_stages"]
        extra = {
            "wall_s": rec.get("engine_wall_s"),
            "effort": rec["effort"] if n else 0,
            "last_gamma": float(stages["gamma_oct"].iloc[-1]) if n else math.nan,
            "stages": stages,
            "statuses": {int(k): (int(c), int(sl)) for k, c, sl in rec.get("statuses", [])},
        }
        nan = rec["nan"]
        outcome = ("NaN IN OUTPUT; " if nan else "") + rec["outcome"]
        return Cell(outcome, seconds, ok=not nan, stages=n, extra=extra)
    kind, message = rec.get("error_type"), rec.get("message", rec["status"])
    if kind == "BadInput":
        return Cell(f"exit 2: {message}", seconds)
    if kind == "EngineError":
        lines = (rec.get("log") or "").splitlines()
        tail = [ln for ln in lines if "ERROR" in ln or "Error" in ln][-1:] or lines[-1:]
        return Cell(
            f"engine error: {message}" + (f" — log: {tail[0].strip()[:160]}" if tail else ""),
            seconds,
        )
    # a traceback here is a workbench bug: record it, never hide it
    return Cell(f"WORKBENCH ERROR {message}", seconds, ok=False)


def run_cell(row: Row, engine: str, tmp: Path, timeout_s: float) -> Cell:
    """One cell in this process (the same task the sweep runs on a worker)."""
    from gem.studies.sweep import run_point

    point = cell_point(row, engine, tmp, timeout_s)
    return point if isinstance(point, Cell) else cell_from(run_point(point, inspect=inspect_cell))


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
            ga, gb = (
                a["gamma_oct"].iloc[:n][pre].to_numpy(),
                b["gamma_oct"].iloc[:n][pre].to_numpy(),
            )
            diff = float(np.abs(ga - gb).max() / np.abs(ga).max()) if len(ga) else math.nan
            out.append(
                f"- **{name}** vs updated geometry (GEM, μσ = −1): pre-slip γoct differs by "
                f"{diff:.2e} of its max; {len(b)} vs {len(a)} stages; "
                f"{c.extra['effort']} vs {ref.extra['effort']} Newton iterations; "
                f"{c.seconds:.1f} s vs {ref.seconds:.1f} s."
            )
    return out


def branch_note(cells: dict, engines) -> list[str]:
    """Where the two friction-45° GEM runs (Newton's equilibria kept / unstable ones left)
    part, and which branch each DEM engine is on there: contacts and sliding contacts."""
    kept = cells.get(("friction 45°", "gem"))
    left = cells.get(("friction 45°, unstable left", "gem"))
    if not (kept and left and kept.stages and left.stages):
        return []
    a, b = kept.extra["statuses"], left.extra["statuses"]
    apart = sorted(k for k in set(a) & set(b) if a[k] != b[k])
    if not apart:
        return []
    s = apart[0]
    where = [f"GEM keeping {a[s][0]} contacts / {a[s][1]} sliding"]
    where.append(f"GEM leaving {b[s][0]} / {b[s][1]}")
    for e in engines:
        c = cells.get(("friction 45°", e))
        if e != "gem" and c and c.stages:
            at = c.extra["statuses"].get(s)
            where.append(f"{e} {at[0]} / {at[1]}" if at else f"{e} –")
    return [
        f"- **friction 45°**: the two GEM runs part at stage {s}, where Newton's equilibrium is "
        'unstable for damped motion (docs/model.md, "Unstable equilibria"): '
        + "; ".join(where)
        + "."
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gem.studies.extremes")
    ap.add_argument("--engines", default="gem,yade,liggghts")
    ap.add_argument("-o", "--output", default=str(ROOT / "reports" / "extremes.md"))
    ap.add_argument("--timeout", type=float, default=900.0, help="per cell")
    from gem.studies.sweep import add_cluster_arguments

    add_cluster_arguments(ap)
    ap.add_argument(
        "--workdir",
        default=None,
        help="where the cells' scenes and packings are written (default: a temporary "
        "directory; on a multi-machine cluster give one every worker can reach)",
    )
    args = ap.parse_args(argv)
    from gem.studies.sweep import engines_or_exit, run_points

    engines = engines_or_exit(ap, args)

    cells = {}
    with tempfile.TemporaryDirectory(prefix="gem-extremes-", dir=args.workdir) as tmp:
        work = [(row, e) for row in ROWS for e in engines]
        todo = [cell_point(row, e, Path(tmp), args.timeout) for row, e in work]
        pts = [p for p in todo if not isinstance(p, Cell)]
        recs = iter(
            run_points(pts, workers=args.workers, scheduler=args.scheduler, inspect=inspect_cell)
        )
        for (row, e), p in zip(work, todo):
            cell = p if isinstance(p, Cell) else cell_from(next(recs))
            cells[(row.name, e)] = cell
            print(f"{row.name:>26} {e:<8} {cell.seconds:7.1f} s  {cell.outcome[:150]}", flush=True)
    lines = [
        "# Extremes matrix",
        "",
        "fcc14 unless the row names another scene (μσ = 0 unless the row says otherwise; "
        "our FCC reading of the paper's 14-sphere cell, d = 2e-2 cm), every engine, one "
        "outcome per cell: converged, a reported loss of stability, "
        "exit 2 with the message, or an engine error with its log line; the time in seconds. "
        f"Per-cell time limit {args.timeout:g} s. Generated by `python -m gem.studies.extremes` "
        f"(engines: {', '.join(engines)}).",
        "",
    ]
    for group, title in (
        ("extremes", "## Extremes"),
        ("model", "## Model only what a scene requires"),
    ):
        lines += [
            title,
            "",
            "| case | what | " + " | ".join(engines) + " |",
            "|---|---|" + "---|" * len(engines),
        ]
        for row in [r for r in ROWS if r.group == group]:
            cs = [cells[(row.name, e)] for e in engines]
            lines.append(
                f"| {row.name} | {row.what} | "
                + " | ".join(f"{c.outcome.replace('|', '/')} ({c.seconds:.1f} s)" for c in cs)
                + " |"
            )
        lines.append("")
    lines += model_costs(cells)
    lines += branch_note(cells, engines)
    bad = [k for k, c in cells.items() if not c.ok]
    if bad:
        lines += ["", "**Workbench failures:** " + ", ".join(f"{r} on {e}" for r, e in bad)]
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
