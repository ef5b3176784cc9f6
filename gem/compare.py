"""Compare run directories stage by stage at equal target stress (SPEC §5, issue 6).

Plain functions, usable from Python and behind ``gemwb compare``:

- :func:`compare_runs` — runs (``gem.rundir.Run``) against a reference → :class:`Comparison`
  (a tidy metrics table, one row per metric × run, and the failures list);
- :func:`load_tolerances` — the committed ``reference_runs/tolerances.toml`` (or another file);
- :func:`write_report` — ``metrics.csv``, ``report.md`` and the figures into a directory;
- :func:`main` — the CLI: exit 0 all tolerances met, 1 a tolerance exceeded (each listed),
  2 bad input (:class:`gem.errors.BadInput`: runs of different scenes / packings / targets).

Conventions (also written into every report):

- **Matching.** Stages are matched by their number (inner join on ``stage``) and the
  targets of matched stages must agree to round-off (``TARGET_RTOL`` × p0), otherwise the
  runs are refused. Only stages converged in both runs are compared.
- **Same scene.** Runs must share the scene name, the packing (SHA-256 of its file) and the
  load path (``[loading]`` except ``max_stages``, which only truncates the path). Engine
  tables (``[gem]``, ``[yade]``, ``[liggghts]``) are the methods' settings and may differ.
  Differences in the contact law or boundary rule (e.g. ``--set contact.kn=…``) are allowed
  but listed in the report as *model differences*: such a comparison measures the model
  change, not only the methods.
- **Reference.** ``reference`` if given, else the first GEM run, else the first run.
- **Parts.** ``pre_slip``: matched stages before the reference's first slip onset in the
  shear phase (the whole path if it never slips there); ``whole``: every matched stage;
  ``slip``, ``end``, ``effort``: per-run slip, end-of-path and cost measures.
- **First slip** is the first slip event of the *shear* phase. A random packing can have a
  few contacts slip while it is consolidated from the stress-free touching state (the
  generated random141 has one at stage 1): counting those would leave no pre-slip part at
  all, so they are counted apart (``consolidation_slip_events``) and the report warns.
- **Relative strain differences** are ``|q_run − q_ref|`` divided by the reference's
  max ``|q_ref|`` over the same stages (so they are defined where q crosses zero, e.g. γoct
  in the isotropic phase); the divisor is floored at ``SCALE_FLOOR`` × the largest
  reference strain component over those stages. The divisor is the row's
  ``reference_value``.
- **Slip** (SPEC §2): a slip event is a contact (sphere-id pair, order-free) sliding at a
  stage and not at the previous recorded stage; its onset is the first stage it slides; a
  slip group is a stage with ≥ ``GROUP_MIN`` events. Sliding flags come from
  ``contacts.csv.gz``.
"""
from __future__ import annotations

import fnmatch
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from gem.errors import BadInput
from gem.rundir import Run, read_run

STRAINS = ["gamma_oct", "ex", "ey", "ez", "eps_v"]
STRAIN_LABELS = {"gamma_oct": "γoct (paper eq. 14)", "ex": "εx", "ey": "εy", "ez": "εz", "eps_v": "εv"}
PARTS = ("pre_slip", "whole", "slip", "end", "effort")
TARGET_RTOL = 1e-9     # matched targets must agree to this × p0
SCALE_FLOOR = 1e-6     # floor of the relative-difference divisor, × max reference strain component
GROUP_MIN = 2          # contacts starting to slide at one stage that make a "slip group"
ENGINE_TABLES = ("gem", "yade", "liggghts")
DEM_ENGINES = ("yade", "liggghts")
METRIC_COLUMNS = ["part", "metric", "run", "engine", "value", "reference_value", "tolerance", "bound",
                  "passed", "tolerance_key", "detail"]


def default_tolerances_path() -> Path:
    return Path(__file__).resolve().parents[1] / "reference_runs" / "tolerances.toml"


# --------------------------------------------------------------------------- tolerances

def load_tolerances(path=None) -> dict:
    """Read and check a tolerance file (default: the committed ``reference_runs/tolerances.toml``).

    Layout: ``[<kind>.<part>]`` tables (kind e.g. ``gem_vs_gem``, ``dem_vs_gem``,
    ``yade_vs_gem``; part one of :data:`PARTS`) whose keys are metric names or fnmatch
    patterns (``"*_rel_max"``) and whose values are ``{max = x | min = x, justification = "…"}``.
    Returns the parsed dict with ``"_source"`` set to the file path.
    """
    from gem.scene import read_toml

    path = Path(path) if path is not None else default_tolerances_path()
    data = read_toml(path, "tolerance file")
    check_tolerances(data, path)
    data["_source"] = str(path)
    return data


def check_tolerances(data: dict, file=None) -> None:
    for kind, table in data.items():
        if kind.startswith("_"):
            continue
        if not isinstance(table, dict):
            raise BadInput("top-level entries must be tables [<kind>]", file=file, key=kind, value=table)
        for part, entries in table.items():
            if part in ("description", "provisional"):
                continue
            if part not in PARTS:
                raise BadInput(f"unknown part (choose {', '.join(PARTS)})", file=file, key=f"{kind}.{part}", value=entries)
            if not isinstance(entries, dict):
                raise BadInput("must be a table of metrics", file=file, key=f"{kind}.{part}", value=entries)
            for name, e in entries.items():
                key = f"{kind}.{part}.{name}"
                if not isinstance(e, dict) or not ({"max", "min"} & set(e)):
                    raise BadInput("must be {max = x} or {min = x} with a justification", file=file, key=key, value=e)
                if not str(e.get("justification", "")).strip():
                    raise BadInput("every tolerance needs a justification string", file=file, key=key, value=e)
                for b in ("max", "min"):
                    if b in e and not (isinstance(e[b], (int, float)) and not isinstance(e[b], bool) and math.isfinite(e[b])):
                        raise BadInput("bound must be a finite number", file=file, key=f"{key}.{b}", value=e[b])
                unknown = set(e) - {"max", "min", "justification", "provisional"}
                if unknown:
                    raise BadInput(f"unknown field(s) {sorted(unknown)}", file=file, key=key, value=e)


def tolerance_kinds(engine: str, ref_engine: str) -> list[str]:
    """Tables consulted for a run of ``engine`` against ``ref_engine``, most specific last."""
    kinds = []
    group = lambda e: "dem" if e in DEM_ENGINES else e  # noqa: E731
    generic = f"{group(engine)}_vs_{group(ref_engine)}"
    specific = f"{engine}_vs_{ref_engine}"
    if generic != specific:
        kinds.append(generic)
    kinds.append(specific)
    return kinds


def find_tolerance(tolerances: dict, engine: str, ref_engine: str, part: str, metric: str):
    """(entry, key) for a metric: the most specific kind wins; within a table an exact key
    wins over patterns, patterns are tried in file order."""
    found = (None, "")
    for kind in tolerance_kinds(engine, ref_engine):
        table = (tolerances.get(kind) or {}).get(part) or {}
        if metric in table:
            found = (table[metric], f"{kind}.{part}.{metric}")
            continue
        for pat, e in table.items():
            if fnmatch.fnmatchcase(metric, pat):
                found = (e, f"{kind}.{part}.{pat}")
                break
    return found


# --------------------------------------------------------------------------- scene identity

def _packing_digest(meta: dict) -> str | None:
    for key in ("packing_sha256",):
        if meta.get(key):
            return str(meta[key])
    pk = (meta.get("scene") or {}).get("packing") or {}
    if pk.get("sha256"):
        return str(pk["sha256"])
    p = pk.get("resolved_path")
    if p and Path(p).is_file():
        return hashlib.sha256(Path(p).read_bytes()).hexdigest()
    return None


def scene_identity(meta: dict) -> dict:
    """The part of meta["scene"] two runs must share: name and load path (minus max_stages)."""
    scene = meta.get("scene") or {}
    loading = dict(scene.get("loading") or {})
    loading.pop("max_stages", None)
    if loading.get("path") != "constant_p":
        loading.pop("mu_sigma", None)   # ignored by the other paths
    return {"name": scene.get("name", meta.get("scene_name")), "loading": loading}


def model_differences(meta: dict, ref_meta: dict) -> list[str]:
    """Scene keys outside the identity and the engine tables that differ (contact law, boundary…)."""
    a, b = meta.get("scene") or {}, ref_meta.get("scene") or {}
    out = []
    for sec in sorted(set(a) | set(b)):
        if sec in ENGINE_TABLES or sec in ("name", "description", "loading", "packing"):
            continue
        va, vb = a.get(sec), b.get(sec)
        if isinstance(va, dict) or isinstance(vb, dict):
            va, vb = va or {}, vb or {}
            for k in sorted(set(va) | set(vb)):
                if va.get(k) != vb.get(k):
                    out.append(f"{sec}.{k} = {va.get(k)!r} (reference {vb.get(k)!r})")
        elif va != vb:
            out.append(f"{sec} = {va!r} (reference {vb!r})")
    return out


def check_comparable(runs: list[Run], reference: Run) -> list[str]:
    """Refuse (BadInput) runs of another scene or packing; return warnings."""
    warnings = []
    ref_id, ref_pk = scene_identity(reference.meta), _packing_digest(reference.meta)
    for r in runs:
        if r is reference:
            continue
        ident = scene_identity(r.meta)
        if ident["name"] != ref_id["name"]:
            raise BadInput(f"run of scene {ident['name']!r} cannot be compared with reference {reference.path} "
                           f"of scene {ref_id['name']!r}", file=r.path, key="meta.scene.name", value=ident["name"])
        if ident["loading"] != ref_id["loading"]:
            diff = {k: (ident["loading"].get(k), ref_id["loading"].get(k))
                    for k in set(ident["loading"]) | set(ref_id["loading"])
                    if ident["loading"].get(k) != ref_id["loading"].get(k)}
            k = sorted(diff)[0]
            raise BadInput(f"different load path than reference {reference.path} "
                           f"({', '.join(f'{kk}: {v[0]!r} vs {v[1]!r}' for kk, v in sorted(diff.items()))})",
                           file=r.path, key=f"meta.scene.loading.{k}", value=diff[k][0])
        pk = _packing_digest(r.meta)
        if pk is not None and ref_pk is not None:
            if pk != ref_pk:
                raise BadInput(f"different packing than reference {reference.path} (sha256 {pk[:12]}… vs {ref_pk[:12]}…)",
                               file=r.path, key="meta.scene.packing", value=(r.meta.get("scene") or {}).get("packing", {}).get("file"))
        else:
            fa = ((r.meta.get("scene") or {}).get("packing") or {}).get("file")
            fb = ((reference.meta.get("scene") or {}).get("packing") or {}).get("file")
            if fa != fb:
                raise BadInput(f"different packing file than reference {reference.path} ({fa!r} vs {fb!r}) and no "
                               "packing hash to prove they are the same", file=r.path, key="meta.scene.packing.file", value=fa)
            warnings.append(f"{r.path}: packing file not found and no packing hash in meta.json — "
                            "packing identity checked by file name only")
    return warnings


# --------------------------------------------------------------------------- per-run slip data

def _effort_column(stages: pd.DataFrame) -> str | None:
    for c in ("iterations", "steps"):
        if c in stages.columns:
            return c
    return None


def _converged(stages: pd.DataFrame) -> pd.DataFrame:
    s = stages.sort_values("stage")
    if "converged" in s.columns:
        s = s[s["converged"].astype(int) == 1]
    return s.reset_index(drop=True)


@dataclass
class SlipData:
    stages: list[int]            # converged stages, in order
    sliding: dict                # stage -> frozenset of (id1, id2) pairs (id1 < id2)
    events: dict                 # stage -> frozenset of pairs starting to slide there
    onset: dict                  # pair -> first stage it slides
    phase: dict = field(default_factory=dict)   # stage -> "isotropic" | "shear"

    def first_slip(self, upto: int | None = None, shear_only: bool = True):
        """First stage with a slip event; by default the first in the shear phase (slips
        during isotropic consolidation are counted by :meth:`consolidation_events`)."""
        for st in self.stages:
            if upto is not None and st > upto:
                return None
            if self.events.get(st) and (not shear_only or self.phase.get(st, "shear") != "isotropic"):
                return st
        return None

    def consolidation_events(self, upto: int | None = None) -> int:
        return sum(len(self.events[st]) for st in self.stages
                   if self.phase.get(st) == "isotropic" and (upto is None or st <= upto))

    def groups(self, upto: int | None = None) -> list[tuple[int, int]]:
        return [(st, len(self.events[st])) for st in self.stages
                if (upto is None or st <= upto) and len(self.events.get(st, ())) >= GROUP_MIN]


def slip_data(run: Run) -> SlipData:
    conv = _converged(run.stages)
    st = conv["stage"].astype(int).tolist()
    phase = dict(zip(st, conv["phase"].astype(str))) if "phase" in conv else {}
    c = run.contacts
    sliding = {s: frozenset() for s in st}
    if len(c):
        sl = c[c["sliding"].astype(int) == 1]
        a, b = sl["id1"].to_numpy(int), sl["id2"].to_numpy(int)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        for s, grp in pd.DataFrame({"stage": sl["stage"].to_numpy(int), "lo": lo, "hi": hi}).groupby("stage"):
            if s in sliding:
                sliding[s] = frozenset(zip(grp["lo"].tolist(), grp["hi"].tolist()))
    events, onset, prev = {}, {}, frozenset()
    for s in st:
        now = sliding[s]
        events[s] = now - prev
        for pair in now:
            onset.setdefault(pair, s)
        prev = now
    return SlipData(st, sliding, events, onset, phase)


# --------------------------------------------------------------------------- the comparison

@dataclass
class Comparison:
    runs: list[Run]
    labels: list[str]
    reference_index: int
    metrics: pd.DataFrame
    failures: list[str]
    matched: dict = field(default_factory=dict)     # label -> matched-stage table (ref_*/run_*/abs_*/rel_*)
    onsets: dict = field(default_factory=dict)      # label -> per-pair onset table
    slips: dict = field(default_factory=dict)       # label -> SlipData
    pre_slip_end: int | None = None                 # reference's first shear-phase slip onset (None: never)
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
        base = Path(r.path).name or r.engine
        n = seen.get(base, 0) + 1
        seen[base] = n
        out.append(base if n == 1 else f"{base}#{n}")
    return out


def _p0(run: Run) -> float:
    try:
        return float(run.meta["scene"]["loading"]["p0"])
    except (KeyError, TypeError):
        s = run.stages
        return float(s[["target_sx", "target_sy", "target_sz"]].abs().to_numpy().max()) if len(s) else 1.0


def match_stages(run: Run, ref: Run, p0: float) -> tuple[pd.DataFrame, int]:
    """Inner join on stage; refuse targets that differ beyond round-off. Returns (both
    converged, number of joined stages excluded because one run did not converge there)."""
    cols = ["stage", "phase", "target_sx", "target_sy", "target_sz"] + STRAINS + \
           ["sx", "sy", "sz", "stress_ratio", "converged"]
    a = run.stages[[c for c in cols if c in run.stages.columns]]
    b = ref.stages[[c for c in cols if c in ref.stages.columns]]
    m = b.merge(a, on="stage", suffixes=("_ref", "_run"), how="inner").sort_values("stage").reset_index(drop=True)
    if not len(m):
        raise BadInput(f"no stage in common with reference {ref.path}", file=run.path, key="stages.csv stage", value=None)
    tol = TARGET_RTOL * max(p0, 1e-300)
    for t in ("target_sx", "target_sy", "target_sz"):
        d = (m[t + "_run"] - m[t + "_ref"]).abs().to_numpy()
        if (d > tol).any():
            i = int(np.flatnonzero(d > tol)[0])
            raise BadInput(f"stage {int(m['stage'][i])}: target {m[t + '_run'][i]!r} differs from the reference's "
                           f"{m[t + '_ref'][i]!r} ({ref.path}) by more than {TARGET_RTOL:g}·p0: not the same load path",
                           file=run.path, key=f"stages.csv {t}", value=float(m[t + "_run"][i]))
    if "phase_run" in m and (m["phase_run"] != m["phase_ref"]).any():
        i = int(np.flatnonzero((m["phase_run"] != m["phase_ref"]).to_numpy())[0])
        raise BadInput(f"stage {int(m['stage'][i])}: phase {m['phase_run'][i]!r} vs reference {m['phase_ref'][i]!r}",
                       file=run.path, key="stages.csv phase", value=m["phase_run"][i])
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
            dict(part=part, metric=f"{q}_abs_max", value=mx, reference_value=np.nan,
                 detail=f"at stage {int(m['stage'].iloc[i])}"),
            dict(part=part, metric=f"{q}_rel_rms", value=rms / scale if scale > 0 else 0.0, reference_value=scale,
                 detail=f"abs_rms / max|ref {q}| over {where}"),
            dict(part=part, metric=f"{q}_rel_max", value=mx / scale if scale > 0 else 0.0, reference_value=scale,
                 detail=f"abs_max / max|ref {q}|, at stage {int(m['stage'].iloc[i])}"),
        ]
    return rows


def _stress_error(run: Run, p0: float) -> tuple[float, int]:
    s = _converged(run.stages)
    if not len(s):
        return 0.0, 0
    e = np.max(np.abs(s[["sx", "sy", "sz"]].to_numpy(float) - s[["target_sx", "target_sy", "target_sz"]].to_numpy(float)), axis=1) / p0
    i = int(np.argmax(e))
    return float(e[i]), int(s["stage"].iloc[i])


def _end(run: Run) -> tuple[int, float, str]:
    s = _converged(run.stages)
    if not len(s):
        return 0, 0.0, str(run.meta.get("end_reason", "?"))
    return int(s["stage"].iloc[-1]), float(s["stress_ratio"].iloc[-1]), str(run.meta.get("end_reason", "?"))


def _effort_rows(run: Run) -> list[dict]:
    s = run.stages.sort_values("stage")
    col = _effort_column(s)
    wall = float(run.meta.get("wall_s", s["wall_s"].iloc[-1] if len(s) and "wall_s" in s else 0.0))
    n = max(len(s), 1)
    rows = [dict(part="effort", metric="wall_s", value=wall, reference_value=np.nan, detail="meta.json wall_s"),
            dict(part="effort", metric="wall_s_per_stage", value=wall / n, reference_value=np.nan, detail=f"{len(s)} stages")]
    if col is not None:
        tot = float(s[col].sum())
        rows += [dict(part="effort", metric="effort_total", value=tot, reference_value=np.nan, detail=col),
                 dict(part="effort", metric="effort_per_stage", value=tot / n, reference_value=np.nan,
                      detail=f"{col} per stage (mean)")]
    return rows


def _onset_table(a: SlipData, b: SlipData, upto: int) -> pd.DataFrame:
    """Per pair: onset stage in the run and in the reference (within the common range)."""
    ra = {k: v for k, v in a.onset.items() if v <= upto}
    rb = {k: v for k, v in b.onset.items() if v <= upto}
    pairs = sorted(set(ra) | set(rb))
    return pd.DataFrame({
        "id1": [p[0] for p in pairs], "id2": [p[1] for p in pairs],
        "onset_run": [ra.get(p, -1) for p in pairs], "onset_ref": [rb.get(p, -1) for p in pairs],
    })


def _jaccard(a: SlipData, b: SlipData, stages) -> pd.Series:
    out = {}
    for s in stages:
        x, y = a.sliding.get(s, frozenset()), b.sliding.get(s, frozenset())
        u = len(x | y)
        out[s] = len(x & y) / u if u else np.nan   # both empty: no information (excluded from mean/min)
    return pd.Series(out, dtype=float)


def _slip_rows(run_sd: SlipData, ref_sd: SlipData, m: pd.DataFrame, run: Run, ref: Run, self_ref: bool):
    rows = []
    stages = m["stage"].astype(int).tolist()
    upto = stages[-1]
    ratio = dict(zip(_converged(run.stages)["stage"].astype(int), _converged(run.stages)["stress_ratio"].astype(float)))
    rratio = dict(zip(_converged(ref.stages)["stage"].astype(int), _converged(ref.stages)["stress_ratio"].astype(float)))
    f_run, f_ref = run_sd.first_slip(upto), ref_sd.first_slip(upto)
    g_run, g_ref = run_sd.groups(upto), ref_sd.groups(upto)
    fmt_groups = lambda g: ", ".join(f"{s}:{n}" for s, n in g) or "none"  # noqa: E731
    rows.append(dict(part="slip", metric="first_slip_stage", value=f_run if f_run is not None else np.nan,
                     reference_value=f_ref if f_ref is not None else np.nan,
                     detail="no slip within the matched stages" if f_run is None else ""))
    rows.append(dict(part="slip", metric="first_slip_ratio", value=ratio[f_run] if f_run is not None else np.nan,
                     reference_value=rratio[f_ref] if f_ref is not None else np.nan, detail="τoct/p at the first slip"))
    rows.append(dict(part="slip", metric="slip_groups", value=len(g_run), reference_value=len(g_ref),
                     detail=f"stage:size {fmt_groups(g_run)}"))
    c_run, c_ref = run_sd.consolidation_events(upto), ref_sd.consolidation_events(upto)
    rows.append(dict(part="slip", metric="consolidation_slip_events", value=c_run, reference_value=c_ref,
                     detail="slip events during isotropic consolidation (not counted as the first slip)"))
    if self_ref:
        return rows, None, None
    both = f_run is not None and f_ref is not None
    rows.append(dict(part="slip", metric="first_slip_stage_diff", value=(f_run - f_ref) if both else (0 if f_run == f_ref else np.nan),
                     reference_value=f_ref if f_ref is not None else np.nan,
                     detail="run − reference" if both or f_run == f_ref else "only one of the runs slips"))
    rows.append(dict(part="slip", metric="first_slip_ratio_rel_diff",
                     value=(ratio[f_run] - rratio[f_ref]) / rratio[f_ref] if both and rratio[f_ref] else (0.0 if f_run == f_ref else np.nan),
                     reference_value=rratio[f_ref] if f_ref is not None else np.nan, detail="(run − reference)/reference"))
    rows.append(dict(part="slip", metric="consolidation_slip_events_diff", value=c_run - c_ref, reference_value=c_ref,
                     detail="run − reference"))
    n = min(len(g_run), len(g_ref))
    rows.append(dict(part="slip", metric="slip_groups_count_diff", value=len(g_run) - len(g_ref), reference_value=len(g_ref),
                     detail=f"reference {fmt_groups(g_ref)}"))
    rows.append(dict(part="slip", metric="slip_group_stage_diff_max",
                     value=max((abs(g_run[i][0] - g_ref[i][0]) for i in range(n)), default=0),
                     reference_value=np.nan, detail=f"groups matched in sequence, first {n}"))
    rows.append(dict(part="slip", metric="slip_group_size_diff_max",
                     value=max((abs(g_run[i][1] - g_ref[i][1]) for i in range(n)), default=0),
                     reference_value=np.nan, detail=f"groups matched in sequence, first {n}"))
    ot = _onset_table(run_sd, ref_sd, upto)
    both_m = (ot["onset_run"] >= 0) & (ot["onset_ref"] >= 0)
    d = (ot.loc[both_m, "onset_run"] - ot.loc[both_m, "onset_ref"]).abs()
    ot["diff"] = np.where(both_m, ot["onset_run"] - ot["onset_ref"], 0)
    ot["matched"] = both_m.astype(int)
    n_union = len(ot)
    rows += [
        dict(part="slip", metric="onset_matched_fraction", value=float(both_m.sum()) / n_union if n_union else 1.0,
             reference_value=float((ot["onset_ref"] >= 0).sum()),
             detail=f"{int(both_m.sum())} of {n_union} pairs slide in both (reference_value: pairs sliding in the reference)"),
        dict(part="slip", metric="onset_diff_mean", value=float(d.mean()) if len(d) else 0.0, reference_value=np.nan,
             detail="mean |onset_run − onset_ref| over pairs sliding in both, stages"),
        dict(part="slip", metric="onset_diff_max", value=float(d.max()) if len(d) else 0.0, reference_value=np.nan,
             detail="max |onset_run − onset_ref|, stages"),
        dict(part="slip", metric="onset_within_1_fraction", value=float((d <= 1).mean()) if len(d) else 1.0,
             reference_value=np.nan,
             detail="fraction of pairs sliding in both whose onsets are at most one stage apart (robust to the few "
                    "contacts that approach the Coulomb limit tangentially, whose onset is ill-conditioned)"),
        dict(part="slip", metric="onset_only_reference", value=int(((ot["onset_ref"] >= 0) & (ot["onset_run"] < 0)).sum()),
             reference_value=np.nan, detail="pairs sliding in the reference only"),
        dict(part="slip", metric="onset_only_run", value=int(((ot["onset_run"] >= 0) & (ot["onset_ref"] < 0)).sum()),
             reference_value=np.nan, detail="pairs sliding in the run only"),
    ]
    jac = _jaccard(run_sd, ref_sd, stages)
    jv = jac.dropna()
    rows += [
        dict(part="slip", metric="jaccard_mean", value=float(jv.mean()) if len(jv) else 1.0, reference_value=np.nan,
             detail=f"over {len(jv)} matched stages where either run has a sliding contact"),
        dict(part="slip", metric="jaccard_min", value=float(jv.min()) if len(jv) else 1.0, reference_value=np.nan,
             detail=f"at stage {int(jv.idxmin())}" if len(jv) else "no sliding contact in either run"),
    ]
    return rows, ot, jac


def _apply_tolerances(df: pd.DataFrame, tolerances: dict, ref_engine: str) -> list[str]:
    failures = []
    tol, bound, passed, keys = [], [], [], []
    for _, r in df.iterrows():
        e, key = find_tolerance(tolerances, r["engine"], ref_engine, r["part"], r["metric"])
        if e is None:
            tol.append(np.nan); bound.append(""); passed.append(""); keys.append("")  # noqa: E702
            continue
        v = r["value"]
        ok = True
        txt = []
        if "max" in e:
            ok &= bool(np.isfinite(v) and abs(v) <= e["max"])
            txt.append(f"|value| <= {e['max']:g}")
        if "min" in e:
            ok &= bool(np.isfinite(v) and v >= e["min"])
            txt.append(f"value >= {e['min']:g}")
        tol.append(float(e["max"] if "max" in e else e["min"]))
        bound.append(" and ".join(txt))
        passed.append("PASS" if ok else "FAIL")
        keys.append(key)
        if not ok:
            failures.append(f"{r['run']} [{r['engine']}]: {r['part']} {r['metric']} = {v:.6g} violates "
                            f"{' and '.join(txt)} ({key})")
    df["tolerance"], df["bound"], df["passed"], df["tolerance_key"] = tol, bound, passed, keys
    return failures


def compare_runs(runs: list[Run], reference: Run | None = None, tolerances: dict | None = None) -> Comparison:
    """Compare ``runs`` stage by stage against ``reference`` (SPEC §5).

    ``reference``: default the first GEM run, else the first run; if it is not one of
    ``runs`` (by identity or directory) it is put first. ``tolerances``: a dict as returned
    by :func:`load_tolerances`; ``None`` loads the committed file if present; ``{}``
    checks nothing. Raises :class:`BadInput` for runs that cannot be compared.
    """
    runs = list(runs)
    if not runs:
        raise BadInput("no runs to compare")
    if reference is None:
        ref_i = next((i for i, r in enumerate(runs) if r.engine == "gem"), 0)
    else:
        ref_i = next((i for i, r in enumerate(runs) if r is reference), None)
        if ref_i is None:
            ref_i = next((i for i, r in enumerate(runs)
                          if Path(r.path).resolve() == Path(reference.path).resolve()), None)
        if ref_i is None:
            runs.insert(0, reference)
            ref_i = 0
    if tolerances is None:
        tolerances = load_tolerances() if default_tolerances_path().is_file() else {}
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
        warnings.append(f"reference {labels[ref_i]}: {n_cons} slip event(s) during isotropic consolidation (first at "
                        f"stage {first_any}); the pre-slip part and the first slip refer to the shear phase "
                        f"(first shear slip: stage {pre_end})")
    rows, matched, onsets, model_diffs = [], {}, {}, {}
    for i, (lab, r) in enumerate(zip(labels, runs)):
        self_ref = i == ref_i
        base = dict(run=lab, engine=r.engine)
        if not self_ref:
            m, n_unconv = match_stages(r, ref, p0)
            if n_unconv:
                warnings.append(f"{lab}: {n_unconv} joined stage(s) not converged in one of the runs, excluded")
            diffs = model_differences(r.meta, ref.meta)
            if diffs:
                model_diffs[lab] = diffs
                warnings.append(f"{lab}: model differs from the reference: {'; '.join(diffs)}")
            if not len(m):
                raise BadInput(f"no stage converged in both this run and the reference {ref.path}", file=r.path)
            for q in STRAINS:
                m["abs_" + q] = m[q + "_run"] - m[q + "_ref"]
            pre = m[m["stage"] < pre_end] if pre_end is not None else m
            for part, mm in (("pre_slip", pre), ("whole", m)):
                if not len(mm):
                    warnings.append(f"{lab}: no matched stage in part {part}")
                rows += [dict(base, **x) for x in _strain_rows(mm, part)]
            for q in STRAINS:
                scale = max(float(np.max(np.abs(m[q + "_ref"]))),
                            SCALE_FLOOR * float(np.max(np.abs(m[["ex_ref", "ey_ref", "ez_ref"]].to_numpy()))))
                m["rel_" + q] = m["abs_" + q] / scale if scale > 0 else 0.0
        else:
            m = _converged(ref.stages)
        err, at = _stress_error(r, p0)
        rows.append(dict(base, part="whole", metric="stress_err_max", value=err,
                         reference_value=_stress_error(ref, p0)[0],
                         detail=f"max_i |σi − target_i| / p0 over converged stages, at stage {at}"))
        slip_m = m if not self_ref else pd.DataFrame({"stage": ref_sd.stages})
        if len(slip_m):
            srows, ot, jac = _slip_rows(slips[lab], ref_sd, slip_m, r, ref, self_ref)
            rows += [dict(base, **x) for x in srows]
            if ot is not None:
                onsets[lab] = ot
                m["jaccard"] = m["stage"].map(jac)
        last, ratio, reason = _end(r)
        rlast, rratio, rreason = _end(ref)
        rows.append(dict(base, part="end", metric="last_converged_stage", value=last, reference_value=rlast,
                         detail=f"end_reason {reason}: {r.meta.get('end_detail', '')}".strip()))
        rows.append(dict(base, part="end", metric="end_stress_ratio", value=ratio, reference_value=rratio,
                         detail="τoct/p at the last converged stage"))
        limits = [((x.meta.get("scene") or {}).get("loading") or {}).get("max_stages") for x in (r, ref)]
        if not self_ref and limits[0] != limits[1]:
            warnings.append(f"{lab}: loading.max_stages {limits[0]} vs reference {limits[1]}: end-of-path "
                            "differences not computed (the paths are truncated differently)")
        elif not self_ref:
            rows.append(dict(base, part="end", metric="last_converged_stage_diff", value=last - rlast,
                             reference_value=rlast, detail="run − reference"))
            rows.append(dict(base, part="end", metric="end_stress_ratio_rel_diff",
                             value=(ratio - rratio) / rratio if rratio else ratio - rratio, reference_value=rratio,
                             detail="(run − reference)/reference"))
            rows.append(dict(base, part="end", metric="end_reason_same", value=float(reason == rreason),
                             reference_value=np.nan, detail=f"{reason} vs reference {rreason}"))
        rows += [dict(base, **x) for x in _effort_rows(r)]
        matched[lab] = m
    df = pd.DataFrame(rows)
    for c in METRIC_COLUMNS:
        if c not in df.columns:
            df[c] = np.nan
    failures = _apply_tolerances(df, tolerances, ref.engine)
    df = df[METRIC_COLUMNS]
    sd_check = _slip_column_check(runs, labels, slips)
    warnings += sd_check
    return Comparison(runs=runs, labels=labels, reference_index=ref_i, metrics=df, failures=failures,
                      matched=matched, onsets=onsets, slips=slips, pre_slip_end=pre_end, warnings=warnings,
                      model_diffs=model_diffs, tolerances=tolerances)


def _slip_column_check(runs, labels, slips) -> list[str]:
    """stages.csv n_slip_onsets should count the events derived from contacts.csv.gz."""
    out = []
    for lab, r in zip(labels, runs):
        s = _converged(r.stages)
        if "n_slip_onsets" not in s:
            continue
        ev = s["stage"].astype(int).map(lambda k: len(slips[lab].events.get(k, ())))
        bad = s.loc[ev.to_numpy() != s["n_slip_onsets"].to_numpy(), "stage"]
        if len(bad):
            out.append(f"{lab}: stages.csv n_slip_onsets disagrees with contacts.csv.gz at {len(bad)} stage(s), "
                       f"first {int(bad.iloc[0])}")
    return out


# --------------------------------------------------------------------------- output

def summary_table(c: Comparison) -> pd.DataFrame:
    """One row per run: the headline figures of the report."""
    m = c.metrics
    out = []
    for lab, r in zip(c.labels, c.runs):
        mm = m[m["run"] == lab]
        get = lambda metric, part=None: (mm[(mm["metric"] == metric) & ((mm["part"] == part) if part else True)]["value"]  # noqa: E731
                                         .pipe(lambda s: s.iloc[0] if len(s) else np.nan))
        rel = lambda part: max((get(f"{q}_rel_max", part) for q in STRAINS), default=np.nan)  # noqa: E731
        verdict = mm["passed"].replace("", np.nan).dropna()
        out.append({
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
            "verdict": ("FAIL" if (verdict == "FAIL").any() else "PASS") if len(verdict) else "—",
        })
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
    """Write ``metrics.csv``, ``report.md`` and the PNG figures into ``out_dir``; returns report.md."""
    from gem import report

    c = comparison
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c.metrics.to_csv(out / "metrics.csv", index=False, float_format="%.17g")
    figs = report.write_figures(c, out)
    ref = c.reference
    scene = ref.meta.get("scene") or {}
    load = scene.get("loading") or {}
    L = [f"# Comparison: {c.scene_name}", ""]
    L.append(f"**{'PASS' if c.passed else 'FAIL'}** — {len(c.failures)} tolerance(s) exceeded; reference "
             f"`{c.reference_label}` ({ref.engine} {ref.meta.get('engine_version', '')}); tolerances from "
             f"`{c.tolerances.get('_source', 'the caller (dict)') if c.tolerances else 'none (nothing checked)'}`.")
    L.append("")
    L.append(f"Scene `{c.scene_name}`: path `{load.get('path')}`"
             + (f", μσ = {load.get('mu_sigma')}" if load.get("path") == "constant_p" else "")
             + f", p0 = {load.get('p0')}, Δσz = {load.get('increment')} per shear stage. Stress compression positive; "
             "γoct is the paper's eq. (14), half the conventional octahedral shear strain.")
    if c.scene_name == "fcc14":
        L.append("fcc14 is our interpretation of the paper's test 1 (an isolated FCC unit cell: 8 corner spheres as boundary, "
                 "6 face centres internal; d = 2×10⁻² cm read from the printed 2×10² cm) — see SPEC §3.1.")
    L.append("")
    L += ["## Verdict", ""]
    if c.failures:
        L += [f"- FAIL {f}" for f in c.failures]
    else:
        n_checked = int((c.metrics["tolerance_key"] != "").sum())
        L.append(f"- PASS: all {n_checked} metrics with a tolerance are within it." if n_checked else
                 "- no tolerance applies to these runs: nothing checked")
    if c.warnings:
        L += ["", "Warnings:", ""] + [f"- {w}" for w in c.warnings]
    L += ["", "## Runs", ""]
    runs_tab = pd.DataFrame([{
        "run": lab, "engine": r.engine, "version": r.meta.get("engine_version", ""),
        "stages": len(r.stages), "matched with reference": len(c.matched.get(lab, [])) if lab != c.reference_label else "—",
        "end reason": r.meta.get("end_reason", "?"), "directory": str(r.path)} for lab, r in zip(c.labels, c.runs)])
    L.append(md_table(runs_tab))
    L += ["", "## Summary", "", md_table(summary_table(c)), ""]
    L.append(f"Pre-slip part: matched stages before the reference's first slip onset in the shear phase "
             f"({'stage ' + str(c.pre_slip_end) if c.pre_slip_end is not None else 'the reference never slips: whole path'}; "
             "slips during consolidation are counted apart as consolidation_slip_events). "
             "Relative strain differences are absolute differences divided by the reference's max |value| of that "
             f"quantity over the same stages (floored at {SCALE_FLOOR:g} × its largest strain component); that divisor "
             "is the `reference_value` column of metrics.csv.")
    L += ["", "## Figures", ""]
    for name, title in figs:
        L += [f"### {title}", "", f"![{title}]({name})", ""]
    L += ["## Metrics", ""]
    for part in PARTS:
        mm = c.metrics[c.metrics["part"] == part]
        if not len(mm):
            continue
        L += [f"### {part}", ""]
        tab = mm[["metric", "run", "value", "reference_value", "tolerance", "passed", "detail"]].copy()
        tab["tolerance"] = [f"{b}" if b else "" for b in mm["bound"]]
        L += [md_table(tab), ""]
    used = sorted({k for k in c.metrics["tolerance_key"] if k})
    if used:
        L += ["## Tolerances used", ""]
        for k in used:
            kind, part, name = k.split(".", 2)
            e = c.tolerances[kind][part][name]
            b = " and ".join(f"{bb} {e[bb]:g}" for bb in ("max", "min") if bb in e)
            prov = " *(provisional)*" if e.get("provisional") or (c.tolerances[kind].get("provisional")) else ""
            L.append(f"- `{k}` {b}{prov}: {e['justification']}")
        L.append("")
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path


def main(args) -> int:
    """``gemwb compare RUNS... [-o DIR] [--reference RUN] [--tolerances FILE]``."""
    runs = [read_run(p) for p in args.runs]
    reference = None
    if getattr(args, "reference", None):
        rp = Path(args.reference).resolve()
        reference = next((r for r in runs if Path(r.path).resolve() == rp), None) or read_run(args.reference)
    tol = load_tolerances(args.tolerances) if getattr(args, "tolerances", None) else None
    c = compare_runs(runs, reference=reference, tolerances=tol)
    print(f"compare {c.scene_name}: reference {c.reference_label} [{c.reference.engine}], "
          f"{len(c.runs) - 1} run(s), pre-slip stages < {c.pre_slip_end}")
    s = summary_table(c)
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        cols = ["run", "engine", "pre-slip max rel. strain diff", "whole-path max rel. strain diff",
                "first slip stage", "last converged stage", "end reason", "wall s", "verdict"]
        print(s[cols].to_string(index=False, na_rep="—", float_format=lambda v: f"{v:.4g}"))
    for w in c.warnings:
        print(f"warning: {w}")
    if getattr(args, "output", None):
        print(f"report: {write_report(c, args.output)}")
    if c.failures:
        print(f"FAIL: {len(c.failures)} tolerance(s) exceeded")
        for f in c.failures:
            print(f"  {f}")
        return 1
    n_checked = int((c.metrics["tolerance_key"] != "").sum())
    print(f"PASS: {n_checked} metric(s) within tolerance" if n_checked else "no tolerance applies: nothing checked")
    return 0
