"""The assembled stiffness (paper eq. 7–9) against finite differences of the force function.

Problem: fcc14 consolidated to p0 = 5 and sheared at μσ = −1 — once in the elastic range
(no contact sliding) and once past the first slips (sliding contacts, consistent
tangent). For a random direction v, the central difference (r(z + hv) − r(z − hv))/2h of
the residual r = [force/moment balance; stress control] must equal J·v:
- small-displacement analysis: r is piecewise linear in z, so exactly: with h = 1e-6·d
  the round-off of absolute positions (1e-16·|x|/h ≈ 1e-10) is the only error; bound 1e-7;
- updated geometry: J omits the rotation of the tangential force and of the moment arms
  with the contact frame, terms of relative size |f|/(kn·d) = overlap/d ≈ 2e-4 here; the
  agreement must be at that level (bound 2e-3), and is not exact (h = 1e-8·d).
"""

import numpy as np
import pytest

from gem.core.loadpath import stage_targets
from gem.core.packing import read_packing
from gem.engines.gem import scene_path, solver_settings
from gem.solver.path import make_workspace
from gem.solver.stage import StageProblem, candidate_pairs


def state_at(scene, stage):
    pk = read_packing(scene.packing_path)
    targets = stage_targets(scene)
    for out, model in scene_path(scene, pk, targets):
        assert out.converged
        if out.stage == stage:
            settings = solver_settings(scene)
            ws = make_workspace(model, settings, np.isin(np.arange(pk.n), pk.rattlers))
            return (model, settings, ws), out.equilibrium, targets
    raise AssertionError("stage not reached")


def fd_error(prob, eq, target, seed=0, h=None):
    model, settings, ws = prob
    pairs = candidate_pairs(eq.pos, model.radius, settings.candidate_margin)
    stage = StageProblem(model, settings, ws, eq, pairs, target)
    nf = ws.dofs.n_free
    rng = np.random.default_rng(seed)
    z = np.concatenate([np.zeros(nf), eq.strain])
    # a nearby trial point inside the current stick/slip state
    dz0 = rng.normal(size=nf + 3) * np.r_[np.full(nf, 1e-8), np.full(3, 1e-9)]
    z = z + dz0

    def r(zz):
        state = stage.evaluate(zz)
        return state.residual, state

    r0, state0 = r(z)
    st0 = state0.contacts
    J = stage.jacobian(z, state0)
    v = rng.normal(size=nf + 3) * np.r_[np.full(nf, 1.0), np.full(3, 0.1 / model.radius.mean())]
    v /= np.linalg.norm(v)
    h = h or (1e-6 if settings.small else 1e-8) * model.radius.mean()
    fd = (r(z + h * v)[0] - r(z - h * v)[0]) / (2 * h)
    jv = J @ v
    return np.linalg.norm(fd - jv) / np.linalg.norm(jv), int(st0.sliding.sum())


@pytest.mark.parametrize("geometry,tol", [("small", 1e-7), ("updated", 2e-3)])
def test_elastic_tangent_matches_finite_differences(fcc14_scene, geometry, tol):
    scene = fcc14_scene("loading.max_stages=20", f"gem.geometry={geometry}")
    prob, eq, targets = state_at(scene, 100)
    t = targets[targets.stage == 101][["target_sx", "target_sy", "target_sz"]].to_numpy()[0]
    err, sliding = fd_error(prob, eq, t)
    assert sliding == 0
    assert err < tol


@pytest.mark.parametrize("geometry,tol", [("small", 1e-5), ("updated", 2e-3)])
def test_sliding_tangent_matches_finite_differences(fcc14_scene, geometry, tol):
    """Past the first slip (stage 178 of μσ = −1, contacts sliding) the consistent
    tangent — normal stiffness kept, tangential stiffness lost along the slip direction,
    μ·kn coupling of ft to fn — still matches finite differences. A sliding force
    μ·fn·t̂ is not linear in z (t̂ turns), so the difference step is h = 1e-9·d, where the
    round-off of absolute positions limits the agreement to about 1e-7 (bound 1e-5)."""
    scene = fcc14_scene(f"gem.geometry={geometry}")
    prob, eq, targets = state_at(scene, 178)
    t = targets[targets.stage == 179][["target_sx", "target_sy", "target_sz"]].to_numpy()[0]
    err, sliding = fd_error(prob, eq, t, h=1e-9 * prob[0].radius.mean())
    assert sliding > 0
    assert err < tol


def test_updated_tangent_is_not_exact(fcc14_scene):
    """Guard that the test above can fail: in updated geometry the omitted geometric terms
    are visible (relative error above 1e-7), so 'exact' is only claimed where it is."""
    scene = fcc14_scene("loading.max_stages=20")
    prob, eq, targets = state_at(scene, 100)
    t = targets[targets.stage == 101][["target_sx", "target_sy", "target_sz"]].to_numpy()[0]
    err, _ = fd_error(prob, eq, t)
    assert err > 1e-7
