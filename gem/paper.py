"""Reproduce the paper's Figs. 3–5 with GEM: ``python -m gem.paper`` → ``reports/paper/``.

Runs (into a temporary directory, not committed unless ``--runs DIR`` is given):

- ``fcc14`` (SPEC §3.1, our FCC-unit-cell reading, d = 2e-2 cm read from the printed
  "2 × 10² cm"), path ``constant_p`` for μσ ∈ {−1, −0.5, 0, 0.5, 1} → Fig. 3, τoct/p
  against γoct;
- ``random141`` (SPEC §3.2, generated packing), path ``triaxial`` → Fig. 4 (σz against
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

from gem import measures  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "reference_runs" / "scenes"
OUT = ROOT / "reports" / "paper"
MU_SIGMAS = (-1.0, -0.5, 0.0, 0.5, 1.0)
GAMMA_LABEL = "γoct, paper eq. (14) (= ½ the conventional octahedral shear strain)"
FCC_NOTE = "fcc14: FCC unit cell (8 corner boundary + 6 face-centre internal spheres), d = 2e-2 cm (read from the printed '2 × 10² cm')"


# ----------------------------------------------------------------------------- runs

def _run_one(job: tuple[str, list[str], str]) -> str:
    scene_file, overrides, out_dir = job
    from gem.engines.gem import run_to_dir
    from gem.scene import load_scene

    scene = load_scene(scene_file, overrides)
    run_to_dir(scene, Path(out_dir), progress=False)
    return out_dir


def run_all(runs_dir: Path, *, fcc: bool = True, random: bool = True, workers: int = 2, reuse: bool = False) -> dict:
    """Run the paper's cases into ``runs_dir``; returns {case: run path}."""
    jobs = []
    if fcc:
        for mu in MU_SIGMAS:
            jobs.append((str(SCENES / "fcc14.toml"), [f"loading.mu_sigma={mu}"], str(runs_dir / f"fcc14_mu{mu:+.1f}")))
    if random:
        jobs.append((str(SCENES / "random141.toml"), [], str(runs_dir / "random141")))
    todo = [j for j in jobs if not (reuse and (Path(j[2]) / "meta.json").is_file())]
    # random141 is the long one: start it first
    todo.sort(key=lambda j: "random141" not in j[2])
    if todo:
        with ProcessPoolExecutor(max_workers=max(1, min(workers, len(todo)))) as ex:
            for done in ex.map(_run_one, todo):
                print(f"  ran {Path(done).name}", file=sys.stderr)
    return {Path(j[2]).name: Path(j[2]) for j in jobs}


def load(path: Path):
    from gem.rundir import read_run

    return read_run(path)


# ----------------------------------------------------------------------- analysis

def shear_part(stages: pd.DataFrame) -> pd.DataFrame:
    """Converged stages from the last isotropic stage on, strains re-based there."""
    s = stages.sort_values("stage")
    s = s[s["converged"].astype(int) == 1].reset_index(drop=True)
    iso = s.index[s["phase"] == "isotropic"]
    start = int(iso[-1]) if len(iso) else 0
    s = s.loc[start:].copy().reset_index(drop=True)
    for c in ("ex", "ey", "ez"):
        s["d" + c] = s[c] - s[c].iloc[0]
    s["dgamma_oct"] = measures.gamma_oct(s["dex"].to_numpy(), s["dey"].to_numpy(), s["dez"].to_numpy())
    s["deps_v"] = s["dex"] + s["dey"] + s["dez"]
    return s


def slip_groups(stages: pd.DataFrame) -> list[tuple[int, int]]:
    k = stages["n_slip_onsets"] > 0
    return [(int(a), int(b)) for a, b in zip(stages.loc[k, "stage"], stages.loc[k, "n_slip_onsets"])]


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
        lin_dev = float(np.max(np.abs(fit - pre["stress_ratio"])) / max(pre["stress_ratio"].max(), 1e-300))
    else:
        slope = intercept = lin_dev = float("nan")
    last = st.iloc[-1]
    groups = slip_groups(st)
    en = st.iloc[-1]
    energy_gap = float((en["work"] - en["stored_energy"] - en["dissipation"]) / en["work"]) if "work" in st and en["work"] else float("nan")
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
        "max_p_error": float(np.max(np.abs(sh["p"] - run.meta["scene"]["loading"]["p0"]))) if len(sh) else 0.0,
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
        "first_shear_slip_ratio": float(first_sh["stress_ratio"]) if first_sh is not None else float("nan"),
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
        "energy_gap_rel": float((en["work"] - en["stored_energy"] - en["dissipation"]) / en["work"]) if en["work"] else float("nan"),
        "wall_s": float(run.meta.get("wall_s", float("nan"))),
        "total_iterations": int(run.meta.get("total_iterations", -1)),
        "rattlers": " ".join(str(i) for i in run.meta.get("model", {}).get("rattlers", [])),
    }


# ------------------------------------------------------------------------ figures

def _mark(ax, x, y, n, colour, label=None):
    k = n > 0
    if k.any():
        ax.scatter(x[k], y[k], s=10 + 10 * n[k], facecolors="none", edgecolors=colour, linewidths=1.0, zorder=4,
                   label=label)


def _end(ax, x, y, colour, text=None):
    ax.plot([x], [y], marker="X", ms=9, color=colour, mec="k", mew=0.6, zorder=5)
    if text:
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color=colour)


def fig3(runs: dict, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(8.5, 6.0), constrained_layout=True)
    cmap = plt.get_cmap("viridis")
    for i, mu in enumerate(MU_SIGMAS):
        r = runs[f"fcc14_mu{mu:+.1f}"]
        s = shear_part(r.stages)
        c = cmap(0.9 * i / (len(MU_SIGMAS) - 1))
        ax.plot(s["dgamma_oct"], s["stress_ratio"], "-", color=c, lw=1.4, label=f"μσ = {mu:+g}")
        _mark(ax, s["dgamma_oct"].to_numpy(), s["stress_ratio"].to_numpy(), s["n_slip_onsets"].to_numpy(), c)
        _end(ax, s["dgamma_oct"].iloc[-1], s["stress_ratio"].iloc[-1], c, f"stage {int(s['stage'].iloc[-1])}")
    ax.scatter([], [], s=50, facecolors="none", edgecolors="k", label="slip onsets (area ∝ contacts)")
    ax.plot([], [], "X", color="grey", mec="k", ms=9, ls="none", label="path end (last converged stage)")
    ax.set_xlabel(GAMMA_LABEL)
    ax.set_ylabel("τoct / p")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.set_title("Fig. 3 (GEM): fcc14, constant p = 5 kgf/cm², Δσz = 0.06 kgf/cm²\n" + FCC_NOTE, fontsize=8.5)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fig4(run, path: Path) -> None:
    s = shear_part(run.stages)
    fig, ax = plt.subplots(figsize=(8.5, 6.0), constrained_layout=True)
    ax.plot(s["dgamma_oct"], s["sz"], "-", color="C0", lw=1.3, label="GEM")
    _mark(ax, s["dgamma_oct"].to_numpy(), s["sz"].to_numpy(), s["n_slip_onsets"].to_numpy(), "C3",
          "slip onsets (area ∝ contacts)")
    _end(ax, s["dgamma_oct"].iloc[-1], s["sz"].iloc[-1], "C0", f"end: stage {int(s['stage'].iloc[-1])} ({run.meta['end_reason']})")
    ax.set_xlabel(GAMMA_LABEL + ", from the isotropic state")
    ax.set_ylabel("σz (kgf/cm², compression positive)")
    ax.set_xlim(left=0)
    ax.set_title("Fig. 4 (GEM): random141, σx = σy = 2 kgf/cm², Δσz = 0.006 kgf/cm² (generated packing, seed 1)", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fig5(run, path: Path) -> None:
    s = shear_part(run.stages)
    fig, ax = plt.subplots(figsize=(8.5, 6.0), constrained_layout=True)
    n = s["n_slip_onsets"].to_numpy()
    for col, lab, c in (("dex", "εx", "C3"), ("dey", "εy", "C2"), ("dez", "εz", "C0")):
        x = s[col].to_numpy()
        ax.plot(x, s["sz"], "-", color=c, lw=1.3, label=lab)
        _mark(ax, x, s["sz"].to_numpy(), n, c)
        _end(ax, x[-1], s["sz"].iloc[-1], c)
    ax.scatter([], [], s=50, facecolors="none", edgecolors="k", label="slip onsets (area ∝ contacts)")
    ax.plot([], [], "X", color="grey", mec="k", ms=9, ls="none", label=f"path end (stage {int(s['stage'].iloc[-1])}, {run.meta['end_reason']})")
    ax.axvline(0.0, color="k", lw=0.6)
    ax.set_xlabel("boundary strain from the isotropic state (compression positive)")
    ax.set_ylabel("σz (kgf/cm², compression positive)")
    ax.set_title("Fig. 5 (GEM): random141, σz against εx, εy, εz", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=130)
    plt.close(fig)


# --------------------------------------------------------------------------- main

def _wait_for(path: Path, timeout_s: float) -> bool:
    t0 = time.monotonic()
    while not path.is_file():
        if time.monotonic() - t0 > timeout_s:
            return False
        time.sleep(10)
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gem.paper", description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=None, help="keep the run directories here (default: a temporary directory, removed)")
    ap.add_argument("--reuse", action="store_true", help="reuse run directories already in --runs")
    ap.add_argument("-o", "--output", default=str(OUT))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-random", action="store_true", help="fcc14 only (Fig. 3)")
    ap.add_argument("--wait", type=float, default=0.0, help="seconds to wait for the random141 packing to appear")
    args = ap.parse_args(argv)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    runs_dir = Path(args.runs) if args.runs else Path(tempfile.mkdtemp(prefix="gem-paper-"))
    random = not args.skip_random
    packing = ROOT / "reference_runs" / "packings" / "random141.csv"
    if random and not packing.is_file() and not _wait_for(packing, args.wait):
        print(f"gem.paper: {packing} is missing (generate it with `make packings`); Figs. 4-5 skipped", file=sys.stderr)
        random = False
    try:
        t0 = time.perf_counter()
        paths = run_all(runs_dir, random=random, workers=args.workers, reuse=args.reuse)
        print(f"runs done in {time.perf_counter() - t0:.1f} s ({runs_dir})", file=sys.stderr)
        runs = {k: load(v) for k, v in paths.items()}
        rows = [fcc_summary(runs[f"fcc14_mu{mu:+.1f}"]) for mu in MU_SIGMAS]
        fig3(runs, out / "fig3_fcc14.png")
        if random:
            fig4(runs["random141"], out / "fig4_random141.png")
            fig5(runs["random141"], out / "fig5_random141.png")
        fcc = pd.DataFrame(rows)
        fcc.to_csv(out / "summary_fcc14.csv", index=False, float_format="%.6g")
        pd.set_option("display.width", 250)
        pd.set_option("display.max_columns", 40)
        print(fcc.drop(columns=["end_detail"]).to_string(index=False))
        for r in rows:
            print(f"{r['case']}: {r['end_detail']}")
        if random:
            rs = random_summary(runs["random141"])
            pd.DataFrame([rs]).to_csv(out / "summary_random141.csv", index=False, float_format="%.6g")
            print(json.dumps(rs, indent=1))
    finally:
        if not args.runs:
            shutil.rmtree(runs_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
