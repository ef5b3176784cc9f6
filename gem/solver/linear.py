"""Linear solves of the stage system, the library chosen by size (docs/model.md, "GEM stage
solve").

- up to ``DENSE_UP_TO`` unknowns: dense LU (LAPACK getrf/getrs). On random141 (201
  unknowns) one factor + solve costs about as much as SuperLU's, without the sparse
  bookkeeping, and the system is assembled straight into a dense array.
- up to ``ITERATIVE_FROM``: PARDISO (MKL's libmkl_rt as the pypardiso wheel installs it,
  called directly: :class:`Pardiso`) with its fill-reducing nested-dissection ordering. The
  consistent sliding tangent is unsymmetric, so the factorisation is LU (mtype 11), without
  the weighted matching (iparm 13: the stage Jacobian is a stiffness, its diagonal
  dominates) and with the symbolic analysis (ordering) kept while the sparsity pattern (the
  candidate list) stays the same: random10k (44 475 unknowns) 4.1 s → 1.4 s per
  factorisation. The factor is single precision (half the time again) and every answer is
  refined by GMRES in double precision (``PARDISO_SINGLE``, :class:`Pardiso`). Measured on
  11k-sphere contact stiffnesses (Z ≈ 6): PARDISO 4.5–11 s (defaults), CHOLMOD with
  reference BLAS 166 s, SuperLU > 240 s. Without pypardiso: SuperLU (slow at 10⁴ spheres).
- from ``ITERATIVE_FROM`` (10⁵ spheres: a factorisation fits neither 8 GB nor minutes):
  flexible GMRES preconditioned with an AMG V-cycle (:class:`AmgPreconditioner`, pyamg);
  the hierarchy plays the kept factor's part (docs/decisions.md §8).

A factorisation is kept: :meth:`LinearSolver.solve_again` back-substitutes with it, and
:meth:`LinearSolver.solve_near` solves a *different* Jacobian of the same pattern (a few
contact statuses changed) by GMRES preconditioned with it, refactorising only when the
Krylov iteration does not reach Newton's forcing term within KRYLOV_BUDGET iterations, or
once the kept factor has cost a factorisation's worth of them (FACTOR_IN_SOLVES;
docs/model.md, "GEM stage solve"). Dense systems always refactorise.
Singular systems (a zero-energy mode, e.g. a sphere spinning about the line of two
opposite contacts) get a tiny diagonal shift; only Newton's path changes, the equilibrium
is judged on the unshifted residual.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.linalg import lapack
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from gem.core import blas
from gem.core.pardiso import Pardiso, pardiso_available

DENSE_UP_TO = 1500  # unknowns
ITERATIVE_FROM = 200_000  # unknowns (~3·10⁴ spheres): AMG-preconditioned Krylov from here
ITERATIVE_MAX_ITER = 200  # a solve with a fresh AMG preconditioner
ITERATIVE_RTOL_MIN = 1e-12  # the tightest relative residual asked of an AMG-Krylov solve
ITERATIVE_ACCEPT = 1e-3  # an AMG-Krylov solve that stalls above its target: kept up to this
KRYLOV_RTOL = 1e-8  # relative true residual |J x − b| / |b| a Krylov solve must reach
# A sparse factorisation costs about this many back-substitutions (PARDISO on this machine:
# random1k 50, random10k 63, fcc10k 95). A count, not a clock, so that which steps are
# Krylov steps — and so the answer's last digits — do not depend on the machine's load.
FACTOR_IN_SOLVES = 60
KRYLOV_BUDGET = 45  # GMRES iterations one solve may take with a kept factor (¾ of the above)
PARDISO_SINGLE = True  # single-precision PARDISO factors, refined by GMRES (class Pardiso)


def single_blas_thread(kind: str):
    """Context for a run of solves: dense LU of a few hundred unknowns gains nothing from BLAS
    threads and loses much when they wait for each other on a loaded machine (201 unknowns:
    0.4 ms on one thread, 1–200 ms with two)."""
    from contextlib import nullcontext

    if kind != "lapack-lu":
        return nullcontext()
    return blas.controller().limit(limits=1, user_api="blas")


KINDS = ("lapack-lu", "pardiso", "superlu", "amg-krylov")


def choose(size: int, requested: str = "auto") -> str:
    """One of KINDS for a system of ``size`` unknowns."""
    if requested != "auto":
        return requested
    if size <= DENSE_UP_TO:
        return "lapack-lu"
    if size >= ITERATIVE_FROM:
        return "amg-krylov"
    return "pardiso" if pardiso_available() else "superlu"


class AmgPreconditioner:
    """An approximate inverse of the stage Jacobian J = [[J_ff, J_fs], [J_sf, J_ss]] (free
    DOFs, then the three strains) for Krylov: one smoothed-aggregation AMG V-cycle (pyamg)
    on the symmetric part of the stiffness −J_ff, with the rigid-body modes as its near
    null space, and the three strain unknowns through their Schur complement
    S = J_ss − J_sf X, X ≈ J_ff⁻¹ J_fs by the same V-cycle (block LU, one V-cycle per
    application). The strain rows couple to every boundary sphere: left inside the AMG
    they would make three dense rows."""

    def __init__(self, J, near_nullspace=None, P=None):
        """``P``: a symmetric positive definite companion of J (same unknowns) to build the
        hierarchy on, when J's own symmetric part is indefinite (sliding contacts)."""
        import pyamg

        J = sp.csr_matrix(J)
        n = J.shape[0]
        nf = n - 3
        A = -(J if P is None else sp.csr_matrix(P))[:nf, :nf]
        A = (0.5 * (A + A.T)).tocsr()
        B = None if near_nullspace is None else np.ascontiguousarray(near_nullspace, float)
        self.ml = pyamg.smoothed_aggregation_solver(
            A,
            B=B,
            symmetry="symmetric",
            strength=("symmetric", {"theta": 0.0}),
            smooth=("jacobi", {"omega": 4.0 / 3.0, "degree": 1}),
            presmoother=("block_gauss_seidel", {"sweep": "symmetric"}),
            postsmoother=("block_gauss_seidel", {"sweep": "symmetric"}),
            max_coarse=500,
        )
        del A
        self.nf = nf
        Jfs = J[:nf, nf:].toarray()
        self.Jsf = J[nf:, :nf]
        self.X = np.column_stack([-self._cycle(Jfs[:, k]) for k in range(3)])
        S = J[nf:, nf:].toarray() - self.Jsf @ self.X
        self.S = S
        self.levels = len(self.ml.levels)

    def _cycle(self, b):
        return self.ml.solve(b, maxiter=1, cycle="V", tol=1e-300)

    def solve(self, r) -> np.ndarray:
        r = np.asarray(r, float)
        nf = self.nf
        yf = -self._cycle(r[:nf])
        try:
            ys = np.linalg.solve(self.S, r[nf:] - self.Jsf @ yf)
        except np.linalg.LinAlgError:
            ys = np.zeros(3)
        return np.concatenate([yf - self.X @ ys, ys])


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
        self.krylov = kind != "lapack-lu"  # solve_near may use GMRES with the kept factor
        # amg-krylov: the "factor" is an AMG preconditioner; every solve is a Krylov solve
        self.iterative = kind == "amg-krylov"
        self.near_nullspace = None  # (n_free, k) or a callable giving it (rigid-body modes)
        self._J = None  # the Jacobian of the kept preconditioner (iterative solves again)
        self.krylov_solves = 0  # solves answered by GMRES with the kept factor
        self.krylov_iterations = 0
        self.krylov_fallbacks = 0  # GMRES gave up: refactorised
        # PARDISO in single precision until a refined solve fails once, then in double
        self.single = kind == "pardiso" and PARDISO_SINGLE
        self.precision_fallbacks = 0
        self.krylov_since_factor = 0  # GMRES iterations on the kept factor (see solve_near)

    @property
    def dense(self) -> bool:
        return self.kind == "lapack-lu"

    def _factorise(self, J, precond=None):
        if self.kind == "lapack-lu":
            # LAPACK directly: scipy.linalg.lu_factor / lu_solve add 60 µs of argument
            # checks per call, twice a back-substitution of random141's 201 unknowns
            lu, piv, info = lapack.dgetrf(J)
            if info < 0 or not np.isfinite(lu).all() or (lu.diagonal() == 0.0).any():
                return None
            return lu, piv
        if self.kind == "pardiso":
            if self._pardiso is None or self._pardiso.single != self.single:
                self._pardiso = Pardiso(single=self.single)
            self._pardiso.factorize(J)
            return self._pardiso
        if self.iterative:
            B = self.near_nullspace() if callable(self.near_nullspace) else self.near_nullspace
            P = precond() if precond is not None else None
            return AmgPreconditioner(J, B, P)
        try:
            return spla.splu(sp.csc_matrix(J))
        except RuntimeError:
            return None

    def _back(self, factor, rhs):
        if self.kind == "lapack-lu":
            x, info = lapack.dgetrs(factor[0], factor[1], rhs)
            return x if info == 0 else None
        return factor.solve(rhs)  # Pardiso, SuperLU and AmgPreconditioner alike

    def _iterative_rtol(self, rtol) -> float:
        return KRYLOV_RTOL if rtol is None else max(rtol, ITERATIVE_RTOL_MIN)

    def _factor_rtol(self, rtol) -> float:
        return KRYLOV_RTOL if rtol is None else max(rtol, KRYLOV_RTOL)

    def solve(self, J, rhs, rtol=None, precond=None) -> np.ndarray | None:
        """Factor J and solve J x = rhs; None when even the shifted system is singular.
        ``rtol``: the relative residual an iterative solver is asked for; ``precond``: a
        callable giving the matrix to build an AMG hierarchy on (None: J itself)."""
        t = time.perf_counter()
        try:
            factor = self._factorise(J, precond)
            if factor is None:
                self.regularised += 1
                diag = np.abs(J.diagonal())
                shift = 1e-10 * max(diag.max() if len(diag) else 1.0, 1.0)
                eye = np.eye(J.shape[0]) if self.dense else sp.eye(J.shape[0], format="csc")
                factor = self._factorise(J + shift * eye, precond)
            self.factorizations += 1
            self.krylov_since_factor = 0
            self._factor = factor
            self._pattern_of_factor = None if self.dense else (J.shape, J.indptr, J.indices)
            if factor is None:
                return None
            if not self.iterative and not self.single:
                self.solves += 1
                return self._back(factor, rhs)
            self._J = J
        finally:
            self.solve_s += time.perf_counter() - t
        # (_krylov adds its own time)
        if self.iterative:
            return self._krylov(J, rhs, self._iterative_rtol(rtol), ITERATIVE_MAX_ITER)
        x = self._krylov(J, rhs, self._factor_rtol(rtol))  # a single-precision factor
        if x is None:  # refinement failed on a fresh factor: double precision from here on
            self.precision_fallbacks += 1
            self.single = False
            return self.solve(J, rhs, rtol, precond)
        return x

    def _same_pattern(self, J) -> bool:
        kept = getattr(self, "_pattern_of_factor", None)
        if kept is None or self.dense or J.shape != kept[0]:
            return False
        return (J.indptr is kept[1] and J.indices is kept[2]) or (
            np.array_equal(J.indptr, kept[1]) and np.array_equal(J.indices, kept[2])
        )

    def solve_near(self, J, rhs, key=None, rtol=None, precond=None) -> np.ndarray | None:
        """Solve J x = rhs for a Jacobian close to the kept factor's (same pattern, a few
        contact statuses changed): GMRES on J M⁻¹ (right preconditioning, so its residual
        is the true one) with M the kept factor, accepted when |J x − rhs| ≤ rtol |rhs|
        (Newton's forcing term, gem.solver.newton.forcing; KRYLOV_RTOL when not given, and
        never tighter), within KRYLOV_BUDGET iterations; abandoned as soon as the rate so far
        would need more than 1.5 budgets. Otherwise (or without a kept sparse factor of this
        pattern) factor J, which then becomes the kept one, for ``key``.

        A factor that has already cost a factorisation's worth of GMRES iterations
        (FACTOR_IN_SOLVES) is refreshed (the ski-rental rule: at most twice the cost of the
        better choice in hindsight). Why: a factor from a few stages back keeps converging,
        slowly — random10k's shear stages took 88 iterations each on a consolidation-stage
        factor, where a fresh one needs a few per Newton step."""
        stale = not self.iterative and self.krylov_since_factor >= FACTOR_IN_SOLVES
        if self.krylov and self._factor is not None and not stale and self._same_pattern(J):
            tol = self._iterative_rtol(rtol) if self.iterative else self._factor_rtol(rtol)
            x = self._krylov(J, rhs, tol)
            if x is not None:
                return x
            self.krylov_fallbacks += 1
        self.key = key
        return self.solve(J, rhs, rtol, precond)

    def _krylov(self, J, rhs, rtol, budget=None):
        t = time.perf_counter()
        try:
            b = np.asarray(rhs, float)
            bnorm = np.linalg.norm(b)
            if bnorm == 0.0:
                return np.zeros_like(b)
            if budget is None:
                budget = KRYLOV_BUDGET
            factor, n = self._factor, J.shape[0]
            # flexible GMRES (right-preconditioned, no restart): V the Arnoldi basis of
            # J M⁻¹, Z = M⁻¹ V; its least-squares residual is the true one (exact arithmetic)
            V = np.empty((budget + 1, n))
            Z = np.empty((budget, n))
            H = np.zeros((budget + 1, budget))
            V[0] = b / bnorm
            y, k, stalled = None, 0, False
            for j in range(budget):
                Z[j] = self._back(factor, V[j])
                w = J @ Z[j]
                h = V[: j + 1] @ w  # classical Gram–Schmidt, twice
                w -= V[: j + 1].T @ h
                h2 = V[: j + 1] @ w
                w -= V[: j + 1].T @ h2
                H[: j + 1, j] = h + h2
                H[j + 1, j] = np.linalg.norm(w)
                e1 = np.zeros(j + 2)
                e1[0] = bnorm
                y, *_ = np.linalg.lstsq(H[: j + 2, : j + 1], e1, rcond=None)
                rel = np.linalg.norm(e1 - H[: j + 2, : j + 1] @ y) / bnorm
                k = j + 1
                if rel <= 0.5 * rtol or H[j + 1, j] <= 1e-14 * bnorm:
                    break
                if k >= 4:
                    # geometric rate so far: would the tolerance be reached within budget?
                    rate = rel ** (1.0 / k) if rel > 0.0 else 0.0
                    if rate >= 1.0 or np.log(0.5 * rtol) / np.log(rate) > 1.5 * budget:
                        stalled = True
                        break
                V[j + 1] = w / H[j + 1, j]
            self.solves += k
            self.krylov_iterations += k
            self.krylov_since_factor += k
            if y is None or (stalled and not self.iterative):
                return None
            x = Z[:k].T @ y
            res = np.linalg.norm(J @ x - b)
            # an AMG-Krylov step short of its target is still an inexact Newton step (there
            # is no factorisation to fall back on): kept while it reduces the linear
            # residual by ITERATIVE_ACCEPT; Newton's own residual test decides the rest
            loosest = ITERATIVE_ACCEPT if self.iterative else rtol
            if not np.all(np.isfinite(x)) or res > max(rtol, loosest) * bnorm:
                return None
            self.krylov_solves += 1
            return x
        finally:
            self.solve_s += time.perf_counter() - t

    def keep_dense_factor(self, lu, piv1, key) -> None:
        """Keep a dense dgetrf factor made by compiled code (gem.solver.dense_newton) as if
        :meth:`solve` had made it, for ``key``: ``lu`` Fortran-ordered with its 1-based
        int32 pivots, or None when that factorisation failed."""
        self.key = key
        self._factor = (lu, piv1 - 1, piv1) if lu is not None else None
        self.krylov_since_factor = 0
        self._pattern_of_factor = None

    def dense_factor(self):
        """The kept dense LU as (lu Fortran-ordered, 1-based int32 pivots) for compiled
        back-substitutions (gem.solver.modified_newton), or None (no kept factor, or not a
        dense one)."""
        if self.kind != "lapack-lu" or self._factor is None:
            return None
        lu, piv = self._factor[:2]
        if not lu.flags.f_contiguous:
            return None
        if len(self._factor) == 2:  # 1-based pivots, made once per factorisation
            self._factor = (lu, piv, (piv + 1).astype(np.int32))
        return lu, self._factor[2]

    def solve_again(self, rhs, rtol=None) -> np.ndarray | None:
        """Back-substitution with the last factorisation (iterative, or a single-precision
        factor: a Krylov solve of the kept factor's Jacobian, i.e. the same modified-Newton
        step)."""
        if self._factor is None:
            return None
        if self.iterative:
            return self._krylov(self._J, rhs, self._iterative_rtol(rtol), ITERATIVE_MAX_ITER)
        if self.single:
            return self._krylov(self._J, rhs, self._factor_rtol(rtol))
        t = time.perf_counter()
        try:
            self.solves += 1
            return self._back(self._factor, rhs)
        finally:
            self.solve_s += time.perf_counter() - t
