"""Load paths (SPEC §2): the stage targets every engine loads through, and the boundary rule.

One table of targets per scene, built here and nowhere else: GEM iterates over it, the
DEM exporters embed it literally in their scripts, so "stage k" means the same target
stress in every engine and runs can be compared stage by stage.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

TARGET_COLUMNS = ["stage", "phase", "target_sx", "target_sy", "target_sz"]


def constant_p_rates(mu_sigma: float) -> tuple[float, float, float]:
    """(dσx, dσy, dσz) per unit dσz that keep p constant and μσ fixed (SPEC §2)."""
    dz = 1.0
    dy = -dz * (3.0 + mu_sigma) / (3.0 - mu_sigma)
    dx = dy + (1.0 + mu_sigma) * (dz - dy) / 2.0
    return dx, dy, dz


def stage_targets(scene) -> pd.DataFrame:
    """All stage targets (compression positive), isotropic consolidation first.

    Consolidation: σ = k·iso_increment, the last stage exactly p0. Shear (``constant_p``,
    ``triaxial``): stage k of at most ``max_stages`` raises σz by k·increment; the table
    stops before any target stress would become ≤ 0 (a granular assembly carries no
    tension), which is a reached end of the path, not an error.
    """
    load = scene.data["loading"] if hasattr(scene, "data") else scene["loading"]
    p0, di = load["p0"], load["iso_increment"]
    n_iso = max(1, math.ceil(p0 / di - 1e-9))
    iso = np.minimum(np.arange(1, n_iso + 1) * di, p0)
    iso[-1] = p0
    rows = [("isotropic", s, s, s) for s in iso]
    if load["path"] != "isotropic":
        rates = constant_p_rates(load["mu_sigma"]) if load["path"] == "constant_p" else (0.0, 0.0, 1.0)
        for k in range(1, load["max_stages"] + 1):
            t = tuple(p0 + k * load["increment"] * r for r in rates)
            if min(t) <= 0.0:
                break
            rows.append(("shear",) + t)
    df = pd.DataFrame(rows, columns=TARGET_COLUMNS[1:])
    df.insert(0, "stage", np.arange(1, len(df) + 1))
    return df


def boundary_centre(packing) -> np.ndarray:
    """The reference centre c of the boundary strain: centroid of boundary reference positions."""
    return packing.pos[packing.boundary].mean(axis=0)
