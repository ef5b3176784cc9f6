"""Compare run directories stage by stage at equal target stress (docs/model.md §10).

:func:`compare_runs` takes runs (``gem.core.rundir.Run``) and a reference and returns a
:class:`Comparison` (a tidy metrics table, one row per metric × run, and the failures
list). Which runs may be compared is decided in :mod:`gem.compare.identity`, slip events
come from :mod:`gem.compare.slips`, bounds from :mod:`gem.compare.tolerances`; the markdown
report is :mod:`gem.report.markdown`.

Conventions (also written into every report):

- **Matching.** Stages are matched by their number (inner join on ``stage``) and the
  targets of matched stages must agree to round-off (``TARGET_RTOL`` × p0), otherwise the
  runs are refused. Only stages converged in both runs are compared.
- **Reference.** ``reference`` if given, else the first GEM run, else the first run.
- **Parts.** ``pre_slip``: matched stages before the reference's first slip onset in the
  shear phase (the whole path if it never slips there); ``whole``: every matched stage;
  ``slip``, ``end``, ``effort``: per-run slip, end-of-path and cost measures.
- **Relative strain differences** are ``|q_run − q_ref|`` divided by the reference's
  max ``|q_ref|`` over the same stages (so they are defined where q crosses zero, e.g. γoct
  in the isotropic phase); the divisor is floored at ``SCALE_FLOOR`` × the largest
  reference strain component over those stages. The divisor is the row's
  ``reference_value``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from gem.compare.identity import check_comparable, model_differences, scene_identity
from gem.compare.slips import (
    SlipData,
    check_slip_column,
    converged_stages,
    jaccard,
    onset_table,
    slip_data,
)
from gem.compare.tolerances import apply_tolerances, load_tolerances
from gem.core.errors import BadInput
from gem.core.rundir import Run

STRAINS = ["gamma_oct", "ex", "ey", "ez", "eps_v"]
STRAIN_LABELS = {
    "gamma_oct": "γoct (paper eq. 14)",
    "ex": "εx",
    "ey": "εy",
    "ez": "εz",
    "eps_v": "εv",
}
TARGET_RTOL = 1e-9  # matched targets must agree to this × p0
SCALE_FLOOR = 1e-6  # floor of the relative-difference divisor, × max reference strain component
METRIC_COLUMNS = [
    "part",
    "metric",
    "run",
    "engine",
    "value",
    "reference_value",
    "tolerance",
    "bound",
    "passed",
    "tolerance_key",
    "detail",
]


@dataclass
class Comparison:
    runs: list[Run]
    labels: list[str]
    reference_index: int
    metrics: pd.DataFrame
    failures: list[str]
    matched: dict = field(
        default_factory=dict
    )  # label -> matched-stage table (ref_*/run_*/abs_*/rel_*)
    onsets: dict = field(default_factory=dict)  # label -> per-pair onset table
    slips: dict = field(default_factory=dict)  # label -> SlipData
    pre_slip_end: int | None = None  # reference's first shear-phase slip onset (None: never)
    warnings: list[str] = field(default_factory=list)
    model_diffs: dict = field(default_factory=dict)  # label -> list of scene differences
    tolerances: dict = field(default_factory=dict)

    @property
    def reference(self) -> Run:
        return self.runs[self.reference_index]

    @property
    def reference_label(self) -> str:
        return self.labels[self.reference_index]

    @property
    def passed(self) -> bool:
        return not self.failures

    @property
    def scene_name(self) -> str:
        return str(scene_identity(self.reference.meta)["name"])

    def value(self, metric: str, run: str | None = None, part: str | None = None) -> float:
        """One metric value (for scripts and tests)."""
        m = self.metrics
        sel = m["metric"] == metric
        if run is not None:
            sel &= m["run"] == run
        if part is not None:
            sel &= m["part"] == part
        rows = m[sel]
        if len(rows) != 1:
            raise KeyError(f"{metric!r} run={run!r} part={part!r}: {len(rows)} rows")
        return float(rows["value"].iloc[0])


def _labels(runs: list[Run]) -> list[str]:
    out, seen = [], {}
    for r in runs:
        base = (Path(r.path).name if r.path is not None else "") or r.engine
        n = seen.get(base, 0) + 1
        seen[base] = n
        out.append(base if n == 1 else f"{base}#{n}")
    return out


def _p0(run: Run) -> float:
    try:
        return float(run.meta["scene"]["loading"]["p0"])
    except (KeyError, TypeError):
        s = run.stages
        return (
            float(s[["target_sx", "target_sy", "target_sz"]].abs().to_numpy().max())
            if len(s)
            else 1.0
        )


def match_stages(run: Run, ref: Run, p0: float) -> tuple[pd.DataFrame, int]:
    """Inner join on stage; refuse targets that differ beyond round-off. Returns (both
    converged, number of joined stages excluded because one run did not converge there)."""
    cols = (
        ["stage", "phase", "target_sx", "target_sy", "target_sz", "target_ez"]
        + STRAINS
        + ["sx", "sy", "sz", "stress_ratio", "converged"]
    )
    a = run.stages[[c for c in cols if c in run.stages.columns]]
    b = ref.stages[[c for c in cols if c in ref.stages.columns]]
    m = (
        b.merge(a, on="stage", suffixes=("_ref", "_run"), how="inner")
        .sort_values("stage")
        .reset_index(drop=True)
    )
    if not len(m):
        raise BadInput(
            f"no stage in common with reference {ref.path}",
            file=run.path,
            key="stages.csv stage",
            value=None,
        )
    tol = TARGET_RTOL * max(p0, 1e-300)
    # mixed-control stages have equal stress targets: they are matched by target_ez too
    # (when both runs record it), at the same relative round-off on the largest target_ez
    targets = ["target_sx", "target_sy", "target_sz"]
    if "target_ez_run" in m and "target_ez_ref" in m:
        targets.append("target_ez")
    for t in targets:
        if t == "target_ez":
            tol = TARGET_RTOL * max(float(m["target_ez_ref"].abs().max()), 1e-300)
        d = (m[t + "_run"] - m[t + "_ref"]).abs().to_numpy()
        if (d > tol).any():
            i = int(np.flatnonzero(d > tol)[0])
            raise BadInput(
                f"stage {int(m['stage'][i])}: target {m[t + '_run'][i]!r} differs from the "
                "reference's "
                f"{m[t + '_ref'][i]!r} ({ref.path}) by more than {TARGET_RTOL:g}·p0: not the "
                "same load path",
                file=run.path,
                key=f"stages.csv {t}",
                value=float(m[t + "_run"][i]),
            )
    if "phase_run" in m and (m["phase_run"] != m["phase_ref"]).any():
        i = int(np.flatnonzero((m["phase_run"] != m["phase_ref"]).to_numpy())[0])
        raise BadInput(
            f"stage {int(m['stage'][i])}: phase {m['phase_run'][i]!r} vs reference "
            f"{m['phase_ref'][i]!r}",
            file=run.path,
            key="stages.csv phase",
            value=m["phase_run"][i],
        )
    ok = np.ones(len(m), bool)
    for c in ("converged_ref", "converged_run"):
        if c in m:
            ok &= m[c].astype(int).to_numpy() == 1
    return m[ok].reset_index(drop=True), int((~ok).sum())


def _strain_rows(m: pd.DataFrame, part: str) -> list[dict]:
    rows = []
    if not len(m):
        return rows
    comp_scale = float(np.max(np.abs(m[["ex_ref", "ey_ref", "ez_ref"]].to_numpy())))
    for q in STRAINS:
        ref, run = m[q + "_ref"].to_numpy(float), m[q + "_run"].to_numpy(float)
        d = np.abs(run - ref)
        scale = max(float(np.max(np.abs(ref))), SCALE_FLOOR * comp_scale)
        rms, mx = float(np.sqrt(np.mean(d * d))), float(np.max(d))
        i = int(np.argmax(d))
        where = f"{len(m)} stages {int(m['stage'].iloc[0])}–{int(m['stage'].iloc[-1])}"
        rows += [
            dict(part=part, metric=f"{q}_abs_rms", value=rms, reference_value=np.nan, detail=where),
            dict(
                part=part,
                metric=f"{q}_abs_max",
                value=mx,
                reference_value=np.nan,
                detail=f"at stage {int(m['stage'].iloc[i])}",
            ),
            dict(
                part=part,
                metric=f"{q}_rel_rms",
                value=rms / scale if scale > 0 else 0.0,
                reference_value=scale,
                detail=f"abs_rms / max|ref {q}| over {where}",
            ),
            dict(
                part=part,
                metric=f"{q}_rel_max",
                value=mx / scale if scale > 0 else 0.0,
                reference_value=scale,
                detail=f"abs_max / max|ref {q}|, at stage {int(m['stage'].iloc[i])}",
            ),
        ]
    return rows


def _stress_error(run: Run, p0: float) -> tuple[float, int]:
    s = converged_stages(run.stages)
    if not len(s):
        return 0.0, 0
    err = np.abs(
        s[["sx", "sy", "sz"]].to_numpy(float)
        - s[["target_sx", "target_sy", "target_sz"]].to_numpy(float)
    )
    if "control" in s.columns:  # a mixed stage prescribes εz: σz is an output there
        err[(s["control"] == "mixed").to_numpy(), 2] = 0.0
    e = np.max(err, axis=1) / p0
    i = int(np.argmax(e))
    return float(e[i]), int(s["stage"].iloc[i])


def _end(run: Run) -> tuple[int, float, str]:
    s = converged_stages(run.stages)
    if not len(s):
        return 0, 0.0, str(run.meta.get("end_reason", "?"))
    return (
        int(s["stage"].iloc[-1]),
        float(s["stress_ratio"].iloc[-1]),
        str(run.meta.get("end_reason", "?")),
    )


def _effort_rows(run: Run) -> list[dict]:
    s = run.stages.sort_values("stage")
    col = _effort_column(s)
    wall = float(run.meta.get("wall_s", s["wall_s"].iloc[-1] if len(s) and "wall_s" in s else 0.0))
    n = max(len(s), 1)
    rows = [
        dict(
            part="effort",
            metric="wall_s",
            value=wall,
            reference_value=np.nan,
            detail="meta.json wall_s",
        ),
        dict(
            part="effort",
            metric="wall_s_per_stage",
            value=wall / n,
            reference_value=np.nan,
            detail=f"{len(s)} stages",
        ),
    ]
    if col is not None:
        tot = float(s[col].sum())
        rows += [
            dict(
                part="effort", metric="effort_total", value=tot, reference_value=np.nan, detail=col
            ),
            dict(
                part="effort",
                metric="effort_per_stage",
                value=tot / n,
                reference_value=np.nan,
                detail=f"{col} per stage (mean)",
            ),
        ]
    return rows


def _effort_column(stages: pd.DataFrame) -> str | None:
    for c in ("iterations", "steps"):
        if c in stages.columns:
            return c
    return None


def _slip_rows(
    run_sd: SlipData, ref_sd: SlipData, m: pd.DataFrame, run: Run, ref: Run, self_ref: bool
):
    rows = []
    stages = m["stage"].astype(int).tolist()
    upto = stages[-1]
    ratio = dict(
        zip(
            converged_stages(run.stages)["stage"].astype(int),
            converged_stages(run.stages)["stress_ratio"].astype(float),
        )
    )
    rratio = dict(
        zip(
            converged_stages(ref.stages)["stage"].astype(int),
            converged_stages(ref.stages)["stress_ratio"].astype(float),
        )
    )
    f_run, f_ref = run_sd.first_slip(upto), ref_sd.first_slip(upto)
    g_run, g_ref = run_sd.groups(upto), ref_sd.groups(upto)
    fmt_groups = lambda g: ", ".join(f"{s}:{n}" for s, n in g) or "none"  # noqa: E731
    rows.append(
        dict(
            part="slip",
            metric="first_slip_stage",
            value=f_run if f_run is not None else np.nan,
            reference_value=f_ref if f_ref is not None else np.nan,
            detail="no slip within the matched stages" if f_run is None else "",
        )
    )
    rows.append(
        dict(
            part="slip",
            metric="first_slip_ratio",
            value=ratio[f_run] if f_run is not None else np.nan,
            reference_value=rratio[f_ref] if f_ref is not None else np.nan,
            detail="τoct/p at the first slip",
        )
    )
    rows.append(
        dict(
            part="slip",
            metric="slip_groups",
            value=len(g_run),
            reference_value=len(g_ref),
            detail=f"stage:size {fmt_groups(g_run)}",
        )
    )
    c_run, c_ref = run_sd.consolidation_events(upto), ref_sd.consolidation_events(upto)
    rows.append(
        dict(
            part="slip",
            metric="consolidation_slip_events",
            value=c_run,
            reference_value=c_ref,
            detail="slip events during isotropic consolidation (not counted as the first slip)",
        )
    )
    if self_ref:
        return rows, None, None
    both = f_run is not None and f_ref is not None
    rows.append(
        dict(
            part="slip",
            metric="first_slip_stage_diff",
            value=(f_run - f_ref) if both else (0 if f_run == f_ref else np.nan),
            reference_value=f_ref if f_ref is not None else np.nan,
            detail="run − reference" if both or f_run == f_ref else "only one of the runs slips",
        )
    )
    rows.append(
        dict(
            part="slip",
            metric="first_slip_ratio_rel_diff",
            value=(ratio[f_run] - rratio[f_ref]) / rratio[f_ref]
            if both and rratio[f_ref]
            else (0.0 if f_run == f_ref else np.nan),
            reference_value=rratio[f_ref] if f_ref is not None else np.nan,
            detail="(run − reference)/reference",
        )
    )
    rows.append(
        dict(
            part="slip",
            metric="consolidation_slip_events_diff",
            value=c_run - c_ref,
            reference_value=c_ref,
            detail="run − reference",
        )
    )
    n = min(len(g_run), len(g_ref))
    rows.append(
        dict(
            part="slip",
            metric="slip_groups_count_diff",
            value=len(g_run) - len(g_ref),
            reference_value=len(g_ref),
            detail=f"reference {fmt_groups(g_ref)}",
        )
    )
    rows.append(
        dict(
            part="slip",
            metric="slip_group_stage_diff_max",
            value=max((abs(g_run[i][0] - g_ref[i][0]) for i in range(n)), default=0),
            reference_value=np.nan,
            detail=f"groups matched in sequence, first {n}",
        )
    )
    rows.append(
        dict(
            part="slip",
            metric="slip_group_size_diff_max",
            value=max((abs(g_run[i][1] - g_ref[i][1]) for i in range(n)), default=0),
            reference_value=np.nan,
            detail=f"groups matched in sequence, first {n}",
        )
    )
    ot = onset_table(run_sd, ref_sd, upto)
    both_m = (ot["onset_run"] >= 0) & (ot["onset_ref"] >= 0)
    d = (ot.loc[both_m, "onset_run"] - ot.loc[both_m, "onset_ref"]).abs()
    ot["diff"] = np.where(both_m, ot["onset_run"] - ot["onset_ref"], 0)
    ot["matched"] = both_m.astype(int)
    n_union = len(ot)
    rows += [
        dict(
            part="slip",
            metric="onset_matched_fraction",
            value=float(both_m.sum()) / n_union if n_union else 1.0,
            reference_value=float((ot["onset_ref"] >= 0).sum()),
            detail=f"{int(both_m.sum())} of {n_union} pairs slide in both "
            "(reference_value: pairs sliding in the reference)",
        ),
        dict(
            part="slip",
            metric="onset_diff_mean",
            value=float(d.mean()) if len(d) else 0.0,
            reference_value=np.nan,
            detail="mean |onset_run − onset_ref| over pairs sliding in both, stages",
        ),
        dict(
            part="slip",
            metric="onset_diff_max",
            value=float(d.max()) if len(d) else 0.0,
            reference_value=np.nan,
            detail="max |onset_run − onset_ref|, stages",
        ),
        dict(
            part="slip",
            metric="onset_within_1_fraction",
            value=float((d <= 1).mean()) if len(d) else 1.0,
            reference_value=np.nan,
            detail="fraction of pairs sliding in both whose onsets are at most one stage apart "
            "(robust to the few "
            "contacts that approach the Coulomb limit tangentially, whose onset is "
            "ill-conditioned)",
        ),
        dict(
            part="slip",
            metric="onset_only_reference",
            value=int(((ot["onset_ref"] >= 0) & (ot["onset_run"] < 0)).sum()),
            reference_value=np.nan,
            detail="pairs sliding in the reference only",
        ),
        dict(
            part="slip",
            metric="onset_only_run",
            value=int(((ot["onset_run"] >= 0) & (ot["onset_ref"] < 0)).sum()),
            reference_value=np.nan,
            detail="pairs sliding in the run only",
        ),
    ]
    jac = jaccard(run_sd, ref_sd, stages)
    jv = jac.dropna()
    rows += [
        dict(
            part="slip",
            metric="jaccard_mean",
            value=float(jv.mean()) if len(jv) else 1.0,
            reference_value=np.nan,
            detail=f"over {len(jv)} matched stages where either run has a sliding contact",
        ),
        dict(
            part="slip",
            metric="jaccard_min",
            value=float(jv.min()) if len(jv) else 1.0,
            reference_value=np.nan,
            detail=f"at stage {int(jv.idxmin())}"
            if len(jv)
            else "no sliding contact in either run",
        ),
    ]
    return rows, ot, jac


def compare_runs(
    runs: list[Run], reference: Run | None = None, tolerances: dict | None = None
) -> Comparison:
    """Compare ``runs`` stage by stage against ``reference`` (docs/model.md §10).

    ``reference``: default the first GEM run, else the first run; if it is not one of
    ``runs`` (by identity or directory) it is put first. ``tolerances``: a dict as returned
    by :func:`load_tolerances`; ``None`` loads the committed file (a missing file is
    :class:`BadInput` naming it, never an empty check); ``{}`` checks nothing. Raises
    :class:`BadInput` for runs that cannot be compared.
    """
    runs = list(runs)
    if not runs:
        raise BadInput("no runs to compare")
    if reference is None:
        ref_i = next((i for i, r in enumerate(runs) if r.engine == "gem"), 0)
    else:
        ref_i = next((i for i, r in enumerate(runs) if r is reference), None)
        if ref_i is None:
            ref_i = next(
                (
                    i
                    for i, r in enumerate(runs)
                    if r.path is not None
                    and reference.path is not None
                    and Path(r.path).resolve() == Path(reference.path).resolve()
                ),
                None,
            )
        if ref_i is None:
            runs.insert(0, reference)
            ref_i = 0
    if tolerances is None:
        tolerances = load_tolerances()
    ref = runs[ref_i]
    warnings = check_comparable(runs, ref)
    labels = _labels(runs)
    p0 = _p0(ref)
    slips = {lab: slip_data(r) for lab, r in zip(labels, runs)}
    ref_sd = slips[labels[ref_i]]
    pre_end = ref_sd.first_slip()
    n_cons = ref_sd.consolidation_events()
    if n_cons:
        first_any = ref_sd.first_slip(shear_only=False)
        warnings.append(
            f"reference {labels[ref_i]}: {n_cons} slip event(s) during isotropic consolidation "
            "(first at "
            f"stage {first_any}); the pre-slip part and the first slip refer to the shear phase "
            f"(first shear slip: stage {pre_end})"
        )
    rows, matched, onsets, model_diffs = [], {}, {}, {}
    for i, (lab, r) in enumerate(zip(labels, runs)):
        self_ref = i == ref_i
        base = dict(run=lab, engine=r.engine)
        if not self_ref:
            m, n_unconv = match_stages(r, ref, p0)
            if n_unconv:
                warnings.append(
                    f"{lab}: {n_unconv} joined stage(s) not converged in one of the runs, excluded"
                )
            diffs = model_differences(r.meta, ref.meta)
            if diffs:
                model_diffs[lab] = diffs
                warnings.append(f"{lab}: model differs from the reference: {'; '.join(diffs)}")
            if not len(m):
                raise BadInput(
                    f"no stage converged in both this run and the reference {ref.path}", file=r.path
                )
            for q in STRAINS:
                m["abs_" + q] = m[q + "_run"] - m[q + "_ref"]
            pre = m[m["stage"] < pre_end] if pre_end is not None else m
            for part, mm in (("pre_slip", pre), ("whole", m)):
                if not len(mm):
                    warnings.append(f"{lab}: no matched stage in part {part}")
                rows += [dict(base, **x) for x in _strain_rows(mm, part)]
            for q in STRAINS:
                scale = max(
                    float(np.max(np.abs(m[q + "_ref"]))),
                    SCALE_FLOOR
                    * float(np.max(np.abs(m[["ex_ref", "ey_ref", "ez_ref"]].to_numpy()))),
                )
                m["rel_" + q] = m["abs_" + q] / scale if scale > 0 else 0.0
        else:
            m = converged_stages(ref.stages)
        err, at = _stress_error(r, p0)
        rows.append(
            dict(
                base,
                part="whole",
                metric="stress_err_max",
                value=err,
                reference_value=_stress_error(ref, p0)[0],
                detail=f"max_i |σi − target_i| / p0 over converged stages, at stage {at}",
            )
        )
        slip_m = m if not self_ref else pd.DataFrame({"stage": ref_sd.stages})
        if len(slip_m):
            srows, ot, jac = _slip_rows(slips[lab], ref_sd, slip_m, r, ref, self_ref)
            rows += [dict(base, **x) for x in srows]
            if ot is not None:
                onsets[lab] = ot
                m["jaccard"] = m["stage"].map(jac)
        last, ratio, reason = _end(r)
        rlast, rratio, rreason = _end(ref)
        rows.append(
            dict(
                base,
                part="end",
                metric="last_converged_stage",
                value=last,
                reference_value=rlast,
                detail=f"end_reason {reason}: {r.meta.get('end_detail', '')}".strip(),
            )
        )
        rows.append(
            dict(
                base,
                part="end",
                metric="end_stress_ratio",
                value=ratio,
                reference_value=rratio,
                detail="τoct/p at the last converged stage",
            )
        )
        limits = [
            ((x.meta.get("scene") or {}).get("loading") or {}).get("max_stages") for x in (r, ref)
        ]
        if not self_ref and limits[0] != limits[1]:
            warnings.append(
                f"{lab}: loading.max_stages {limits[0]} vs reference {limits[1]}: end-of-path "
                "differences not computed (the paths are truncated differently)"
            )
        elif not self_ref:
            rows.append(
                dict(
                    base,
                    part="end",
                    metric="last_converged_stage_diff",
                    value=last - rlast,
                    reference_value=rlast,
                    detail="run − reference",
                )
            )
            rows.append(
                dict(
                    base,
                    part="end",
                    metric="end_stress_ratio_rel_diff",
                    value=(ratio - rratio) / rratio if rratio else ratio - rratio,
                    reference_value=rratio,
                    detail="(run − reference)/reference",
                )
            )
            rows.append(
                dict(
                    base,
                    part="end",
                    metric="end_reason_same",
                    value=float(reason == rreason),
                    reference_value=np.nan,
                    detail=f"{reason} vs reference {rreason}",
                )
            )
        rows += [dict(base, **x) for x in _effort_rows(r)]
        matched[lab] = m
    df = pd.DataFrame(rows)
    for c in METRIC_COLUMNS:
        if c not in df.columns:
            df[c] = np.nan
    failures = apply_tolerances(df, tolerances, ref.engine)
    df = df[METRIC_COLUMNS]
    warnings += check_slip_column(runs, labels, slips)
    return Comparison(
        runs=runs,
        labels=labels,
        reference_index=ref_i,
        metrics=df,
        failures=failures,
        matched=matched,
        onsets=onsets,
        slips=slips,
        pre_slip_end=pre_end,
        warnings=warnings,
        model_diffs=model_diffs,
        tolerances=tolerances,
    )
