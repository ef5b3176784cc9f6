"""The compiled contact blocks against their definition (docs/model.md §2, assembly.py).

Problem: random unit normals, random (non-symmetric, as when sliding) tangents D and
rotating-normal stiffnesses geo. The 12×12 block Kc that assembly.py writes out entry by
entry must be Bᵀ D B − Bᵀ (geo P) B_t with B = [−I, N, I, N], B_t = [−I, 0, I, 0] (here as
numpy matmuls, to round-off: the kernel's rounding is that of one BLAS, not of every
one); the generalised forces Bᵀ f; and the fused gather of the pattern
(``ReducedPattern.matrix``) must be exactly the gathered ``contact_stiffness`` blocks.
"""

import numpy as np
import pytest

from gem.solver import assembly
from gem.solver.kinematics import ContactState


def _skew(n):
    s = np.zeros((len(n), 3, 3))
    s[:, 0, 1], s[:, 0, 2] = -n[:, 2], n[:, 1]
    s[:, 1, 0], s[:, 1, 2] = n[:, 2], -n[:, 0]
    s[:, 2, 0], s[:, 2, 1] = -n[:, 1], n[:, 0]
    return s


def _B(n, rotations):
    B = np.zeros((len(n), 3, 12))
    B[:, :, 0:3], B[:, :, 6:9] = -np.eye(3), np.eye(3)
    if rotations:
        B[:, :, 3:6] = B[:, :, 9:12] = _skew(n)
    return B


def _state(m, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.standard_normal((m, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    z = np.zeros(m)
    return ContactState(
        normal=n,
        branch=n,
        dist=z + 1.0,
        overlap=z,
        active=z == 0,
        fn=rng.uniform(0, 2, m),
        ft=rng.standard_normal((m, 3)),
        ft_trial=np.zeros((m, 3)),
        sliding=z != 0,
        slip=z,
        D=rng.standard_normal((m, 3, 3)) * 100.0,
        geo=rng.uniform(0, 5, m) * (rng.uniform(size=m) > 0.3),
    )


@pytest.mark.parametrize("rotations", [True, False])
def test_block_is_its_definition(rotations):
    st = _state(50)
    n = st.normal
    B, Bt = _B(n, rotations), _B(n, False)
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    BT = B.transpose(0, 2, 1)
    expected = BT @ (st.D @ B) - BT @ ((st.geo[:, None, None] * P) @ Bt)
    Kc = assembly.contact_stiffness(st, rotations)
    assert np.max(np.abs(Kc - expected)) <= 1e-13 * np.max(np.abs(expected))
    f = st.fn[:, None] * n + st.ft
    fc = assembly.contact_forces(st, rotations)
    assert np.max(np.abs(fc - np.einsum("mij,mi->mj", B, f))) <= 1e-14 * np.max(np.abs(f))


@pytest.mark.parametrize("rotations", [True, False])
def test_fused_assembly_is_the_gathered_blocks(rotations):
    """The compiled assembly (dense and CSC) equals the reduced blocks gathered from the
    (m,12,12) contact stiffness in numpy, entry by entry in the same order, bit for bit:
    J[col_i, col_j] += sign(row)·coef_i·coef_j·Kc_ij, then the strain block; rows that
    are zeroed get no contact entries."""
    rng = np.random.default_rng(1)
    n_sph = 12
    boundary = np.zeros(n_sph, bool)
    boundary[:5] = True
    ref = rng.uniform(-1, 1, (n_sph, 3))
    dofs = assembly.make_dofmap(
        boundary, ref, np.zeros(3), rotations=rotations, boundary_rotation_free=False
    )
    pairs = np.array([(i, j) for i in range(n_sph) for j in range(i + 1, n_sph)])[::3]
    pattern = assembly.ReducedPattern(dofs, pairs)
    st = _state(len(pairs), seed=2)
    block = rng.standard_normal((3, 3))
    Kc = assembly.contact_stiffness(st, rotations)
    idx = assembly.dof_index(pairs)
    cols, coef = dofs.col[idx], dofs.coef[idx]
    nf, size = dofs.n_free, dofs.size
    for zero in (None, nf + 1):
        expected = np.zeros((size, size))
        for c in range(len(pairs)):
            for i in np.flatnonzero(cols[c] >= 0):
                for j in np.flatnonzero(cols[c] >= 0):
                    w = (-1.0 if cols[c, i] < nf else 1.0) * coef[c, i] * coef[c, j]
                    v = 0.0 if cols[c, i] == zero else Kc[c, i, j] * w
                    expected[cols[c, i], cols[c, j]] += v
        expected[nf:, nf:] += block
        zero_rows = None
        if zero is not None:
            zero_rows = np.zeros(size, bool)
            zero_rows[zero] = True
        dense = pattern.matrix(st, rotations, block, dense=True, zero_rows=zero_rows)
        sparse = pattern.matrix(st, rotations, block, dense=False, zero_rows=zero_rows)
        assert np.array_equal(dense, expected)
        assert np.array_equal(sparse.toarray(), expected)
        assert sparse.has_sorted_indices and sparse.nnz == len(sparse.indices)
        # every structurally possible entry is in the pattern, each once
        structural = np.zeros((size, size), bool)
        for c in range(len(pairs)):
            v = cols[c][cols[c] >= 0]
            structural[np.ix_(v, v)] = True
        structural[nf:, nf:] = True
        assert sparse.nnz == structural.sum()
    fc = assembly.contact_forces(st, rotations)
    expected = np.bincount(
        pattern.vec_col, pattern.vec_coef * fc.ravel()[pattern.vec_src], minlength=pattern.size
    )
    assert np.array_equal(pattern.vector(fc), expected)
