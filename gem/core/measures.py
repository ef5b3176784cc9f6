"""Physical measures, one implementation each (docs/model.md §6, §7 eq. 10–14, §9).

Plain functions over arrays, compression positive. Every engine's stress, invariants and
slip flags come from here, so differences between engines are differences of method.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.spatial import ConvexHull

from gem.core.summation import pairwise_sum

SLIP_EPS = 1e-9


def mean_stress(sx, sy, sz):
    """Eq. (10): p = (σx + σy + σz)/3."""
    return (np.asarray(sx) + sy + sz) / 3.0


def tau_oct(sx, sy, sz, sxy=0.0, syz=0.0, szx=0.0):
    """Eq. (11): τoct = sqrt(((σx−p)² + (σy−p)² + (σz−p)² + 2(τxy² + τyz² + τzx²))/3)."""
    p = mean_stress(sx, sy, sz)
    s = (
        (sx - p) ** 2
        + (sy - p) ** 2
        + (sz - p) ** 2
        + 2.0 * (np.square(sxy) + np.square(syz) + np.square(szx))
    )
    return np.sqrt(s / 3.0)


def stress_ratio(sx, sy, sz, sxy=0.0, syz=0.0, szx=0.0):
    """τoct/p, the ordinate of the paper's Fig. 3."""
    return tau_oct(sx, sy, sz, sxy, syz, szx) / mean_stress(sx, sy, sz)


def mu_sigma(sx, sy, sz, rel_threshold: float = 1e-3):
    """Eq. (12): μσ = 2(σx − σy)/(σz − σy) − 1.

    Undefined (NaN, written as an empty cell) while |σz − σy| < rel_threshold·p: in an
    isotropic state the ratio is 0/0 and its value would be round-off noise.
    """
    sx, sy, sz = (np.asarray(v, float) for v in (sx, sy, sz))
    den = sz - sy
    ok = np.abs(den) >= rel_threshold * np.abs(mean_stress(sx, sy, sz))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok, 2.0 * (sx - sy) / np.where(ok, den, 1.0) - 1.0, np.nan)


def eps_v(ex, ey, ez):
    """Eq. (13): εv = εx + εy + εz."""
    return np.asarray(ex) + ey + ez


def gamma_oct(ex, ey, ez, gxy=0.0, gyz=0.0, gzx=0.0):
    """Eq. (14), the paper's definition: sqrt(((εi − εv/3)² summed + (γxy² + γyz² + γzx²)/2)/3).

    γij are engineering shear strains. This is HALF the usual octahedral shear strain
    (2/3)·sqrt(Σ(εi − εj)²): see :func:`gamma_oct_conventional`.
    """
    m = eps_v(ex, ey, ez) / 3.0
    s = (
        (ex - m) ** 2
        + (ey - m) ** 2
        + (ez - m) ** 2
        + (np.square(gxy) + np.square(gyz) + np.square(gzx)) / 2.0
    )
    return np.sqrt(s / 3.0)


def gamma_oct_conventional(ex, ey, ez):
    """The usual octahedral shear strain (2/3)·sqrt((εx−εy)² + (εy−εz)² + (εz−εx)²),
    twice the paper's γoct."""
    return (2.0 / 3.0) * np.sqrt((ex - ey) ** 2 + (ey - ez) ** 2 + (ez - ex) ** 2)


def love_weber_stress(forces, branches, volume: float) -> np.ndarray:
    """σij = (1/V) Σc f_i l_j, f the force by A on B, l = x_B − x_A (compression positive).

    Returns the full 3×3 tensor; report its symmetric part, its skew part is a diagnostic.
    """
    f = np.asarray(forces, float).reshape(-1, 3)
    l = np.asarray(branches, float).reshape(-1, 3)
    return np.einsum("ci,cj->ij", f, l) / volume


def symmetric_part(sigma):
    """The symmetric part of a tensor, or of each of a stack of them (..., 3, 3)."""
    return 0.5 * (sigma + np.swapaxes(sigma, -1, -2))


def stress_asymmetry(sigma) -> float:
    """|skew part| / |tensor| (Frobenius), 0 for a perfectly balanced assembly."""
    norm = np.linalg.norm(sigma)
    return float(np.linalg.norm(0.5 * (sigma - sigma.T)) / norm) if norm > 0 else 0.0


def hull_volume(points) -> float:
    """Volume of the convex hull of the boundary particles' current centres (docs/model.md §6)."""
    return float(ConvexHull(np.asarray(points, float)).volume)


def friction_coefficient(friction_deg: float) -> float:
    return math.tan(math.radians(friction_deg))


def is_sliding(fn, ft, friction_deg: float, eps: float = SLIP_EPS):
    """Slip test (docs/model.md §9): |ft| ≥ (1 − ε)·tan(φμ)·fn, for loaded contacts (fn > 0)."""
    fn = np.asarray(fn, float)
    ft = np.asarray(ft, float)
    return (fn > 0) & (ft >= (1.0 - eps) * friction_coefficient(friction_deg) * fn)


def spring_energy(fn, ft, kn: float, kt: float) -> float:
    """Elastic energy stored in linear springs: Σ fn²/(2kn) + ft²/(2kt)."""
    fn, ft = np.asarray(fn, float).ravel(), np.asarray(ft, float).ravel()
    return float(spring_energies(fn, ft, np.array([len(fn)]), float(kn), float(kt))[0])


@njit(cache=True)
def spring_energies(fn, ft, ends, kn, kt):
    """:func:`spring_energy` of each stage of a path at once: rows ends[k−1]:ends[k] of fn
    and ft (|ft| per contact) are stage k's; each sum rounds as np.sum does. Compiled, as
    one call: the stored energy was 600 numpy calls on random141's path."""
    out = np.empty(ends.shape[0])
    start = 0
    for k in range(ends.shape[0]):
        e = pairwise_sum(np.square(fn[start : ends[k]])) / (2.0 * kn)
        if kt > 0:
            e += pairwise_sum(np.square(ft[start : ends[k]])) / (2.0 * kt)
        out[k] = e
        start = ends[k]
    return out
