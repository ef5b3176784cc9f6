"""Figures in the paper's axes and difference plots (matplotlib, Agg, PNG).

Reusable by reports and notebooks; every function takes run objects
(:class:`gem.core.rundir.Run`, from :func:`gem.core.rundir.read_run`) or a
:class:`gem.compare.metrics.Comparison` and returns the matplotlib Figure:

- :func:`plot_fig3` — Fig. 3: τoct/p against γoct, one curve per run (fcc14 paths, μσ by
  colour, engine by line style);
- :func:`plot_fig4` — Fig. 4: σz against γoct (random141);
- :func:`plot_fig5` — Fig. 5: σz against εx, εy, εz (random141);
- :func:`plot_differences` — strain differences against the reference per stage, the
  per-contact slip onsets, and the Jaccard overlap of the sliding sets.

Stress and strain are compression positive; γoct is the paper's eq. (14) (half the
conventional octahedral shear strain). Slip onsets (stages with at least one contact
starting to slide) are marked ○ on every curve, the marker area growing with the number of
contacts; stages where loaded contacts are lost (they open: the curves kink there too)
are marked ×. Figures 4 and 5 measure strain from the end of isotropic consolidation (the
shear path's origin, as in the paper's plots) unless ``from_consolidation=False``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from gem.compare.metrics import STRAIN_LABELS, STRAINS
from gem.core import measures

ENGINE_STYLE = {
    "gem": dict(ls="-", marker="o"),
    "yade": dict(ls="--", marker="s"),
    "liggghts": dict(ls=":", marker="^"),
}
ENGINE_COLOUR = {"gem": "C0", "yade": "C1", "liggghts": "C2"}
GAMMA_LABEL = "γoct (paper eq. 14 = ½ conventional)"


def _style(run):
    return ENGINE_STYLE.get(run.engine, dict(ls="-.", marker="D"))


def _mu(run):
    try:
        return float(run.meta["scene"]["loading"]["mu_sigma"])
    except (KeyError, TypeError):
        return None


def _label(run, label=None, with_mu=False):
    name = label or (Path(run.path).name if run.path is not None else "")
    s = f"{name} [{run.engine}]" if name else run.engine
    if with_mu and _mu(run) is not None:
        s += f" μσ={_mu(run):g}"
    return s


def shear_part(stages):
    """Converged stages from the last isotropic stage on (the shear path's origin), with
    the strains re-based there as extra columns ``dex``, ``dey``, ``dez``,
    ``dgamma_oct`` and ``deps_v`` (the totals from the stress-free packing are kept)."""
    s = stages.sort_values("stage")
    if "converged" in s:
        s = s[s["converged"].astype(int) == 1]
    s = s.reset_index(drop=True)
    iso = s.index[s["phase"] == "isotropic"]
    s = s.loc[int(iso[-1]) if len(iso) else 0 :].copy().reset_index(drop=True)
    if len(s):
        for c in ("ex", "ey", "ez"):
            s["d" + c] = s[c] - s[c].iloc[0]
        s["dgamma_oct"] = measures.gamma_oct(
            s["dex"].to_numpy(), s["dey"].to_numpy(), s["dez"].to_numpy()
        )
        s["deps_v"] = s["dex"] + s["dey"] + s["dez"]
    return s


def _shear(run, from_consolidation: bool):
    """(shear part, column prefix): prefix "d" selects the strains re-based at the end of
    isotropic consolidation, "" the total strains."""
    return shear_part(run.stages), "d" if from_consolidation else ""


MAX_MARKS = 40  # per curve; beyond that only the larger events are marked


def _threshold(counts) -> int:
    """Smallest event size n such that at most MAX_MARKS stages have >= n events."""
    counts = np.asarray(counts)
    n = 1
    while (counts >= n).sum() > MAX_MARKS:
        n += 1
    return n


def _mark_slips(ax, s, x, y, colour, marker):
    """○ at stages with slip onsets (area grows with their number); on busy curves only
    stages with at least n onsets (n chosen so that at most MAX_MARKS are drawn)."""
    if "n_slip_onsets" not in s:
        return 1
    cnt = s["n_slip_onsets"].to_numpy()
    n = _threshold(cnt)
    k = cnt >= n
    if k.any():
        ax.scatter(
            s[x].to_numpy()[k],
            s[y].to_numpy()[k],
            s=12 + 8 * np.minimum(cnt[k], 30),
            facecolors="none",
            edgecolors=colour,
            marker=marker,
            linewidths=0.9,
            zorder=3,
        )
    return n


def _mark_losses(ax, s, x, y, colour):
    """× where loaded contacts are lost (contacts opening also kink the curves); on busy
    curves only the larger losses, as for the slips."""
    if "n_contacts" not in s:
        return 1
    nc = s["n_contacts"].to_numpy()
    lost = -np.diff(nc, prepend=nc[:1])
    n = _threshold(lost) if (lost > 0).any() else 1
    k = lost >= max(n, 1)
    if k.any():
        ax.scatter(
            s[x].to_numpy()[k],
            s[y].to_numpy()[k],
            s=18,
            color=colour,
            marker="x",
            linewidths=0.9,
            zorder=3,
        )
    return n


def _mark_end(ax, s, x, y, colour):
    """X at the last converged stage: where the path ended (see the run's end_reason)."""
    if len(s):
        ax.plot(
            [s[x].iloc[-1]], [s[y].iloc[-1]], "X", ms=8, color=colour, mec="k", mew=0.6, zorder=5
        )


def _marks_note(n_slip: int, n_lost: int) -> str:
    a = "○ slip onsets" + (f" ≥ {n_slip}/stage" if n_slip > 1 else "")
    b = "× contacts lost" + (f" ≥ {n_lost}/stage" if n_lost > 1 else "")
    return f"({a}, size ∝ number; {b}; X path end)"


def _curve(ax, s, x, y, colour, style, label, marks):
    """One run's curve with its slip onsets (○), contact losses (×) and path end (X);
    ``marks`` [slip threshold, loss threshold] is raised to what this curve needed."""
    ax.plot(s[x], s[y], ls=style["ls"], color=colour, lw=1.2, label=label)
    marks[0] = max(marks[0], _mark_slips(ax, s, x, y, colour, style["marker"]))
    marks[1] = max(marks[1], _mark_losses(ax, s, x, y, colour))
    _mark_end(ax, s, x, y, colour)


def _new(ax, figsize=(6.4, 4.8)):
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    else:
        fig = ax.figure
    return fig, ax


def plot_fig3(runs, ax=None, labels=None, from_consolidation: bool = False):
    """Paper Fig. 3: τoct/p against γoct for each run (colour: μσ; line style: engine)."""
    fig, ax = _new(ax)
    marks = [1, 1]
    mus = sorted({m for m in (_mu(r) for r in runs) if m is not None})
    cmap = plt.get_cmap("viridis")
    for i, r in enumerate(runs):
        s, d = _shear(r, from_consolidation)
        mu = _mu(r)
        colour = (
            cmap(0.9 * mus.index(mu) / max(len(mus) - 1, 1))
            if mu is not None and len(mus) > 1
            else f"C{i}"
        )
        label = _label(r, labels[i] if labels else None, with_mu=True)
        _curve(ax, s, d + "gamma_oct", "stress_ratio", colour, _style(r), label, marks)
    ax.set_xlabel(GAMMA_LABEL)
    ax.set_ylabel("τoct / p")
    ax.set_title("Fig. 3: τoct/p against γoct\n" + _marks_note(*marks))
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig


def plot_fig4(runs, ax=None, labels=None, from_consolidation: bool = True):
    """Paper Fig. 4: σz against γoct (strain from the end of consolidation by default)."""
    fig, ax = _new(ax)
    marks = [1, 1]
    for i, r in enumerate(runs):
        s, d = _shear(r, from_consolidation)
        colour = (
            ENGINE_COLOUR.get(r.engine, f"C{i + 3}")
            if len({x.engine for x in runs}) == len(runs)
            else f"C{i}"
        )
        label = _label(r, labels[i] if labels else None)
        _curve(ax, s, d + "gamma_oct", "sz", colour, _style(r), label, marks)
    ax.set_xlabel(GAMMA_LABEL + (" from the isotropic state" if from_consolidation else ""))
    ax.set_ylabel("σz (compression positive)")
    ax.set_title("Fig. 4: σz against γoct\n" + _marks_note(*marks))
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig


def plot_fig5(runs, ax=None, labels=None, from_consolidation: bool = True):
    """Paper Fig. 5: σz against εx, εy, εz (colour: component; line style: engine)."""
    fig, ax = _new(ax)
    marks = [1, 1]
    comp = {"ex": ("εx", "C3"), "ey": ("εy", "C2"), "ez": ("εz", "C0")}
    for i, r in enumerate(runs):
        s, d = _shear(r, from_consolidation)
        st = dict(ENGINE_STYLE.get(r.engine, dict(ls=["-", "--", ":", "-."][i % 4], marker="D")))
        if len({x.engine for x in runs}) < len(runs):
            st["ls"] = ["-", "--", ":", "-."][i % 4]
        name = _label(r, labels[i] if labels else None)
        for c, (lab, colour) in comp.items():
            _curve(ax, s, d + c, "sz", colour, st, f"{lab} {name}", marks)
    ax.axvline(0.0, color="k", lw=0.5)
    ax.set_xlabel(
        "strain (compression positive)"
        + (", from the isotropic state" if from_consolidation else "")
    )
    ax.set_ylabel("σz (compression positive)")
    ax.set_title("Fig. 5: σz against εx, εy, εz\n" + _marks_note(*marks))
    ax.legend(fontsize=7, ncol=max(1, len(runs) // 2))
    ax.grid(alpha=0.3)
    return fig


def plot_differences(comparison):
    """Per compared run: (a) strain differences relative to the reference per stage (the
    normalisation of metrics.csv), (b) onset stage run vs reference per contact, (c)
    Jaccard overlap of the sliding sets per stage. The reference's first slip is a
    vertical line."""
    c = comparison
    others = [lab for lab in c.labels if lab != c.reference_label]
    n = max(len(others), 1)
    fig, axes = plt.subplots(n, 3, figsize=(14, 3.6 * n), squeeze=False, constrained_layout=True)
    for row, lab in zip(axes, others):
        m = c.matched[lab]
        ax = row[0]
        for q in STRAINS:
            ax.plot(m["stage"], m["rel_" + q], lw=1.0, label=STRAIN_LABELS[q])
        if c.pre_slip_end is not None:
            for a in row[[0, 2]]:
                a.axvline(c.pre_slip_end, color="k", ls="--", lw=0.8)
        ax.set_xlabel("stage")
        ax.set_ylabel("(run − ref) / max|ref| over the path")
        ax.set_title(f"{lab} − {c.reference_label}: strains")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        ax = row[1]
        ot = c.onsets.get(lab)
        if ot is not None and len(ot):
            both = (ot["onset_run"] >= 0) & (ot["onset_ref"] >= 0)
            ax.scatter(
                ot.loc[both, "onset_ref"],
                ot.loc[both, "onset_run"],
                s=14,
                label=f"both ({int(both.sum())})",
            )
            only_ref = (ot["onset_ref"] >= 0) & (ot["onset_run"] < 0)
            only_run = (ot["onset_run"] >= 0) & (ot["onset_ref"] < 0)
            vals = np.concatenate([ot["onset_ref"].to_numpy(), ot["onset_run"].to_numpy()])
            lo = float(vals[vals >= 0].min())
            hi = float(max(ot["onset_ref"].max(), ot["onset_run"].max()))
            if only_ref.any():
                ax.scatter(
                    ot.loc[only_ref, "onset_ref"],
                    np.full(int(only_ref.sum()), lo - 1),
                    marker="v",
                    s=14,
                    label=f"reference only ({int(only_ref.sum())})",
                )
            if only_run.any():
                ax.scatter(
                    np.full(int(only_run.sum()), lo - 1),
                    ot.loc[only_run, "onset_run"],
                    marker="<",
                    s=14,
                    label=f"run only ({int(only_run.sum())})",
                )
            ax.plot([lo - 1, hi + 1], [lo - 1, hi + 1], color="k", lw=0.6)
            ax.legend(fontsize=7)
        else:
            ax.text(
                0.5, 0.5, "no slip in either run", ha="center", va="center", transform=ax.transAxes
            )
        ax.set_xlabel(f"onset stage, {c.reference_label}")
        ax.set_ylabel(f"onset stage, {lab}")
        ax.set_title("slip onset per contact (sphere-id pair)")
        ax.grid(alpha=0.3)
        ax = row[2]
        if "jaccard" in m:
            ax.plot(m["stage"], m["jaccard"], ".", ms=3)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("stage")
        ax.set_ylabel("Jaccard |A∩B| / |A∪B|")
        ax.set_title("overlap of the sliding sets")
        ax.grid(alpha=0.3)
    if not others:
        axes[0][0].text(
            0.5,
            0.5,
            "only the reference run",
            ha="center",
            va="center",
            transform=axes[0][0].transAxes,
        )
    return fig


def save(fig, path) -> None:
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_figures(comparison, out_dir) -> list[tuple[str, str]]:
    """The report's figures by load path: constant_p → Fig. 3; triaxial (and others) →
    Figs. 4 and 5; always the difference plots. Returns (file name, title) pairs."""
    c = comparison
    path = ((c.reference.meta.get("scene") or {}).get("loading") or {}).get("path")
    out = []
    if path == "constant_p":
        save(plot_fig3(c.runs, labels=c.labels), f"{out_dir}/fig3.png")
        out.append(("fig3.png", "Fig. 3 overlay: τoct/p – γoct"))
    else:
        save(plot_fig4(c.runs, labels=c.labels), f"{out_dir}/fig4.png")
        out.append(("fig4.png", "Fig. 4 overlay: σz – γoct"))
        save(plot_fig5(c.runs, labels=c.labels), f"{out_dir}/fig5.png")
        out.append(("fig5.png", "Fig. 5 overlay: σz – εx, εy, εz"))
    if len(c.runs) > 1:
        save(plot_differences(c), f"{out_dir}/differences.png")
        out.append(("differences.png", "Differences against the reference"))
    return out
