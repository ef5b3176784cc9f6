"""Equilibrium of one stage (paper eq. 9): the physics half of the Newton split.

From the last equilibrium, find the free DOFs and the three boundary strains such that
every free DOF is balanced and σ_kk = target_k on the stress-controlled axes (a
"mixed" stage prescribes ε_z instead; docs/model.md, "Load paths"). Within a stage the
tangential forces are updated from the *total* stage increment (elastic predictor,
Coulomb corrector), so the result does not depend on the iteration history, and the
tangent is the consistent one.

:class:`StageProblem` supplies residual and Jacobian to :func:`gem.solver.newton.solve`;
:func:`solve_stage` adds what is not Newton: the candidate list, extended until no
contact closes outside it, and the snap-through test.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from gem.solver import assembly, dense_newton, kinematics, line_search, modified_newton, newton
from gem.solver import residual
from gem.solver.linear import LinearSolver
from gem.solver.settings import Settings

SQRT3 = math.sqrt(3.0)  # a displacement's largest component × √3 bounds its length
# how a compiled Newton loop's end is worded (as newton.solve words it), but the strain jump
# (the problem's stop_reason) and the stalls (their numbers)
END_WORDS = {
    dense_newton.CONVERGED: "",
    dense_newton.NON_FINITE: "non-finite residual",
    dense_newton.SINGULAR: "singular stiffness",
}


@dataclass
class Model:
    """The scene as arrays, fixed for the whole path (coordinates about the boundary centre)."""

    radius: np.ndarray  # (N,)
    boundary: np.ndarray  # (N,) bool
    ref_pos: np.ndarray  # (N,3) reference centres about the boundary centre
    volume0: float  # hull volume of the boundary centres
    law: kinematics.ContactLaw
    p_scale: float  # stress scale of the residual (p0)

    @property
    def n(self) -> int:
        return len(self.radius)

    # fixed for the path, so computed once (every stage problem uses them)
    @functools.cached_property
    def boundary_index(self) -> np.ndarray:
        return np.flatnonzero(self.boundary)

    @functools.cached_property
    def boundary_arm(self) -> np.ndarray:
        """(X_b − c) of the boundary spheres, c = 0."""
        return self.ref_pos[self.boundary_index]

    @functools.cached_property
    def r_min(self) -> float:
        return self.radius.min()


@dataclass
class Equilibrium:
    """A converged state: positions, boundary strain and the contact history."""

    pos: np.ndarray  # (N,3) current centres (about the boundary centre)
    u: np.ndarray  # (N,3) displacement from the reference: kept apart from pos so that
    # overlaps never come from differences of nearly equal distances (eps·|du|, not eps·d)
    strain: np.ndarray  # (3,)
    pairs: np.ndarray  # (m,2) candidate pairs (i<j)
    ft: np.ndarray  # (m,3) tangential force on id2 by id1
    normal: np.ndarray  # (m,3)
    dissipation: float = 0.0  # cumulative frictional work
    work: float = 0.0  # cumulative work done on the boundary
    Q: np.ndarray = field(default_factory=lambda: np.zeros(3))  # boundary virial at this state
    contacts: kinematics.ContactState | None = None
    # how this state was reached, for the next stage's predictor (StageProblem.initial_guess):
    target: np.ndarray | None = None  # the stress target it is in equilibrium with
    step: np.ndarray | None = None  # z − z0 of the stage that reached it
    step_load: np.ndarray | None = None  # that stage's change of target
    step_dofs: object = None  # the DofMap of ``step``


@dataclass
class StageResult:
    converged: bool
    iterations: int
    residual: float
    reason: str = ""
    equilibrium: Equilibrium | None = None
    jump_ratio: float = 0.0  # |converged − predicted strain increment| / |predicted|
    history: list = field(default_factory=list)
    last_state: object = None  # the last Newton state (a failed stage: where it gave up)
    coarse: int = 0  # pieces kept whole although their slip turn exceeds path_tolerance
    relaxed: bool = False  # reached by relaxation (newton.relax) through a snap-through
    relax_failure: str = ""  # a failed stage: why its relaxation found no equilibrium either
    departed: int = 0  # unstable equilibria left by relaxation on the way (path.leave_unstable)
    events: int = 0  # contact events located inside the stage (path.by_events)


@dataclass
class Timing:
    """Totals over a run for meta["timing"] (seconds and counts)."""

    evaluate_s: float = 0.0
    assemble_s: float = 0.0
    iterations: int = 0
    modified_steps: int = 0  # iterations taken by the compiled modified-Newton loop
    # the compiled Newton loop of dense systems (gem.solver.dense_newton): its evaluations,
    # assemblies, factorisations and solves together, not in the three above
    newton_loop_s: float = 0.0


class Workspace:
    """What a path keeps between stages: the unknowns' map, the linear solver, the timing,
    and the scatter pattern of the last candidate list (rebuilt only when the list changes)."""

    def __init__(self, dofs: assembly.DofMap, linear: LinearSolver, make_dofs=None):
        self.dofs, self.linear, self.timing = dofs, linear, Timing()
        self._make_dofs = make_dofs  # frozen (N,) bool -> DofMap
        self.frozen: np.ndarray | None = None  # detached spheres (outside the unknowns)
        self._pairs: np.ndarray | None = None
        self._pattern: assembly.ReducedPattern | None = None
        self.patterns_built = 0
        self._candidates: np.ndarray | None = None
        self._u_built: np.ndarray | None = None
        self.candidate_builds = 0
        # a packing with no contact: the strain that closed its first gap (gem.solver.path)
        self.closing_strain: float | None = None

    def candidates(self, model: Model, settings: Settings, eq: Equilibrium) -> np.ndarray:
        """The candidate list, rebuilt only when a sphere has moved far enough since the last
        build that a pair outside it could touch (a Verlet list): an outside pair had a gap
        of at least margin·(ri + rj) ≥ 2·margin·r_min then, and closes by at most twice the
        largest displacement. Pairs in the list that do not touch carry no force and no
        history, so keeping them changes nothing."""
        if self._candidates is None or not self.still_complete(model, settings, eq.u):
            self._candidates = candidate_pairs(eq.pos, model.radius, settings.candidate_margin)
            self._u_built = eq.u.copy()
            self.candidate_builds += 1
        return self._candidates

    def still_complete(self, model: Model, settings: Settings, u: np.ndarray) -> bool:
        """No pair outside the candidate list can be touching at displacements ``u``."""
        if self._u_built is None:
            return False
        skin = (settings.candidate_margin - model.law.touch_tol) * model.r_min
        moved = np.abs(u - self._u_built).max() * SQRT3 if len(u) else 0.0
        return bool(moved < 0.9 * skin)

    def set_frozen(self, frozen: np.ndarray) -> None:
        """New set of spheres held outside the unknowns: new map, pattern and factorisation."""
        self.dofs = self._make_dofs(frozen)
        self.frozen = np.asarray(frozen, bool).copy()
        self._pairs = self._pattern = None
        self.linear.key = None

    def extend(self, pairs: np.ndarray) -> None:
        """Pairs found touching outside the list join it (the list stays valid)."""
        self._candidates = pairs

    def pattern(self, pairs: np.ndarray) -> assembly.ReducedPattern:
        if self._pairs is None or not same_pairs(self._pairs, pairs):
            self._pattern = assembly.ReducedPattern(self.dofs, pairs)
            self._pairs = pairs
            self.patterns_built += 1
            self._pattern.serial = self.patterns_built
        return self._pattern


def candidate_pairs(pos, radius, margin):
    from gem.core.packing import contact_pairs

    pairs, _ = contact_pairs(pos, radius, margin)
    return pairs


def touching_pairs(pos, radius, touch_tol):
    """Pairs touching or overlapping in a converged configuration (new-contact check)."""
    return candidate_pairs(pos, radius, touch_tol)


def pair_keys(pairs: np.ndarray, n: int) -> np.ndarray:
    return pairs[:, 0].astype(np.int64) * n + pairs[:, 1]


def same_pairs(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two candidate lists are the same (most stages keep the list object itself)."""
    return a is b or (len(a) == len(b) and np.array_equal(a, b))


def match_pairs(old: np.ndarray, pairs: np.ndarray, n: int):
    """Where each pair of ``pairs`` is in the list ``old``: (found (m,) bool, the old indices
    of the found ones)."""
    hit = np.zeros(len(pairs), bool)
    if not (len(old) and len(pairs)):
        return hit, np.zeros(0, np.int64)
    old_key, new_key = pair_keys(old, n), pair_keys(pairs, n)
    order = np.argsort(old_key)
    loc = np.minimum(np.searchsorted(old_key[order], new_key), len(old_key) - 1)
    hit = old_key[order][loc] == new_key
    return hit, order[loc[hit]]


def carry_history(old: Equilibrium, pairs: np.ndarray, n: int, sliding: bool = False):
    """Tangential force and normal of the new candidate list, from the old one by pair key
    (and, with ``sliding``, whether the pair slid at ``old``)."""
    if same_pairs(old.pairs, pairs):
        # the same list (most stages): no search
        ft, normal = old.ft.copy(), old.normal.copy()
        if not sliding:
            return ft, normal
        if old.contacts is None:
            return ft, normal, np.zeros(len(pairs), bool)
        return ft, normal, old.contacts.sliding.copy()
    ft = np.zeros((len(pairs), 3))
    slid = np.zeros(len(pairs), bool)
    branch = old.pos[pairs[:, 1]] - old.pos[pairs[:, 0]]
    normal = branch / np.linalg.norm(branch, axis=1)[:, None]
    hit, at = match_pairs(old.pairs, pairs, n)
    ft[hit] = old.ft[at]
    normal[hit] = old.normal[at]
    if sliding and old.contacts is not None:
        slid[hit] = old.contacts.sliding[at]
    return (ft, normal, slid) if sliding else (ft, normal)


def weights(model: Model, strain, small: bool):
    """W_k with σ_kk = Q_k / W_k, and dW_k/dε_j."""
    if small:
        return np.full(3, model.volume0), np.zeros((3, 3))
    # as Python floats: the same IEEE products as numpy's, without its scalar overhead
    o0, o1, o2 = (1.0 - np.asarray(strain, float)).tolist()
    v = model.volume0
    W = v * np.array([o1 * o2, o0 * o2, o0 * o1])
    dW = -v * np.array([[0.0, o2, o1], [o2, 0.0, o0], [o1, o0, 0.0]])
    return W, dW


@dataclass
class StageState:
    """One evaluation of the stage residual at z."""

    pos: np.ndarray
    u: np.ndarray
    strain: np.ndarray
    contacts: kinematics.ContactState
    fc: np.ndarray  # (m,12) contact generalised forces
    Q: np.ndarray  # boundary virial
    residual: np.ndarray  # [R; G]
    norm: float
    pairs: np.ndarray  # the candidate list evaluated
    # Newton's sliding set (StageProblem.newton_sliding), computed once per state
    newton_sliding: np.ndarray | None = None


class StageProblem:
    """Residual and Jacobian of one stage on a fixed candidate list (for newton.solve).

    Unknowns z = [free DOFs; ε]. Residual [R; G]: R the reduced generalised forces of the
    free DOFs, G_k = Q_k − target_k W_k(ε) for a stress-controlled axis, ε_k − target_ε_k
    for a strain-controlled one (scaled by the volume so the rows are commensurate).
    """

    def __init__(
        self,
        model: Model,
        settings: Settings,
        ws: Workspace,
        eq: Equilibrium,
        pairs: np.ndarray,
        target: np.ndarray,
        strain_control: np.ndarray | None = None,
        target_strain: np.ndarray | None = None,
    ):
        self.model, self.settings, self.dofs, self.eq = model, settings, ws.dofs, eq
        self.pairs, self.target, self.linear, self.timing = pairs, target, ws.linear, ws.timing
        self.ft_old, self.n_old, self.slid = carry_history(eq, pairs, model.n, sliding=True)
        self.pattern = ws.pattern(pairs)
        self.bidx = model.boundary_index
        self.arm = model.boundary_arm
        self.strain_control = (
            np.zeros(3, bool) if strain_control is None else np.asarray(strain_control, bool)
        )
        self._mixed = bool(self.strain_control.any())  # a strain-controlled axis
        self.target_strain = np.zeros(3) if target_strain is None else target_strain
        self.r_min = model.r_min
        # contacts of detached spheres carry nothing while they are detached: the sphere is
        # out of the model until it rejoins (path.py), so the rest stays in exact balance
        frozen = ws.frozen
        self.silent = frozen[pairs].any(axis=1) if frozen is not None and frozen.any() else None
        # the arrays of the compiled residual (gem.solver.residual), converted once
        self._pairs = np.ascontiguousarray(pairs, np.int64)
        self._free = np.ascontiguousarray(self.dofs.free, np.int64)
        self._target = np.ascontiguousarray(target, np.float64)
        self._target_strain = np.ascontiguousarray(self.target_strain, np.float64)
        self._silent = np.zeros(len(pairs), np.bool_) if self.silent is None else self.silent.copy()
        # Newton's tangent of sliding contacts (newton_contacts)
        beta = settings.sliding_stiffness
        if beta is None:
            beta = 0.0 if ws.linear.dense else SLIDING_STIFFNESS
        self.sliding_stiffness, self._beta, self._last_status = float(beta), 0.0, None
        self._args = None  # the compiled residual's fixed arguments (_trial_args)
        self._dense = None  # and those of the compiled Newton loop (_dense_problem)

    def start(self) -> np.ndarray:
        """z at the last equilibrium (with a prescribed strain already at its target)."""
        z = np.zeros(self.dofs.size)
        z[self.dofs.n_free :] = (
            np.where(self.strain_control, self.target_strain, self.eq.strain)
            if self._mixed
            else self.eq.strain
        )
        return z

    def initial_guess(self) -> np.ndarray:
        """The start, moved along the last stage's step when this stage's change of target
        is that step's, scaled (a secant predictor, second-order accurate on a smooth path:
        random141 starts its shear stages at a residual of 1e-5 instead of 3e-3, and saves
        an iteration in four). Not across a change of the unknowns (a detachment) or of the
        load direction, nor under mixed control. Only Newton's path changes."""
        z = self.start()
        eq = self.eq
        if eq.step is None or eq.step_dofs is not self.dofs or self._mixed or eq.step_load is None:
            return z
        load, last = self.target - eq.target, eq.step_load
        # |x| as np.linalg.norm computes it for a vector (√(x·x)), without its overhead
        along, squared = float(np.dot(load, last)), float(np.dot(last, last))
        norms = math.sqrt(float(np.dot(load, load))) * math.sqrt(squared)
        if norms <= 0.0 or along < (1.0 - 1e-9) * norms:
            return z
        return z + (along / squared) * eq.step

    def _trial_args(self) -> tuple:
        """The arguments of the compiled residual after z (fixed for the problem)."""
        if self._args is None:
            model, law, pattern = self.model, self.model.law, self.pattern
            self._args = (
                self.dofs.n_free,
                self._free,
                self.bidx,
                self.arm,
                self.eq.u,
                self.eq.strain,
                model.ref_pos,
                self._pairs,
                model.radius,
                self.ft_old,
                self.n_old,
                float(law.kn),
                float(law.kt),
                float(law.mu),
                float(law.touch_tol),
                bool(self.settings.small),
                bool(self.dofs.rotations),
                self._silent,
                pattern.vec_col,
                pattern.vec_coef,
                pattern.vec_src,
                pattern.size,
                self._target,
                self.strain_control,
                self._target_strain,
                float(model.volume0),
                float(model.p_scale),
                float(self.r_min),
            )
        return self._args

    def _state(self, z, out) -> StageState:
        """The state of the compiled residual's outputs ``out`` at z."""
        u, fc, Q, res, norm = out[0], out[13], out[14], out[15], out[16]
        return StageState(
            self.model.ref_pos + u,
            u,
            z[self.dofs.n_free :],
            kinematics.ContactState(*out[1:13]),
            fc,
            Q,
            res,
            norm,
            self.pairs,
        )

    def evaluate(self, z) -> StageState:
        t = time.perf_counter()
        out = residual.trial_state(np.asarray(z, np.float64), *self._trial_args())
        self.timing.evaluate_s += time.perf_counter() - t
        return self._state(z, out)

    def line_search(self, z, dz, r, first, halvings, fallback_halvings):
        """newton.backtrack's halved steps from k = ``first`` (the full step refused),
        compiled (gem.solver.line_search): (α, the state at z + α dz, k)."""
        t = time.perf_counter()
        alpha, k, zt, out = line_search.halvings(
            np.asarray(z, np.float64),
            np.asarray(dz, np.float64),
            float(r),
            int(first),
            int(halvings),
            int(fallback_halvings),
            self._trial_args(),
        )
        self.timing.evaluate_s += time.perf_counter() - t
        return alpha, self._state(zt, out), k

    def modified_steps(self, z, state: StageState, linear, settings, iterations_left, steps_left):
        """Newton's modified steps with the linear solver's kept dense factor, compiled
        (gem.solver.modified_newton), from z while they contract and keep the statuses of
        ``state`` (whose tangent key is the factor's). None without a dense factor.

        Returns (norms of the accepted states, first step, z, state, whether the step from
        that state was tried and failed): with no step accepted, z and state are the given
        ones."""
        factor = linear.dense_factor()
        if factor is None or steps_left <= 0 or iterations_left <= 0:
            return None
        lu, piv1 = factor
        t = time.perf_counter()
        code, accepted, norms, first, z_new, solves, out = modified_newton.steps(
            np.asarray(z, np.float64),
            state.residual,
            float(state.norm),
            lu,
            piv1,
            state.contacts.active,
            self.newton_sliding(state),
            self.slid,
            float(self.model.law.mu),
            AT_LIMIT,
            self.dofs.n_free,
            float(self.r_min),
            self.eq.strain,
            float(self.settings.max_strain_increment),
            float(settings.tolerance),
            float(settings.contraction),
            int(iterations_left),
            int(steps_left),
            self._trial_args(),
        )
        linear.solves += solves
        self.timing.evaluate_s += time.perf_counter() - t
        self.timing.modified_steps += accepted
        failed = code != modified_newton.STOPPED
        if accepted == 0:
            return norms, None, z, state, failed
        new_state = self.evaluate(z_new) if failed else self._state(z_new, out)
        return norms, first, z_new, new_state, failed

    def _dense_problem(self) -> tuple:
        """The fixed arrays and numbers of gem.solver.dense_newton's loops (made once)."""
        if self._dense is not None:
            return self._dense
        _, dw = weights(self.model, self.eq.strain, True)
        law = self.model.law
        self._dense = (
            np.ascontiguousarray(dw),
            self._target,
            self.strain_control,
            float(self.model.volume0),
            float(self.model.p_scale),
            bool(self.settings.small),
            self.slid,
            float(law.kn),
            float(law.kt),
            float(law.mu),
            AT_LIMIT,
            self.dofs.n_free,
            float(self.r_min),
            self.eq.strain,
            float(self.settings.max_strain_increment),
            self.pattern.cols,
            self.pattern.coef,
            bool(self.dofs.rotations),
            self._trial_args(),
        )
        return self._dense

    def _compiled(self, linear) -> bool:
        """Whether gem.solver.dense_newton can take this problem's solves: the dense linear
        solver and no sliding stiffness β (a Python-loop feature of sparse systems)."""
        return dense_newton.ENABLED and linear.kind == "lapack-lu" and not self.sliding_stiffness

    def _take_back(self, linear, counts, factor, key, t) -> None:
        """The compiled loop's counts, its last factor and key, and its time."""
        factorizations, regularised, solves = counts
        linear.factorizations += factorizations
        linear.regularised += regularised
        linear.solves += solves
        if factorizations:
            lu, piv1, have = factor
            linear.keep_dense_factor(lu.T if have else None, piv1, key)
        self.timing.newton_loop_s += time.perf_counter() - t

    def _result(self, code, z, out, it, history, first, settings, stall_message):
        """newton.NewtonResult of a compiled loop's end, worded as newton.solve / relax."""
        state = self._state(z, out)
        r = float(history[-1])
        if code == dense_newton.STRAIN_JUMP:
            reason = self.stop_reason(z, state)
        else:
            reason = END_WORDS[code] if code in END_WORDS else stall_message(code, r)
        converged = code == dense_newton.CONVERGED
        if not converged and settings.deadline is not None and time.monotonic() > settings.deadline:
            reason = "wall-clock limit"  # checked once the loop is back (a solve is short)
        return newton.NewtonResult(converged, z, state, it, r, reason, first, history.tolist())

    def solve_compiled(self, z0, settings, linear) -> newton.NewtonResult | None:
        """newton.solve from z0 in one compiled call (gem.solver.dense_newton); None when it
        cannot take the solve (:meth:`_compiled`). The kept factor, its key and the counters
        are handed over and taken back, so modified Newton goes on across calls as in the
        Python loop."""
        if not self._compiled(linear):
            return None
        t = time.perf_counter()
        z = np.array(z0, np.float64)
        kept_status = self._key_status(linear.key) if settings.reuse_factor else None
        key_valid = kept_status is not None
        if not key_valid:
            kept_status = np.zeros(len(self.pairs), np.int8)
        factor = linear.dense_factor()
        lu = np.ascontiguousarray(factor[0].T) if factor else np.zeros((0, 0))
        piv1 = factor[1] if factor else np.zeros(0, np.int32)
        (code, z, out, it, history, first, lu, piv1, status, have, valid, *counts) = (
            dense_newton.solve(
                z,
                lu,
                piv1,
                kept_status,
                factor is not None,
                bool(key_valid),
                float(settings.tolerance),
                int(settings.max_iterations),
                int(settings.stall_iterations),
                float(settings.contraction),
                int(settings.line_search_halvings),
                int(settings.fallback_halvings),
                bool(settings.reuse_factor),
                self._dense_problem(),
            )
        )
        modified = counts.pop()
        self.timing.modified_steps += modified
        self._take_back(linear, counts, (lu, piv1, have), self._key(status) if valid else None, t)

        def stall_message(code, r):
            if code == dense_newton.MAX_ITERATIONS:
                return f"no convergence in {settings.max_iterations} iterations (residual {r:.2e})"
            return (
                f"no progress in {settings.stall_iterations} iterations (residual {r:.2e}, "
                f"best {history.min():.2e})"
            )

        first = first if len(first) else None
        return self._result(code, z, out, it, history, first, settings, stall_message)

    def relax_compiled(self, z0, settings, linear, depart) -> newton.NewtonResult | None:
        """newton.relax from z0 in one compiled call (gem.solver.dense_newton); None when it
        cannot take the relaxation (:meth:`_compiled`). The pseudo-mass comes from the
        first Jacobian as in newton.relax (its median is numpy's)."""
        if not self._compiled(linear):
            return None
        t = time.perf_counter()
        z = np.array(z0, np.float64)
        out = residual.trial_state(z, *self._trial_args())
        mass = np.asarray(self.damping(self.jacobian(z, self._state(z, out)).diagonal()), float)
        delta = 1.0 if depart is None else newton.DEPART_STEP / depart
        lo, hi = newton.RELAX_STEP_RANGE[0], settings.relax_growth
        (code, z, out, it, history, since, lu, piv1, have, *counts) = dense_newton.relax(
            z,
            out,
            mass,
            float(delta),
            depart is not None,
            newton.DEPART_RISE,
            float(settings.tolerance),
            int(settings.relax_iterations),
            int(settings.relax_stall),
            float(lo),
            float(hi),
            newton.RELAX_STEP_MAX,
            self._dense_problem(),
        )
        self._take_back(linear, counts, (lu, piv1, have), None, t)

        def stall_message(code, r):
            if code == dense_newton.MAX_ITERATIONS:
                n = settings.relax_iterations
                return f"no rest in {n} pseudo-time steps (residual {r:.2e})"
            best_at = since + int(np.argmin(history[since:]))
            return (
                f"no rest: the residual has not fallen below {history[best_at]:.2e} in "
                f"{settings.relax_stall} pseudo-time steps (residual {r:.2e})"
            )

        return self._result(code, z, out, it, history, None, settings, stall_message)

    def jacobian(self, z, state: StageState):
        """d[R; G]/dz: −TᵀKT on the free rows; TᵀKT − target·dW/dε on the stress rows."""
        return self._matrix(state, self.newton_contacts(state), self.linear.dense)

    def preconditioner(self, z, state: StageState):
        """A positive definite companion of the Jacobian for an AMG hierarchy
        (gem.solver.linear.AmgPreconditioner): the same contacts, each with
        kn n n + k (I − n n), k = kt sticking and SLIDING_STIFFNESS·kt sliding (and the
        rotating-normal term, fn/ℓ ≪ kn). The symmetric part of the consistent sliding tangent is
        indefinite (its μ kn t nᵀ coupling), and smoothed aggregation built on it does not
        converge (random10k's first stage); the Krylov iteration runs on the Jacobian."""
        cs = state.contacts
        law = self.model.law
        k = np.where(self.newton_sliding(state), SLIDING_STIFFNESS * law.kt, law.kt)
        return self._matrix(state, kinematics.spring_tangent(cs, law.kn, k), dense=False)

    def _matrix(self, state: StageState, contacts: kinematics.ContactState, dense: bool):
        t = time.perf_counter()
        nf = self.dofs.n_free
        _, dW = weights(self.model, state.strain, self.settings.small)
        block = -self.target[:, None] * dW
        zero_rows = None
        if self.strain_control.any():
            # a strain-controlled row is ε_k − target (scaled): no contact entries, unit diagonal
            zero_rows = np.zeros(self.dofs.size, np.bool_)
            zero_rows[nf + np.flatnonzero(self.strain_control)] = True
            block = block.copy()
            block[self.strain_control] = 0.0
            scaled = np.zeros((3, 3))
            scaled[self.strain_control, self.strain_control] = (
                self.model.volume0 * self.model.p_scale
            )
            block += scaled
        J = self.pattern.matrix(
            contacts, self.dofs.rotations, block, dense=dense, zero_rows=zero_rows
        )
        self.timing.assemble_s += time.perf_counter() - t
        return J

    def continued_sliding(self, cs: kinematics.ContactState) -> np.ndarray:
        """Contacts that slid at the last equilibrium and sit on the Coulomb limit here
        without exceeding it (|ft trial| ≥ (1 − AT_LIMIT) μ fn): a stage's initial point
        puts every sliding contact exactly there, with no increment yet to exceed it, so
        the consistent tangent would call it sticking and Newton's first step would treat
        it as elastic. Under continued loading it slides on (random141: two factorisations
        per stage, one for the sticking tangent at the start and one for the sliding one
        after the first step). Newton takes the sliding tangent for these contacts (only
        its path changes: the residual is untouched)."""
        if not self.slid.any():
            return np.zeros(len(cs.fn), bool)
        candidates = self.slid & ~cs.sliding & (cs.fn > 0)
        if not candidates.any():
            return candidates
        trial = np.linalg.norm(cs.ft_trial[candidates], axis=1)
        at = candidates.copy()
        at[candidates] = trial >= (1.0 - AT_LIMIT) * self.model.law.mu * cs.fn[candidates]
        return at

    def newton_sliding(self, state: StageState) -> np.ndarray:
        """The contacts sliding in Newton's tangent: sliding, or :meth:`continued_sliding`."""
        if state.newton_sliding is None:
            cs = state.contacts
            state.newton_sliding = cs.sliding | self.continued_sliding(cs)
        return state.newton_sliding

    def newton_contacts(self, state: StageState) -> kinematics.ContactState:
        """The contact tangents Newton uses: the consistent ones, with two exceptions that
        change only Newton's path (the residual, so the equilibrium, is untouched).

        - Contacts continuing to slide from the last equilibrium (:meth:`continued_sliding`)
          get the sliding tangent, with the slip direction of their trial force.
        - A sliding contact keeps β·kt of tangential stiffness (β = ``sliding_stiffness``)
          while the contact statuses change; β falls tenfold at every Jacobian whose
          statuses equal the last one's and is 0 once below 1e-6 of its start (then Newton
          is exact again). Why: a sphere whose contacts slide has (nearly) no stiffness in
          the slip directions, and its huge step, scaled down by limit_step, stalls every
          other sphere (random10k's first consolidation stage: no convergence in 40
          iterations at any of 5 sub-steps)."""
        cs = state.contacts
        sliding = self.newton_sliding(state)
        at = sliding & ~cs.sliding
        D = cs.D
        if at.any():
            law = self.model.law
            n = cs.normal[at]
            t = cs.ft_trial[at] / np.linalg.norm(cs.ft_trial[at], axis=1)[:, None]
            P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
            D = D.copy()
            D[at] = (
                law.kn * n[:, :, None] * n[:, None, :]
                + law.mu * law.kn * t[:, :, None] * n[:, None, :]
                + law.kt * (P - t[:, :, None] * t[:, None, :])
            )
        beta0 = self.sliding_stiffness
        if beta0 > 0.0 and sliding.any():
            status = cs.active.astype(np.int8) + 2 * sliding.astype(np.int8)
            same = self._last_status is not None and np.array_equal(status, self._last_status)
            self._beta = 0.1 * self._beta if same else beta0
            self._last_status = status
            if self._beta >= 1e-6 * beta0:
                n = cs.normal[sliding]
                D = D.copy() if D is cs.D else D
                D[sliding] += (self._beta * self.model.law.kt) * (
                    np.eye(3)[None] - n[:, :, None] * n[:, None, :]
                )
        if D is cs.D:
            return cs
        return kinematics.ContactState(**{**cs.__dict__, "D": D})

    def tangent_key(self, state: StageState) -> bytes:
        """Same candidate list (pattern) and same stick/slip/open status of every contact
        in Newton's tangent (newton_contacts)."""
        status = state.contacts.active.astype(np.int8) + 2 * self.newton_sliding(state).astype(
            np.int8
        )
        return self._key(status)

    def _key(self, status: np.ndarray) -> bytes:
        """The tangent key of the (int8) contact statuses ``status``."""
        return b"%d:" % self.pattern.serial + status.tobytes() + self.strain_control.tobytes()

    def _key_status(self, key) -> np.ndarray | None:
        """The contact statuses of ``key`` if it is a tangent key of this problem (same
        pattern and strain control), else None."""
        prefix, suffix = b"%d:" % self.pattern.serial, self.strain_control.tobytes()
        m = len(self.pairs)
        if not (
            isinstance(key, bytes)
            and len(key) == len(prefix) + m + len(suffix)
            and key.startswith(prefix)
            and key.endswith(suffix)
        ):
            return None
        return np.frombuffer(key, np.int8, m, len(prefix)).copy()

    def damping(self, diagonal: np.ndarray) -> np.ndarray:
        """The pseudo-mass of a relaxation (newton.relax), from the Jacobian's ``diagonal``
        at its start and with its signs: the same drag on every free DOF — the median of
        the free diagonal, a typical sphere's contact stiffness — as damped DEM slows every
        sphere alike; on the strain
        rows the Jacobian's own diagonal (the boundary's stiffness, as a DEM servo moves the
        walls by the stress error over a modulus). Why not the Jacobian's diagonal on the
        free rows too: a sphere losing its contacts then loses its drag, races ahead, and
        limit_step shrinks everybody's step with it (random141 with kn = 3000: 322 steps
        against 16; with iso_increment = 0.004 no rest in 1000 steps against 82)."""
        d = np.array(diagonal, float)
        nf = self.dofs.n_free
        if nf:
            # free rows of the Jacobian are −TᵀKT: a negative diagonal
            d[:nf] = -(np.median(np.abs(d[:nf])) or self.model.law.kn)
        rows = d[nf:]
        d[nf:] = np.where(rows > 0, rows, np.abs(rows).max() or 1.0)
        return d

    def limit_step(self, z, dz):
        # keep one iteration from throwing a sphere across the cell
        nf = self.dofs.n_free
        step = np.abs(dz[:nf]).max() if nf else 0.0
        if step > 0.25 * self.r_min:
            dz = dz * (0.25 * self.r_min / step)
        return dz

    def stop_reason(self, z, state: StageState) -> str:
        limit = self.settings.max_strain_increment
        if np.abs(state.strain - self.eq.strain).max() > limit:
            return f"strain jump above {limit:g}"
        return ""


def at_rest(model: Model, settings: Settings, ws: Workspace, eq: Equilibrium, target):
    """The stage problem from ``eq`` towards ``target`` (a path.StageTarget: stresses and
    strain control) on eq's own pairs, with its start (eq at rest) and the state there:
    what a look from an equilibrium along the next load needs (its tangent step, its
    stability)."""
    prob = StageProblem(
        model, settings, ws, eq, eq.pairs, target.stress, target.strain_control, target.strain
    )
    z = prob.start()
    return prob, z, prob.evaluate(z)


# The disturbance of an unstable rest point that a departure starts from (solve_stage's
# depart), in units of the smallest radius along a mode scaled to 1: far below any
# overlap (1e-4 r and more on the shipped scenes), far above round-off
DISTURBANCE = 1e-8
MAX_CANDIDATE_EXTENSIONS = 50
AT_LIMIT = 1e-9  # relative distance to the Coulomb limit of a contact that slides on
# β of StageProblem.newton_contacts for sparse systems: random1k's first consolidation
# stage (0 → 1 kgf/cm²) converges in 13–18 iterations without sub-steps for β = 0.005–0.02
# (β = 0: 242 iterations, 11 sub-steps; β = 0.002: no convergence; β = 0.5: linear, slow)
SLIDING_STIFFNESS = 0.01


def solve_stage(
    model: Model,
    settings: Settings,
    ws: Workspace,
    eq: Equilibrium,
    target: np.ndarray,
    *,
    strain_control: np.ndarray | None = None,
    target_strain: np.ndarray | None = None,
    relax: bool = False,
    depart: tuple[float, np.ndarray] | None = None,
    patient: bool = False,
) -> StageResult:
    """Newton–Raphson from ``eq`` to the equilibrium with normal stresses ``target``;
    ``relax``: relaxation (newton.relax) from ``eq`` instead, an equilibrium that need not
    continue the last one (so the snap-through test below does not apply), with the slower
    schedule newton.PATIENT_RELAX if ``patient``; ``depart``
    (with ``relax``): ``eq`` is an unstable rest point at ``target`` and (rate, mode) its
    fastest-growing mode (gem.solver.stability): the relaxation starts from ``eq`` disturbed
    by DISTURBANCE·r_min along the mode, so the motion leaves it as damped motion would.

    The candidate list (pairs within ``candidate_margin`` at the start) is extended by every
    contact found closed in the converged state outside it, and the stage is solved again
    on the extended list, until no contact is missing: the forces returned always belong
    to the returned list (the list only grows, so this ends; a bound gives a clear reason).
    """
    n = model.n
    pairs = ws.candidates(model, settings, eq)
    opts = newton.NewtonSettings(
        settings.tolerance,
        settings.max_iterations,
        reuse_factor=settings.reuse_factor,
        deadline=settings.deadline,
    )
    if patient:
        opts = replace(opts, **newton.PATIENT_RELAX)
    iterations = 0
    for _extension in range(MAX_CANDIDATE_EXTENSIONS + 1):
        prob = StageProblem(model, settings, ws, eq, pairs, target, strain_control, target_strain)
        # relaxation: from rest at the last equilibrium; Newton: from the predictor (the
        # retry below has the same: same eq, target, unknowns)
        z0 = prob.start() if relax else prob.initial_guess()
        if relax and depart is not None:
            rate, mode = depart
            res = newton.relax(prob, z0 + DISTURBANCE * model.r_min * mode, opts, ws.linear, rate)
        elif relax:
            res = newton.relax(prob, z0, opts, ws.linear)
        else:
            res = newton.solve(prob, z0, opts, ws.linear)
        iterations += res.iterations
        ws.timing.iterations += res.iterations
        stalled = not res.converged and res.reason.startswith("no convergence")
        if stalled and not prob.sliding_stiffness and not relax:
            # Newton stalled, typically cycling between stick and slide at contacts sitting
            # at the Coulomb limit: once more with sliding contacts keeping some tangential
            # stiffness in Newton's tangent while statuses change (newton_contacts)
            sticky = replace(settings, sliding_stiffness=SLIDING_STIFFNESS)
            retry = StageProblem(
                model, sticky, ws, eq, pairs, target, strain_control, target_strain
            )
            again = newton.solve(retry, z0, opts, ws.linear)
            iterations += again.iterations
            ws.timing.iterations += again.iterations
            if again.converged:
                prob, res = retry, again
        if not res.converged:
            return StageResult(
                False,
                iterations,
                float(res.residual) if np.isfinite(res.residual) else 1e300,
                res.reason,
                history=res.history,
                last_state=res.state,
            )
        st: StageState = res.state
        nf = ws.dofs.n_free
        # the tangent's strain increment from eq (with a prescribed strain's jump, if any)
        step = res.first_step[nf:] if res.first_step is not None else np.zeros(3)
        predicted = z0[nf:] + step - eq.strain
        jump = np.abs(st.strain - eq.strain - predicted).max()
        # scale: the tangent's prediction, floored by the secant estimate (relative stress
        # step × current strain) so that a step the tangent predicts as ~0 is not a "snap"
        W0, _ = weights(model, eq.strain, settings.small)
        secant = np.abs(target - eq.Q / W0).max() / model.p_scale * np.abs(eq.strain).max()
        jump_ratio = jump / max(np.abs(predicted).max(), secant, 1e-300)
        if jump_ratio > settings.jump_factor and not relax:
            # the equilibrium found is not the continuation of the last one: a snap-through
            # (past a limit point under stress control), i.e. no quasi-static path to it
            return StageResult(
                False,
                iterations,
                float(res.residual),
                f"equilibrium jump: strain off the tangent prediction by {jump:.3g} "
                f"({jump_ratio:.3g}x)",
                jump_ratio=jump_ratio,
                history=res.history,
                last_state=res.state,
            )
        if settings.small or ws.still_complete(model, settings, st.u):
            break
        # contacts closing between spheres that were not candidates: extend and redo
        fresh = touching_pairs(st.pos, model.radius, model.law.touch_tol)
        missing = ~np.isin(pair_keys(fresh, n), pair_keys(pairs, n))
        if not missing.any():
            break
        pairs = np.unique(np.vstack([pairs, fresh[missing]]), axis=0)
        ws.extend(pairs)
    else:
        return StageResult(
            False,
            iterations,
            float(res.residual),
            f"contacts kept closing outside the candidate list after "
            f"{MAX_CANDIDATE_EXTENSIONS} extensions",
        )
    cs = st.contacts
    work = eq.work + float(np.sum(0.5 * (eq.Q + st.Q) * (st.strain - eq.strain)))
    # plastic work of the Coulomb corrector: |ft| times the slip it removed
    diss = eq.dissipation + float(np.sum(model.law.mu * cs.fn * cs.slip))
    new = Equilibrium(
        pos=st.pos,
        u=st.u,
        strain=st.strain.copy(),
        pairs=pairs,
        ft=cs.ft.copy(),
        normal=cs.normal.copy(),
        dissipation=diss,
        work=work,
        Q=st.Q.copy(),
        contacts=cs,
        target=np.array(target, float),
        # the secant predictor of the next stage (initial_guess); not a snap-through's jump
        step=None if relax else res.z - prob.start(),
        step_load=None if eq.target is None else target - eq.target,
        step_dofs=ws.dofs,
    )
    return StageResult(
        True,
        iterations,
        float(res.residual),
        "",
        new,
        float(jump_ratio),
        res.history,
        relaxed=relax,
    )


def stress_strain_tangent(model: Model, settings: Settings, ws: Workspace, eq: Equilibrium):
    """The 3×3 tangent dσ/dε of the assembly at an equilibrium, with the internal DOFs
    condensed out (Schur complement), for its own contact statuses and for all contacts
    sticking (the elastic one). Returns (smallest eigenvalue of the symmetric part of each,
    in stress units). Under stress control the path has a limit point (a peak) where the
    first one reaches zero. Also returns, for systems up to 3000 internal unknowns, the
    smallest eigenvalue of the symmetric part of the internal stiffness (negative: the
    internal DOFs alone are unstable — a bifurcation, not visible in the 3×3 tangent)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    nf = ws.dofs.n_free
    pattern = assembly.ReducedPattern(ws.dofs, eq.pairs)
    W, dW = weights(model, eq.strain, settings.small)
    target = eq.Q / W
    cs = eq.contacts
    out = []
    internal_min = None
    for elastic in (False, True):
        state = cs
        if elastic:
            state = kinematics.spring_tangent(cs, model.law.kn, model.law.kt)
        J = pattern.matrix(state, ws.dofs.rotations, -target[:, None] * dW, dense=False)
        Jff, Jfs, Jsf, Jss = J[:nf, :nf], J[:nf, nf:], J[nf:, :nf], J[nf:, nf:].toarray()
        if not elastic and 0 < nf <= 3000:
            Kff = -Jff.toarray()
            internal_min = float(np.linalg.eigvalsh(0.5 * (Kff + Kff.T)).min())
        try:
            X = spla.splu(Jff.tocsc()).solve(Jfs.toarray()) if nf else np.zeros((0, 3))
        except RuntimeError:  # singular internal stiffness: a mechanism
            out.append(0.0)
            continue
        S = (Jss - (sp.csr_matrix(Jsf) @ X)) / W[:, None]
        out.append(float(np.linalg.eigvalsh(0.5 * (S + S.T)).min()))
    return out[0], out[1], internal_min
