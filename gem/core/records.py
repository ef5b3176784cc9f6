"""Turn one engine's equilibrium state into run-directory rows (stages.csv,
contacts.parquet: docs/formats.md §3).

Every engine (GEM in memory, YADE and LIGGGHTS from their raw outputs) hands over the
same thing per recorded stage — contact forces, normals, branch vectors, overlaps, the
boundary strain and the volume — and this module derives stress, invariants and slip
flags with :mod:`gem.core.measures`. That is the "one implementation" of docs/model.md §6–§9.
"""

from __future__ import annotations

import numpy as np

from gem.core import measures

CONTACT_COLUMNS = [
    "stage",
    "id1",
    "id2",
    "fn",
    "ft",
    "overlap",
    "sliding",
    "nx",
    "ny",
    "nz",
    "fx",
    "fy",
    "fz",
    "lx",
    "ly",
    "lz",
]

STAGE_COLUMNS = [
    "stage",
    "phase",
    "target_sx",
    "target_sy",
    "target_sz",
    "sx",
    "sy",
    "sz",
    "sxy",
    "syz",
    "szx",
    "ex",
    "ey",
    "ez",
    "p",
    "tau_oct",
    "stress_ratio",
    "gamma_oct",
    "eps_v",
    "mu_sigma",
    "n_contacts",
    "n_sliding",
    "n_slip_onsets",
    "converged",
    "effort",
    "residual",
    "wall_s",
    "volume",
    "stress_asymmetry",
]


# --- which stages record their contacts (scene key output.contacts) ----------------------
#
# 10^4 spheres x 600 stages is ~2e7 contact rows: a run directory cannot hold every stage
# of every large run. The rule is a string; one function decides per stage, and the run
# writer (gem.core.rundir.write_run) applies it to every engine's table. Stage rows
# (stages.csv) are always computed from the full contact state of every stage.

CONTACT_RULES = ("auto", "all", "slip", "none", "every:K")
AUTO_ALL_BELOW = 1000  # "auto": every stage below this many spheres, slip stages above


def contact_rule_error(rule) -> str | None:
    """Why ``rule`` is not a valid ``output.contacts`` value (None if it is)."""
    if rule in ("auto", "all", "slip", "none"):
        return None
    if isinstance(rule, str) and rule.startswith("every:"):
        k = rule[len("every:") :]
        if k.isdigit() and int(k) >= 1:
            return None
    return "must be one of auto, all, slip, none, every:K (K an integer >= 1)"


def resolve_contact_rule(rule: str, n_spheres: int) -> str:
    """The concrete rule "auto" stands for: "all" below AUTO_ALL_BELOW spheres, else "slip"."""
    if rule == "auto":
        return "all" if n_spheres < AUTO_ALL_BELOW else "slip"
    return rule


def records_contacts(rule: str, stage: int, n_slip_onsets: int, n_spheres: int) -> bool:
    """Does a stage record its contacts under ``rule`` (scene key ``output.contacts``)?

    - ``all``: every stage; ``none``: no stage;
    - ``every:K``: stages whose number is a multiple of K (stage numbers count from 1
      over the whole path, consolidation included);
    - ``slip``: stages with at least one slip event (a contact sliding now that was
      sticking at the previous stage) -- every contact's onset stage is then recorded,
      so onsets read from the file are exact; sliding sets exist only at those stages;
    - ``auto``: ``all`` below AUTO_ALL_BELOW spheres, ``slip`` otherwise.
    """
    rule = resolve_contact_rule(rule, n_spheres)
    if rule == "all":
        return True
    if rule == "none":
        return False
    if rule == "slip":
        return n_slip_onsets > 0
    if rule.startswith("every:"):
        return stage % int(rule[len("every:") :]) == 0
    raise ValueError(f"unknown contact recording rule {rule!r}")


def recorded_stage_mask(rule: str, stages, n_spheres: int) -> np.ndarray:
    """``records_contacts`` for every row of a stages table (a DataFrame or a mapping of
    column names to arrays; columns stage, n_slip_onsets)."""
    st = np.asarray(stages["stage"], dtype=int)
    ons = (
        np.asarray(stages["n_slip_onsets"], dtype=int)
        if "n_slip_onsets" in stages
        else np.zeros(len(st), int)
    )
    return np.array(
        [records_contacts(rule, int(s), int(o), n_spheres) for s, o in zip(st, ons)], bool
    )


def contact_columns(
    stage,
    id1,
    id2,
    force,
    normal,
    branch,
    overlap,
    friction_deg: float,
    eps: float = measures.SLIP_EPS,
) -> dict:
    """Contacts of one stage, or of a whole path at once (``stage`` one number, or one per
    contact), as a dict of arrays; ``force`` is the force exerted by id1 on id2, ``normal``
    id1→id2."""
    f = np.asarray(force, float).reshape(-1, 3)
    n = np.asarray(normal, float).reshape(-1, 3)
    l = np.asarray(branch, float).reshape(-1, 3)
    fn = np.einsum("ci,ci->c", f, n)
    ft = np.linalg.norm(f - fn[:, None] * n, axis=1)
    return dict(
        {
            "stage": np.full(len(f), stage, dtype=int),
            "id1": np.asarray(id1, int),
            "id2": np.asarray(id2, int),
            "fn": fn,
            "ft": ft,
            "overlap": np.asarray(overlap, float),
            "sliding": measures.is_sliding(fn, ft, friction_deg, eps).astype(int),
            "nx": n[:, 0],
            "ny": n[:, 1],
            "nz": n[:, 2],
            "fx": f[:, 0],
            "fy": f[:, 1],
            "fz": f[:, 2],
            "lx": l[:, 0],
            "ly": l[:, 1],
            "lz": l[:, 2],
        }
    )


def path_records(
    stage,
    lengths,
    id1,
    id2,
    force,
    normal,
    branch,
    overlap,
    volumes,
    friction_deg: float,
    eps: float = measures.SLIP_EPS,
) -> tuple[dict, dict]:
    """The recorded stages of a path at once, from their contacts in stage order (``stage``
    and ``volumes`` one per stage, ``lengths`` its number of contact rows): the contacts
    table (:func:`contact_columns`, one call) and, per stage, what its stages.csv row takes
    from its contacts — the Love–Weber stress (measures.love_weber_stress of its rows), the
    loaded (fn > 0) and sliding contacts and those sliding now that did not at the stage
    before (the first stage: against none). Per stage the arithmetic is that of the
    stage's own rows, in their order, so every number is the one a stage-by-stage record
    gives (GEM and the DEM engines alike). Returns (table, {name: one value per stage})."""
    lengths = np.asarray(lengths, int)
    force = np.asarray(force, float).reshape(-1, 3)
    branch = np.asarray(branch, float).reshape(-1, 3)
    table = contact_columns(
        np.repeat(np.asarray(stage, int), lengths),
        id1,
        id2,
        force,
        normal,
        branch,
        overlap,
        friction_deg,
        eps,
    )
    ends = np.cumsum(lengths)
    n_stages = len(lengths)
    row_stage = np.repeat(np.arange(n_stages), lengths)  # each row's place in the path
    per_stage = {
        "sigma": [
            measures.love_weber_stress(force[a:b], branch[a:b], volume)
            for a, b, volume in zip(ends - lengths, ends, volumes)
        ],
        "n_contacts": np.bincount(row_stage[table["fn"] > 0], minlength=n_stages).tolist(),
    }
    per_stage["n_sliding"], per_stage["n_slip_onsets"] = slip_counts(table, row_stage, n_stages)
    return table, per_stage


def slip_counts(table, row_stage, n_stages: int) -> tuple[list, list]:
    """Per stage of a path's contacts table (``row_stage``: each row's stage, 0 … n_stages
    − 1, in order): the sliding contacts, and those of them that did not slide at the stage
    before (the first stage: against none). A contact is its (id1, id2); all stages at once,
    by looking each sliding row's key up among the stage before's."""
    sliding = np.asarray(table["sliding"]) == 1
    id1, id2 = np.asarray(table["id1"])[sliding], np.asarray(table["id2"])[sliding]
    stage = row_stage[sliding]
    n_ids = int(max(id1.max(initial=0), id2.max(initial=0))) + 1
    per_stage = n_ids * n_ids
    # (stage, contact) as one integer, each once (sorted)
    known = np.unique(stage * per_stage + id1 * n_ids + id2)
    before = known - per_stage  # the same contact a stage earlier
    at = np.minimum(np.searchsorted(known, before), max(len(known) - 1, 0))
    slid_before = known[at] == before if len(known) else np.zeros(0, bool)
    stage = known // per_stage
    counts = np.bincount(stage, minlength=n_stages)
    onsets = np.bincount(stage[~slid_before], minlength=n_stages)
    return counts.tolist(), onsets.tolist()


def stage_columns(
    *,
    stage,
    phase,
    targets,
    sigma,
    strain,
    volume,
    n_contacts,
    n_sliding,
    n_slip_onsets,
    converged,
    effort_name: str,
    effort,
    residual,
    wall_s,
) -> dict:
    """The stages.csv columns (:data:`STAGE_COLUMNS`, in order) of k stages at once, from
    their stress tensors ``sigma`` (k, 3, 3), strains (k, 3), targets (k, 3) and per-stage
    counts: the invariants are evaluated once over the whole path (an engine that records
    hundreds of stages spent more on them, stage by stage, than on ten-sphere solves)."""
    sigma = np.asarray(sigma, float).reshape(-1, 3, 3)
    targets = np.asarray(targets, float).reshape(-1, 3)
    strain = np.asarray(strain, float).reshape(-1, 3)
    sym = measures.symmetric_part(sigma)
    sx, sy, sz = sym[:, 0, 0], sym[:, 1, 1], sym[:, 2, 2]
    sxy, syz, szx = sym[:, 0, 1], sym[:, 1, 2], sym[:, 2, 0]
    ex, ey, ez = strain[:, 0], strain[:, 1], strain[:, 2]
    p = measures.mean_stress(sx, sy, sz)
    loaded = p > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = measures.stress_ratio(sx, sy, sz, sxy, syz, szx)
    k = len(sigma)
    ints = lambda v: np.broadcast_to(np.asarray(v, int), (k,)).copy()  # noqa: E731
    floats = lambda v: np.broadcast_to(np.asarray(v, float), (k,)).copy()  # noqa: E731
    return {
        "stage": ints(stage),
        "phase": np.broadcast_to(np.asarray(phase, object), (k,)).copy(),
        "target_sx": targets[:, 0].copy(),
        "target_sy": targets[:, 1].copy(),
        "target_sz": targets[:, 2].copy(),
        "sx": sx.copy(),
        "sy": sy.copy(),
        "sz": sz.copy(),
        "sxy": sxy.copy(),
        "syz": syz.copy(),
        "szx": szx.copy(),
        "ex": ex.copy(),
        "ey": ey.copy(),
        "ez": ez.copy(),
        "p": p,
        "tau_oct": measures.tau_oct(sx, sy, sz, sxy, syz, szx),
        "stress_ratio": np.where(loaded, ratio, 0.0),
        "gamma_oct": measures.gamma_oct(ex, ey, ez),
        "eps_v": measures.eps_v(ex, ey, ez),
        "mu_sigma": measures.mu_sigma(sx, sy, sz),
        "n_contacts": ints(n_contacts),
        "n_sliding": ints(n_sliding),
        "n_slip_onsets": ints(n_slip_onsets),
        "converged": ints(np.asarray(converged, bool)),
        effort_name: ints(effort),
        "residual": floats(residual),
        "wall_s": floats(wall_s),
        "volume": floats(volume),
        "stress_asymmetry": np.array([measures.stress_asymmetry(s) for s in sigma]),
    }
