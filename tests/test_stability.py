"""Unstable equilibria (gem.solver.stability, path.leave_unstable, gem.unstable).

Problem: fcc14 (μσ = 0) with friction 45°. Up to stage 162 Newton's equilibria are
stable for the damped motion M ż = −F (every eigenvalue of M⁻¹J has a positive real part,
although the symmetric part of the internal stiffness is indefinite from stage 150). At
stage 163 eight contacts of the z-face spheres open, and Newton's equilibrium there (28
contacts, 16 sliding) has two growing modes (rates 0.116 and 0.109 in the drag's units).
Answers the tests check:
- the test: None (stable) at stage 162, a rate above 0.05 at stage 163, and the mode it
  returns is an unstable direction of the tangent: M⁻¹J v = −rate v to round-off;
- with gem.unstable = "keep" (the default) the path ends at a peak at stage 166, as it
  always did; with "leave", stage 163 is relaxed on from Newton's equilibrium along the
  fastest mode and comes to rest with 24 contacts of which 4 slide — the branch YADE takes
  there — and the path completes at 167 (all targets reached), as YADE's and LIGGGHTS'
  do. Stages 1–162 are the same run in both modes (bit for bit), stage 163 is an
  equilibrium at its target (stress to 1e-9 p0, residual below the tolerance), it is the
  only stage left, and the strains of the two branches at stage 163 differ by far more
  than the path error (1e-2 of εx at least).
"""

import numpy as np
import pytest

from conftest import ROOT
from gem.core.loadpath import stage_targets
from gem.core.packing import read_packing
from gem.core.scene import load_scene
from gem.engines import gem as adapter
from gem.engines.gem import simulate
from gem.solver import path, stability
from gem.solver.stage import at_rest

FCC14 = ROOT / "reference_runs" / "scenes" / "fcc14.toml"
ROUGH = ["loading.mu_sigma=0", "contact.friction_deg=45"]


def test_stability_test_finds_the_first_unstable_equilibrium():
    scene = load_scene(FCC14, ROUGH)
    packing = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    model = adapter.solver_model(scene, packing)
    settings = adapter.solver_settings(scene)
    ws = path.make_workspace(model, settings, np.zeros(packing.n, bool))
    targets = {t.stage: t for t in adapter.solver_targets(stage_targets(scene))}
    found = {}
    for out, _ in adapter.scene_path(scene, packing, stage_targets(scene), ws, model, settings):
        if out.stage in (162, 163):
            eq, target = out.equilibrium, targets[out.stage]
            found[out.stage] = stability.unstable_mode(model, settings, ws, eq, target)
            if out.stage == 163:
                break
    assert found[162] is None
    rate, mode = found[163]
    assert rate > 0.05
    prob, z, state = at_rest(model, settings, ws, eq, target)
    J = prob.jacobian(z, state)
    J = J.toarray() if hasattr(J, "toarray") else J
    d = prob.damping(J.diagonal())
    growth = (J @ mode) / d
    assert np.abs(growth + rate * mode).max() <= 1e-9 * np.abs(growth).max()


@pytest.fixture(scope="module")
def both():
    return {
        mode: simulate(load_scene(FCC14, [*ROUGH, f"gem.unstable={mode}"]), progress=False)
        for mode in ("keep", "leave")
    }


def test_keeping_newtons_equilibria_ends_at_a_peak_at_166(both):
    stages, _, meta = both["keep"]
    assert meta["end_reason"] == "peak" and meta["last_converged_stage"] == 166
    assert meta["model"]["unstable_left_stages"] == [] == meta["model"]["relaxed_stages"]


def test_leaving_the_unstable_equilibrium_completes_the_path_on_yades_branch(both):
    kept, _, _ = both["keep"]
    stages, contacts, meta = both["leave"]
    assert meta["end_reason"] == "path_complete" and meta["last_converged_stage"] == 167
    assert meta["model"]["unstable_left_stages"] == [163]
    assert meta["model"]["relaxed_stages"] == [163]
    before = stages["stage"] <= 162
    assert (
        stages[before]
        .drop(columns=["wall_s"])
        .equals(kept[kept["stage"] <= 162].drop(columns=["wall_s"]))
    )
    left = stages[stages["stage"] == 163].iloc[0]
    newton_163 = kept[kept["stage"] == 163].iloc[0]
    assert (left["n_contacts"], left["n_sliding"]) == (24, 4)
    assert (newton_163["n_contacts"], newton_163["n_sliding"]) == (28, 16)
    assert left["relaxed"] == 1 and left["residual"] <= 1e-10
    for axis in "xyz":
        assert abs(left[f"s{axis}"] - left[f"target_s{axis}"]) <= 1e-9 * 5.0  # p0 = 5
    assert abs(left["ex"] - newton_163["ex"]) > 1e-2 * abs(newton_163["ex"])
    numbers = stages.select_dtypes("number").drop(columns=["mu_sigma"])
    assert np.isfinite(numbers.to_numpy(float)).all()
    assert np.isfinite(contacts.select_dtypes("number").to_numpy(float)).all()


def test_meta_says_where_the_stability_test_ran(both):
    """meta model.stability_test: every converged stage of fcc14 (39 unknowns) with
    "leave"; not run with "keep"; and not run, saying why, where the system is above
    STABILITY_UP_TO unknowns (random1k: 3039), whose Newton equilibria are then kept."""
    assert both["leave"][2]["model"]["stability_test"] == "every converged stage"
    assert both["keep"][2]["model"]["stability_test"].startswith("not run (gem.unstable")
    scene = load_scene(
        ROOT / "reference_runs" / "scenes" / "random1k.toml",
        ["loading.iso_increment=1.0", "loading.max_stages=1", "gem.unstable=leave"],
    )
    _, _, meta = simulate(scene, progress=False)
    assert meta["model"]["stability_test"].startswith("not run: 3039 unknowns")
    assert meta["model"]["unstable_left_stages"] == []
