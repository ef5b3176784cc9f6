"""Reproduce the paper's Figs. 3–5 with GEM: ``python -m gem.studies.paper`` → ``reports/paper/``.

Runs (into a temporary directory, not committed unless ``--runs DIR`` is given):

- ``fcc14`` (docs/decisions.md §1–2, our FCC-unit-cell reading, d = 2e-2 cm read from the printed
  "2 × 10² cm"), path ``constant_p`` for μσ ∈ {−1, −0.5, 0, 0.5, 1} → Fig. 3, τoct/p
  against γoct;
- ``random141`` (docs/decisions.md §3, generated packing), path ``triaxial`` → Fig. 4 (σz against
  γoct) and Fig. 5 (σz against εx, εy, εz, compression positive).

γoct is the paper's eq. (14) (half the conventional octahedral shear strain), and strains
are measured from the end of isotropic consolidation (the origin of the shear path).
Every curve marks the slip onsets (stages with ``n_slip_onsets > 0``, marker area ∝ the
number of contacts starting to slide) and the end of the path (last converged stage).

Writes ``fig3_fcc14.png``, ``fig4_random141.png``, ``fig5_random141.png``,
``summary.csv`` (the table values quoted in ``README.md``). ``README.md`` itself is
written by hand from those numbers; this module prints them in the same form.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from gem.core.constants import PAPER_FRICTION_DEG, PAPER_KN, PAPER_KT  # noqa: E402
from gem.core.constants import PAPER_MU_SIGMAS as MU_SIGMAS  # noqa: E402
from gem.report import figures  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "reference_runs" / "scenes"
OUT = ROOT / "reports" / "paper"
FCC_NOTE = (
    "fcc14: FCC unit cell (8 corner boundary + 6 face-centre internal spheres), "
    "d = 2e-2 cm (read from the printed '2 × 10² cm')"
)


# ----------------------------------------------------------------------------- runs


def _run_one(job: tuple[str, list[str], str]) -> str:
    scene_file, overrides, out_dir = job
    from gem.engines.gem import run_to_dir
    from gem.core.scene import load_scene

    scene = load_scene(scene_file, overrides)
    run_to_dir(scene, Path(out_dir), progress=False)
    return out_dir


def run_all(
    runs_dir: Path,
    *,
    fcc: bool = True,
    random: bool = True,
    extend: int = 0,
    workers: int = 2,
    reuse: bool = False,
) -> dict:
    """Run the paper's cases into ``runs_dir``; returns {case: run path}."""
    jobs = []
    if fcc:
        for mu in MU_SIGMAS:
            jobs.append(
                (
                    str(SCENES / "fcc14.toml"),
                    [f"loading.mu_sigma={mu}"],
                    str(runs_dir / f"fcc14_mu{mu:+.1f}"),
                )
            )
    if random:
        jobs.append((str(SCENES / "random141.toml"), [], str(runs_dir / "random141")))
        if extend:
            jobs.append(
                (
                    str(SCENES / "random141.toml"),
                    [f"loading.max_stages={extend}"],
                    str(runs_dir / "random141_long"),
                )
            )
    todo = [j for j in jobs if not (reuse and (Path(j[2]) / "meta.json").is_file())]
    # random141 is the long one: start it first
    todo.sort(key=lambda j: ("random141_long" not in j[2], "random141" not in j[2]))
    if todo:
        with ProcessPoolExecutor(max_workers=max(1, min(workers, len(todo)))) as ex:
            for done in ex.map(_run_one, todo):
                print(f"  ran {Path(done).name}", file=sys.stderr)
    return {Path(j[2]).name: Path(j[2]) for j in jobs}


def load(path: Path):
    from gem.core.rundir import read_run

    return read_run(path)


# ----------------------------------------------------------------------- analysis


shear_part = figures.shear_part


def slip_groups(stages: pd.DataFrame) -> list[tuple[int, int]]:
    k = stages["n_slip_onsets"] > 0
    return [
        (int(a), int(b)) for a, b in zip(stages.loc[k, "stage"], stages.loc[k, "n_slip_onsets"])
    ]


def fcc_summary(run) -> dict:
    st = run.stages.sort_values("stage")
    st = st[st["converged"] == 1]
    s = shear_part(st)
    mu = float(run.meta["scene"]["loading"]["mu_sigma"])
    sliding = st[st["n_sliding"] > 0]
    first = sliding.iloc[0] if len(sliding) else None
    # pre-slip: shear stages before the first stage with a sliding contact
    shear = s[s["phase"] == "shear"]
    pre = shear[shear["stage"] < first["stage"]] if first is not None else shear
    if len(pre) >= 2:
        slope, intercept = np.polyfit(pre["dgamma_oct"], pre["stress_ratio"], 1)
        fit = slope * pre["dgamma_oct"] + intercept
        lin_dev = float(
            np.max(np.abs(fit - pre["stress_ratio"])) / max(pre["stress_ratio"].max(), 1e-300)
        )
    else:
        slope = intercept = lin_dev = float("nan")
    last = st.iloc[-1]
    groups = slip_groups(st)
    en = st.iloc[-1]
    energy_gap = (
        float((en["work"] - en["stored_energy"] - en["dissipation"]) / en["work"])
        if "work" in st and en["work"]
        else float("nan")
    )
    sh = st[st["phase"] == "shear"]
    return {
        "case": f"fcc14 mu_sigma={mu:+g}",
        "mu_sigma": mu,
        "first_slip_stage": int(first["stage"]) if first is not None else -1,
        "first_slip_phase": first["phase"] if first is not None else "",
        "first_slip_ratio": float(first["stress_ratio"]) if first is not None else float("nan"),
        "first_slip_n": int(first["n_sliding"]) if first is not None else 0,
        "preslip_slope": float(slope),
        "preslip_intercept": float(intercept),
        "preslip_points": int(len(pre)),
        "preslip_max_dev": lin_dev,
        "slip_groups": " ".join(f"{a}:{b}" for a, b in groups),
        "n_slip_groups": len(groups),
        "last_stage": int(last["stage"]),
        "last_ratio": float(last["stress_ratio"]),
        "last_sz": float(last["sz"]),
        "last_gamma_oct": float(s["dgamma_oct"].iloc[-1]),
        "last_n_contacts": int(last["n_contacts"]),
        "last_n_sliding": int(last["n_sliding"]),
        "n_targets": int(run.meta.get("n_targets", -1)),
        "end_reason": run.meta.get("end_reason", ""),
        "end_detail": run.meta.get("end_detail", ""),
        "max_p_error": float(np.max(np.abs(sh["p"] - run.meta["scene"]["loading"]["p0"])))
        if len(sh)
        else 0.0,
        "max_mu_sigma_error": float(np.nanmax(np.abs(sh["mu_sigma"] - mu))) if len(sh) else 0.0,
        "max_stress_asymmetry": float(st["stress_asymmetry"].max()),
        "energy_gap_rel": energy_gap,
        "wall_s": float(run.meta.get("wall_s", float("nan"))),
        "total_iterations": int(run.meta.get("total_iterations", -1)),
    }


def random_summary(run) -> dict:
    st = run.stages.sort_values("stage")
    st = st[st["converged"] == 1]
    s = shear_part(st)
    sliding = st[st["n_sliding"] > 0]
    first = sliding.iloc[0] if len(sliding) else None
    sh_sl = sliding[sliding["phase"] == "shear"]
    first_sh = sh_sl.iloc[0] if len(sh_sl) else None
    last = st.iloc[-1]
    groups = [g for g in slip_groups(st)]
    shear_groups = slip_groups(st[st["phase"] == "shear"])
    big = sorted(shear_groups, key=lambda g: -g[1])[:5]
    i_peak = int(s["sz"].idxmax())
    en = st.iloc[-1]
    return {
        "case": "random141",
        "first_slip_stage": int(first["stage"]) if first is not None else -1,
        "first_slip_phase": first["phase"] if first is not None else "",
        "first_slip_ratio": float(first["stress_ratio"]) if first is not None else float("nan"),
        "first_slip_sz": float(first["sz"]) if first is not None else float("nan"),
        "first_slip_n": int(first["n_sliding"]) if first is not None else 0,
        "first_shear_slip_stage": int(first_sh["stage"]) if first_sh is not None else -1,
        "first_shear_slip_ratio": float(first_sh["stress_ratio"])
        if first_sh is not None
        else float("nan"),
        "first_shear_slip_sz": float(first_sh["sz"]) if first_sh is not None else float("nan"),
        "n_slip_onset_stages_iso": len(groups) - len(shear_groups),
        "n_slip_onset_stages_shear": len(shear_groups),
        "n_slip_onsets_shear": int(sum(g[1] for g in shear_groups)),
        "largest_slip_groups": " ".join(f"{a}:{b}" for a, b in big),
        "last_stage": int(last["stage"]),
        "last_ratio": float(last["stress_ratio"]),
        "last_sz": float(last["sz"]),
        "peak_sz": float(s["sz"].iloc[i_peak]),
        "peak_sz_stage": int(s["stage"].iloc[i_peak]),
        "last_dex": float(s["dex"].iloc[-1]),
        "last_dey": float(s["dey"].iloc[-1]),
        "last_dez": float(s["dez"].iloc[-1]),
        "last_deps_v": float(s["deps_v"].iloc[-1]),
        "last_gamma_oct": float(s["dgamma_oct"].iloc[-1]),
        "ex_sign": "positive (compressive)" if s["dex"].iloc[-1] > 0 else "negative (extension)",
        "ey_sign": "positive (compressive)" if s["dey"].iloc[-1] > 0 else "negative (extension)",
        "iso_end_strain": " ".join(f"{v:.4g}" for v in s[["ex", "ey", "ez"]].iloc[0]),
        "last_n_contacts": int(last["n_contacts"]),
        "last_n_sliding": int(last["n_sliding"]),
        "n_targets": int(run.meta.get("n_targets", -1)),
        "end_reason": run.meta.get("end_reason", ""),
        "end_detail": run.meta.get("end_detail", ""),
        "max_stress_asymmetry": float(st["stress_asymmetry"].max()),
        "energy_gap_rel": float((en["work"] - en["stored_energy"] - en["dissipation"]) / en["work"])
        if en["work"]
        else float("nan"),
        "wall_s": float(run.meta.get("wall_s", float("nan"))),
        "total_iterations": int(run.meta.get("total_iterations", -1)),
        "rattlers": " ".join(str(i) for i in run.meta.get("model", {}).get("rattlers", [])),
        "regularised_linear_solves": int(
            run.meta.get("model", {}).get("regularised_linear_solves", -1)
        ),
        "max_drop_n_sliding": int(-st["n_sliding"].diff().min()) if len(st) > 1 else 0,
        "max_drop_stage": int(
            st["stage"].iloc[int(np.argmin(st["n_sliding"].diff().fillna(0).to_numpy()))]
        )
        if len(st) > 1
        else -1,
        "max_jump_ratio": float(st["jump_ratio"].max()) if "jump_ratio" in st else float("nan"),
        "total_ex_last": float(last["ex"]),
        "total_ex_min": float(st["ex"].min()),
        "stage_total_ex_turns_negative": int(st.loc[st["ex"] < 0, "stage"].iloc[0])
        if (st["ex"] < 0).any()
        else -1,
    }


# ------------------------------------------- independent check: linear elasticity


def linear_fcc14(
    mu_sigma: float,
    *,
    d=0.02,
    kn=PAPER_KN,
    kt=PAPER_KT,
    friction_deg=PAPER_FRICTION_DEG,
    p0=5.0,
    increment=0.06,
    n_iso_stages=84,
) -> dict:
    """Small-strain, linear-elastic fcc14 (no GEM code: a 14-sphere stiffness built here
    from the same contact law), loaded like the scene. Returns the pre-slip slope of
    τoct/p against γoct and the first slip (Δσz, τoct/p, stage, contacts): what GEM must
    give before any slip, up to geometric nonlinearity and the stage quantisation."""
    import math

    h = d / math.sqrt(2.0)
    X = np.array(
        [(sx * h, sy * h, sz * h) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)]
        + [(-h, 0, 0), (h, 0, 0), (0, -h, 0), (0, h, 0), (0, 0, -h), (0, 0, h)],
        float,
    )
    n = 14
    pairs = [
        (i, j)
        for i in range(n)
        for j in range(i + 1, n)
        if abs(np.linalg.norm(X[j] - X[i]) - d) < 1e-9 * d
    ]
    K = np.zeros((6 * n, 6 * n))
    ops = []
    for i, j in pairs:
        l = X[j] - X[i]
        nn = l / np.linalg.norm(l)
        N = np.array([[0, -nn[2], nn[1]], [nn[2], 0, -nn[0]], [-nn[1], nn[0], 0]])
        B = np.zeros((3, 6 * n))
        B[:, 6 * i : 6 * i + 3], B[:, 6 * j : 6 * j + 3] = -np.eye(3), np.eye(3)
        B[:, 6 * i + 3 : 6 * i + 6], B[:, 6 * j + 3 : 6 * j + 6] = N, N
        D = kn * np.outer(nn, nn) + kt * (np.eye(3) - np.outer(nn, nn))
        K += B.T @ D @ B
        ops.append((B, D, l, nn))
    free = np.array([6 * i + k for i in range(8, 14) for k in range(6)])
    fixed = np.setdiff1d(np.arange(6 * n), free)
    V = (2 * h) ** 3

    def state(E):
        q = np.zeros(6 * n)
        for b in range(8):
            q[6 * b : 6 * b + 3] = -E * X[b]
        q[free] = np.linalg.solve(K[np.ix_(free, free)], -K[np.ix_(free, fixed)] @ q[fixed])
        S = np.zeros((3, 3))
        fnt = []
        for B, D, l, nn in ops:
            f = -D @ (B @ q)
            S += np.outer(f, l)
            fn = f @ nn
            fnt.append((fn, np.linalg.norm(f - fn * nn)))
        return S / V, np.array(fnt)

    M = np.column_stack([np.diag(state(np.eye(3)[k])[0]) for k in range(3)])
    e_iso = np.linalg.solve(M, np.full(3, p0))
    dz = 1.0
    dy = -dz * (3.0 + mu_sigma) / (3.0 - mu_sigma)
    dx = dy + (1.0 + mu_sigma) * (dz - dy) / 2.0
    ds = np.array([dx, dy, dz])
    de = np.linalg.solve(M, ds)
    tan_phi = math.tan(math.radians(friction_deg))
    gam = math.sqrt(float(np.sum((de - de.mean()) ** 2)) / 3.0)
    tau = math.sqrt(float(np.sum((ds - ds.mean()) ** 2)) / 3.0)

    def excess(t):
        F = state(e_iso + t * de)[1]
        return F[:, 1] - tan_phi * F[:, 0]

    lo, hi = 0.0, 3.0 * p0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if excess(mid).max() > 0 else (mid, hi)
    sig = p0 + hi * ds
    p = sig.mean()
    ex = excess(hi)
    return {
        "slope": tau / p0 / gam,
        "first_slip_dsz": hi,
        "first_slip_ratio": math.sqrt(float(np.sum((sig - p) ** 2)) / 3.0) / p,
        "first_slip_stage": n_iso_stages + math.ceil(hi / increment - 1e-12),
        "first_slip_n": int(np.sum(ex > -1e-9 * kn * d)),
    }


# ------------------------------------------------------------------------ figures
# The curves are drawn by gem.report.figures (the same functions as every comparison
# report); this module only lays out the paper's panels and annotates the path ends.


def end_label(run) -> str:
    reason = run.meta.get("end_reason", "")
    if reason in ("loss_of_stability", "no_equilibrium"):
        return "no equilibrium at the next stage"
    if reason == "peak":
        return "peak"
    if reason == "path_complete":
        return "last target (next needs σ < 0)"
    return reason


def _annotate_end(ax, s, x, y, text, offset=(4, 4), ha="left"):
    ax.annotate(
        text,
        (s[x].iloc[-1], s[y].iloc[-1]),
        textcoords="offset points",
        xytext=offset,
        fontsize=7,
        ha=ha,
    )


def fig3(runs: dict, path: Path) -> None:
    cases = [runs[f"fcc14_mu{mu:+.1f}"] for mu in MU_SIGMAS]
    fig, ax = plt.subplots(figsize=(9.0, 6.4), constrained_layout=True)
    figures.plot_fig3(cases, ax=ax, labels=["fcc14"] * len(cases), from_consolidation=True)
    inset = ax.inset_axes([0.40, 0.08, 0.30, 0.36])
    figures.plot_fig3(cases, ax=inset, from_consolidation=True)
    inset.get_legend().remove()
    inset.set_xlabel("")
    inset.set_ylabel("")
    inset.set_xlim(0, 1.4e-4)
    inset.set_ylim(0, 0.42)
    inset.set_title("first slips (zoom)", fontsize=7)
    inset.tick_params(labelsize=6)
    inset.ticklabel_format(axis="x", style="sci", scilimits=(-3, 3))
    inset.xaxis.get_offset_text().set_fontsize(6)
    for mu, r in zip(MU_SIGMAS, cases):
        s = figures.shear_part(r.stages)
        off, ha = {0.5: ((-8, 7), "right"), 1.0: ((6, -12), "left")}.get(mu, ((4, 4), "left"))
        text = f"stage {int(s['stage'].iloc[-1])}: {end_label(r)}"
        _annotate_end(ax, s, "dgamma_oct", "stress_ratio", text, offset=off, ha=ha)
    xmax = max(figures.shear_part(r.stages)["dgamma_oct"].max() for r in cases)
    ax.set_xlim(0, 1.25 * xmax)
    ax.set_title(
        "Fig. 3 (GEM): fcc14, constant p = 5 kgf/cm², Δσz = 0.06 kgf/cm²\n" + FCC_NOTE, fontsize=8.5
    )
    ax.legend(fontsize=7.5, loc="lower right")
    figures.save(fig, path)


def _long_label(long) -> str:
    return (
        f"continued: --set loading.max_stages={long.meta['scene']['loading']['max_stages']} "
        f"(end: stage {int(long.stages['stage'].iloc[-1])}, {long.meta['end_reason']})"
    )


def _with_long(run, long):
    shipped = f"shipped scene (loading.max_stages = {run.meta['scene']['loading']['max_stages']})"
    if long is None:
        return [run], [shipped]
    return [run, long], [shipped, _long_label(long)]


def fig4(run, path: Path, long=None) -> None:
    """σz against γoct, and below it the slip onsets and contacts per stage; ``long``: the
    same scene with a larger stage limit, drawn as the continuation of the shipped path."""
    fig, (ax, low) = plt.subplots(
        2,
        1,
        figsize=(8.5, 7.4),
        constrained_layout=True,
        sharex=True,
        gridspec_kw={"height_ratios": [3, 1]},
    )
    cases, labels = _with_long(run, long)
    figures.plot_fig4(cases, ax=ax, labels=labels, from_consolidation=True)
    s = figures.shear_part(run.stages)
    text = f"end: stage {int(s['stage'].iloc[-1])} ({run.meta['end_reason']})"
    _annotate_end(ax, s, "dgamma_oct", "sz", text, offset=(8, -10))
    ax.set_xlabel("")
    ax.set_xlim(left=0)
    ax.set_title(
        "Fig. 4 (GEM): random141, σx = σy = 2 kgf/cm², Δσz = 0.006 kgf/cm² "
        "(generated packing, seed 1)",
        fontsize=9,
    )
    ax.legend(fontsize=7.5, loc="lower right")
    src = figures.shear_part(cases[-1].stages)
    xs = src["dgamma_oct"].to_numpy()
    low.vlines(xs, 0, src["n_slip_onsets"], color="C3", lw=1.0)
    low.set_ylabel("slip onsets / stage", color="C3", fontsize=8)
    tw = low.twinx()
    tw.plot(xs, src["n_sliding"], color="k", lw=0.9, label="sliding contacts")
    tw.plot(xs, src["n_contacts"], color="C7", lw=0.9, ls="--", label="contacts")
    tw.set_ylabel("contacts", fontsize=8)
    tw.set_ylim(bottom=0)
    tw.legend(fontsize=7, loc="center right")
    if long is not None:
        low.axvline(s["dgamma_oct"].iloc[-1], color="C0", lw=0.8, ls=":")
    low.set_xlabel(figures.GAMMA_LABEL + ", from the isotropic state")
    low.grid(alpha=0.3)
    figures.save(fig, path)


def fig5(run, path: Path, long=None) -> None:
    """(a) strains from the isotropic state (the shear path's origin); (b) the total
    boundary strain from the stress-free touching state (consolidation included) — the
    sign of εx depends on that choice of origin. ``long`` as in :func:`fig4`."""
    fig, axes = plt.subplots(1, 2, figsize=(12.5, 5.8), constrained_layout=True, sharey=True)
    cases, labels = _with_long(run, long)
    for ax, rebased, title in (
        (axes[0], True, "(a) boundary strain from the isotropic state"),
        (axes[1], False, "(b) total boundary strain from the stress-free packing"),
    ):
        figures.plot_fig5(cases, ax=ax, labels=labels, from_consolidation=rebased)
        ax.set_title(title, fontsize=8.5)
        ax.legend(fontsize=6.5, loc="lower right")
    fig.suptitle(
        "Fig. 5 (GEM): random141, σz against εx, εy, εz (σx = σy = 2 kgf/cm², generated packing)",
        fontsize=9.5,
    )
    figures.save(fig, path)


# --------------------------------------------------------------------------- main


def _same_prefix(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """The longer run repeats the shipped one stage by stage (same strains to 1e-12)."""
    n = min(len(a), len(b))
    cols = ["ex", "ey", "ez", "n_sliding"]
    return bool(
        np.allclose(
            a[cols].iloc[:n].to_numpy(float), b[cols].iloc[:n].to_numpy(float), rtol=0, atol=1e-12
        )
    )


def _wait_for(path: Path, timeout_s: float) -> bool:
    t0 = time.monotonic()
    while not path.is_file():
        if time.monotonic() - t0 > timeout_s:
            return False
        time.sleep(10)
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m gem.studies.paper", description=__doc__.splitlines()[0]
    )
    ap.add_argument(
        "--runs",
        default=None,
        help="keep the run directories here (default: a temporary directory, removed)",
    )
    ap.add_argument("--reuse", action="store_true", help="reuse run directories already in --runs")
    ap.add_argument("-o", "--output", default=str(OUT))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-random", action="store_true", help="fcc14 only (Fig. 3)")
    ap.add_argument(
        "--extend",
        type=int,
        default=2000,
        help="also run random141 with loading.max_stages=N, drawn as the continuation (0: off)",
    )
    ap.add_argument(
        "--wait",
        type=float,
        default=0.0,
        help="seconds to wait for the random141 packing to appear",
    )
    args = ap.parse_args(argv)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    runs_dir = Path(args.runs) if args.runs else Path(tempfile.mkdtemp(prefix="gem-paper-"))
    random = not args.skip_random
    packing = ROOT / "reference_runs" / "packings" / "random141.csv"
    if random and not packing.is_file() and not _wait_for(packing, args.wait):
        print(
            f"gem.studies.paper: {packing} is missing (generate it with `make packings`); Figs. "
            "4-5 skipped",
            file=sys.stderr,
        )
        random = False
    try:
        t0 = time.perf_counter()
        paths = run_all(
            runs_dir, random=random, extend=args.extend, workers=args.workers, reuse=args.reuse
        )
        print(f"runs done in {time.perf_counter() - t0:.1f} s ({runs_dir})", file=sys.stderr)
        runs = {k: load(v) for k, v in paths.items()}
        rows = [fcc_summary(runs[f"fcc14_mu{mu:+.1f}"]) for mu in MU_SIGMAS]
        for r in rows:
            lin = linear_fcc14(r["mu_sigma"])
            r.update(
                {
                    "linear_slope": lin["slope"],
                    "linear_first_slip_ratio": lin["first_slip_ratio"],
                    "linear_first_slip_stage": lin["first_slip_stage"],
                    "linear_first_slip_n": lin["first_slip_n"],
                }
            )
        fig3(runs, out / "fig3_fcc14.png")
        long = runs.get("random141_long")
        if random:
            fig4(runs["random141"], out / "fig4_random141.png", long)
            fig5(runs["random141"], out / "fig5_random141.png", long)
        fcc = pd.DataFrame(rows)
        fcc.to_csv(out / "summary_fcc14.csv", index=False, float_format="%.6g")
        pd.set_option("display.width", 250)
        pd.set_option("display.max_columns", 40)
        print(fcc.drop(columns=["end_detail"]).to_string(index=False))
        for r in rows:
            print(f"{r['case']}: {r['end_detail']}")
        if random:
            rs = [random_summary(runs["random141"])]
            if long is not None:
                rs.append(random_summary(long))
                rs[-1]["case"] = f"random141 max_stages={args.extend}"
                rs[-1]["same_path_as_shipped"] = bool(
                    _same_prefix(runs["random141"].stages, long.stages)
                )
            pd.DataFrame(rs).to_csv(out / "summary_random141.csv", index=False, float_format="%.6g")
            print(json.dumps(rs, indent=1))
    finally:
        if not args.runs:
            shutil.rmtree(runs_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
