"""The FCC block report: σz/σx against γoct for every engine with Thornton's line, and the
lattice metrics against the closed forms (docs/model.md, FCC blocks)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from gem.compare.lattice import check_lattice, lattice_rows  # noqa: E402


def plot_block_ratio(runs, scene, path) -> None:
    from gem.compare.lattice import peak_ratio_updated, thornton_ratio

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    styles = ["-", "--", ":", "-."]
    phi = scene.data["contact"]["friction_deg"]
    for k, run in enumerate(runs):
        st = run.stages
        ax.plot(
            st["gamma_oct"],
            st["sz"] / st["sx"],
            styles[k % len(styles)],
            label=run.meta.get("engine", "?"),
            lw=2.0 - 0.4 * k,
        )
    if runs:  # the deformed lattice's sliding-and-opening ratio along the first run's strains
        st = runs[0].stages
        shear = st[st["phase"] == "shear"]
        ax.plot(
            shear["gamma_oct"],
            peak_ratio_updated(phi, shear["ex"], shear["ez"]),
            color="0.6",
            lw=0.8,
            label="2 tanθ tan(θ+φ), tanθ = (1−εz)/(1−εx)",
        )
    ax.axhline(
        thornton_ratio(phi),
        color="k",
        ls="--",
        lw=0.8,
        label=f"Thornton 2(1+μ)/(1−μ) = {thornton_ratio(phi):.4f}",
    )
    ax.set_xlabel("γoct (paper's eq. 14)")
    ax.set_ylabel("σz/σx")
    ax.set_title(f"{scene.name}: stress ratio against shear strain")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_ylim(0.9, 1.06 * thornton_ratio(phi))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_lattice_report(runs: list, scene, out_dir, tolerances: dict) -> list[str]:
    """``lattice.md``, ``lattice.csv`` and ``fig_block_ratio.png`` for an FCC block case."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, unusable = [], []
    for run in runs:
        try:
            rows += lattice_rows(run, scene)
        except ValueError as exc:  # e.g. no shear strain at all: a failure, never a NaN
            unusable.append(f"{run.meta.get('engine', '?')}: no lattice metrics ({exc})")
    failures = unusable + check_lattice(rows, tolerances)
    df = pd.DataFrame(rows)
    df.drop(columns=[c for c in ("bound",) if c in df]).to_csv(out_dir / "lattice.csv", index=False)
    wide = df.pivot_table(index="metric", columns="engine", values="value", aggfunc="first")
    order = [k for k in dict.fromkeys(df["metric"])]
    wide = wide.loc[order]
    lines = [
        f"# {scene.name}: FCC block against the closed-form answers",
        "",
        "docs/model.md, FCC blocks. Formulas: dεx/dεz = −(kn − kt)/(3kn + kt) (small geometry, "
        "any n); Thornton's peak σz/σx = 2(1 + μ)/(1 − μ); the deformed lattice's "
        "2 tanθ tan(θ + φ), tanθ = (1 − εz)/(1 − εx) at the last stage; the six-class affine "
        "lattice model (gem.compare.lattice) in the run's geometry (DEM: updated).",
        "",
        "| metric | " + " | ".join(wide.columns) + " |",
        "|---|" + "---|" * len(wide.columns),
    ]
    for metric, vals in wide.iterrows():
        lines.append(f"| {metric} | " + " | ".join(f"{v:.6g}" for v in vals) + " |")
    lines += [
        "",
        "Bounds (gem/compare/tolerances.toml, [lattice_gem.*], [lattice_dem.*]):",
        "",
    ]
    for r in rows:
        if "bound" in r:
            lines.append(
                f"- {r['engine']} {r['metric']} = {r['value']:.6g}: "
                f"{ {k: v for k, v in r['bound'].items() if k != 'justification'} } "
                f"— {r['bound']['justification']}"
            )
    lines += ["", "Verdict: " + ("PASS" if not failures else "FAIL: " + "; ".join(failures))]
    lines += ["", "![σz/σx against γoct](fig_block_ratio.png)", ""]
    (out_dir / "lattice.md").write_text("\n".join(lines) + "\n")
    plot_block_ratio(runs, scene, out_dir / "fig_block_ratio.png")
    return failures
