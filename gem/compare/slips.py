"""Slip events of a run, read from its contacts table.

A slip event is a contact (sphere-id pair, order-free) sliding at a stage and not at the
previous recorded stage; its onset is the first stage it slides; a slip group is a stage
with at least :data:`GROUP_MIN` events (docs/model.md §9). The *first slip* is the first event of
the shear phase: a random packing can have a few contacts slip while it is consolidated
from the stress-free touching state (the generated random141 has one at stage 1), and
counting those would leave no pre-slip part at all, so they are counted apart
(:meth:`SlipData.consolidation_events`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from gem.core.rundir import Run, recorded_stages

GROUP_MIN = 2  # contacts starting to slide at one stage that make a "slip group"


def converged_stages(stages: pd.DataFrame) -> pd.DataFrame:
    """The converged stages, sorted by stage number."""
    s = stages.sort_values("stage")
    if "converged" in s.columns:
        s = s[s["converged"].astype(int) == 1]
    return s.reset_index(drop=True)


@dataclass
class SlipData:
    stages: list[int]  # converged stages, in order
    sliding: dict  # stage -> frozenset of (id1, id2) pairs (id1 < id2)
    events: dict  # stage -> frozenset of pairs starting to slide there
    onset: dict  # pair -> first stage it slides
    phase: dict = field(default_factory=dict)  # stage -> "isotropic" | "shear"

    def first_slip(self, upto: int | None = None, shear_only: bool = True):
        """First stage with a slip event; by default the first in the shear phase (slips
        during isotropic consolidation are counted by :meth:`consolidation_events`)."""
        for st in self.stages:
            if upto is not None and st > upto:
                return None
            if self.events.get(st) and (
                not shear_only or self.phase.get(st, "shear") != "isotropic"
            ):
                return st
        return None

    def consolidation_events(self, upto: int | None = None) -> int:
        return sum(
            len(self.events[st])
            for st in self.stages
            if self.phase.get(st) == "isotropic" and (upto is None or st <= upto)
        )

    def groups(self, upto: int | None = None) -> list[tuple[int, int]]:
        return [
            (st, len(self.events[st]))
            for st in self.stages
            if (upto is None or st <= upto) and len(self.events.get(st, ())) >= GROUP_MIN
        ]


def slip_data(run: Run) -> SlipData:
    conv = converged_stages(run.stages)
    st = conv["stage"].astype(int).tolist()
    phase = dict(zip(st, conv["phase"].astype(str))) if "phase" in conv else {}
    c = run.contacts
    sliding = {s: frozenset() for s in st}
    if len(c):
        sl = c[c["sliding"].astype(int) == 1]
        a, b = sl["id1"].to_numpy(int), sl["id2"].to_numpy(int)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        for s, grp in pd.DataFrame(
            {"stage": sl["stage"].to_numpy(int), "lo": lo, "hi": hi}
        ).groupby("stage"):
            if s in sliding:
                sliding[s] = frozenset(zip(grp["lo"].tolist(), grp["hi"].tolist()))
    # a run that recorded contacts at some stages only (output.contacts): sliding sets and
    # events exist there only (events against the previous recorded stage); onsets stay
    # exact under the "slip" rule, which records every stage with an event
    recorded = recorded_stages(run)
    if recorded is not None:
        sliding = {s: v for s, v in sliding.items() if s in recorded}
    events, onset, prev = {}, {}, frozenset()
    for s in st:
        if s not in sliding:
            events[s] = frozenset()
            continue
        now = sliding[s]
        events[s] = now - prev
        for pair in now:
            onset.setdefault(pair, s)
        prev = now
    return SlipData(st, sliding, events, onset, phase)


def onset_table(a: SlipData, b: SlipData, upto: int) -> pd.DataFrame:
    """Per pair: onset stage in the run and in the reference (within the common range)."""
    ra = {k: v for k, v in a.onset.items() if v <= upto}
    rb = {k: v for k, v in b.onset.items() if v <= upto}
    pairs = sorted(set(ra) | set(rb))
    return pd.DataFrame(
        {
            "id1": [p[0] for p in pairs],
            "id2": [p[1] for p in pairs],
            "onset_run": [ra.get(p, -1) for p in pairs],
            "onset_ref": [rb.get(p, -1) for p in pairs],
        }
    )


def jaccard(a: SlipData, b: SlipData, stages) -> pd.Series:
    out = {}
    for s in stages:
        if s not in a.sliding or s not in b.sliding:  # not recorded (output.contacts)
            out[s] = np.nan
            continue
        x, y = a.sliding[s], b.sliding[s]
        u = len(x | y)
        out[s] = (
            len(x & y) / u if u else np.nan
        )  # both empty: no information (excluded from mean/min)
    return pd.Series(out, dtype=float)


def check_slip_column(runs, labels, slips) -> list[str]:
    """stages.csv n_slip_onsets should count the events derived from the contacts table."""
    out = []
    for lab, r in zip(labels, runs):
        s = converged_stages(r.stages)
        if "n_slip_onsets" not in s or recorded_stages(r) is not None:
            continue  # events from a subset of stages are not stage-to-stage events
        ev = s["stage"].astype(int).map(lambda k: len(slips[lab].events.get(k, ())))
        bad = s.loc[ev.to_numpy() != s["n_slip_onsets"].to_numpy(), "stage"]
        if len(bad):
            out.append(
                f"{lab}: stages.csv n_slip_onsets disagrees with the contacts table at {len(bad)} "
                "stage(s), "
                f"first {int(bad.iloc[0])}"
            )
    return out
