"""The comparison as a markdown report: ``metrics.csv``, ``report.md`` and the figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from gem.compare.metrics import SCALE_FLOOR, STRAINS, Comparison
from gem.compare.tolerances import PARTS
from gem.report import figures


def summary_table(c: Comparison) -> pd.DataFrame:
    """One row per run: the headline figures of the report."""
    m = c.metrics
    out = []
    for lab, r in zip(c.labels, c.runs):
        mm = m[m["run"] == lab]

        def get(metric, part=None, mm=mm):
            rows = mm[(mm["metric"] == metric) & ((mm["part"] == part) if part else True)]
            return rows["value"].iloc[0] if len(rows) else np.nan

        def rel(part):
            return max((get(f"{q}_rel_max", part) for q in STRAINS), default=np.nan)

        verdict = mm["passed"].replace("", np.nan).dropna()
        out.append(
            {
                "run": lab + (" (reference)" if lab == c.reference_label else ""),
                "engine": r.engine,
                "stages": len(r.stages),
                "pre-slip max rel. strain diff": rel("pre_slip"),
                "whole-path max rel. strain diff": rel("whole"),
                "first slip stage": get("first_slip_stage"),
                "first slip τoct/p": get("first_slip_ratio"),
                "onsets matched": get("onset_matched_fraction"),
                "Jaccard mean": get("jaccard_mean"),
                "last converged stage": get("last_converged_stage"),
                "end τoct/p": get("end_stress_ratio"),
                "end reason": r.meta.get("end_reason", "?"),
                "stress err /p0": get("stress_err_max", "whole"),
                "wall s": get("wall_s"),
                "effort/stage": get("effort_per_stage"),
                "verdict": ("FAIL" if (verdict == "FAIL").any() else "PASS")
                if len(verdict)
                else "—",
            }
        )
    return pd.DataFrame(out)


def md_table(df: pd.DataFrame) -> str:
    """A DataFrame as a GitHub-markdown table (floats to 4 significant digits, NaN as —)."""

    def fmt(v):
        if isinstance(v, (float, np.floating)):
            if not np.isfinite(v):
                return "—"
            if v == int(v) and abs(v) < 1e6:
                return str(int(v))
            return f"{v:.4g}"
        return str(v).replace("|", "\\|")

    head = "| " + " | ".join(str(c) for c in df.columns) + " |"
    sep = "|" + "|".join("---" for _ in df.columns) + "|"
    body = ["| " + " | ".join(fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, sep] + body)


def write_report(comparison: Comparison, out_dir) -> Path:
    """Write ``metrics.csv``, ``report.md`` and the PNG figures into ``out_dir``; returns the
    path of report.md."""
    c = comparison
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c.metrics.to_csv(out / "metrics.csv", index=False, float_format="%.17g")
    figs = figures.write_figures(c, out)
    ref = c.reference
    scene = ref.meta.get("scene") or {}
    load = scene.get("loading") or {}
    L = [f"# Comparison: {c.scene_name}", ""]
    source = (
        c.tolerances.get("_source", "the caller (dict)")
        if c.tolerances
        else "none (nothing checked)"
    )
    L.append(
        f"**{'PASS' if c.passed else 'FAIL'}** — {len(c.failures)} tolerance(s) exceeded; "
        f"reference `{c.reference_label}` ({ref.engine} {ref.meta.get('engine_version', '')}); "
        f"tolerances from `{source}`."
    )
    L.append("")
    L.append(
        f"Scene `{c.scene_name}`: path `{load.get('path')}`"
        + (f", μσ = {load.get('mu_sigma')}" if load.get("path") == "constant_p" else "")
        + f", p0 = {load.get('p0')}, Δσz = {load.get('increment')} per shear stage. "
        "Stress compression positive; γoct is the paper's eq. (14), half the conventional "
        "octahedral shear strain."
    )
    if c.scene_name == "fcc14":
        L.append(
            "fcc14 is our interpretation of the paper's test 1 (an isolated FCC unit cell: 8 "
            "corner spheres as boundary, "
            "6 face centres internal; d = 2×10⁻² cm read from the printed 2×10² cm) — see "
            "docs/decisions.md §1–2."
        )
    L.append("")
    L += ["## Verdict", ""]
    if c.failures:
        L += [f"- FAIL {f}" for f in c.failures]
    else:
        n_checked = int((c.metrics["tolerance_key"] != "").sum())
        L.append(
            f"- PASS: all {n_checked} metrics with a tolerance are within it."
            if n_checked
            else "- no tolerance applies to these runs: nothing checked"
        )
    if c.warnings:
        L += ["", "Warnings:", ""] + [f"- {w}" for w in c.warnings]
    L += ["", "## Runs", ""]
    runs_tab = pd.DataFrame(
        [
            {
                "run": lab,
                "engine": r.engine,
                "version": r.meta.get("engine_version", ""),
                "stages": len(r.stages),
                "matched with reference": len(c.matched.get(lab, []))
                if lab != c.reference_label
                else "—",
                "end reason": r.meta.get("end_reason", "?"),
                "directory": str(r.path) if r.path is not None else "(in memory)",
            }
            for lab, r in zip(c.labels, c.runs)
        ]
    )
    L.append(md_table(runs_tab))
    L += ["", "## Summary", "", md_table(summary_table(c)), ""]
    pre_end = (
        f"stage {c.pre_slip_end}"
        if c.pre_slip_end is not None
        else "the reference never slips: whole path"
    )
    L.append(
        f"Pre-slip part: matched stages before the reference's first slip onset in the shear phase "
        f"({pre_end}; "
        "slips during consolidation are counted apart as consolidation_slip_events). "
        "Relative strain differences are absolute differences divided by the reference's max "
        "|value| of that "
        f"quantity over the same stages (floored at {SCALE_FLOOR:g} × its largest strain "
        "component); that divisor "
        "is the `reference_value` column of metrics.csv."
    )
    L += ["", "## Figures", ""]
    for name, title in figs:
        L += [f"### {title}", "", f"![{title}]({name})", ""]
    L += ["## Metrics", ""]
    for part in PARTS:
        mm = c.metrics[c.metrics["part"] == part]
        if not len(mm):
            continue
        L += [f"### {part}", ""]
        tab = mm[
            ["metric", "run", "value", "reference_value", "tolerance", "passed", "detail"]
        ].copy()
        tab["tolerance"] = [f"{b}" if b else "" for b in mm["bound"]]
        L += [md_table(tab), ""]
    used = sorted({k for k in c.metrics["tolerance_key"] if k})
    if used:
        L += ["## Tolerances used", ""]
        for k in used:
            kind, part, name = k.split(".", 2)
            e = c.tolerances[kind][part][name]
            b = " and ".join(f"{bb} {e[bb]:g}" for bb in ("max", "min") if bb in e)
            prov = (
                " *(provisional)*"
                if e.get("provisional") or (c.tolerances[kind].get("provisional"))
                else ""
            )
            L.append(f"- `{k}` {b}{prov}: {e['justification']}")
        L.append("")
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path
