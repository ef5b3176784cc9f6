"""Newton's loop and the relaxation for a dense stage system, compiled (the stage problem's
``solve_compiled`` and ``relax_compiled``: gem.solver.newton.solve and relax hand their
work to them when the problem offers them).

On small systems a Newton iteration is a few microseconds of arithmetic in about 250 µs
of Python: fcc14 (39 unknowns) evaluates its residual in 3 µs and factorises its Jacobian
in 10 µs, but each call hands 29 arrays to compiled code and 17 back, and the iteration's
tests, status key, Jacobian glue and LAPACK wrappers are numpy calls on 3-vectors. Near a
peak, where every failing sub-step iterates until the stall window gives up, that was
three quarters of a coarse fcc14 run. Here the whole loop runs in compiled code and
returns once, with the end it reached.

:func:`solve` is :func:`gem.solver.newton.solve` for the dense linear solver, and
:func:`relax` is :func:`gem.solver.newton.relax`, test for test and rounded the same way:
the residual and line search are the compiled ones Python calls
(:func:`gem.solver.residual.trial_state`, :func:`gem.solver.line_search.halvings`), the
modified-Newton run is :func:`gem.solver.modified_newton.steps`, the Jacobian is
assembled by :func:`gem.solver.assembly._assemble` from the tangents of
``StageProblem.newton_contacts`` (each product in numpy's order), and the factorisation
and back-substitution are LAPACK's dgetrf and dgetrs, the routines scipy's wrappers call.
So a run is bit for bit the run of the Python loop (tests/test_dense_newton.py). What it
leaves out is what the dense path does not use: Krylov solves, the sliding stiffness β of
sparse systems, a deadline inside a solve (checked when it returns).
"""

from __future__ import annotations

import llvmlite.binding
import numpy as np
from numba import njit, types
from numba.core.extending import get_cython_function_address

from gem.solver.assembly import _assemble
from gem.solver.line_search import halvings
from gem.solver.modified_newton import (
    STOPPED,
    _newton_sliding,
    back_step,
    limit_step,
    steps,
    strain_jump,
)
from gem.solver.residual import trial_state

llvmlite.binding.add_symbol(
    "gem_dgetrf", get_cython_function_address("scipy.linalg.cython_lapack", "dgetrf")
)
_dgetrf = types.ExternalFunction("gem_dgetrf", types.void(*([types.voidptr] * 6)))

ENABLED = True  # False: every solve takes Newton's Python loop (the tests compare the two)

# how the loop ended (gem.solver.stage.StageProblem.solve_compiled words them as newton.solve)
CONVERGED = 0
NON_FINITE = 1
STRAIN_JUMP = 2  # the problem's stop_reason
MAX_ITERATIONS = 3
STALLED = 4
SINGULAR = 5
GOING = -1  # none of them yet


@njit(cache=True)
def ended(r, z, tolerance, n_free, eq_strain, strain_limit):
    """The first tests of newton.finished on a state of residual norm r at z: NON_FINITE,
    CONVERGED, STRAIN_JUMP (the problem's stop_reason), or GOING."""
    if not np.isfinite(r):
        return NON_FINITE
    if r <= tolerance:
        return CONVERGED
    if strain_jump(z, n_free, eq_strain, strain_limit):
        return STRAIN_JUMP
    return GOING


@njit(cache=True)
def factorise(J):
    """LinearSolver._factorise for a dense J (C-ordered n×n): LU by dgetrf of J in Fortran
    order, with the same failure test (info < 0, a non-finite entry, a zero pivot). Returns
    (ok, lu as the (n, n) C-ordered buffer of the Fortran factor, 1-based int32 pivots)."""
    n = J.shape[0]
    lu = J.T.copy()  # C order of Jᵀ: J in Fortran order
    piv1 = np.zeros(n, np.int32)
    dims = np.array([n, 0], np.int32)  # n, info
    _dgetrf(dims.ctypes, dims.ctypes, lu.ctypes, dims.ctypes, piv1.ctypes, dims[1:].ctypes)
    ok = dims[1] >= 0
    if ok:
        for i in range(n):
            if lu[i, i] == 0.0:
                ok = False
                break
    if ok:
        for i in range(n):
            for j in range(n):
                if not np.isfinite(lu[i, j]):
                    ok = False
                    break
    return ok, lu, piv1


@njit(cache=True)
def factorise_regularised(J):
    """LinearSolver.solve's factorisation: J, or if that is refused J + shift·I with
    shift = 1e-10 · max(max |J_ii|, 1) (a zero-energy mode; only Newton's path changes).
    Returns (ok, whether the shift was needed, lu, 1-based pivots)."""
    ok, lu, piv1 = factorise(J)
    if ok:
        return True, 0, lu, piv1
    size = J.shape[0]
    big = 1.0
    if size:
        big = abs(J[0, 0])
        for i in range(size):
            if abs(J[i, i]) > big:
                big = abs(J[i, i])
        big = max(big, 1.0)
    shift = 1e-10 * big
    A = J.copy()
    for i in range(size):
        for j in range(size):
            A[i, j] = J[i, j] + (shift if i == j else 0.0)
    ok, lu, piv1 = factorise(A)
    return ok, 1, lu, piv1


@njit(cache=True)
def strain_block(z, weights_dw, target, strain_control, volume0, p_scale, small, n_free):
    """StageProblem._matrix's strain–strain block (row-major 9): −target·dW/dε, and for a
    strain-controlled axis its row zeroed and volume0·p_scale on its diagonal. dW/dε as
    stage.weights at the strains of z (``weights_dw`` in small geometry)."""
    dw = weights_dw
    if not small:
        o0, o1, o2 = 1.0 - z[n_free], 1.0 - z[n_free + 1], 1.0 - z[n_free + 2]
        v = -volume0  # stage.weights: −v × each entry, the zeros too
        dw = np.array(
            [[v * 0.0, v * o2, v * o1], [v * o2, v * 0.0, v * o0], [v * o1, v * o0, v * 0.0]]
        )
    any_control = False
    for i in range(3):
        if strain_control[i]:
            any_control = True
    block = np.empty(9)
    for i in range(3):
        for j in range(3):
            b = -target[i] * dw[i, j]
            if any_control:
                if strain_control[i]:
                    b = 0.0
                b = b + (volume0 * p_scale if i == j and strain_control[i] else 0.0)
            block[3 * i + j] = b
    return block


@njit(cache=True)
def stalled(history, count, window):
    """newton.stalled on history[:count]."""
    if window <= 0 or count <= window:
        return False
    recent = history[count - window]
    for i in range(count - window, count):
        if history[i] < recent:
            recent = history[i]
    before = history[0]
    for i in range(count - window):
        if history[i] < before:
            before = history[i]
    return recent >= 0.9 * before


@njit(cache=True)
def newton_tangent(out, newton_sliding, kn, kt, mu):
    """StageProblem.newton_contacts' D for the dense path (β = 0): contacts sliding in
    Newton's tangent but not in the consistent one get the sliding tangent with the slip
    direction of their trial force, kn n nᵀ + μ kn t nᵀ + kt (I − n nᵀ − t tᵀ)."""
    sliding, normal, ft_trial, D = out[9], out[1], out[8], out[11]
    changed = False
    for c in range(sliding.shape[0]):
        if newton_sliding[c] and not sliding[c]:
            changed = True
            break
    if not changed:
        return D
    D = D.copy()
    mukn = mu * kn
    for c in range(sliding.shape[0]):
        if not newton_sliding[c] or sliding[c]:
            continue
        f = ft_trial[c]
        norm = np.sqrt((f[0] * f[0] + f[1] * f[1]) + f[2] * f[2])
        n = normal[c]
        t = np.empty(3)
        for i in range(3):
            t[i] = f[i] / norm
        for i in range(3):
            for j in range(3):
                nn = n[i] * n[j]
                p = (1.0 if i == j else 0.0) - nn
                D[c, i, j] = (kn * n[i] * n[j] + mukn * t[i] * n[j]) + kt * (p - t[i] * t[j])
    return D


@njit(cache=True)
def jacobian(z, out, newton_sliding, problem):
    """StageProblem.jacobian on the dense path at z (``out``: its state): the C-ordered
    size × size matrix of the contacts' Newton tangents and the strain block."""
    (
        weights_dw, target, strain_control, volume0, p_scale, small, slid, kn, kt, mu,
        at_limit, n_free, r_min, eq_strain, strain_limit, cols, coef, rotations, trial_args,
    ) = problem  # fmt: skip
    size = z.shape[0]
    block = strain_block(z, weights_dw, target, strain_control, volume0, p_scale, small, n_free)
    zero = np.zeros(size, np.bool_)
    for i in range(3):
        if strain_control[i]:
            zero[n_free + i] = True
    D = newton_tangent(out, newton_sliding, kn, kt, mu)
    J = np.zeros(size * size)
    _assemble(
        J,
        np.zeros(0, np.int32),
        size,
        cols,
        coef,
        n_free,
        out[1],
        D,
        out[12],
        rotations,
        block,
        zero,
    )
    return J.reshape(size, size)


@njit(cache=True)
def status_of(out, newton_sliding):
    """The contact part of StageProblem.tangent_key: active + 2 × sliding in Newton's tangent."""
    active = out[5]
    status = np.empty(active.shape[0], np.int8)
    for c in range(active.shape[0]):
        status[c] = np.int8(active[c]) + np.int8(2) * np.int8(newton_sliding[c])
    return status


@njit(cache=True)
def solve(
    z,
    kept_lu,
    kept_piv1,
    kept_status,
    have_factor,
    key_valid,
    tolerance,
    max_iterations,
    stall_iterations,
    contraction,
    line_search_halvings,
    fallback_halvings,
    reuse_factor,
    problem,
):
    """newton.solve from z (the residual evaluated there first, in this call: the 17 arrays
    of that evaluation are not handed back and forth) with the kept factor
    (``kept_lu``, ``kept_piv1``: its key's statuses ``kept_status``; ``have_factor``: the
    factor exists, ``key_valid``: the linear solver's key is of this problem, so equal
    statuses mean equal keys); ``problem``: the stage problem's fixed arrays and numbers
    (StageProblem._dense_problem: dW/dε in small geometry, target, strain control, volume0,
    p0, small, slid, kn, kt, μ, AT_LIMIT, free DOFs, r_min, the last equilibrium's strain,
    the strain limit, the pattern's columns and coefficients, rotations, trial_state's
    arguments).

    Returns (code, z, out at z, iterations, history, first step (empty: none), the kept
    factor and its statuses, whether one is kept and whether the key is this problem's,
    factorisations, regularised ones, back-substitutions, modified steps)."""
    (
        weights_dw, target, strain_control, volume0, p_scale, small, slid, kn, kt, mu,
        at_limit, n_free, r_min, eq_strain, strain_limit, cols, coef, rotations, trial_args,
    ) = problem  # fmt: skip
    out = trial_state(z, *trial_args)
    history = np.empty(max_iterations + 2)
    count = 0
    it = 0
    modified_failed = False
    last_halvings = 0
    first = np.zeros(0)
    have_first = False
    factorizations = 0
    regularised = 0
    solves = 0
    modified = 0
    lu, piv1, key_status = kept_lu, kept_piv1, kept_status
    slid_any = slid.any()
    while True:
        r = out[16]
        history[count] = r
        count += 1
        code = ended(r, z, tolerance, n_free, eq_strain, strain_limit)
        if code != GOING:
            break
        if it >= max_iterations:
            code = MAX_ITERATIONS
            break
        if stalled(history, count, stall_iterations):
            code = STALLED
            break
        nsl = _newton_sliding(out[9], out[5], out[6], out[8], slid, slid_any, mu, at_limit)
        status = status_of(out, nsl)
        same_key = False
        if reuse_factor and key_valid and not modified_failed:
            same_key = True
            for c in range(status.shape[0]):
                if status[c] != key_status[c]:
                    same_key = False
                    break
        if same_key:
            window = stall_iterations - count if stall_iterations > 0 else max_iterations
            if have_factor and window > 0:
                code_m, accepted, norms, step, z_m, n_solves, out_m = steps(
                    z,
                    out[15],
                    r,
                    lu.T,
                    piv1,
                    out[5],
                    nsl,
                    slid,
                    mu,
                    at_limit,
                    n_free,
                    r_min,
                    eq_strain,
                    strain_limit,
                    tolerance,
                    contraction,
                    max_iterations - it,
                    window,
                    trial_args,
                )
                solves += n_solves
                modified += accepted
                if accepted > 0:
                    for k in range(accepted - 1):
                        history[count] = norms[k]
                        count += 1
                    if not have_first:
                        first, have_first = step, True
                    z = z_m
                    out = trial_state(z, *trial_args) if code_m != STOPPED else out_m
                    it += accepted
                    modified_failed = code_m != STOPPED
                    continue
            elif have_factor:
                # beyond the stall window: one back-substitution step (newton's solve_again)
                solves += 1
                dz, finite = back_step(lu.T, piv1, out[15])
                if finite:
                    dz = limit_step(dz, n_free, r_min)
                    zt = z + dz
                    trial = trial_state(zt, *trial_args)
                    if trial[16] <= contraction * r:
                        if not have_first:
                            first, have_first = dz.copy(), True
                        z, out = zt, trial
                        it += 1
                        continue
        # the Jacobian, factorised (linear.solve with the key of this state)
        J = jacobian(z, out, nsl, problem)
        key_status, key_valid = status, reuse_factor
        factorizations += 1
        ok, shifted, lu, piv1 = factorise_regularised(J)
        regularised += shifted
        have_factor = ok
        if not ok:
            code = SINGULAR
            break
        solves += 1
        dz, finite = back_step(lu.T, piv1, out[15])
        if not finite:
            code = SINGULAR
            break
        dz = limit_step(dz, n_free, r_min)
        if not have_first:
            first, have_first = dz.copy(), True
        # newton.backtrack: the full step, then the compiled halvings
        trial = trial_state(z + dz, *trial_args)
        if trial[16] < r:
            alpha, k_used = 1.0, 0
        else:
            alpha, k_used, _zt, trial = halvings(
                z,
                dz,
                r,
                max(1, last_halvings - 1),
                line_search_halvings,
                fallback_halvings,
                trial_args,
            )
        z = z + alpha * dz
        out = trial
        it += 1
        modified_failed = False
        last_halvings = k_used
    return (
        code,
        z,
        out,
        it,
        history[:count].copy(),
        first,
        lu,
        piv1,
        key_status,
        have_factor,
        key_valid,
        factorizations,
        regularised,
        solves,
        modified,
    )


@njit(cache=True)
def _py_max(a, b):
    """Python's max(a, b) for floats (the first unless the second is larger)."""
    return b if b > a else a


@njit(cache=True)
def _py_min(a, b):
    return b if b < a else a


@njit(cache=True)
def relax(
    z,
    out,
    mass,
    delta,
    departing,
    depart_rise,
    tolerance,
    relax_iterations,
    relax_stall,
    step_lo,
    step_hi,
    step_max,
    problem,
):
    """newton.relax from z (``out``: :func:`trial_state` there): backward-Euler steps of
    (M/δ + J) Δz = −F with ``mass`` M (the problem's damping of the first Jacobian's
    diagonal) and δ from ``delta``; ``departing``: held there until the residual has risen
    ``depart_rise``-fold and fallen below half its peak; ``problem`` as for :func:`solve`.

    Returns (code, z, out at z, steps, history, where the stall window starts (the end of
    a departure), the last factor, whether it exists, factorisations, regularised ones,
    back-substitutions); code MAX_ITERATIONS for "no rest in relax_iterations steps",
    STALLED for relax_stall steps without a new least residual."""
    (
        weights_dw, target, strain_control, volume0, p_scale, small, slid, kn, kt, mu,
        at_limit, n_free, r_min, eq_strain, strain_limit, cols, coef, rotations, trial_args,
    ) = problem  # fmt: skip
    size = z.shape[0]
    history = np.empty(relax_iterations + 2)
    count = 0
    it = 0
    since = 0
    factorizations = 0
    regularised = 0
    solves = 0
    lu = np.zeros((0, 0))
    piv1 = np.zeros(0, np.int32)
    have_factor = False
    slid_any = slid.any()
    while True:
        r = out[16]
        history[count] = r
        count += 1
        code = ended(r, z, tolerance, n_free, eq_strain, strain_limit)
        if code != GOING:
            break
        if it >= relax_iterations:
            code = MAX_ITERATIONS
            break
        if not departing:
            best_at = since
            for i in range(since, count):
                if history[i] < history[best_at]:
                    best_at = i
            if it - best_at >= relax_stall:
                code = STALLED
                break
        nsl = _newton_sliding(out[9], out[5], out[6], out[8], slid, slid_any, mu, at_limit)
        J = jacobian(z, out, nsl, problem)
        A = J.copy()
        for i in range(size):
            A[i, i] += mass[i] / delta
        factorizations += 1
        have_factor, shifted, lu, piv1 = factorise_regularised(A)
        regularised += shifted
        if not have_factor:
            code = SINGULAR
            break
        solves += 1
        dz, finite = back_step(lu.T, piv1, out[15])
        if not finite:
            code = SINGULAR
            break
        z = z + limit_step(dz, n_free, r_min)
        out = trial_state(z, *trial_args)
        it += 1
        if departing:
            peak = history[0]
            for i in range(count):
                peak = _py_max(peak, history[i])
            if peak > depart_rise * history[0] and out[16] < 0.5 * peak:
                departing, since = False, it
            continue
        ratio = r / _py_max(out[16], 1e-300)
        delta = _py_min(delta * _py_min(_py_max(ratio, step_lo), step_hi), step_max)
    return (
        code,
        z,
        out,
        it,
        history[:count].copy(),
        since,
        lu,
        piv1,
        have_factor,
        factorizations,
        regularised,
        solves,
    )
