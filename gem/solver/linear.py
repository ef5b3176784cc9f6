"""Linear solves of the stage system, the library chosen by size (docs/model.md, "GEM stage
solve").

- up to ``DENSE_UP_TO`` unknowns: dense LU (LAPACK getrf/getrs). On random141 (201
  unknowns) one factor + solve costs about as much as SuperLU's, without the sparse
  bookkeeping, and the system is assembled straight into a dense array.
- above: PARDISO (pypardiso, MKL) with its fill-reducing nested-dissection ordering. The
  consistent sliding tangent is unsymmetric, so the factorisation is LU (mtype 11).
  Measured on 11k-sphere contact stiffnesses (Z ≈ 6): PARDISO 4.5–11 s, CHOLMOD with
  reference BLAS 166 s, SuperLU > 240 s. Without pypardiso: SuperLU (slow at 10⁴ spheres).

A factorisation is kept: :meth:`LinearSolver.solve_again` back-substitutes with it.
Singular systems (a zero-energy mode, e.g. a sphere spinning about the line of two
opposite contacts) get a tiny diagonal shift; only Newton's path changes, the equilibrium
is judged on the unshifted residual.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

DENSE_UP_TO = 1500  # unknowns


def single_blas_thread(kind: str):
    """Context for a run of solves: dense LU of a few hundred unknowns gains nothing from BLAS
    threads and loses much when they wait for each other on a loaded machine (201 unknowns:
    0.4 ms on one thread, 1–200 ms with two)."""
    from contextlib import nullcontext

    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas") if kind == "lapack-lu" else nullcontext()


def pardiso_available() -> bool:
    try:
        import pypardiso  # noqa: F401
    except ImportError:
        return False
    return True


def choose(size: int, requested: str = "auto") -> str:
    """ "lapack-lu" | "pardiso" | "superlu" for a system of ``size`` unknowns."""
    if requested != "auto":
        return requested
    if size <= DENSE_UP_TO:
        return "lapack-lu"
    return "pardiso" if pardiso_available() else "superlu"


class LinearSolver:
    """Factor-and-solve with counters (factorisations, solves, seconds) for meta["timing"]."""

    def __init__(self, kind: str):
        self.kind = kind
        self.factorizations = 0
        self.solves = 0
        self.solve_s = 0.0
        self.regularised = 0
        self._factor = None
        self._pardiso = None
        self.key = None  # what the kept factorisation was computed for (set by the caller)

    @property
    def dense(self) -> bool:
        return self.kind == "lapack-lu"

    def _factorise(self, J):
        if self.kind == "lapack-lu":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", sla.LinAlgWarning)
                lu = sla.lu_factor(J, check_finite=False)
            if not np.all(np.isfinite(lu[0])) or np.any(np.diag(lu[0]) == 0.0):
                return None
            return lu
        if self.kind == "pardiso":
            import pypardiso

            if self._pardiso is None:
                self._pardiso = pypardiso.PyPardisoSolver(mtype=11)
                self._pardiso.set_statistical_info_off()
            A = sp.csr_matrix(J)
            self._pardiso.factorize(A)
            return A
        try:
            return spla.splu(sp.csc_matrix(J))
        except RuntimeError:
            return None

    def _back(self, factor, rhs):
        if self.kind == "lapack-lu":
            return sla.lu_solve(factor, rhs, check_finite=False)
        if self.kind == "pardiso":
            return self._pardiso.solve(factor, rhs)
        return factor.solve(rhs)

    def solve(self, J, rhs) -> np.ndarray | None:
        """Factor J and solve J x = rhs; None when even the shifted system is singular."""
        t = time.perf_counter()
        try:
            factor = self._factorise(J)
            if factor is None:
                self.regularised += 1
                diag = np.abs(J.diagonal())
                shift = 1e-10 * max(diag.max() if len(diag) else 1.0, 1.0)
                eye = np.eye(J.shape[0]) if self.dense else sp.eye(J.shape[0], format="csc")
                factor = self._factorise(J + shift * eye)
            self.factorizations += 1
            self._factor = factor
            if factor is None:
                return None
            self.solves += 1
            return self._back(factor, rhs)
        finally:
            self.solve_s += time.perf_counter() - t

    def solve_again(self, rhs) -> np.ndarray | None:
        """Back-substitution with the last factorisation."""
        if self._factor is None:
            return None
        t = time.perf_counter()
        try:
            self.solves += 1
            return self._back(self._factor, rhs)
        finally:
            self.solve_s += time.perf_counter() - t
