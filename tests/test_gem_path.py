"""GEM along the paper's load paths: targets held, linear before slip, energy, refinement.

Problems (fcc14 unless stated) and the exact answers:
- every recorded stage meets its target stresses, so p = p0 and μσ = the scene's value
  along a constant-p path, to the Newton tolerance (1e-10 of p0; μσ to 1e-6 since its
  denominator σz − σy is small on the first shear stages);
- in small-displacement analysis the response before the first slip is exactly linear:
  equal stress steps give equal strain steps (to 1e-8);
- updated geometry converges to small displacement as the load shrinks: the relative
  difference of pre-slip strains is proportional to the strain, so scaling p0 and the
  increments by 1/10 divides it by 10 (ratio within [7, 13]);
- energy: work done on the boundary = stored spring energy + frictional dissipation;
  exact (round-off) before the first slip in small displacement, and after slip to an
  error that halves when the increment halves (a first-order dissipation estimate);
- refinement: the strain at equal target stress converges as the increment shrinks.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from gem.engines.gem import simulate
from gem.core.measures import mu_sigma as mu_sigma_of


@pytest.mark.parametrize("mu", [-1.0, 0.0, 1.0])
def test_targets_p_and_mu_sigma_held(fcc14_scene, mu):
    stages, _, meta = simulate(fcc14_scene(f"loading.mu_sigma={mu}"), progress=False)
    assert meta["end_reason"] in ("peak", "no_equilibrium", "path_complete")
    for k in ("x", "y", "z"):
        assert_allclose(stages[f"s{k}"], stages[f"target_s{k}"], rtol=0, atol=1e-9 * 5.0)
    shear = stages[stages["phase"] == "shear"]
    assert len(shear) > 30
    assert_allclose(shear["p"], 5.0, rtol=1e-10)
    assert_allclose(mu_sigma_of(shear["sx"], shear["sy"], shear["sz"]), mu, atol=1e-6)
    assert (stages["residual"] <= 1e-10).all()
    # shear strains are zero and the cell symmetric: shear stresses are round-off, except on
    # the last stages before a limit point, where the nearly singular stiffness amplifies it,
    # and past a bifurcation (the internal stiffness no longer positive definite), where the
    # path may leave the symmetric branch
    symmetric = stages["stage"] < first_bifurcation(fcc14_scene(f"loading.mu_sigma={mu}"))
    shear_stress = np.abs(stages[["sxy", "syz", "szx"]].to_numpy())[symmetric.to_numpy()]
    assert shear_stress[:-3].max() < 1e-9 * 5.0


def first_bifurcation(scene) -> int:
    """First stage whose equilibrium has an internal stiffness with a negative eigenvalue of
    its symmetric part (fcc14 mu_sigma = 0: stage 150, five stages before its z-face spheres
    detach); a stage past the end when there is none."""
    from gem.core.loadpath import stage_targets
    from gem.core.packing import read_packing
    from gem.engines.gem import solver_model, solver_settings, solver_targets
    from gem.solver.path import make_workspace, run_path
    from gem.solver.stage import stress_strain_tangent

    packing = read_packing(scene.packing_path)
    model, settings = solver_model(scene, packing), solver_settings(scene)
    frozen = np.zeros(packing.n, bool)
    ws = make_workspace(model, settings, frozen)
    last = 0
    for out in run_path(model, settings, solver_targets(stage_targets(scene)), frozen, ws):
        if not out.converged:
            break
        last = out.stage
        if stress_strain_tangent(model, settings, ws, out.equilibrium)[2] < 0:
            return out.stage
    return last + 1


def test_small_displacement_is_linear_before_slip(fcc14_scene):
    stages, _, _ = simulate(
        fcc14_scene("gem.geometry=small", "loading.mu_sigma=-0.5"), progress=False
    )
    shear = stages[(stages["phase"] == "shear")]
    pre = shear[shear["n_sliding"] == 0]
    assert len(pre) > 20
    steps = np.diff(pre[["ex", "ey", "ez"]].to_numpy(), axis=0)
    assert_allclose(
        steps, np.broadcast_to(steps[0], steps.shape), rtol=0, atol=1e-8 * np.abs(steps).max()
    )
    iso = stages[stages["phase"] == "isotropic"]
    ratio = iso["ex"] / iso["target_sx"]
    assert_allclose(ratio, ratio.iloc[0], rtol=1e-8)


def _pre_slip_difference(fcc14_scene, scale):
    common = [
        f"loading.p0={5.0 * scale!r}",
        f"loading.iso_increment={0.06 * scale!r}",
        f"loading.increment={0.06 * scale!r}",
        "loading.max_stages=60",
        "loading.mu_sigma=0",
    ]
    small, _, _ = simulate(fcc14_scene("gem.geometry=small", *common), progress=False)
    upd, _, _ = simulate(fcc14_scene("gem.geometry=updated", *common), progress=False)
    n = min(len(small), len(upd))
    a = small[["ex", "ey", "ez"]].to_numpy()[:n]
    b = upd[["ex", "ey", "ez"]].to_numpy()[:n]
    return np.abs(a - b).max() / np.abs(a).max(), np.abs(a).max()


def test_updated_geometry_converges_to_small_displacement(fcc14_scene):
    d1, e1 = _pre_slip_difference(fcc14_scene, 1.0)
    d2, e2 = _pre_slip_difference(fcc14_scene, 0.1)
    assert d1 < 10 * e1  # the difference is of the order of the strain
    assert 7.0 < d1 / d2 < 13.0  # and proportional to it


def test_energy_balance_exact_before_slip_in_small_displacement(fcc14_scene):
    stages, _, _ = simulate(
        fcc14_scene("gem.geometry=small", "loading.max_stages=20"), progress=False
    )
    assert (stages["dissipation"] == 0).all()
    assert_allclose(stages["work"], stages["stored_energy"], rtol=1e-9)


def test_energy_balance_error_halves_with_the_increment(fcc14_scene):
    """μσ = −1 through its slip groups to σz = 10 (before the peak, all runs converge)."""
    errors = []
    for inc in (0.06, 0.03):
        stages, _, _ = simulate(
            fcc14_scene(
                f"loading.increment={inc}",
                "loading.mu_sigma=-1",
                f"loading.max_stages={int(round(5.0 / inc))}",
            ),
            progress=False,
        )
        last = stages.iloc[-1]
        assert last["dissipation"] > 0.05 * last["work"]  # slips really dissipate
        errors.append(
            abs(last["work"] - last["stored_energy"] - last["dissipation"]) / last["work"]
        )
    assert errors[0] < 1e-2
    assert 0.35 < errors[1] / errors[0] < 0.65


def test_strains_converge_under_increment_refinement(fcc14_scene):
    """γoct at the targets σz = 5.06·k shared by the increments 0.06, 0.03, 0.015 up to
    σz = 8.96 (μσ = 0): the differences shrink as the increment is refined, and before the
    first slip they are zero (elastic response is path independent) to 1e-8."""
    runs = {}
    for inc in (0.06, 0.03, 0.015):
        stages, _, _ = simulate(
            fcc14_scene(
                f"loading.increment={inc}",
                "loading.mu_sigma=0",
                f"loading.max_stages={int(round(3.96 / inc))}",
                # whole stages: the increment sets the error (with the default path
                # tolerance the tolerance does, test_path_tolerance.py)
                "gem.path_tolerance=0",
            ),
            progress=False,
        )
        s = stages[stages["phase"] == "shear"].copy()
        s["key"] = np.round(s["target_sz"], 9)
        runs[inc] = s.set_index("key")
    keys = runs[0.06].index
    g = {inc: runs[inc].loc[keys, "gamma_oct"].to_numpy() for inc in runs}
    slip = runs[0.06].loc[keys, "n_sliding"].to_numpy() > 0
    assert slip.any() and (~slip).any()
    d1 = np.abs(g[0.06] - g[0.03])
    d2 = np.abs(g[0.03] - g[0.015])
    scale = np.abs(g[0.015]).max()
    assert d1[~slip].max() < 1e-8 * scale and d2[~slip].max() < 1e-8 * scale
    assert d2.max() < d1.max()
    assert d2.max() < 1e-2 * scale
