"""How Newton solves a stage: the compiled residual, the tangent of contacts that go on
sliding, the secant predictor. None of them may change an equilibrium.

Problem: fcc14 (μσ = −1) from the isotropic state into its first slips (stage 108), and the
stage after the last one run. Exact statements checked:

- the residual of one compiled call (gem.solver.residual) is, bit for bit, the chain of its
  pieces (contact law, generalised forces, reduced forces, stress rows) evaluated one by one;
- at a stage's starting point a contact that slid at the last equilibrium sits on the
  Coulomb limit to round-off, so the consistent tangent calls it sticking (or sliding, by
  the last bit); Newton's status there
  (``continued_sliding``) is the last equilibrium's, so the kept factor still applies;
- a stage reached from the plain start and from the secant predictor is the same
  equilibrium to the Newton tolerance, and on a smooth stretch of the path the predictor
  starts far closer to it (second order against first order in the increment).
"""

import numpy as np
import pytest

from gem.core.loadpath import stage_targets
from gem.core.packing import read_packing
from gem.core.scene import load_scene
from gem.engines.gem import solver_model, solver_settings, solver_targets
from gem.solver import assembly, kinematics, newton
from gem.core.summation import pairwise_sum
from gem.solver.linear import LinearSolver
from gem.solver.path import make_workspace, run_path
from gem.solver.residual import max_abs
from gem.solver.stage import StageProblem, weights
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def fcc14_into_slip():
    """fcc14 μσ = −1 to 30 shear stages (first slips at stage 108): the outcomes, the
    model, settings, workspace and the stage targets."""
    scene = load_scene(ROOT / "reference_runs" / "scenes" / "fcc14.toml", ["loading.max_stages=31"])
    pk = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    model, settings = solver_model(scene, pk), solver_settings(scene)
    targets = solver_targets(stage_targets(scene))
    frozen = np.zeros(pk.n, bool)
    ws = make_workspace(model, settings, frozen)
    outs = list(run_path(model, settings, targets[:-1], frozen, ws))
    assert all(o.converged for o in outs)
    return outs, model, settings, ws, targets


def test_pairwise_sum_and_max_abs_round_as_numpy():
    rng = np.random.default_rng(3)
    for n in list(range(0, 300)) + [1000, 4097, 12345]:
        a = rng.random(n) * rng.random(n) * 1e3
        assert pairwise_sum(a) == np.sum(a), n
        if n:
            assert max_abs(a - 500.0) == np.max(np.abs(a - 500.0))
    assert np.isnan(max_abs(np.array([1.0, np.nan, 3.0])))


def test_compiled_residual_is_its_pieces(fcc14_into_slip):
    outs, model, settings, ws, targets = fcc14_into_slip
    eq, nxt = outs[-1].equilibrium, targets[len(outs)]
    prob = StageProblem(model, settings, ws, eq, eq.pairs, nxt.stress)
    z = (
        prob.start()
        + 1e-3
        * np.random.default_rng(0).standard_normal(prob.dofs.size)
        * np.r_[np.full(prob.dofs.n_free, model.radius.min()), 1e-2 * np.ones(3)]
    )
    state = prob.evaluate(z)

    nf, n = prob.dofs.n_free, model.n
    q = np.zeros(6 * n)
    q[prob.dofs.free] = z[:nf]
    q = q.reshape(n, 6)
    strain = z[nf:]
    disp, theta = q[:, :3].copy(), q[:, 3:].copy()
    disp[prob.bidx] = -(strain - eq.strain) * prob.arm
    u = eq.u + disp
    u[prob.bidx] = -strain * prob.arm
    cs = kinematics.evaluate(
        model.law, eq.pairs, model.radius, model.ref_pos, u, disp, theta,
        prob.ft_old, prob.n_old, small=False, rotations=prob.dofs.rotations,
    )  # fmt: skip
    reduced = prob.pattern.vector(assembly.contact_forces(cs, prob.dofs.rotations))
    Q = -reduced[nf:]
    W, _ = weights(model, strain, False)
    expected = np.concatenate([reduced[:nf], Q - nxt.stress * W])
    assert np.array_equal(state.u, u)
    assert np.array_equal(state.contacts.ft, cs.ft) and np.array_equal(state.contacts.D, cs.D)
    assert np.array_equal(state.residual, expected)
    fscale = np.mean(np.linalg.norm(cs.force[cs.fn > 0], axis=1))
    stress_res = np.max(np.abs(Q / W - nxt.stress)) / model.p_scale
    norm = max(np.max(np.abs(reduced[:nf])) / fscale, stress_res)
    assert state.norm == norm


def test_contacts_sliding_on_keep_their_status_at_the_stage_start(fcc14_into_slip):
    outs, model, settings, ws, targets = fcc14_into_slip
    eq, nxt = outs[-1].equilibrium, targets[len(outs)]
    slid = eq.contacts.sliding
    assert slid.any()
    prob = StageProblem(model, settings, ws, eq, eq.pairs, nxt.stress)
    at_start = prob.evaluate(prob.start()).contacts
    # the consistent status at the start: on the limit, past it only at round-off, so most
    # of them sticking
    assert (slid & ~at_start.sliding).sum() > slid.sum() // 2
    np.testing.assert_allclose(
        np.linalg.norm(at_start.ft_trial[slid], axis=1),
        model.law.mu * at_start.fn[slid],
        rtol=1e-12,
    )
    # Newton's status there is the last equilibrium's
    continued = prob.continued_sliding(at_start)
    assert np.array_equal(at_start.sliding | continued, slid)
    assert np.array_equal(at_start.active, eq.contacts.active)
    # and its tangent is the sliding one: no stiffness along the slip direction t,
    # the normal stiffness coupled into t by μ (D n = kn n + μ kn t)
    D = prob.newton_contacts(prob.evaluate(prob.start())).D[slid]
    n, ft = at_start.normal[slid], at_start.ft_trial[slid]
    t = ft / np.linalg.norm(ft, axis=1)[:, None]
    kn, mu = model.law.kn, model.law.mu
    atol = 1e-9 * kn
    np.testing.assert_allclose(np.einsum("cij,cj->ci", D, t), 0.0, rtol=0, atol=atol)
    np.testing.assert_allclose(
        np.einsum("cij,cj->ci", D, n), kn * n + mu * kn * t, rtol=0, atol=atol
    )


def test_predictor_changes_where_newton_starts_not_where_it_ends(fcc14_into_slip):
    outs, model, settings, ws, targets = fcc14_into_slip
    opts = newton.NewtonSettings(settings.tolerance, settings.max_iterations)
    for k in (60, len(outs) - 1):  # isotropic (elastic) and sliding
        eq, nxt = outs[k - 1].equilibrium, targets[k]
        prob = StageProblem(model, settings, ws, eq, eq.pairs, nxt.stress)
        start, guess = prob.start(), prob.initial_guess()
        assert not np.array_equal(start, guess)
        ends = []
        for z0 in (start, guess):
            res = newton.solve(prob, z0, opts, LinearSolver("lapack-lu"))
            assert res.converged
            ends.append((res.state.strain, res.history))
        scale = np.abs(ends[0][0]).max()
        np.testing.assert_allclose(ends[1][0], ends[0][0], rtol=0, atol=1e-9 * scale)
        if k == 60:  # smooth: the predictor's first residual is orders of magnitude lower
            assert ends[1][1][0] < 1e-2 * ends[0][1][0]


def test_stiff_springs_run_the_whole_path():
    """fcc14 μσ = 0 with kn/(p0·d) = 10⁶ (overlaps of 10⁻⁶ d) reaches its last target,
    stage 167 at τoct/p = 0.8132, as YADE and LIGGGHTS do. With the sticking tangent at a
    stage's start for contacts on the Coulomb limit, Newton cycled between stick and slide
    in the sub-steps past the bifurcation at stage 150 and the path ended at 154."""
    import gem

    scene = gem.load_scene(
        ROOT / "reference_runs" / "scenes" / "fcc14.toml",
        ["loading.mu_sigma=0.0", "contact.kn=100000.0", "contact.kt=70000.0"],
    )
    run = gem.run(scene, engine="gem")
    assert run.meta["end_reason"] == "path_complete"
    assert run.meta["last_converged_stage"] == 167
    assert run.stages["stress_ratio"].iloc[-1] == pytest.approx(0.8132, abs=1e-4)


def test_newton_gives_up_on_a_residual_that_cycles_not_on_slow_progress():
    """``newton.stalled``: a residual cycling between contact statuses (no new best below
    0.9 × the best in the window) is given up; steady progress of 10 % every 3
    iterations — slower than any converged solve of the shipped scenes — is not."""
    window = 15
    cycling = [1.2e-3, 1.0e-3, 1.8e-3, 1.1e-3] * 5
    assert newton.stalled(cycling, window)
    assert not newton.stalled(cycling[:window], window)  # not before a whole window
    slow = [0.9 ** (k // 3) for k in range(60)]
    assert not any(newton.stalled(slow[:k], window) for k in range(1, 61))
    assert not newton.stalled([1.0] * 40, 0)  # window 0: off


class _Valley:
    """A residual along one step: |1 − α| + 3·[α > 2^-8] — a full step that overshoots,
    and a decrease only for α ≤ 2^-8 (as near a peak, where the tangent is nearly
    singular). Counts its evaluations."""

    def __init__(self, last: int = 8):
        self.last, self.calls = last, 0

    def evaluate(self, z):
        self.calls += 1
        alpha = float(z[0])
        state = type("S", (), {})()
        state.norm = abs(1.0 - alpha) + (3.0 if alpha > 0.5**self.last else 0.0)
        return state


def test_backtracking_resumes_near_the_last_search_and_still_tries_the_full_step():
    """``newton.backtrack`` on the valley above, from r = 1: walking down from the full
    step finds α = 2^-8 in 9 evaluations; resumed from the last search's 8 halvings it
    finds the same α in 3 (the full step, 2^-7, 2^-8); a full step that decreases is taken
    at once whatever the last search needed; with no decrease anywhere the step is
    2^-fallback_halvings, as before."""
    settings = newton.NewtonSettings(tolerance=1e-10, max_iterations=10)
    z, dz = np.zeros(1), np.ones(1)
    walk = _Valley()
    alpha, _, k = newton.backtrack(walk, z, dz, 1.0, settings)
    assert (alpha, k, walk.calls) == (0.5**8, 8, 9)
    resumed = _Valley()
    alpha, _, k = newton.backtrack(resumed, z, dz, 1.0, settings, resume=k)
    assert (alpha, k, resumed.calls) == (0.5**8, 8, 3)
    smooth = _Valley(last=0)
    alpha, _, k = newton.backtrack(smooth, z, 0.5 * dz, 1.0, settings, resume=8)
    assert (alpha, k, smooth.calls) == (1.0, 0, 1)
    for resume in (0, 12):
        nowhere = _Valley()
        alpha, state, k = newton.backtrack(nowhere, z, dz, 0.5, settings, resume=resume)
        assert (alpha, k) == (0.5**settings.fallback_halvings, settings.fallback_halvings)
        assert state.norm == pytest.approx(1.0 - alpha + 3.0)
