"""Turn one engine's equilibrium state into the SPEC §4 rows (stages.csv, contacts.csv.gz).

Every engine (GEM in memory, YADE and LIGGGHTS from their raw outputs) hands over the
same thing per recorded stage — contact forces, normals, branch vectors, overlaps, the
boundary strain and the volume — and this module derives stress, invariants and slip
flags with :mod:`gem.measures`. That is the "one implementation" of SPEC §2.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from gem import measures

CONTACT_COLUMNS = ["stage", "id1", "id2", "fn", "ft", "overlap", "sliding", "nx", "ny", "nz",
                   "fx", "fy", "fz", "lx", "ly", "lz"]

STAGE_COLUMNS = ["stage", "phase", "target_sx", "target_sy", "target_sz",
                 "sx", "sy", "sz", "sxy", "syz", "szx", "ex", "ey", "ez",
                 "p", "tau_oct", "stress_ratio", "gamma_oct", "eps_v", "mu_sigma",
                 "n_contacts", "n_sliding", "n_slip_onsets", "converged", "effort",
                 "residual", "wall_s", "volume", "stress_asymmetry"]


def contact_table(stage: int, id1, id2, force, normal, branch, overlap, friction_deg: float,
                  eps: float = measures.SLIP_EPS) -> pd.DataFrame:
    """Contacts of one stage; ``force`` is the force exerted by id1 on id2, ``normal`` id1→id2."""
    f = np.asarray(force, float).reshape(-1, 3)
    n = np.asarray(normal, float).reshape(-1, 3)
    l = np.asarray(branch, float).reshape(-1, 3)
    fn = np.einsum("ci,ci->c", f, n)
    ft = np.linalg.norm(f - fn[:, None] * n, axis=1)
    return pd.DataFrame({
        "stage": np.full(len(f), stage, dtype=int),
        "id1": np.asarray(id1, int), "id2": np.asarray(id2, int),
        "fn": fn, "ft": ft, "overlap": np.asarray(overlap, float),
        "sliding": measures.is_sliding(fn, ft, friction_deg, eps).astype(int),
        "nx": n[:, 0], "ny": n[:, 1], "nz": n[:, 2],
        "fx": f[:, 0], "fy": f[:, 1], "fz": f[:, 2],
        "lx": l[:, 0], "ly": l[:, 1], "lz": l[:, 2],
    })


def sliding_keys(contacts: pd.DataFrame) -> set:
    s = contacts[contacts["sliding"] == 1]
    return set(zip(s["id1"].tolist(), s["id2"].tolist()))


def stage_row(*, stage: int, phase: str, targets, contacts: pd.DataFrame, strain, volume: float,
              previous_sliding: set, converged: bool, effort_name: str, effort: int,
              residual: float, wall_s: float) -> dict:
    """One stages.csv row from a stage's contact table (stress recomputed from contacts).

    ``effort_name`` is ``iterations`` (GEM) or ``steps`` (DEM): the column "effort" of
    :data:`STAGE_COLUMNS` takes that name in the file.
    """
    sigma = measures.love_weber_stress(contacts[["fx", "fy", "fz"]].to_numpy(),
                                       contacts[["lx", "ly", "lz"]].to_numpy(), volume)
    sym = measures.symmetric_part(sigma)
    sx, sy, sz = sym[0, 0], sym[1, 1], sym[2, 2]
    sxy, syz, szx = sym[0, 1], sym[1, 2], sym[2, 0]
    ex, ey, ez = (float(v) for v in strain)
    now = sliding_keys(contacts)
    p = float(measures.mean_stress(sx, sy, sz))
    return {
        "stage": stage, "phase": phase,
        "target_sx": float(targets[0]), "target_sy": float(targets[1]), "target_sz": float(targets[2]),
        "sx": sx, "sy": sy, "sz": sz, "sxy": sxy, "syz": syz, "szx": szx,
        "ex": ex, "ey": ey, "ez": ez,
        "p": p,
        "tau_oct": float(measures.tau_oct(sx, sy, sz, sxy, syz, szx)),
        "stress_ratio": float(measures.stress_ratio(sx, sy, sz, sxy, syz, szx)) if p > 0 else 0.0,
        "gamma_oct": float(measures.gamma_oct(ex, ey, ez)),
        "eps_v": float(measures.eps_v(ex, ey, ez)),
        "mu_sigma": float(measures.mu_sigma(sx, sy, sz)),
        "n_contacts": int((contacts["fn"] > 0).sum()),
        "n_sliding": len(now),
        "n_slip_onsets": len(now - previous_sliding),
        "converged": int(bool(converged)),
        effort_name: int(effort),
        "residual": float(residual), "wall_s": float(wall_s),
        "volume": float(volume),
        "stress_asymmetry": measures.stress_asymmetry(sigma),
    }, now
