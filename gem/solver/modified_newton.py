"""Modified-Newton steps with a kept dense LU factor, compiled (the stage problem's
``modified_steps``; gem.solver.newton decides when to take them).

Between contact-status changes a stage is solved by back-substitutions with the kept
factor: step, evaluate, accept if the residual fell by the contraction factor. Each of
those iterations is ~60 µs of arithmetic on random141 (the compiled residual and a
201-unknown back-substitution) inside ~170 µs of Python around it (the Newton loop's
tests, the status key, the state objects). Here the loop runs in compiled code and returns
to Python at the first state Newton must look at itself.

Every test is the one of :func:`gem.solver.newton.solve` and of the stage problem, rounded
the same way: the back-substitution is LAPACK's dgetrs (the routine and library
``scipy.linalg.lapack.dgetrs`` calls), the step limit that of ``StageProblem.limit_step``,
the Newton statuses those of ``StageProblem.newton_sliding``. So runs are bit for bit those
of the Python loop (tests/test_modified_newton.py).
"""

from __future__ import annotations

import llvmlite.binding
import numpy as np
from numba import njit, types
from numba.core.extending import get_cython_function_address

from gem.solver.residual import trial_state

# LAPACK's dgetrs as scipy ships it, bound by symbol name (not as a ctypes pointer, which
# numba cannot cache): the name is registered with the JIT linker before any call
llvmlite.binding.add_symbol(
    "gem_dgetrs", get_cython_function_address("scipy.linalg.cython_lapack", "dgetrs")
)
_dgetrs = types.ExternalFunction("gem_dgetrs", types.void(*([types.voidptr] * 9)))

# why the loop handed back to Python
STOPPED = 0  # at a state Newton must test itself (converged, status change, limits)
NOT_CONTRACTING = 1  # the step from the current state did not cut the residual enough
NO_STEP = 2  # the back-substitution failed or gave a non-finite step


@njit(cache=True)
def back_substitute(lu, piv1, b):
    """x with A x = b for A = P L U as dgetrf left it (``lu`` Fortran-ordered, ``piv1`` the
    1-based pivots as int32); returns (x, info)."""
    n = lu.shape[0]
    x = b.copy()
    trans = np.array([78], np.uint8)  # 'N'
    dims = np.array([n, 1, 0], np.int32)  # n, nrhs, info
    n_ = dims[0:]
    _dgetrs(
        trans.ctypes,
        n_.ctypes,
        dims[1:].ctypes,
        lu.ctypes,
        n_.ctypes,
        piv1.ctypes,
        x.ctypes,
        n_.ctypes,
        dims[2:].ctypes,
    )
    return x, dims[2]


@njit(cache=True)
def back_step(lu, piv1, residual):
    """The step −J⁻¹ residual with a dgetrf factor (``lu`` Fortran-ordered; LinearSolver's
    solve and solve_again), and whether it is finite (LAPACK's info 0, every entry finite)."""
    dz, info = back_substitute(lu, piv1, -residual)
    finite = info == 0
    if finite:
        for k in range(dz.shape[0]):
            if not np.isfinite(dz[k]):
                return dz, False
    return dz, finite


@njit(cache=True)
def limit_step(dz, n_free, r_min):
    """StageProblem.limit_step."""
    step = 0.0
    for k in range(n_free):
        a = abs(dz[k])
        if a > step:
            step = a
    if step > 0.25 * r_min:
        return dz * (0.25 * r_min / step)
    return dz


@njit(cache=True)
def strain_jump(z, n_free, eq_strain, strain_limit):
    """StageProblem.stop_reason: the strain more than ``strain_limit`` from the last
    equilibrium's."""
    jump = 0.0
    for k in range(3):
        d = abs(z[n_free + k] - eq_strain[k])
        if d > jump:
            jump = d
    return jump > strain_limit


@njit(cache=True)
def _newton_sliding(sliding, active, fn, ft_trial, slid, slid_any, mu, at_limit):
    """StageProblem.newton_sliding: sliding, or continuing to slide at the Coulomb limit."""
    out = sliding.copy()
    if not slid_any:
        return out
    limit_factor = (1.0 - at_limit) * mu
    for c in range(sliding.shape[0]):
        if slid[c] and not sliding[c] and fn[c] > 0:
            t = ft_trial[c]
            if np.sqrt((t[0] * t[0] + t[1] * t[1]) + t[2] * t[2]) >= limit_factor * fn[c]:
                out[c] = True
    return out


@njit(cache=True)
def steps(
    z,
    residual,
    norm,
    lu,
    piv1,
    active_ref,
    sliding_ref,
    slid,
    mu,
    at_limit,
    n_free,
    r_min,
    eq_strain,
    strain_limit,
    tolerance,
    contraction,
    iterations_left,
    steps_left,
    trial_args,
):
    """Modified-Newton steps from z (its residual and norm given) while each step cuts the
    residual by ``contraction`` and the new state keeps the reference statuses, is not
    converged, finite, within the strain limit, and within ``iterations_left`` and
    ``steps_left`` (beyond which Newton's stall test could apply).

    Returns (code, accepted, norms of the accepted states, first step, z, back-substitutions,
    the last trial's outputs of :func:`trial_state`). Those are the state at z only with
    STOPPED: otherwise they are the trial refused (with NO_STEP the residual at z itself),
    and the caller evaluates z again (once per refactorisation; the state stays out of the
    returned tuple because numba types a variable by its first assignment).
    """
    norms = np.empty(max(steps_left, 0))
    first = np.zeros(0)
    solves = 0
    accepted = 0
    r = norm
    res = residual
    slid_any = slid.any()
    while True:
        dz, finite = back_step(lu, piv1, res)
        solves += 1
        if not finite:
            return (
                NO_STEP,
                accepted,
                norms[:accepted],
                first,
                z,
                solves,
                trial_state(z, *trial_args),
            )
        dz = limit_step(dz, n_free, r_min)
        zt = z + dz
        out = trial_state(zt, *trial_args)
        if not out[16] <= contraction * r:
            return NOT_CONTRACTING, accepted, norms[:accepted], first, z, solves, out
        if accepted == 0:
            first = dz.copy()
        z, res, r = zt, out[15], out[16]
        norms[accepted] = r
        accepted += 1
        # Newton's own tests of the new state: hand back when one of them might apply
        if not np.isfinite(r) or r <= tolerance:
            break
        if (
            strain_jump(z, n_free, eq_strain, strain_limit)
            or accepted >= iterations_left
            or accepted >= steps_left
        ):
            break
        sliding = _newton_sliding(out[9], out[5], out[6], out[8], slid, slid_any, mu, at_limit)
        same = True
        for c in range(sliding.shape[0]):
            if out[5][c] != active_ref[c] or sliding[c] != sliding_ref[c]:
                same = False
                break
        if not same:
            break
    return STOPPED, accepted, norms[:accepted], first, z, solves, out
