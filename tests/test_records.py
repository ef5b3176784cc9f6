"""What a stages.csv row takes from its stage's contacts, for a whole path at once
(records.path_records, the same for GEM and the DEM engines).

Exact problem: four recorded stages of a 4-sphere path, sliding contacts by hand:
- stage 10: (0, 1) and (1, 2) slide, (2, 3) sticks: 2 sliding, 2 onsets (against none);
- stage 20: (0, 1) slides again, (2, 3) starts, (1, 2) stops: 2 sliding, 1 onset;
- stage 30: only (2, 3), still sliding: 1 sliding, 0 onsets (the stage before is the one
  recorded before, 20, not stage 29);
- stage 40: (0, 1) slides (it did not at stage 30): 1 sliding, 1 onset; its row is there
  twice (an engine that lists a contact twice), and counts once.
Loaded contacts count rows with fn > 0; the stress is Σ f lᵀ / V of the stage's own rows.
"""

import numpy as np

from gem.core import measures
from gem.core.records import path_records

FRICTION_DEG = 30.0
MU = measures.friction_coefficient(FRICTION_DEG)


def _rows(spec):
    """(id1, id2, fn, sliding) per row → ids, forces along x (normal x), branches along x."""
    id1 = np.array([r[0] for r in spec], int)
    id2 = np.array([r[1] for r in spec], int)
    fn = np.array([r[2] for r in spec], float)
    ft = np.where([r[3] for r in spec], MU * fn, 0.5 * MU * fn)  # at the limit, or half
    force = np.column_stack([fn, ft, np.zeros(len(spec))]).reshape(-1, 3)
    normal = np.tile([1.0, 0.0, 0.0], (len(spec), 1))
    return id1, id2, force, normal


def test_counts_and_onsets_by_hand():
    stages = [10, 20, 30, 40]
    spec = [
        [(0, 1, 1.0, True), (1, 2, 2.0, True), (2, 3, 1.0, False)],
        [(0, 1, 1.0, True), (1, 2, 1.0, False), (2, 3, 3.0, True)],
        [(2, 3, 3.0, True)],
        [(0, 1, 1.0, True), (0, 1, 1.0, True), (1, 2, 0.0, False)],
    ]
    lengths = [len(s) for s in spec]
    id1, id2, force, normal = _rows([r for s in spec for r in s])
    branch = np.tile([2.0, 0.0, 0.0], (len(id1), 1))
    volumes = [10.0, 10.0, 10.0, 8.0]
    table, per_stage = path_records(
        stages, lengths, id1, id2, force, normal, branch, np.zeros(len(id1)), volumes, FRICTION_DEG
    )
    assert per_stage["n_sliding"] == [2, 2, 1, 1]
    assert per_stage["n_slip_onsets"] == [2, 1, 0, 1]
    assert per_stage["n_contacts"] == [3, 3, 1, 2]
    assert table["stage"].tolist() == [10] * 3 + [20] * 3 + [30] + [40] * 3
    # σxx = Σ fn·2 / V: (1 + 2 + 1)·2/10, (1 + 1 + 3)·2/10, 3·2/10, (1 + 1 + 0)·2/8
    assert [s[0, 0] for s in per_stage["sigma"]] == [0.8, 1.0, 0.6, 0.5]
