"""Newton–Raphson with a backtracking line search; it knows no physics.

A *problem* supplies (as DOLFINx splits NonlinearProblem from NewtonSolver):

- ``evaluate(z) -> state`` with ``state.residual`` (vector) and ``state.norm`` (the
  scaled residual norm the tolerance applies to);
- ``jacobian(z, state)`` (dense array or sparse matrix, as the linear solver wants);
- ``limit_step(z, dz) -> dz`` (a bound on one step) and ``stop_reason(z, state) -> str``
  ("" to go on): the problem's own reasons to give up early;
- ``tangent_key(state) -> bytes``: equal keys promise nearly equal Jacobians (for the
  stage problem: same candidate list and same stick/slip/open status of every contact);
- optionally ``preconditioner(z, state)``: a symmetric positive definite matrix for an
  iterative linear solver to build its preconditioner on (PETSc's P beside A);
- for :func:`relax` only, ``damping(diagonal)``: the diagonal of a pseudo-mass matrix, with
  the signs of the Jacobian's diagonal (given: the one at the start).

Modified Newton (``reuse_factor``): while the key stays the one of the factorisation
kept by the linear solver — across iterations *and* calls — a step is one
back-substitution with that factor; it is kept when the residual falls by
``contraction`` at least, otherwise the Jacobian is assembled and factorised afresh.
So a stage whose contact statuses do not change costs a few back-substitutions. When
the key differs, the Jacobian is assembled and handed to ``linear.solve_near`` if the
solver has it (gem.solver.linear: GMRES preconditioned with the kept sparse factor, a
refactorisation only when that stalls), else factorised.

The solver returns the last state, so the caller never recomputes it.

:func:`relax` is the other solver: pseudo-transient continuation, for a problem whose
solution is not reached along Newton's path (a snap-through).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class NewtonSettings:
    tolerance: float
    max_iterations: int
    # 2^-20 of a step: a step capped at a quarter radius (StageProblem.limit_step) shrinks
    # to ~1e-7 r, below the overlaps. With 6 halvings (1/64) Newton could not get back under
    # its residual at a near-mechanism (fcc14 mu_sigma = -0.5 after its z-face spheres
    # detach: every trial point destroyed the contacts at the Coulomb limit) and the path
    # ended at stage 172, 11 stages before YADE and LIGGGHTS
    line_search_halvings: int = 20
    fallback_halvings: int = 5  # the step taken when no point along it lowers the residual
    reuse_factor: bool = True
    contraction: float = 0.1  # a back-substitution step must cut the residual by this
    deadline: float | None = None  # time.monotonic() value
    # Given up when the best residual has not fallen by a tenth in this many iterations.
    # Converged solves of the shipped scenes went at most 8 without (random1k, once in 548;
    # none in fcc14, random141, fcc_block); the failing sub-steps at a peak cycle between
    # contact statuses for all max_iterations (fcc14 μσ = −1: 58 % of its run)
    stall_iterations: int = 15
    # pseudo-time steps of relax(). Its converged solves of random141 from loose starts took
    # 15-82 (kn = 3000-10000, iso_increment = 0.004); at a peak it does not converge at all
    relax_iterations: int = 200
    # ...and it gives up when the residual has not fallen below its least value in this many
    # steps: at a peak the motion flows on and the residual creeps up after the first few
    # steps (fcc14 μσ = −1, the FCC block), while the loose starts waited at most 49 steps
    # for a new least residual (iso_increment = 0.004, while the packing buckles)
    relax_stall: int = 80
    # the largest factor by which the pseudo-time step grows per step (RELAX_STEP_RANGE)
    relax_growth: float = 2.0


@dataclass
class NewtonResult:
    converged: bool
    z: np.ndarray
    state: object
    iterations: int
    residual: float
    reason: str = ""
    first_step: np.ndarray | None = None  # the tangent's step from z0
    history: list = field(default_factory=list)  # residual norm per iteration


FORCING_MAX = 1e-2  # loosest relative linear residual an iterative step may have


def forcing(history: list, tolerance: float) -> float:
    """Relative linear residual an iterative (Krylov) Newton step needs: Eisenstat–Walker
    choice 2, η = 0.5 (r_k / r_{k−1})², at most FORCING_MAX, and no tighter than what still
    takes the next residual below a tenth of the tolerance (0.1 tol / r_k). The linear
    solver floors it at its own KRYLOV_RTOL. The equilibrium test is untouched: only how
    accurately each step solves the linearised problem changes."""
    r = history[-1]
    eta = 0.5 * (r / history[-2]) ** 2 if len(history) > 1 and history[-2] > 0 else FORCING_MAX
    if r > 0:
        eta = max(eta, 0.1 * tolerance / r)
    return float(min(eta, FORCING_MAX))


def linear_rtol(history: list, tolerance: float, linear) -> float:
    """The relative linear residual to ask of an iterative step: :func:`forcing` for GMRES
    preconditioned with a kept factor; for a purely iterative solver (AMG-Krylov: every
    Newton iteration is an assembly and a Krylov solve) straight to what takes the residual
    below a hundredth of the tolerance — a stage is nearly linear between status changes,
    and a few more Krylov iterations cost less than another Newton iteration. (A hundredth:
    the Krylov residual is a 2-norm relative to the right-hand side, Newton's a scaled
    norm; at a tenth, fcc100k's stages ended one step on at 0.98 and 1.02 tolerances.)"""
    if getattr(linear, "iterative", False):
        r = history[-1]
        return float(min(FORCING_MAX, 0.01 * tolerance / r)) if r > 0 else FORCING_MAX
    return forcing(history, tolerance)


def stalled(history: list, window: int) -> bool:
    """True when none of the last ``window`` residuals is below 0.9 × the best before them."""
    if window <= 0 or len(history) <= window:
        return False
    return min(history[-window:]) >= 0.9 * min(history[:-window])


def backtrack(problem, z, dz, r: float, settings: NewtonSettings, resume: int = 0):
    """Backtracking along the Newton step dz from z (residual norm r): contacts opening and
    slips starting make the residual non-smooth, and a full step can overshoot into another
    stick/slip state and cycle there. Try the full step, then halve it until the residual
    decreases (α = 2^-k, k < line_search_halvings). ``resume``: the halvings the last search
    of this solve needed; after a failed full step the search resumes one halving above
    it instead of walking down from 1/2 again. Why: near a peak the tangent is nearly
    singular and every step of a failing solve needs 6–11 halvings (fcc14 μσ = −1: 91 % of
    a run's residual evaluations went to the last stage's failing solves); the full step
    is still tried first, so a search that needs none (every converged solve of the
    `make verify` paths) is unchanged.

    No decrease anywhere: the step is 2^-fallback_halvings of dz all the same (a nearly
    zero step would stall Newton; this one may cross a status change and recover, or run
    away — a strain jump, which the problem's stop_reason reports). Returns (α, the state
    at z + α dz, k)."""
    trial = problem.evaluate(z + dz)
    if trial.norm < r:
        return 1.0, trial, 0
    first = max(1, resume - 1)
    if hasattr(problem, "line_search"):  # the halvings compiled (the same trial points)
        return problem.line_search(
            z, dz, r, first, settings.line_search_halvings, settings.fallback_halvings
        )
    k, fallback = first, (1.0, trial) if settings.fallback_halvings == 0 else None
    while k < settings.line_search_halvings:
        alpha = 0.5**k
        trial = problem.evaluate(z + alpha * dz)
        if trial.norm < r:
            return alpha, trial, k
        if k == settings.fallback_halvings:
            fallback = (alpha, trial)
        k += 1
    if fallback is None:  # resumed below it: evaluate the fallback point itself
        alpha = 0.5**settings.fallback_halvings
        fallback = (alpha, problem.evaluate(z + alpha * dz))
    return fallback[0], fallback[1], settings.fallback_halvings


def finished(problem, z, state, it, history, settings, give_up, first=None):
    """The tests at the top of every iteration of :func:`solve` and :func:`relax`: the
    residual norm appended to ``history``, then a NewtonResult if the solve is over —
    converged, non-finite, the problem's ``stop_reason``, the solver's own ``give_up(r)``
    reason, or the deadline — else None."""
    r = state.norm
    history.append(float(r))
    if not math.isfinite(r):
        return NewtonResult(False, z, state, it, r, "non-finite residual", first, history)
    if r <= settings.tolerance:
        return NewtonResult(True, z, state, it, r, "", first, history)
    reason = problem.stop_reason(z, state) or give_up(r)
    if not reason and settings.deadline is not None and time.monotonic() > settings.deadline:
        reason = "wall-clock limit"
    if reason:
        return NewtonResult(False, z, state, it, r, reason, first, history)
    return None


def solve(problem, z0: np.ndarray, settings: NewtonSettings, linear) -> NewtonResult:
    """Newton from z0. A problem may offer ``solve_compiled(z0, settings, linear)``: this loop
    in compiled code, test for test (None when it cannot take the solve)."""
    if hasattr(problem, "solve_compiled"):
        done = problem.solve_compiled(z0, settings, linear)
        if done is not None:
            return done
    z = np.array(z0, float)
    state = problem.evaluate(z)
    first = None
    history = []
    it = 0
    modified_failed = False
    halvings = 0  # of the last line search's accepted step

    def give_up(r):
        if it >= settings.max_iterations:
            return f"no convergence in {settings.max_iterations} iterations (residual {r:.2e})"
        if stalled(history, settings.stall_iterations):
            return (
                f"no progress in {settings.stall_iterations} iterations (residual {r:.2e}, "
                f"best {min(history):.2e})"
            )
        return ""

    while True:
        ended = finished(problem, z, state, it, history, settings, give_up, first)
        if ended is not None:
            return ended
        r = state.norm
        key = problem.tangent_key(state) if settings.reuse_factor else None
        if key is not None and getattr(linear, "key", None) == key and not modified_failed:
            # the problem's own compiled loop of the steps below, if it has one: it hands
            # back at the first state these tests must see (so the window of stalled()
            # and the iteration limit bound it)
            swept = None
            if hasattr(problem, "modified_steps"):
                window = settings.stall_iterations
                window = window - len(history) if window > 0 else settings.max_iterations
                swept = problem.modified_steps(
                    z, state, linear, settings, settings.max_iterations - it, window
                )
            if swept is not None:
                norms, step, z_swept, state_swept, next_fails = swept
                if len(norms):
                    history.extend(float(v) for v in norms[:-1])  # the last: at the top
                    if first is None:
                        first = step
                    z, state = z_swept, state_swept
                    it += len(norms)
                    # a step from this state was tried and failed: straight to the Jacobian
                    # after the tests at the top
                    modified_failed = next_fails
                    continue
                # no step taken: the back-substitution failed or did not contract
            else:
                rtol = linear_rtol(history, settings.tolerance, linear)
                dz = linear.solve_again(-state.residual, rtol)
                if dz is not None and np.isfinite(dz).all():
                    dz = problem.limit_step(z, dz)
                    trial = problem.evaluate(z + dz)
                    if trial.norm <= settings.contraction * r:
                        if first is None:
                            first = dz.copy()
                        z, state = z + dz, trial
                        it += 1
                        continue
        J = problem.jacobian(z, state)
        if hasattr(linear, "solve_near"):
            # a sparse kept factor of the same pattern preconditions GMRES on J; it
            # refactorises (and records the key) only when that does not converge
            rtol = linear_rtol(history, settings.tolerance, linear)
            precond = None
            if getattr(linear, "iterative", False) and hasattr(problem, "preconditioner"):
                # what an AMG hierarchy is built on, if one is built (assembled only then)
                precond = functools.partial(problem.preconditioner, z, state)
            dz = linear.solve_near(J, -state.residual, key, rtol, precond)
        else:
            linear.key = key
            dz = linear.solve(J, -state.residual)
        if dz is None or not np.isfinite(dz).all():
            return NewtonResult(False, z, state, it, r, "singular stiffness", first, history)
        dz = problem.limit_step(z, dz)
        if first is None:
            first = dz.copy()
        alpha, trial, halvings = backtrack(problem, z, dz, r, settings, halvings)
        z = z + alpha * dz
        state = trial
        it += 1
        modified_failed = False


# The pseudo-time step's factor per step (switched evolution relaxation: the step grows as
# the residual falls and shrinks as it rises, by the residuals' ratio clipped to this range;
# NewtonSettings.relax_growth replaces its upper end)
RELAX_STEP_RANGE = (0.5, 2.0)
RELAX_STEP_MAX = 1e14  # M/δ below round-off of J: a Newton step
# A slower relaxation schedule, for a consolidation stage whose relaxation with the default
# one found no rest (gem.solver.path.reach). random141 loaded first well below the 0.008 its
# overlaps carry as given unloads toward jamming: ~100 of its 266 contacts open in the first
# pseudo-time steps, and with the step allowed to double per step the contacts left chatter
# between statuses at a residual of 1e-2 (iso_increment 0.003-0.005, kn = 20000: no rest in
# 200 steps, nor in 1000). Growing by at most 1.25 per step all of those come to rest, in
# 64-809 steps (measured: iso_increment 0.0025-0.005, kn = 3000-50000)
PATIENT_RELAX = {"relax_growth": 1.25, "relax_iterations": 1000, "relax_stall": 400}
# Departure from an unstable rest point (relax's ``depart``): δ·λ per step, and the rise of
# the residual over its start that shows the motion has left the rest point
DEPART_STEP = 0.5
DEPART_RISE = 10.0


def shifted(J, d):
    """J + diag(d), for a dense array or a sparse matrix (whose pattern has the diagonal)."""
    if isinstance(J, np.ndarray):
        A = J.copy()
        A[np.diag_indices_from(A)] += d
        return A
    return (J + sp.diags(d, format=J.format)).asformat(J.format)


def relax(
    problem, z0: np.ndarray, settings: NewtonSettings, linear, depart: float | None = None
) -> NewtonResult:
    """The equilibrium that the damped motion M ż = −F(z) comes to rest at, from z0:
    pseudo-transient continuation (Kelley & Keyes, SIAM J. Numer. Anal. 35, 1998), for
    when Newton's path has no continuation to it (a snap-through, where damped dynamics
    jumps to another equilibrium). Backward-Euler steps of pseudo-time δ,
    (M/δ + J) Δz = −F, every step taken, since the residual rises while a mechanism moves;
    δ starts at 1 (for M the size of the Jacobian's diagonal, about half a Newton step) and
    is multiplied after every step by the residuals' ratio r_old / r_new clipped to
    RELAX_STEP_RANGE (its upper end ``settings.relax_growth``), so once the motion settles
    the steps become Newton's and converge quadratically. M is the problem's ``damping`` of
    the Jacobian's diagonal at the start (its own choice of drag); the result's equilibrium
    is judged on the unchanged residual and tolerance. Gives up after ``relax_iterations``
    steps, after ``relax_stall`` steps without a new least residual, at the problem's
    stop_reason, or at the deadline.

    ``depart``: z0 is a small disturbance of an unstable rest point along a mode that grows
    at this rate λ (M⁻¹J has the eigenvalue −λ there; in the units of δ). The motion has to move
    away first, and the residual rises while it does: δ is held at DEPART_STEP / λ (each
    step then multiplies the disturbance by 1 / (1 − DEPART_STEP) = 2; a larger δ would
    steer Newton back to the rest point, a smaller one crawl) until the residual has risen
    DEPART_RISE-fold and fallen back below half its peak; from there on, as above, with the
    stall count starting there.

    A problem may offer ``relax_compiled(z0, settings, linear, depart)``: this loop in
    compiled code, step for step (None when it cannot take the relaxation)."""
    if hasattr(problem, "relax_compiled"):
        done = problem.relax_compiled(z0, settings, linear, depart)
        if done is not None:
            return done
    z = np.array(z0, float)
    state = problem.evaluate(z)
    mass = None  # from the first Jacobian's diagonal
    delta = 1.0 if depart is None else DEPART_STEP / depart
    departing = depart is not None
    history: list = []
    it = 0
    since = 0  # the stall window counts from here (the end of a departure)

    def give_up(r):
        if it >= settings.relax_iterations:
            return f"no rest in {settings.relax_iterations} pseudo-time steps (residual {r:.2e})"
        if departing:
            return ""
        best_at = since + int(np.argmin(history[since:]))  # the first of the least residuals
        if it - best_at >= settings.relax_stall:
            return (
                f"no rest: the residual has not fallen below {history[best_at]:.2e} in "
                f"{settings.relax_stall} pseudo-time steps (residual {r:.2e})"
            )
        return ""

    while True:
        ended = finished(problem, z, state, it, history, settings, give_up)
        if ended is not None:
            return ended
        r = state.norm
        J = problem.jacobian(z, state)
        if mass is None:
            mass = np.asarray(problem.damping(J.diagonal()), float)
        A = shifted(J, mass / delta)
        linear.key = None  # a new matrix every step
        precond = None
        if getattr(linear, "iterative", False) and hasattr(problem, "preconditioner"):
            precond = functools.partial(problem.preconditioner, z, state)
        dz = linear.solve(
            A, -state.residual, linear_rtol(history, settings.tolerance, linear), precond
        )
        if dz is None or not np.isfinite(dz).all():
            return NewtonResult(False, z, state, it, r, "singular stiffness", None, history)
        z = z + problem.limit_step(z, dz)
        state = problem.evaluate(z)
        it += 1
        if departing:
            peak = max(history)
            if peak > DEPART_RISE * history[0] and state.norm < 0.5 * peak:
                departing, since = False, it
            continue
        lo, hi = RELAX_STEP_RANGE[0], settings.relax_growth
        delta = min(delta * min(max(r / max(state.norm, 1e-300), lo), hi), RELAX_STEP_MAX)
