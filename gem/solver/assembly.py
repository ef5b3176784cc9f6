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
from numba import njit, types
from numba.extending import intrinsic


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


def contact_forces(state, rotations: bool) -> np.ndarray:
    """(m,12) generalised forces Bᵀ f on [A, B] (moments divided by r): with N v = n × v,
    Nᵀ f = f × n."""
    return _contact_forces(state.fn, state.normal, state.ft, rotations)


def contact_stiffness(state, rotations: bool) -> np.ndarray:
    """(m,12,12) Kc with dF = −Kc dq: Bᵀ D B minus the rotating-normal term Bᵀ (fn/ℓ) P B_t."""
    return _contact_stiffness(state.normal, state.D, state.geo, rotations)


# Compiled kernels (docs/decisions.md §6, "numba for the contact kernel"): per contact the work
# is a few hundred flops, and as batched numpy it was mostly call overhead and (m,12,12)
# temporaries. One loop over the contacts, and the scatter loops of ReducedPattern in the
# order np.bincount sums, so the sums are the same.


@njit(cache=True)
def _contact_forces(fn, normal, ft, rotations):
    m = fn.shape[0]
    fc = np.zeros((m, 12))
    for c in range(m):
        n = normal[c]
        f0 = fn[c] * n[0] + ft[c, 0]
        f1 = fn[c] * n[1] + ft[c, 1]
        f2 = fn[c] * n[2] + ft[c, 2]
        fc[c, 0], fc[c, 1], fc[c, 2] = -f0, -f1, -f2
        fc[c, 6], fc[c, 7], fc[c, 8] = f0, f1, f2
        if rotations:
            m0, m1, m2 = f1 * n[2] - f2 * n[1], f2 * n[0] - f0 * n[2], f0 * n[1] - f1 * n[0]
            fc[c, 3], fc[c, 4], fc[c, 5] = m0, m1, m2
            fc[c, 9], fc[c, 10], fc[c, 11] = m0, m1, m2
    return fc


@intrinsic
def _fma(typingctx, a, b, c):
    """a·b + c with a single rounding (llvm.fma)."""

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return types.float64(types.float64, types.float64, types.float64), codegen


@njit(cache=True, inline="always")
def _dot_fma(a0, a1, a2, b0, b1, b2):
    """a·b as the batched matmul it replaces computes it: numpy's stacked ``@`` calls
    OpenBLAS dgemm per contact, whose kernels here (SkylakeX) accumulate k = 0, 1, 2 with
    fused multiply-adds. Matching it bit for bit keeps the Newton path of the committed
    reference runs: fcc14's symmetric contacts reach the Coulomb limit together, and a
    Jacobian differing in the last bits changes which of them slide first (make verify)."""
    return _fma(a2, b2, _fma(a1, b1, a0 * b0))


@njit(cache=True, inline="always")
def _block(K, n, D, geo, rotations, N, DN):
    """K (12,12) ← the contact block Kc of one contact, from B = [−I, N, I, N] written out:
    with M = D − geo·P (the rotating-normal term acts on translations only),

        Kc = [[ M,  −DN, −M,  −DN],        N = skew(n), N v = n × v
              [−NᵀM, NᵀDN, NᵀM, NᵀDN],
              [−M,   DN,  M,   DN],
              [−NᵀM, NᵀDN, NᵀM, NᵀDN]]     (rotation rows and columns 0 without rotations).

    Each entry is rounded as in Bᵀ (D B) − Bᵀ ((geo P) B_t) by batched matmuls (the ±1
    and 0 entries of B are exact): products over k by :func:`_dot_fma`, NᵀM as NᵀD − NᵀG.
    N and DN are (3,3) scratch arrays of the caller (no allocation per contact).
    """
    N[0, 0], N[0, 1], N[0, 2] = 0.0, -n[2], n[1]
    N[1, 0], N[1, 1], N[1, 2] = n[2], 0.0, -n[0]
    N[2, 0], N[2, 1], N[2, 2] = -n[1], n[0], 0.0
    for i in range(3):
        for j in range(3):
            M = D[i, j] - geo * ((1.0 if i == j else 0.0) - n[i] * n[j])
            K[i, j], K[i, 6 + j], K[6 + i, j], K[6 + i, 6 + j] = M, -M, -M, M
    if not rotations:
        return
    for i in range(3):
        for j in range(3):
            DN[i, j] = _dot_fma(D[i, 0], D[i, 1], D[i, 2], N[0, j], N[1, j], N[2, j])
    for j in range(3):
        G0 = geo * ((1.0 if j == 0 else 0.0) - n[0] * n[j])
        G1 = geo * ((1.0 if j == 1 else 0.0) - n[1] * n[j])
        G2 = geo * ((1.0 if j == 2 else 0.0) - n[2] * n[j])
        for i in range(3):
            NtD = _dot_fma(N[0, i], N[1, i], N[2, i], D[0, j], D[1, j], D[2, j])
            NtG = _dot_fma(N[0, i], N[1, i], N[2, i], G0, G1, G2)
            NtM = NtD - NtG
            NtDN = _dot_fma(N[0, i], N[1, i], N[2, i], DN[0, j], DN[1, j], DN[2, j])
            dn = DN[i, j]
            K[i, 3 + j], K[i, 9 + j], K[6 + i, 3 + j], K[6 + i, 9 + j] = -dn, -dn, dn, dn
            K[3 + i, j], K[3 + i, 6 + j], K[9 + i, j], K[9 + i, 6 + j] = -NtM, NtM, -NtM, NtM
            K[3 + i, 3 + j], K[3 + i, 9 + j] = NtDN, NtDN
            K[9 + i, 3 + j], K[9 + i, 9 + j] = NtDN, NtDN


@njit(cache=True)
def _contact_stiffness(normal, D, geo, rotations):
    m = normal.shape[0]
    Kc = np.zeros((m, 12, 12))
    N, DN = np.empty((3, 3)), np.empty((3, 3))
    for c in range(m):
        _block(Kc[c], normal[c], D[c], geo[c], rotations, N, DN)
    return Kc


@njit(cache=True)
def _stiffness_values(start, local, weight, normal, D, geo, rotations, strain_block):
    """Kc.ravel()[src] * weight (then the strain block) without forming Kc: contact c's
    entries are start[c]:start[c+1], at local = src − 144 c in its block."""
    m = normal.shape[0]
    ne = local.shape[0]
    v = np.empty(ne + 9)
    K = np.zeros((12, 12))
    Kf = K.reshape(144)
    N, DN = np.empty((3, 3)), np.empty((3, 3))
    for c in range(m):
        if start[c] == start[c + 1]:
            continue
        _block(K, normal[c], D[c], geo[c], rotations, N, DN)
        for e in range(start[c], start[c + 1]):
            v[e] = Kf[local[e]] * weight[e]
    for e in range(9):
        v[ne + e] = strain_block[e]
    return v


@njit(cache=True)
def _gather_sum(col, coef, src, x, size):
    """np.bincount(col, coef * x[src], minlength=size), summed in the same order."""
    out = np.zeros(size)
    for e in range(col.shape[0]):
        out[col[e]] += coef[e] * x[src[e]]
    return out


@njit(cache=True)
def _scatter_sum(key, values, size):
    """np.bincount(key, values, minlength=size), summed in the same order."""
    out = np.zeros(size)
    for e in range(key.shape[0]):
        out[key[e]] += values[e]
    return out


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
        # the same entries contact by contact: contact c's are mat_start[c]:mat_start[c+1]
        self.mat_start = np.searchsorted(src, 144 * np.arange(len(pairs) + 1))
        local = src - 144 * np.repeat(np.arange(len(pairs)), np.diff(self.mat_start))
        self.mat_local = local.astype(np.int16)  # < 144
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
        return _gather_sum(self.vec_col, self.vec_coef, self.vec_src, fc.ravel(), self.size)

    def values(self, Kc: np.ndarray, strain_block: np.ndarray) -> np.ndarray:
        """Entry values in pattern order (before summing duplicates)."""
        v = Kc.ravel()[self.mat_src] * self.mat_weight
        return np.concatenate([v, np.asarray(strain_block, float).ravel()])

    def stiffness_values(self, state, rotations: bool, strain_block) -> np.ndarray:
        """``values(contact_stiffness(state, rotations), strain_block)`` without the
        (m,12,12) blocks in memory (each block is built and scattered at once)."""
        block = np.ascontiguousarray(strain_block, np.float64).ravel()
        return _stiffness_values(
            self.mat_start,
            self.mat_local,
            self.mat_weight,
            state.normal,
            state.D,
            state.geo,
            rotations,
            block,
        )

    def dense(self, values: np.ndarray) -> np.ndarray:
        return _scatter_sum(self.dense_key, values, self.size * self.size).reshape(
            self.size, self.size
        )

    def sparse(self, values: np.ndarray) -> sp.csc_matrix:
        data = _scatter_sum(self.mat_pos, values, self.nnz)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))
