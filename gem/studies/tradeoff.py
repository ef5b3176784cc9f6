"""Speed against accuracy (docs/model.md §11, issue 7): sweep the settings users trade,
measure both.

For one scene: a converged reference (GEM, increment/16, tolerance 1e-12, path tolerance
0.0005, and the check that it is converged: GEM at increment/8 must differ from it far
less than the smallest error reported), then one-at-a-time sweeps around each engine's defaults —
GEM: stress increment ×4 … ×1/8, Newton tolerance 1e-4 … 1e-12, small vs updated geometry;
YADE / LIGGGHTS: damping, timestep factor, settling (unbalanced-force) tolerance, servo
gain, density scaling; every engine: the consolidation increment ×4, and both increments
×4, ×8, … ×128 (GEM there also at coarse path tolerances). Each run's error
against the reference — γoct and εv at the run's own shear stages, the reference
interpolated there in target σz (exact at common stages), RMS and max relative to the
reference's max; the stress ratio of the first slip; the end of path — and its cost
(wall time, median of repeats; steps/iterations).

Every setting is one task of the Dask sweep layer (gem.studies.sweep: a LocalCluster of
``--workers`` processes, or ``--scheduler ADDRESS``); results are cached by a hash of
(resolved scene, engine, engine version) in ``DIR/cache``: re-running only runs what
changed. ``python -m gem.studies.tradeoff [SCENES...] [--engines ...] [-o DIR]``.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "reference_runs" / "scenes"
OUT = ROOT / "reports" / "tradeoff"
LEVELS = (0.10, 0.01, 0.001)
ERROR = "gamma_oct_rel_max"  # the headline error metric


@dataclass(frozen=True)
class Setting:
    engine: str
    knob: str  # what is varied ("default" for the engine's defaults)
    value: str
    overrides: tuple


def _fmt(v):
    return repr(v) if isinstance(v, float) else str(v).lower() if isinstance(v, bool) else str(v)


def sweeps(scene, engines) -> list[Setting]:
    inc = scene.data["loading"]["increment"]
    max_st = scene.data["loading"]["max_stages"]

    def shear_increment(f):  # the shear increment ×f, over at least as much of the path
        return (
            f"loading.increment={inc * f!r}",
            f"loading.max_stages={max(1, math.ceil(max_st / f))}",
        )

    def consolidation_increment(f):  # the consolidation increment ×f
        return (f"loading.iso_increment={scene.data['loading']['iso_increment'] * f!r}",)

    out = []
    if "gem" in engines:
        for f in (4.0, 2.0, 1.0, 0.5, 0.25, 0.125):
            out.append(Setting("gem", "increment", f"×{f:g}", shear_increment(f)))
        for tol in (1e-4, 1e-6, 1e-8, 1e-12):
            out.append(Setting("gem", "tolerance", f"{tol:g}", (f"gem.tolerance={tol!r}",)))
        for turn in PATH_TOLERANCES:
            if turn != scene.data["gem"]["path_tolerance"]:
                out.append(
                    Setting("gem", "path_tolerance", f"{turn:g}", (f"gem.path_tolerance={turn!r}",))
                )
        # the coarsest increment without sub-steps, consolidation as shipped
        whole = ("gem.path_tolerance=0.0",)
        out.append(
            Setting("gem", "increment, path_tolerance", "×4, 0", shear_increment(4.0) + whole)
        )
        out.append(Setting("gem", "geometry", "small", ("gem.geometry=small",)))
        # contact events located inside the steps (gem.events): as shipped, at ×4, and at ×4
        # with whole stages, where an error of integrating through an event would show most
        located = ("gem.events=locate",)
        for knob, value, extra in (
            ("events", "locate", ()),
            ("events, increment", "locate, ×4", shear_increment(4.0)),
            ("events, increment, path_tolerance", "locate, ×4, 0", shear_increment(4.0) + whole),
        ):
            out.append(Setting("gem", knob, value, extra + located))
    for e in engines:
        # consolidation in a quarter of the stages, for every engine: fcc14 is 84
        # consolidation stages and 42-100 shear stages, the same in every other setting
        out.append(Setting(e, "iso_increment", "×4", consolidation_increment(4.0)))
    for f in COARSE_FACTORS:
        # both increments ×f, for every engine alike (DEM relaxes each stage to equilibrium
        # however large its step); GEM also with its path tolerance coarsened: its error is
        # set by the tolerance, not by the increment (fcc14 μσ = +1 at ×4 and ×8: 6.0e-4
        # and 6.3e-4 at tolerance 0.01, 5.7e-3 and 1.0e-2 with whole stages)
        coarse = shear_increment(f) + consolidation_increment(f)
        for e in engines:
            out.append(Setting(e, "increment, iso_increment", f"×{f:g}, ×{f:g}", coarse))
        # and each engine's convergence test loosened there: the cheapest settings are the
        # coarse ones, so a looser test swept at the scene's increments alone never counted
        if "gem" in engines:
            key, values = COARSE_CONVERGENCE["gem"]
            for tol in (None,) + values:  # None: the scene's own Newton tolerance
                loose = () if tol is None else (f"gem.{key}={tol!r}",)
                knob = "increment, iso_increment, path_tolerance" + (", tolerance" if loose else "")
                for turn in COARSE_PATH_TOLERANCES:
                    value = f"×{f:g}, ×{f:g}, {turn:g}" + (f", {tol:g}" if loose else "")
                    turned = (f"gem.path_tolerance={turn!r}",)
                    out.append(Setting("gem", knob, value, coarse + loose + turned))
        for e in [e for e in engines if e != "gem"]:
            key, values = COARSE_CONVERGENCE[e]
            knob = f"increment, iso_increment, {key}"
            for tol in values if key in scene.data[e] else ():
                loose = coarse + (f"{e}.{key}={tol!r}",)
                out.append(Setting(e, knob, f"×{f:g}, ×{f:g}, {tol:g}", loose))
    for e in [e for e in engines if e != "gem"]:
        d = scene.data[e]
        out.append(Setting(e, "default", "default", ()))
        variants = {
            "damping": [0.2, 0.5, 0.95] if e == "yade" else None,
            "timestep_factor": [0.05, 0.1, 0.4],
            "unbalanced_tol": [1e-2, 1e-3, 1e-5, 1e-6],
            "servo_gain": [0.2, 1.0],
            "density_scaling": [not d["density_scaling"]],
        }
        for knob, values in variants.items():
            if values is None or knob not in d:
                continue
            for v in values:
                if v != d[knob]:
                    out.append(Setting(e, knob, _fmt(v), (f"{e}.{knob}={_fmt(v)}",)))
    return out


REFERENCE_FACTOR = 16
REFERENCE_PATH_TOLERANCE = 0.0005  # a quarter of the default: GEM's error is about linear in it
PATH_TOLERANCES = (0.0, 0.02, 0.005, 0.002, 0.0005)
# both increments ×f: the cheap end of every engine's trade. ×32 because at ×16 random141's
# YADE and LIGGGHTS were still getting faster at unchanged error (3.1 and 2.1 s); ×64 and
# ×128 because at ×32 GEM's cheapest run at error <= 1e-3 was still at 1.2e-4, so the sweep
# ended before GEM's trade did (random141 at ×64 / ×128: GEM 1.8e-4 / 1.7e-4, LIGGGHTS
# 1.1e-3 / 1.8e-3, YADE 1.6e-3 / 3.1e-3; decisions §21)
COARSE_FACTORS = (4.0, 8.0, 16.0, 32.0, 64.0, 128.0)
# GEM at the coarse increments. 0.04: between whole stages and 0.02 the sweep had no setting,
# and on fcc14 μσ = +1 at ×32 that gap held GEM's cheapest run at error <= 1e-3 (whole
# stages 7.7e-3, 0.04 8.4e-4 in 12.0 ms, 0.02 3.5e-4 in 15.3 ms; decisions §22)
COARSE_PATH_TOLERANCES = (0.0, 0.04, 0.02, 0.01, 0.005)
# each engine's convergence test at the coarse increments: the two loosest values swept at
# the scene's increments (GEM's Newton tolerance, the DEM engines' unbalanced-force ratio)
COARSE_CONVERGENCE = {
    "gem": ("tolerance", (1e-4, 1e-6)),
    "yade": ("unbalanced_tol", (1e-2, 1e-3)),
    "liggghts": ("unbalanced_tol", (1e-2, 1e-3)),
}


def reference_setting(scene, factor: int = REFERENCE_FACTOR, knob="reference") -> Setting:
    """GEM at 1/16 of the scene's increment (half the finest sweep step), Newton tolerance
    1e-12 and path tolerance REFERENCE_PATH_TOLERANCE; with ``factor`` 8 and knob
    "reference check", the run that tells whether the reference is converged."""
    inc = scene.data["loading"]["increment"]
    max_st = scene.data["loading"]["max_stages"]
    return Setting(
        "gem",
        knob,
        f"×1/{factor}, tol 1e-12, path {REFERENCE_PATH_TOLERANCE:g}",
        (
            f"loading.increment={inc / factor!r}",
            f"loading.max_stages={max_st * factor}",
            "gem.tolerance=1e-12",
            f"gem.path_tolerance={REFERENCE_PATH_TOLERANCE!r}",
        ),
    )


def is_timed(setting: Setting) -> bool:
    """GEM's settings other than the reference: timed over repeats, and alone."""
    return setting.engine == "gem" and setting.knob != "reference"


def run_timed(pts, settings, client, cache) -> list[dict]:
    """The points' summaries, GEM's timed settings first and alone (one at a time, nothing
    beside them: a DEM run on the other core made GEM's wall times 2–3× its times alone),
    then the reference and the DEM settings on every worker."""
    from gem.studies.sweep import run_points

    timed = [i for i, s in enumerate(settings) if is_timed(s)]
    rest = sorted(set(range(len(pts))) - set(timed))
    out = [None] * len(pts)
    for idx, alone in ((timed, True), (rest, False)):
        got = run_points([pts[i] for i in idx], client=client, cache_dir=cache, alone=alone)
        for i, r in zip(idx, got):
            out[i] = r
    return out


def points(scene_path, base_overrides, settings, repeats: int) -> list:
    """One sweep point per setting (GEM settings timed ``repeats`` times, the reference
    and DEM runs once); no run directory is kept (the summary holds the stages)."""
    from gem.studies.sweep import Point

    return [
        Point(
            str(Path(scene_path).resolve()),
            tuple(base_overrides) + tuple(s.overrides),
            s.engine,
            None,
            repeats if is_timed(s) else 1,
        )
        for s in settings
    ]


def with_setting(rec: dict, setting: Setting) -> dict:
    """A point's summary labelled with its setting (knob, value, the setting's overrides)."""
    return {
        **rec,
        "knob": setting.knob,
        "value": setting.value,
        "overrides": list(setting.overrides),
    }


def _shear(stages: dict) -> pd.DataFrame:
    df = pd.DataFrame(stages)
    return df[df["phase"] == "shear"] if len(df) else df


def errors(rec: dict, ref: dict) -> dict:
    """Errors of one run against the reference, at equal target σz on the shear path."""
    out = {}
    if rec.get("status") != "ok":
        return {"error_note": rec.get("status", "?")}
    a, b = _shear(rec["stages"]), _shear(ref["stages"])
    if len(a) == 0 or len(b) == 0:
        return {
            "error_note": f"no shear stage reached ({rec.get('end_reason')}): "
            "never reaches the reference"
        }
    lo, hi = (
        max(a["target_sz"].min(), b["target_sz"].min()),
        min(a["target_sz"].max(), b["target_sz"].max()),
    )
    # at the run's own stages, the reference interpolated: its stages are 16x finer and,
    # for the GEM increments swept, include the run's (so the difference there is the
    # method's error alone). Interpolating the run on the reference's grid instead would
    # add the run's own interpolation error, O(increment^2 * curvature) — near the peak,
    # where the strain accelerates, that dominated the x4 errors (fcc14: 4.5e-3 against
    # 1.6e-3 at the x4 stages).
    grid = a[(a["target_sz"] >= lo) & (a["target_sz"] <= hi)]
    if len(grid) == 0:
        # e.g. a coarse increment whose only shear stage lies beyond the reference's end
        return {"error_note": "no stage within the reference's stress range"}
    for q in ("gamma_oct", "eps_v"):
        rb = np.interp(grid["target_sz"], b["target_sz"], b[q])
        d = grid[q].to_numpy() - rb
        scale = max(np.abs(b[q]).max(), 1e-300)
        out[f"{q}_rel_rms"] = float(np.sqrt(np.mean(d**2)) / scale)
        out[f"{q}_rel_max"] = float(np.abs(d).max() / scale)

    def first_slip(df):
        s = df[df["n_sliding"] > 0]
        return float(s["stress_ratio"].iloc[0]) if len(s) else math.nan

    fa, fb = first_slip(a), first_slip(b)
    out["first_slip_ratio_rel"] = (
        abs(fa - fb) / fb if np.isfinite(fa) and np.isfinite(fb) else math.nan
    )
    ea, eb = float(a["stress_ratio"].iloc[-1]), float(b["stress_ratio"].iloc[-1])
    out["end_ratio_rel"] = abs(ea - eb) / eb
    out["compared_to_sz"] = float(hi)
    return out


def pareto(df: pd.DataFrame) -> pd.DataFrame:
    d = df.dropna(subset=[ERROR]).sort_values("wall_s")
    keep, best = [], math.inf
    for i, r in d.iterrows():
        if r[ERROR] < best:
            keep.append(i)
            best = r[ERROR]
    return d.loc[keep]


def analyse(
    scene_name: str, recs: list[dict], ref: dict, out: Path
) -> tuple[pd.DataFrame, list[str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for r in recs:
        row = {
            k: r.get(k)
            for k in (
                "engine",
                "knob",
                "value",
                "status",
                "end_reason",
                "wall_s",
                "effort",
                "effort_name",
                "cached",
            )
        }
        row.update(errors(r, ref))
        row["scene"] = scene_name
        rows.append(row)
    df = pd.DataFrame(rows)
    # converged? the reference and its check (x1/8, same tolerances) must differ far less
    # than the errors the table reports for every other setting
    finest = df[(df["engine"] == "gem") & (df["knob"] == "reference check")]
    conv = float(finest[ERROR].iloc[0]) if len(finest) else math.nan
    others = df.drop(finest.index)[ERROR].dropna()
    others = others[others > 0]
    smallest = float(others.min()) if len(others) else math.nan
    verdict = (
        "converged: well below"
        if conv < 0.2 * smallest
        else "NOT well below: errors near this size are within the reference's own uncertainty"
    )
    notes = [
        f"reference: GEM, increment ×1/{REFERENCE_FACTOR}, tolerance 1e-12, path tolerance "
        f"{REFERENCE_PATH_TOLERANCE:g} ({ref['wall_s']:.1f} s). Converged check: "
        f"GEM ×1/8 at the same tolerances differs from it by {ERROR} = {conv:.2e}; "
        f"the smallest error of any other setting is "
        f"{smallest:.2e} ({verdict}). GEM's error is set by gem.path_tolerance (about "
        "linear in it) and, with whole stages (path tolerance 0), falls about linearly with "
        "the increment (the Coulomb corrector is backward Euler)."
    ]
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    colours = {"gem": "k", "yade": "tab:blue", "liggghts": "tab:red"}
    for e, g in df.groupby("engine"):
        g = g.dropna(subset=[ERROR])
        g = g[g[ERROR] > 0]
        if not len(g):
            continue
        ax.loglog(g["wall_s"], g[ERROR], "o", color=colours.get(e, "grey"), label=e, alpha=0.7)
        p = pareto(g)
        ax.loglog(p["wall_s"], p[ERROR], "-", color=colours.get(e, "grey"), lw=1)
    for lev in LEVELS:
        ax.axhline(lev, color="0.8", lw=0.8, ls=":")
    ax.set_xlabel("wall time per run [s] (median of repeats)")
    ax.set_ylabel("max relative error of γoct (paper's definition) at equal σz")
    ax.set_title(f"{scene_name}: speed against accuracy (frontier per engine)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"pareto_{scene_name}.png", dpi=120)
    plt.close(fig)
    return df, notes


def cheapest(df: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for e, g in df.groupby("engine"):
        for lev in LEVELS:
            ok = g[g[ERROR] <= lev].sort_values("wall_s")
            rows.append(
                {
                    "scene": g["scene"].iloc[0],
                    "engine": e,
                    "error ≤": lev,
                    "cheapest setting": f"{ok['knob'].iloc[0]} = {ok['value'].iloc[0]}"
                    if len(ok)
                    else "never reached",
                    "wall s": float(ok["wall_s"].iloc[0]) if len(ok) else math.nan,
                    "error": float(ok[ERROR].iloc[0]) if len(ok) else math.nan,
                }
            )
    return pd.DataFrame(rows)


SHIPPED = {"gem": ("increment", "×1")}  # (knob, value) of each engine's shipped setting
SHIPPED_DEM = ("default", "default")


def shipped(df: pd.DataFrame) -> pd.DataFrame:
    """Each scene at its shipped settings (the scene as committed, nothing overridden: GEM's
    increment ×1 and the DEM engines' defaults), timed in the same run: GEM's wall time and
    error, the fastest DEM engine's, and their ratio (issue 12's 'in one run')."""
    rows = []
    for scene_name, g in df.groupby("scene", sort=False):
        at = {}
        for e, h in g.groupby("engine"):
            knob, value = SHIPPED.get(e, SHIPPED_DEM)
            at[e] = h[(h["knob"] == knob) & (h["value"] == value) & (h["status"] == "ok")]
        gem_row, dem = at.get("gem"), [(e, h) for e, h in at.items() if e != "gem" and len(h)]
        if gem_row is None or not len(gem_row) or not dem:
            continue
        engine, fastest = min(dem, key=lambda eh: float(eh[1]["wall_s"].iloc[0]))
        gem_s, dem_s = float(gem_row["wall_s"].iloc[0]), float(fastest["wall_s"].iloc[0])
        rows.append(
            {
                "scene": scene_name,
                "GEM wall s": gem_s,
                "GEM error": float(gem_row[ERROR].iloc[0]),
                "fastest DEM": engine,
                "DEM wall s": dem_s,
                "DEM error": float(fastest[ERROR].iloc[0]),
                "GEM : DEM": gem_s / dem_s,
            }
        )
    return pd.DataFrame(rows)


SCENE_SET = [
    ("fcc14_mu-1", "fcc14.toml", ("loading.mu_sigma=-1.0",)),
    ("fcc14_mu+1", "fcc14.toml", ("loading.mu_sigma=1.0",)),
    ("random141", "random141.toml", ()),
]


def main(argv=None) -> int:
    from gem.report.markdown import md_table
    from gem.core.rundir import made_directory, probe_writable
    from gem.core.scene import load_scene
    from gem.studies.sweep import check_workers, client_for, failures, parse_engines

    ap = argparse.ArgumentParser(prog="gemwb tradeoff")
    ap.add_argument(
        "scenes", nargs="*", help="scene TOMLs (default: fcc14 μσ=−1, +1 and random141)"
    )
    ap.add_argument("--engines", default="gem,yade,liggghts")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("-o", "--output", default=str(OUT))
    from gem.studies.sweep import add_cluster_arguments

    add_cluster_arguments(ap)
    ap.add_argument(
        "--repeats", type=int, default=3, help="timing repeats for GEM runs (DEM runs once)"
    )
    args = ap.parse_args(argv)
    engines = parse_engines(args.engines)
    check_workers(args.workers)
    cases = (
        [(Path(s).stem, s, tuple(args.set)) for s in args.scenes]
        if args.scenes
        else [(n, str(SCENES / f), ov) for n, f, ov in SCENE_SET]
    )
    # every scene read (and so checked) before anything is written
    scenes = [load_scene(path, list(base)) for _, path, base in cases]
    out = Path(args.output)
    probe_writable(out)
    cache = out / "cache"
    tables, cheap, notes_all, versions = [], [], [], {}
    # (removed again if no cell finished: an unreachable scheduler leaves nothing)
    with made_directory(out, keep_files=True), client_for(args.workers, args.scheduler) as client:
        for (name, path, base), scene in zip(cases, scenes):
            todo = [
                reference_setting(scene),
                reference_setting(scene, 8, "reference check"),
            ] + sweeps(scene, engines)
            t0 = time.perf_counter()
            pts = points(path, base, todo, args.repeats)
            recs = [with_setting(r, s) for s, r in zip(todo, run_timed(pts, todo, client, cache))]
            for s, r in zip(todo, recs):
                versions.setdefault(s.engine, r.get("version", "?"))
                print(
                    f"{name:>12} {s.engine:<8} {s.knob:>16} = {s.value:<16} {r['wall_s']:7.1f} s "
                    f"{'(cached) ' if r.get('cached') else ''}{r.get('status')}",
                    flush=True,
                )
            for line in failures(pts, recs):
                print(f"  failed: {line}", flush=True)
            if recs[0]["status"] != "ok":
                print(f"{name}: the reference run failed; no errors can be computed", flush=True)
                continue
            df, notes = analyse(name, recs[1:], recs[0], out)
            tables.append(df)
            cheap.append(cheapest(df))
            notes_all += [
                f"**{name}**: " + n + f" Sweep wall time {time.perf_counter() - t0:.0f} s."
                for n in notes
            ]
    if not tables:
        return 1
    df = pd.concat(tables, ignore_index=True)
    df.to_csv(out / "runs.csv", index=False, float_format="%.6g")
    ch = pd.concat(cheap, ignore_index=True)
    ratios = []
    for (scene_name, lev), g in ch.groupby(["scene", "error ≤"]):
        gem_t = g[g["engine"] == "gem"]["wall s"]
        dem_t = g[g["engine"] != "gem"]["wall s"].dropna()
        if len(gem_t) and np.isfinite(gem_t.iloc[0]) and len(dem_t):
            ratios.append(
                {
                    "scene": scene_name,
                    "error ≤": lev,
                    "GEM wall s": gem_t.iloc[0],
                    "fastest DEM wall s": dem_t.min(),
                    "GEM : DEM": gem_t.iloc[0] / dem_t.min(),
                }
            )
    lines = [
        "# Speed against accuracy",
        "",
        f"Error metric: `{ERROR}` — max over the shear path of |γoct − γoct,ref| "
        "at the run's shear stages (the 16x finer reference interpolated in target σz; "
        "exact at common stages), relative to the reference's max γoct (the paper's γoct). "
        "Engines: " + ", ".join(f"{e} {versions.get(e, '?')}" for e in engines) + ".",
        "",
    ] + [f"- {n}" for n in notes_all]
    for name, *_ in cases:
        lines += ["", f"![{name}](pareto_{name}.png)"]
    lines += ["", "## Cheapest setting per error level", "", md_table(ch), ""]
    if ratios:
        lines += ["## GEM : fastest DEM at equal error", "", md_table(pd.DataFrame(ratios)), ""]
    at_shipped = shipped(df)
    if len(at_shipped):
        lines += [
            "## GEM : fastest DEM at the shipped settings",
            "",
            "Each scene as committed (GEM: increment ×1; DEM: `default`), timed in this run "
            "like every other cell (a warm worker, the run and its directory; a DEM engine's "
            "time includes starting it).",
            "",
            md_table(at_shipped),
            "",
        ]
    lines += [
        "## Every run",
        "",
        "`runs.csv` (tidy; cached by scene/settings/engine-version hash in `cache/`).",
        "",
        md_table(
            # reindex, not [...]: a column no run produced (error_note when every run
            # converged) is shown empty instead of raising KeyError
            df.reindex(
                columns=[
                    "scene",
                    "engine",
                    "knob",
                    "value",
                    "end_reason",
                    "wall_s",
                    "effort",
                    ERROR,
                    "eps_v_rel_max",
                    "first_slip_ratio_rel",
                    "end_ratio_rel",
                    "error_note",
                ]
            )
            .astype(object)
            .fillna("—")
        ),
    ]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'README.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
