"""Load paths (docs/model.md §8): the stage targets every engine loads through, and the
boundary rule.

One table of targets per scene, built here and nowhere else: GEM iterates over it, the
DEM exporters embed it literally in their scripts, so "stage k" means the same target
stress in every engine and runs can be compared stage by stage.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

TARGET_COLUMNS = [
    "stage",
    "phase",
    "target_sx",
    "target_sy",
    "target_sz",
    "control",
    "target_ez",
]


def constant_p_rates(mu_sigma: float) -> tuple[float, float, float]:
    """(dσx, dσy, dσz) per unit dσz that keep p constant and μσ fixed (docs/model.md §8)."""
    dz = 1.0
    dy = -dz * (3.0 + mu_sigma) / (3.0 - mu_sigma)
    dx = dy + (1.0 + mu_sigma) * (dz - dy) / 2.0
    return dx, dy, dz


def stage_targets(scene) -> pd.DataFrame:
    """:func:`target_columns` as a DataFrame."""
    import pandas as pd  # here, not at import: a GEM run needs none (decisions §20)

    columns = target_columns(scene)
    # text columns as lists, so pandas gives them its string dtype
    return pd.DataFrame(
        {k: v.tolist() if v.dtype == object else v for k, v in columns.items()},
        columns=TARGET_COLUMNS,
    )


def target_columns(scene) -> dict[str, np.ndarray]:
    """All stage targets (compression positive), isotropic consolidation first.

    Consolidation: σ = k·iso_increment, the last stage exactly p0. Shear (``constant_p``,
    ``triaxial``): stage k of at most ``max_stages`` raises σz by k·increment; the table
    stops before any target stress would become ≤ 0 (a granular assembly carries no
    tension), which is a reached end of the path, not an error.

    ``control``: "stress" for every stage of a stress-controlled path and for the
    consolidation; "mixed" for the shear stages when ``loading.control = "mixed"``
    (docs/model.md, mixed control): there εz is prescribed, ``target_ez`` = k·strain_increment
    is the change of εz since the end of the last stress-controlled stage (so the table does
    not depend on what consolidation produced), σx and σy are held at their targets, and
    ``target_sz`` repeats the last stress-controlled σz target (a placeholder: σz is an
    output). ``target_ez`` is 0.0 on stress-controlled stages (never NaN).

    As {column: array} in TARGET_COLUMNS' order: GEM's adapter reads them as they are
    (building the DataFrame took 0.6 ms, a thirtieth of a coarse fcc14 run).
    """
    load = scene.data["loading"] if hasattr(scene, "data") else scene["loading"]
    if load.get("control", "stress") == "mixed":
        return _mixed_targets(load)
    p0 = load["p0"]
    rows = _consolidation(load)
    if load["path"] != "isotropic":
        rates = (
            constant_p_rates(load["mu_sigma"]) if load["path"] == "constant_p" else (0.0, 0.0, 1.0)
        )
        for k in range(1, load["max_stages"] + 1):
            t = tuple(p0 + k * load["increment"] * r for r in rates)
            if min(t) <= 0.0:
                break
            rows.append(("shear",) + t)
    return _table(rows, ["stress"] * len(rows), np.zeros(len(rows)))


def _consolidation(load) -> list:
    p0, di = load["p0"], load["iso_increment"]
    n_iso = max(1, math.ceil(p0 / di - 1e-9))
    iso = np.minimum(np.arange(1, n_iso + 1) * di, p0)
    iso[-1] = p0
    return [("isotropic", s, s, s) for s in iso]


def _mixed_targets(load) -> dict[str, np.ndarray]:
    """Consolidation to p0, then k = 1 … max_stages stages of Δεz = k·strain_increment with
    σx = σy = p0 held (mixed control is a triaxial path: the scene check enforces it)."""
    rows = _consolidation(load)
    n_iso = len(rows)
    p0 = load["p0"]
    k = np.arange(1, load["max_stages"] + 1)
    rows += [("shear", p0, p0, p0)] * len(k)
    control = ["stress"] * n_iso + ["mixed"] * len(k)
    target_ez = np.concatenate([np.zeros(n_iso), k * load["strain_increment"]])
    return _table(rows, control, target_ez)


def _table(rows, control, target_ez) -> dict[str, np.ndarray]:
    """The targets as columns."""
    stress = np.array([r[1:] for r in rows], dtype=float).reshape(len(rows), 3)
    return {
        "stage": np.arange(1, len(rows) + 1),
        "phase": np.array([r[0] for r in rows], dtype=object),
        "target_sx": stress[:, 0],
        "target_sy": stress[:, 1],
        "target_sz": stress[:, 2],
        "control": np.array(list(control), dtype=object),
        "target_ez": np.asarray(target_ez, dtype=float),
    }


def boundary_centre(packing) -> np.ndarray:
    """The reference centre c of the boundary strain: centroid of boundary reference positions."""
    return packing.pos[packing.boundary].mean(axis=0)
