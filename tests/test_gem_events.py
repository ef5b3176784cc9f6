"""gem.events = "locate": contact-status changes located inside a step.

Problems and solutions:

- The event margin (gem.solver.events.margins) is positive exactly while a pair keeps the
  status it had at the step's start, for states of the compiled contact law itself
  (random configurations: open, closing, sticking, slipping, sliding and sticking again).
- Where overlaps, normal and trial forces are affine in the step fraction before the change
  (small-displacement mode, fixed statuses), the line through the start and a point before
  the change predicts it exactly: a gap closing linearly, a trial force reaching the cone
  along a straight line or turning.
- On the equilibria themselves (fcc14 μσ = +1, small displacement, whole stages): at the
  fraction located for the first status change of a stage some pair has changed status,
  and at EVENT_TOLERANCE of the step before it none has — the change lies inside that
  window, as located on the residual, not on a prediction.
- The paths end where they end without events (fcc14, all five μσ: same end reason, stage
  and τoct/p to 1e-9), and the events are counted in meta.json.
"""

import numpy as np
import pytest

from gem.engines.gem import simulate
from gem.solver import events, kinematics


def test_margin_is_positive_while_the_status_holds():
    rng = np.random.default_rng(3)
    m = 400
    law = kinematics.ContactLaw(kn=1000.0, kt=800.0, mu=0.5, touch_tol=1e-9)
    radius = np.full(2 * m, 0.01)
    pairs = np.arange(2 * m).reshape(m, 2)
    ref = np.zeros((2 * m, 3))
    normal = rng.normal(size=(m, 3))
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    ref[1::2] = 0.02 * normal  # touching pairs along random normals
    disp = 1e-5 * rng.normal(size=(2 * m, 3))
    theta = 1e-5 * rng.normal(size=(2 * m, 3))
    ft_old = 2e-3 * rng.normal(size=(m, 3))
    ft_old -= np.einsum("ij,ij->i", ft_old, normal)[:, None] * normal
    cs = kinematics.evaluate(law, pairs, radius, ref, disp, disp, theta, ft_old, normal, small=True)
    assert cs.active.any() and (~cs.active).any() and cs.sliding.any()
    assert (cs.active & ~cs.sliding).any()
    for active0 in (False, True):
        for sliding0 in (False, True):
            if sliding0 and not active0:
                continue
            a0, s0 = np.full(m, active0), np.full(m, sliding0)
            margin = events.margins(law, radius, pairs, cs, a0, s0)
            kept = ~events.changed(cs, a0, s0)
            assert kept.any() and (~kept).any()
            # zero is the law's to decide (a pair exactly on the cone sticks)
            assert np.all(kept[margin > 0]) and np.all(~kept[margin < 0])


def test_prediction_is_exact_where_the_regime_is_linear():
    """Three pairs whose overlap, fn and trial force are affine in the step fraction f, seen
    at f = 0 and f = a = 0.1 before any change (μ = 0.5, fn = 4: the cone at |ft| = 2):
    ft = (1 + 2f, 0, 0) reaches it at f = 1/2; ft = (1, 2f, 0), turning, at f = √3/2; an
    open pair with overlap −1e-3 + 4e-3 f closes at f = 1/4."""
    from types import SimpleNamespace

    law = kinematics.ContactLaw(kn=1000.0, kt=800.0, mu=0.5, touch_tol=0.0)
    radius, pairs = np.full(6, 0.01), np.arange(6).reshape(3, 2)
    active0 = np.array([True, True, False])

    def state(f):
        ft = np.array([[1 + 2 * f, 0, 0], [1, 2 * f, 0], [0, 0, 0]], float)
        overlap = np.array([4e-3, 4e-3, -1e-3 + 4e-3 * f])
        return SimpleNamespace(overlap=overlap, fn=np.array([4.0, 4.0, 0.0]), ft_trial=ft)

    s0, sa = state(0.0), state(0.1)

    def predicted(which):
        return events.predicted_fraction(law, radius, pairs, s0, 0.0, sa, 0.1, active0, which)

    assert predicted(np.array([True, False, False])) == pytest.approx(0.5, rel=1e-12)
    assert predicted(np.array([False, True, False])) == pytest.approx(3**0.5 / 2, rel=1e-12)
    assert predicted(np.array([False, False, True])) == pytest.approx(0.25, rel=1e-12)
    assert predicted(np.ones(3, bool)) == pytest.approx(0.25, rel=1e-12)
    # through any two states before the change
    later = events.predicted_fraction(
        law, radius, pairs, state(0.05), 0.05, state(0.2), 0.2, active0, np.ones(3, bool)
    )
    assert later == pytest.approx(0.25, rel=1e-12)
    # before anything inside the step is known: the chord of the margins to b
    m_0, m_b = np.array([3.0, 1.0]), np.array([-1.0, -3.0])
    assert events.chord_fraction(m_0, m_b, 0.8, np.array([True, True])) == pytest.approx(0.2)


def test_event_located_on_the_equilibria(fcc14_scene):
    from gem.core.loadpath import stage_targets
    from gem.core.packing import read_packing
    from gem.engines.gem import solver_model, solver_settings, solver_targets
    from gem.solver import path

    scene = fcc14_scene("loading.mu_sigma=1", "gem.geometry=small", "gem.path_tolerance=0")
    packing = read_packing(scene.packing_path)
    model, settings = solver_model(scene, packing), solver_settings(scene)
    frozen = np.zeros(packing.n, bool)
    ws = path.make_workspace(model, settings, frozen)
    start = path.StageTarget(0, "start", np.zeros(3), np.zeros(3, bool), np.zeros(3))
    eq = None
    located = []
    for out in path.run_path(model, settings, solver_targets(stage_targets(scene)), frozen, ws):
        assert out.converged
        if eq is not None and out.phase == "shear":
            target = stress_target(out)
            res = path.solve_detaching(model, settings, ws, eq, target)
            found, _ = path.locate_event(model, settings, ws, eq, start, target, res)
            if found is not None:
                located.append((eq, start, target, found))
        eq = out.equilibrium
        start = stress_target(out)
        if len(located) >= 3:
            break
    assert located, "fcc14 μσ = +1 has slip onsets inside its shear stages"
    for eq, start, target, (f, res) in located:
        assert 0.0 < f < 1.0
        pairs = res.equilibrium.pairs
        at_start, active0, sliding0 = path.start_contacts(model, eq, pairs)
        # pairs that keep their status at the start (a sliding pair that sticks at once
        # changes at the start, not inside the step)
        held = events.margins(model.law, model.radius, pairs, at_start, active0, sliding0) > 0
        assert (events.changed(res.equilibrium.contacts, active0, sliding0) & held).any()
        before = path.fraction_target(start, target, eq, f - path.EVENT_TOLERANCE)
        earlier = path.solve_detaching(model, settings, ws, eq, before)
        assert earlier.converged
        assert not (events.changed(earlier.equilibrium.contacts, active0, sliding0) & held).any()


def stress_target(out):
    from gem.solver.path import StageTarget

    return StageTarget(out.stage, out.phase, out.target, np.zeros(3, bool), np.zeros(3))


@pytest.mark.parametrize("mu", [-1.0, -0.5, 0.0, 0.5, 1.0])
def test_paths_end_where_they_end_without_events(fcc14_scene, mu):
    ends = {}
    for mode in ("off", "locate"):
        stages, _, meta = simulate(
            fcc14_scene(f"loading.mu_sigma={mu}", f"gem.events={mode}"), progress=False
        )
        last = stages.iloc[-1]
        ends[mode] = (meta["end_reason"], int(last["stage"]), last["tau_oct"] / last["p"])
        located = meta["contact_events"]
        assert (located["located"] > 0) == (mode == "locate")
        assert located["located"] == sum(k for _, k in located["per_stage"])
    assert ends["off"][:2] == ends["locate"][:2]
    assert ends["off"][2] == pytest.approx(ends["locate"][2], abs=1e-9)
