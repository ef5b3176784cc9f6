"""The stage system over its unknowns, assembled directly from the contact blocks
(paper eq. 7–9; docs/model.md, "GEM stage solve").

Unknowns z of a stage: the free DOFs (internal translations, their scaled rotations when
rotations carry stiffness, boundary rotations when the scene frees them) and the three
nominal boundary strains ε. Every sphere DOF follows from z linearly and *diagonally*:
a free DOF is one entry of z, a boundary translation x_b,k depends on ε_k alone through
``x_b = c + (I − E)(X_b − c)``, i.e. ``∂x_b,k/∂ε_k = −(X_b − c)_k``, and every other DOF
is held. So each of a contact's 12 DOFs maps to at most one column of z with one
coefficient, and the reduced contact block is ``coef_i coef_j Kc_ij`` at
``(col_i, col_j)``: no 6N×6N matrix and no TᵀKT. The reduced forces are likewise
``Σ coef_i fc_i`` per column: balance of the free DOFs, and for ε_k minus the boundary
"virial" ``Q_k = Σ_b F_b,k (X_b − c)_k`` (σ_kk V = (1 − ε_k) Q_k, the stress-control
equation of the stage).

The sparsity pattern depends on the candidate list only: :class:`ReducedPattern` builds it
once per list, and every Newton iteration only sums new values into it (one bincount).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from gem.solver.kinematics import cross, skew


@dataclass
class DofMap:
    """Where each of the 6n sphere DOFs goes in z: column ``col`` (−1: held), times ``coef``."""

    n: int  # spheres
    free: np.ndarray  # global DOF indices (6*i + k) that are unknowns, ascending
    col: np.ndarray  # (6n,) column in z, −1 where the DOF is held
    coef: np.ndarray  # (6n,) ∂q/∂z_col (1 for free DOFs, −(X_b − c)_k for boundary ones)
    rotations: bool

    @property
    def n_free(self) -> int:
        return len(self.free)

    @property
    def size(self) -> int:
        return self.n_free + 3


def make_dofmap(
    boundary: np.ndarray,
    ref_pos: np.ndarray,
    centre: np.ndarray,
    *,
    rotations: bool,
    boundary_rotation_free: bool,
    frozen: np.ndarray | None = None,
) -> DofMap:
    """Unknowns: translations (and rotations) of the moving spheres — internal and not
    ``frozen`` (detached or rattling, see path.py) — then the three strains."""
    n = len(boundary)
    frozen = np.zeros(n, bool) if frozen is None else np.asarray(frozen, bool)
    moving = ~boundary & ~frozen
    is_free = np.zeros((n, 6), bool)
    is_free[moving, :3] = True
    if rotations:
        is_free[moving, 3:] = True
        if boundary_rotation_free:
            is_free[boundary, 3:] = True
    free = np.flatnonzero(is_free.ravel())
    nf = len(free)
    col = np.full(6 * n, -1, dtype=np.int64)
    coef = np.zeros(6 * n)
    col[free] = np.arange(nf)
    coef[free] = 1.0
    b = np.flatnonzero(boundary)
    for k in range(3):
        col[6 * b + k] = nf + k
        coef[6 * b + k] = -(ref_pos[b, k] - centre[k])
    return DofMap(n=n, free=free, col=col, coef=coef, rotations=rotations)


def dof_index(pairs: np.ndarray) -> np.ndarray:
    """(m,12) global DOF indices [A's 6, B's 6] of each pair."""
    a, b = pairs[:, 0], pairs[:, 1]
    k = np.arange(6)
    return np.concatenate([6 * a[:, None] + k, 6 * b[:, None] + k], axis=1)


def contact_B(normal: np.ndarray, rotations: bool) -> np.ndarray:
    """(m,3,12) map from [x_A, Θ_A, x_B, Θ_B] to the relative displacement Δd = B q."""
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


def contact_forces(state, rotations: bool) -> np.ndarray:
    """(m,12) generalised forces Bᵀ f on [A, B] (moments divided by r): with N v = n × v,
    Nᵀ f = f × n."""
    f = state.force
    fc = np.zeros((len(f), 12))
    fc[:, 0:3] = -f
    fc[:, 6:9] = f
    if rotations:
        m = cross(f, state.normal)
        fc[:, 3:6] = m
        fc[:, 9:12] = m
    return fc


def contact_stiffness(state, rotations: bool) -> np.ndarray:
    """(m,12,12) Kc with dF = −Kc dq: Bᵀ D B minus the rotating-normal term Bᵀ (fn/ℓ) P B_t."""
    B = contact_B(state.normal, rotations)
    BT = B.transpose(0, 2, 1)
    Kc = BT @ (state.D @ B)  # batched matmul: ~20x faster than a 3-operand einsum
    if np.any(state.geo):
        Bt = contact_B(state.normal, False)
        P = np.eye(3)[None] - state.normal[:, :, None] * state.normal[:, None, :]
        Kc -= BT @ ((state.geo[:, None, None] * P) @ Bt)
    return Kc


class ReducedPattern:
    """Scatter maps from contact blocks to the reduced vector and matrix of one candidate list.

    Rows of the Jacobian are signed: force balance rows are −(reduced K) (dR/dz = −TᵀKT),
    stress rows +TᵀKT, and the strain–strain block gets the −target·dW/dε of the weights;
    those nine entries are always in the pattern.
    """

    def __init__(self, dofs: DofMap, pairs: np.ndarray):
        self.size = dofs.size
        nf = dofs.n_free
        idx = dof_index(pairs)  # (m,12)
        cols = dofs.col[idx]
        coef = dofs.coef[idx]
        valid = cols >= 0
        self.vec_src = np.flatnonzero(valid.ravel())  # into fc.ravel()
        self.vec_col = cols.ravel()[self.vec_src]
        self.vec_coef = coef.ravel()[self.vec_src]
        # matrix entries (i, j) of each 12×12 block with both DOFs in z
        both = (valid[:, :, None] & valid[:, None, :]).reshape(len(pairs), 144)
        src = np.flatnonzero(both.ravel())  # into Kc.ravel()
        ci = np.repeat(cols, 12, axis=1).ravel()[src]
        cj = np.tile(cols, (1, 12)).ravel()[src]
        wi = np.repeat(coef, 12, axis=1).ravel()[src]
        wj = np.tile(coef, (1, 12)).ravel()[src]
        sign = np.where(ci < nf, -1.0, 1.0)
        self.mat_src = src
        self.mat_weight = sign * wi * wj
        k3 = np.arange(nf, nf + 3)
        strain_rows = np.repeat(k3, 3)
        strain_cols = np.tile(k3, 3)
        rows = np.concatenate([ci, strain_rows])
        cols_ = np.concatenate([cj, strain_cols])
        # CSC order (column-major) with duplicates summed: position of every entry
        key = cols_ * self.size + rows
        uniq, self.mat_pos = np.unique(key, return_inverse=True)
        self.nnz = len(uniq)
        self.indices = (uniq % self.size).astype(np.int32)
        counts = np.bincount(uniq // self.size, minlength=self.size)
        self.indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        self.rows = rows
        self.dense_key = rows * self.size + cols_  # row-major flat index for dense systems
        self.n_strain_entries = 9

    def vector(self, fc: np.ndarray) -> np.ndarray:
        """Tᵀ F: reduced generalised forces (length size)."""
        return np.bincount(
            self.vec_col, self.vec_coef * fc.ravel()[self.vec_src], minlength=self.size
        )

    def values(self, Kc: np.ndarray, strain_block: np.ndarray) -> np.ndarray:
        """Entry values in pattern order (before summing duplicates)."""
        v = Kc.ravel()[self.mat_src] * self.mat_weight
        return np.concatenate([v, np.asarray(strain_block, float).ravel()])

    def dense(self, values: np.ndarray) -> np.ndarray:
        return np.bincount(self.dense_key, values, minlength=self.size * self.size).reshape(
            self.size, self.size
        )

    def sparse(self, values: np.ndarray) -> sp.csc_matrix:
        data = np.bincount(self.mat_pos, values, minlength=self.nnz)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))
