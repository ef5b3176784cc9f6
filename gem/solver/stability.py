"""Is an equilibrium one that damped motion stays at? (docs/model.md, "Unstable equilibria")

Newton converges to any equilibrium near its start, stable or not. Damped DEM does not
stay at an unstable one: the smallest disturbance grows and the packing moves on to
another. The motion a relaxation follows, M ż = −F(z) (newton.relax, M the drag of
StageProblem.damping, with the signs of J's diagonal), is linearised about an equilibrium
z* as ż = −M⁻¹J (z − z*), J the consistent tangent for continued loading (contacts that
slide go on sliding). The rest point is unstable when M⁻¹J has an eigenvalue with a
negative real part; its magnitude is the rate at which that mode grows.

The symmetric part of the internal stiffness tells less: with sliding contacts it is
indefinite at equilibria damped motion stays at (fcc14 μσ = 0 with friction 45°: from
stage 150, while every eigenvalue has a positive real part up to stage 162). It is the
cheap half of the test: positive definite, the internal spheres are stable whatever the
drag, and the full eigenvalue problem is not solved; what is then left is the 3×3
stress–strain tangent, whose loss is the peak (path.classify_failure).
"""

from __future__ import annotations

import numpy as np

from gem.solver.stage import Equilibrium, Model, Workspace, at_rest
from gem.solver.settings import Settings

# largest system whose eigenvalues are computed (dense LAPACK, about 0.1 s at this size)
STABILITY_UP_TO = 600
# growth rate (minus an eigenvalue of M⁻¹J, whose stiff modes have eigenvalues of O(1))
# below which a mode is taken as neutral: zero modes of barely loaded spheres come out at
# round-off
NEUTRAL_RATE = 1e-6


def covers(ws: Workspace) -> bool:
    """Whether :func:`unstable_mode` tests the stages of this workspace's system."""
    return ws.dofs.size <= STABILITY_UP_TO


def unstable_mode(model: Model, settings: Settings, ws: Workspace, eq: Equilibrium, target):
    """(rate, mode) of the fastest-growing mode of the damped motion about ``eq`` under the
    loads of ``target`` (a StageTarget), or None when ``eq`` is stable or the system has more
    than STABILITY_UP_TO unknowns. ``mode`` is in the stage unknowns, scaled to a largest
    entry of 1 and signed to continue the last step (else its largest entry positive)."""
    nf = ws.dofs.n_free
    if nf == 0 or not covers(ws):
        return None
    prob, z, state = at_rest(model, settings, ws, eq, target)
    J = prob.jacobian(z, state)
    J = J.toarray() if hasattr(J, "toarray") else np.array(J, float)
    K = -J[:nf, :nf]
    try:
        np.linalg.cholesky(0.5 * (K + K.T))
        return None
    except np.linalg.LinAlgError:
        pass
    d = np.asarray(prob.damping(J.diagonal()), float)
    w, V = np.linalg.eig(J / d[:, None])
    k = int(np.argmin(w.real))
    rate = -float(w[k].real)
    if rate <= NEUTRAL_RATE:
        return None
    mode = V[:, k].real
    mode = mode / np.abs(mode).max()
    step = eq.step if eq.step is not None and eq.step_dofs is ws.dofs else None
    lead = float(np.dot(mode, step)) if step is not None else 0.0
    if lead < 0 or (lead == 0 and mode[np.argmax(np.abs(mode))] < 0):
        mode = -mode
    return rate, mode
