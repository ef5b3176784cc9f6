"""The stage residual in one compiled call: unknowns z → sphere displacements → contact
law → generalised forces → reduced forces (docs/model.md, "GEM stage solve").

Each piece is the one of its own module (:func:`gem.solver.kinematics._contact_law`,
:func:`gem.solver.assembly._contact_forces`, ``ReducedPattern.vector``); this only chains
them without leaving compiled code. Why: on random141 (387 candidate pairs, 201 unknowns)
the numpy glue between the pieces — some thirty small array operations per trial — cost
three times the contact law itself (evaluate 380 µs, the law 105 µs, on this machine).
Every operation rounds as the numpy glue did, so results are bit for bit the same.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from gem.solver.assembly import _contact_forces, _gather_sum
from gem.solver.kinematics import _contact_law, mean_loaded_force


@njit(cache=True)
def trial_state(
    z,
    n_free,
    free,
    bidx,
    arm,
    eq_u,
    eq_strain,
    ref_pos,
    pairs,
    radius,
    ft_old,
    n_old,
    kn,
    kt,
    mu,
    touch_tol,
    small,
    rotations,
    silent,
    vec_col,
    vec_coef,
    vec_src,
    size,
    target,
    strain_control,
    target_strain,
    volume0,
    p_scale,
    r_min,
):
    """Everything one trial point of a stage needs, from z = [free DOFs; ε].

    Boundary spheres follow u_b = −ε (X_b − c) exactly (docs/model.md, "Boundary
    kinematics"); contacts flagged ``silent`` (those of detached spheres) carry nothing.
    The residual is [R; G] (gem.solver.stage.StageProblem) and its scaled norm the larger
    of max|R| / (mean force of the loaded contacts) and max |σ_kk − target_k| / p0 over
    the stress-controlled axes. Returns (u, the contact law's fields…, fc, Q, [R; G],
    norm)."""
    n = ref_pos.shape[0]
    q = np.zeros(6 * n)
    for k in range(n_free):
        q[free[k]] = z[k]
    strain = z[n_free:]
    disp = np.empty((n, 3))
    theta = np.empty((n, 3))
    for i in range(n):
        for k in range(3):
            disp[i, k] = q[6 * i + k]
            theta[i, k] = q[6 * i + 3 + k]
    for j in range(bidx.shape[0]):
        b = bidx[j]
        for k in range(3):
            disp[b, k] = -(strain[k] - eq_strain[k]) * arm[j, k]
    u = eq_u + disp
    for j in range(bidx.shape[0]):
        b = bidx[j]
        for k in range(3):
            u[b, k] = -strain[k] * arm[j, k]
    normal, branch, dist, overlap, active, fn, ft, ft_trial, sliding, slip, D, geo = _contact_law(
        pairs,
        radius,
        ref_pos,
        u,
        disp,
        theta,
        ft_old,
        n_old,
        kn,
        kt,
        mu,
        touch_tol,
        small,
        rotations,
    )
    for c in range(silent.shape[0]):
        if silent[c]:
            fn[c] = 0.0
            slip[c] = 0.0
            geo[c] = 0.0
            active[c] = False
            sliding[c] = False
            for i in range(3):
                ft[c, i] = 0.0
                for j in range(3):
                    D[c, i, j] = 0.0
    fc = _contact_forces(fn, normal, ft, rotations)
    reduced = _gather_sum(vec_col, vec_coef, vec_src, fc.ravel(), size)
    fscale, count = mean_loaded_force(fn, normal, ft)
    if count == 0:
        fscale = kn * r_min * 1e-12
    W = np.empty(3)
    if small:
        W[:] = volume0
    else:
        one = 1.0 - strain
        W[0] = volume0 * (one[1] * one[2])
        W[1] = volume0 * (one[0] * one[2])
        W[2] = volume0 * (one[0] * one[1])
    res = np.empty(size)
    Q = np.empty(3)
    for k in range(n_free):
        res[k] = reduced[k]
    for k in range(3):
        Q[k] = -reduced[n_free + k]
        if strain_control[k]:
            res[n_free + k] = (strain[k] - target_strain[k]) * volume0 * p_scale
        else:
            res[n_free + k] = Q[k] - target[k] * W[k]
    force_res = max_abs(res[:n_free]) / fscale if n_free else 0.0
    stress_res = 0.0
    stressed = False
    for k in range(3):
        if not strain_control[k]:
            e = abs(Q[k] / W[k] - target[k])
            if not stressed or e > stress_res or np.isnan(e):
                stress_res = e
            stressed = True
    if stressed:
        stress_res = stress_res / p_scale
    norm = force_res  # Python's max(force_res, stress_res)
    if stress_res > norm:
        norm = stress_res
    return (
        u,
        normal,
        branch,
        dist,
        overlap,
        active,
        fn,
        ft,
        ft_trial,
        sliding,
        slip,
        D,
        geo,
        fc,
        Q,
        res,
        norm,
    )


@njit(cache=True)
def max_abs(x):
    """np.max(np.abs(x)) (NaN if any entry is NaN)."""
    out = 0.0
    for i in range(x.shape[0]):
        a = abs(x[i])
        if np.isnan(a):
            return a
        if i == 0 or a > out:
            out = a
    return out
