"""Global stiffness relation ΔF = S ΔX (paper eq. 7–9), reduced to a stage's unknowns.

Unknowns z of a stress-controlled stage: the free DOFs (internal translations, their
scaled rotations when rotations carry stiffness, boundary rotations when the scene frees
them) and the three nominal boundary strains ε. Every sphere's 6 DOFs follow from z
linearly, ``q = T z``: free DOFs map one to one, a boundary translation depends on ε_k
through ``x_b = c + (I − E)(X_b − c)``, i.e. ``∂x_b,k/∂ε_k = −(X_b − c)_k``. So the
reduced generalised forces are ``Tᵀ F``: balance of the free DOFs, and for ε_k minus the
boundary "virial" ``Q_k = Σ_b F_b,k (X_b − c)_k`` — with σ_kk V = (1 − ε_k) Q_k, the
stress-control equation of the stage.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass
class DofMap:
    n: int                      # spheres
    free: np.ndarray            # global DOF indices (6*i + k) that are unknowns
    T: sp.csr_matrix            # (6n, n_free + 3)
    rotations: bool

    @property
    def n_free(self) -> int:
        return len(self.free)

    @property
    def size(self) -> int:
        return self.n_free + 3


def make_dofmap(boundary: np.ndarray, ref_pos: np.ndarray, centre: np.ndarray, *, rotations: bool,
                boundary_rotation_free: bool, frozen: np.ndarray | None = None) -> DofMap:
    n = len(boundary)
    frozen = np.zeros(n, bool) if frozen is None else frozen
    moving = ~boundary & ~frozen
    free = [6 * i + k for i in np.flatnonzero(moving) for k in range(3)]
    if rotations:
        free += [6 * i + k for i in np.flatnonzero(moving) for k in range(3, 6)]
        if boundary_rotation_free:
            free += [6 * i + k for i in np.flatnonzero(boundary) for k in range(3, 6)]
    free = np.array(sorted(free), dtype=int)
    rows = list(free)
    cols = list(range(len(free)))
    vals = [1.0] * len(free)
    nf = len(free)
    for i in np.flatnonzero(boundary):
        for k in range(3):
            rows.append(6 * i + k)
            cols.append(nf + k)
            vals.append(-(ref_pos[i, k] - centre[k]))
    T = sp.csr_matrix((vals, (rows, cols)), shape=(6 * n, nf + 3))
    return DofMap(n=n, free=free, T=T, rotations=rotations)


def _contact_B(normal: np.ndarray, rotations: bool) -> np.ndarray:
    """(m,3,12) map from [x_A, Θ_A, x_B, Θ_B] to the relative displacement Δd."""
    from gem.solver.kinematics import skew

    m = len(normal)
    B = np.zeros((m, 3, 12))
    eye = np.eye(3)[None]
    B[:, :, 0:3] = -eye
    B[:, :, 6:9] = eye
    if rotations:
        N = skew(normal)
        B[:, :, 3:6] = N
        B[:, :, 9:12] = N
    return B


def _dof_index(pairs: np.ndarray) -> np.ndarray:
    a, b = pairs[:, 0], pairs[:, 1]
    k = np.arange(6)
    return np.concatenate([6 * a[:, None] + k, 6 * b[:, None] + k], axis=1)  # (m,12)


def generalised_forces(pairs, state, n: int, rotations: bool) -> np.ndarray:
    """F (6n): Σ_c Bᵀ f, forces and moments/r on every sphere from its contacts."""
    B = _contact_B(state.normal, rotations)
    fc = np.einsum("mij,mi->mj", B, state.force)           # (m,12)
    F = np.zeros(6 * n)
    np.add.at(F, _dof_index(pairs).ravel(), fc.ravel())
    return F


def stiffness(pairs, state, n: int, rotations: bool) -> sp.csr_matrix:
    """K (6n×6n) with dF = −K dq: Σ_c Bᵀ D B minus the rotating-normal term Bᵀ (fn/ℓ) P B_t."""
    B = _contact_B(state.normal, rotations)
    BT = B.transpose(0, 2, 1)
    Kc = BT @ (state.D @ B)          # batched matmul: ~20x faster than a 3-operand einsum
    if np.any(state.geo):
        Bt = _contact_B(state.normal, False)
        P = np.eye(3)[None] - state.normal[:, :, None] * state.normal[:, None, :]
        Kc -= BT @ ((state.geo[:, None, None] * P) @ Bt)
    keep = state.active
    idx = _dof_index(pairs)[keep]
    rows = np.repeat(idx, 12, axis=1).ravel()
    cols = np.tile(idx, (1, 12)).ravel()
    return sp.csr_matrix((Kc[keep].ravel(), (rows, cols)), shape=(6 * n, 6 * n))
