"""MKL PARDISO, called directly (sparse LU with a kept symbolic analysis).

In core because two layers use it: the stage solve (gem.solver.linear, which chooses it by
size and documents its settings) and the random-packing generator's deflation
(gem.packings.random). The entry point is MKL's libmkl_rt as the pypardiso wheel installs
it; without pypardiso, :func:`pardiso_available` is False and callers fall back.
"""

from __future__ import annotations

import functools
import os

import numpy as np
import scipy.sparse as sp


@functools.lru_cache(maxsize=1)
def _mkl_pardiso():
    """MKL's ``pardiso`` entry point, or None. Looked up directly in the environment's
    ``lib`` (where the mkl wheel pypardiso depends on puts libmkl_rt): importing pypardiso
    globs the whole environment for it and took 2 s per run. pypardiso's own search is
    the fallback."""
    import ctypes
    import glob
    import importlib.util
    import sys

    if importlib.util.find_spec("pypardiso") is None:
        return None
    # MKL's conditional numerical reproducibility for this machine's code path: a threaded
    # PARDISO factorisation otherwise sums in a different order from run to run (random1k:
    # stresses apart by 2e-15 between two runs), at no measured cost (random10k's numerical
    # factorisation 0.70–0.95 s with it, 0.70–0.77 s without; COMPATIBLE: 1.1–1.6 s)
    os.environ.setdefault("MKL_CBWR", "AUTO")
    given = os.environ.get("PYPARDISO_MKL_RT")
    candidates = [given] if given else sorted(glob.glob(f"{sys.prefix}/lib/libmkl_rt.so*"))
    for path in candidates:
        try:
            return ctypes.CDLL(path).pardiso
        except OSError:
            continue
    try:
        import pypardiso
    except ImportError:
        return None
    return pypardiso.PyPardisoSolver(mtype=11)._mkl_pardiso


def pardiso_available() -> bool:
    return _mkl_pardiso() is not None


class Pardiso:
    """MKL PARDISO LU (mtype 11), or Cholesky (mtype 2, ``spd``), with the analysis kept
    per sparsity pattern.

    Takes CSC matrices as the scatter builds them (read as CSR of Aᵀ, solved transposed:
    no format conversion) and keeps the 1-based index arrays of the analysed pattern, so a
    refactorisation of new values on the same pattern is phase 22 only.

    ``single``: factor and back-substitute in single precision (iparm 28). The factor is then
    a preconditioner, not a solver — :class:`LinearSolver` always refines its answers by
    GMRES in double precision. Measured on random10k's stage Jacobian (44 475 unknowns,
    nnz(LU) 3.8·10⁷): factorisation 2.1–2.3 s → 1.0–1.2 s, back-substitution 36 → 28 ms,
    relative residual of one solve 6·10⁻⁵.

    ``spd``: the matrix is symmetric positive definite and only its lower half is read.
    Measured on the deflation's damped normal equations at random10k (29 952 unknowns):
    analysis, factorisation and solve 0.43–0.50 s against the LU's 0.84–0.96 s."""

    def __init__(self, single: bool = False, spd: bool = False):
        self._pardiso = _mkl_pardiso()
        self.single = single
        self.spd = spd  # symmetric positive definite: Cholesky (mtype 2) of the lower half
        self.dtype = np.float32 if single else np.float64
        self.pt = np.zeros(64, np.int64)
        self.iparm = np.zeros(64, np.int32)
        ip = self.iparm  # 0-based here; the MKL manual's iparm(k) is ip[k-1]
        ip[0] = 1  # no solver defaults
        ip[1] = 2  # METIS nested dissection
        ip[7] = 0  # iterative refinement (2 steps) only after perturbed pivots
        ip[9] = 6 if single else 13  # pivot perturbation 1e-6 / 1e-13
        ip[10] = 1  # scaling
        # CSC given as CSR of the transpose: solve Aᵀ x = b for that matrix (symmetric: the
        # lower half's CSC is the upper half's CSR, what mtype 2 reads)
        ip[11] = 0 if spd else 2
        ip[12] = 0  # no weighted matching
        ip[17] = -1  # report nnz(LU)
        ip[27] = 1 if single else 0  # precision of the factor and of the solves
        ip[33] = os.cpu_count() or 1  # threads of the reproducible mode (see _mkl_pardiso)
        self.n = 0
        self._ia = self._ja = None
        self._pattern = None  # (indptr, indices) analysed
        self._data = None
        self.analyses = 0

    def _call(self, phase, data, b=None):
        import ctypes

        n = self.n
        b = np.zeros(n, self.dtype) if b is None else np.asfortranarray(b, self.dtype)
        x = np.zeros_like(b)
        err = ctypes.c_int32(0)
        i32 = ctypes.POINTER(ctypes.c_int32)
        real = ctypes.c_void_p  # float or double, as iparm 28 says
        self._pardiso(
            self.pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
            ctypes.byref(ctypes.c_int32(1)),
            ctypes.byref(ctypes.c_int32(1)),
            ctypes.byref(ctypes.c_int32(2 if self.spd else 11)),
            ctypes.byref(ctypes.c_int32(phase)),
            ctypes.byref(ctypes.c_int32(n)),
            real(data.ctypes.data),
            self._ia.ctypes.data_as(i32),
            self._ja.ctypes.data_as(i32),
            np.zeros(1, np.int32).ctypes.data_as(i32),
            ctypes.byref(ctypes.c_int32(1 if b.ndim == 1 else b.shape[1])),
            self.iparm.ctypes.data_as(i32),
            ctypes.byref(ctypes.c_int32(0)),
            real(b.ctypes.data),
            real(x.ctypes.data),
            ctypes.byref(err),
        )
        if err.value != 0:
            raise RuntimeError(f"PARDISO error {err.value} in phase {phase}")
        return x.astype(np.float64, copy=False)

    def same_pattern(self, A) -> bool:
        if self._pattern is None or A.shape[0] != self.n:
            return False
        indptr, indices = self._pattern
        return (A.indptr is indptr and A.indices is indices) or (
            np.array_equal(A.indptr, indptr) and np.array_equal(A.indices, indices)
        )

    def factorize(self, A) -> None:
        A = sp.tril(A, format="csc") if self.spd else sp.csc_matrix(A)
        A.sort_indices()
        if not self.same_pattern(A):
            self.release()
            self.n = A.shape[0]
            self._ia = (A.indptr + 1).astype(np.int32)
            self._ja = (A.indices + 1).astype(np.int32)
            self._pattern = (A.indptr, A.indices)
            self._data = np.ascontiguousarray(A.data, self.dtype)
            self._call(11, self._data)
            self.analyses += 1
        self._data = np.ascontiguousarray(A.data, self.dtype)
        self._call(22, self._data)

    def solve(self, b) -> np.ndarray:
        return self._call(33, self._data, b)

    def release(self) -> None:
        if self._pattern is not None:
            try:
                self._call(-1, self._data)
            except RuntimeError:
                pass
        self._pattern = None

    def __del__(self):
        try:
            self.release()
        except Exception:
            pass
