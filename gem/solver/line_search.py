"""The backtracking line search's halved trial points in one compiled loop (the stage
problem's ``line_search``; gem.solver.newton.backtrack tries the full step itself first).

Near a peak nearly every step of a failing solve is refused at full length and halved
6–11 times (up to ``line_search_halvings`` = 20): fcc14 μσ = −1 at ×16 its coarse increment
spent 85 % of its run in the failing solves of its last stage, most of it evaluating trial
points one Python call at a time (15 µs a call for 36 contacts, of which the contact law
is 3 µs: the rest is handing 29 arrays to compiled code and 17 back). Here the halvings
run without leaving compiled code and return the first point whose residual falls below
``r``, or the fallback point. Every trial is ``z + 2^-k dz`` and
:func:`gem.solver.residual.trial_state` at it, as in Python, so the runs are bit for bit
those of the Python loop (tests/test_stage_newton.py).
"""

from __future__ import annotations

from numba import njit

from gem.solver.residual import trial_state


@njit(cache=True)
def halvings(z, dz, r, first, line_search_halvings, fallback_halvings, trial_args):
    """From k = ``first`` up: the first α = 2^-k (k < line_search_halvings) whose trial
    residual norm is below ``r``; otherwise α = 2^-fallback_halvings. Returns (α, k, the
    trial point, :func:`trial_state`'s outputs there)."""
    k = first
    while k < line_search_halvings:
        alpha = 0.5**k
        zt = z + alpha * dz
        out = trial_state(zt, *trial_args)
        if out[16] < r:
            return alpha, k, zt, out
        k += 1
    alpha = 0.5**fallback_halvings
    zt = z + alpha * dz
    return alpha, fallback_halvings, zt, trial_state(zt, *trial_args)
