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
once per list, and every Newton iteration only sums new values into it (one compiled pass
over the contacts, :func:`_assemble`).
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


def rigid_body_modes(dofs: DofMap, ref_pos: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(n_free, 6) the assembly's rigid motions restricted to the free DOFs: three
    translations, then three rotations ω = e_j (translation ω × (x − c), scaled rotation
    r ω: with these no contact deforms). The near null space of the stiffness, for AMG."""
    sphere, k = dofs.free // 6, dofs.free % 6
    arm = ref_pos[sphere] - ref_pos.mean(axis=0)
    modes = np.zeros((len(dofs.free), 6))
    for j in range(3):
        modes[:, j] = k == j
        w = np.zeros(3)
        w[j] = 1.0
        t = np.cross(w, arm)
        for i in range(3):
            modes[k == i, 3 + j] = t[k == i, i]
        modes[k == 3 + j, 3 + j] = radius[sphere[k == 3 + j]]
    return modes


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
def _assemble(out, pos, dense_size, cols, coef, nf, normal, D, geo, rotations, block, zero_row):
    """Sum the reduced contact blocks and the strain block into ``out``: the CSC data at
    ``pos`` (entry order as in :func:`_csc_pattern`), or, when ``dense_size`` > 0, a
    row-major dense matrix. Entry (i, j) of contact c is sign(row)·coef_i·coef_j·Kc_ij, Kc
    built per contact (:func:`_block`, no (m,12,12) array); rows with ``zero_row`` get 0.
    Summed in entry order, as np.bincount would."""
    m = normal.shape[0]
    K = np.zeros((12, 12))
    Kf = K.reshape(144)
    N, DN = np.empty((3, 3)), np.empty((3, 3))
    e = 0
    for c in range(m):
        nv = 0
        for a in range(12):
            if cols[c, a] >= 0:
                nv += 1
        if nv == 0:
            continue
        _block(K, normal[c], D[c], geo[c], rotations, N, DN)
        for a in range(12):
            ca = cols[c, a]
            if ca < 0:
                continue
            wa = (-1.0 if ca < nf else 1.0) * coef[c, a]
            for b in range(12):
                cb = cols[c, b]
                if cb < 0:
                    continue
                v = 0.0 if zero_row[ca] else Kf[12 * a + b] * (wa * coef[c, b])
                p = ca * dense_size + cb if dense_size > 0 else pos[e]
                out[p] += v
                e += 1
    for i in range(3):
        for j in range(3):
            p = (nf + i) * dense_size + nf + j if dense_size > 0 else pos[e]
            out[p] += block[3 * i + j]
            e += 1


@njit(cache=True)
def _gather_sum(col, coef, src, x, size):
    """np.bincount(col, coef * x[src], minlength=size), summed in the same order."""
    out = np.zeros(size)
    for e in range(col.shape[0]):
        out[col[e]] += coef[e] * x[src[e]]
    return out


@njit(cache=True)
def _csc_pattern(cols, nf, size):
    """CSC pattern of the reduced matrix and, for every entry (contact by contact, row i
    then column j of its 12×12 block, both DOFs in z; then the nine strain–strain entries,
    row-major), its position in the CSC data, duplicates summed (rows ascending in each
    column, as np.unique of col·size + row orders them). Entries are bucketed by column
    and each bucket sorted: O(entries) memory in int32, no global sort."""
    m = cols.shape[0]
    start = np.zeros(size + 1, np.int64)
    for c in range(m):
        nv = 0
        for a in range(12):
            if cols[c, a] >= 0:
                nv += 1
        for b in range(12):
            if cols[c, b] >= 0:
                start[cols[c, b] + 1] += nv
    for k in range(3):
        start[nf + k + 1] += 3
    for k in range(size):
        start[k + 1] += start[k]
    n_entries = start[size]
    rows = np.empty(n_entries, np.int32)
    fill = start[:size].copy()
    for c in range(m):
        for a in range(12):
            ca = cols[c, a]
            if ca < 0:
                continue
            for b in range(12):
                cb = cols[c, b]
                if cb >= 0:
                    rows[fill[cb]] = ca
                    fill[cb] += 1
    for i in range(3):
        for j in range(3):
            rows[fill[nf + j]] = nf + i
            fill[nf + j] += 1
    # per column: sort the bucket, merge duplicates; final[slot] = position in the data
    final = np.empty(n_entries, np.int32)
    indices = np.empty(n_entries, np.int32)
    indptr = np.zeros(size + 1, np.int32)
    nnz = 0
    for col in range(size):
        s0, s1 = start[col], start[col + 1]
        order = np.argsort(rows[s0:s1])
        prev = -1
        for t in range(s1 - s0):
            r = rows[s0 + order[t]]
            if r != prev:
                indices[nnz] = r
                nnz += 1
                prev = r
            final[s0 + order[t]] = nnz - 1
        indptr[col + 1] = nnz
    # the same traversal again: entry e's slot, hence its position
    pos = rows  # reused: slot → position, in entry order
    fill[:] = start[:size]
    e = 0
    for c in range(m):
        for a in range(12):
            if cols[c, a] < 0:
                continue
            for b in range(12):
                cb = cols[c, b]
                if cb >= 0:
                    pos[e] = final[fill[cb]]
                    fill[cb] += 1
                    e += 1
    for i in range(3):
        for j in range(3):
            pos[e] = final[fill[nf + j]]
            fill[nf + j] += 1
            e += 1
    return pos, indices[:nnz].copy(), indptr


class ReducedPattern:
    """Scatter maps from contact blocks to the reduced vector and matrix of one candidate list.

    Rows of the Jacobian are signed: force balance rows are −(reduced K) (dR/dz = −TᵀKT),
    stress rows +TᵀKT, and the strain–strain block gets the −target·dW/dε of the weights;
    those nine entries are always in the pattern. Kept per list: each contact's 12 columns
    and coefficients, and one int32 data position per matrix entry (10⁵ spheres: 8.6·10⁷
    entries, 0.34 GB; the index arrays of a global sort took 11 GB).
    """

    def __init__(self, dofs: DofMap, pairs: np.ndarray):
        self.size = dofs.size
        self.n_free = dofs.n_free
        idx = dof_index(pairs)  # (m,12)
        self.cols = np.ascontiguousarray(dofs.col[idx])
        self.coef = np.ascontiguousarray(dofs.coef[idx])
        valid = self.cols >= 0
        self.vec_src = np.flatnonzero(valid.ravel())  # into fc.ravel()
        self.vec_col = self.cols.ravel()[self.vec_src]
        self.vec_coef = self.coef.ravel()[self.vec_src]
        self._pos = None  # CSC data positions, built on the first sparse assembly
        self.indices = self.indptr = None
        self.nnz = 0

    def _sparse_pattern(self):
        if self._pos is None:
            self._pos, self.indices, self.indptr = _csc_pattern(self.cols, self.n_free, self.size)
            self.nnz = len(self.indices)
        return self._pos

    def vector(self, fc: np.ndarray) -> np.ndarray:
        """Tᵀ F: reduced generalised forces (length size)."""
        return _gather_sum(self.vec_col, self.vec_coef, self.vec_src, fc.ravel(), self.size)

    def matrix(self, state, rotations: bool, strain_block, *, dense: bool, zero_rows=None):
        """The reduced Jacobian of the contact tangents in ``state`` (normal, D, geo) plus
        ``strain_block`` (3×3) on the strain rows and columns: a dense array or CSC.
        ``zero_rows``: unknowns whose rows get no contact entries (strain-controlled)."""
        block = np.ascontiguousarray(strain_block, np.float64).ravel()
        zero = np.zeros(self.size, np.bool_) if zero_rows is None else zero_rows
        args = (
            self.cols,
            self.coef,
            self.n_free,
            state.normal,
            state.D,
            state.geo,
            rotations,
            block,
            zero,
        )
        if dense:
            out = np.zeros(self.size * self.size)
            _assemble(out, np.zeros(0, np.int32), self.size, *args)
            return out.reshape(self.size, self.size)
        pos = self._sparse_pattern()
        data = np.zeros(self.nnz)
        _assemble(data, pos, 0, *args)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))
