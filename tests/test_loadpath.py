"""Stage targets shared by every engine (docs/model.md §8).

- consolidation to p0 = 5 in steps of 0.06: 84 stages, the last exactly 5;
- constant_p: p stays exactly p0 and μσ is the scene's for every μσ in [−1, 1];
  Δσy = −Δ(3 + μσ)/(3 − μσ) (μσ = 1: −2Δ, so σy reaches 0 after 5/0.12 = 41.7 stages and
  the table stops at 41 shear stages: no tensile targets);
- triaxial: σx = σy = p0, σz = p0 + kΔ up to max_stages.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from gem.core.loadpath import constant_p_rates, stage_targets
from gem.core.measures import mean_stress, mu_sigma


def scene(**load):
    base = {
        "p0": 5.0,
        "iso_increment": 0.06,
        "path": "constant_p",
        "mu_sigma": -1.0,
        "increment": 0.06,
        "max_stages": 2000,
    }
    base.update(load)
    return {"loading": base}


def test_isotropic_consolidation_stages():
    t = stage_targets(scene(path="isotropic"))
    assert len(t) == 84 and (t["phase"] == "isotropic").all()
    assert t["target_sz"].iloc[-1] == 5.0
    assert_allclose(t["target_sx"].iloc[:3], [0.06, 0.12, 0.18])
    assert (t["stage"] == np.arange(1, 85)).all()


@pytest.mark.parametrize("mu", [-1.0, -0.5, 0.0, 0.5, 1.0])
def test_constant_p_holds_p_and_mu_sigma(mu):
    t = stage_targets(scene(mu_sigma=mu))
    shear = t[t["phase"] == "shear"]
    assert len(shear) > 20
    assert_allclose(
        mean_stress(shear["target_sx"], shear["target_sy"], shear["target_sz"]), 5.0, rtol=1e-14
    )
    assert_allclose(
        mu_sigma(shear["target_sx"], shear["target_sy"], shear["target_sz"]), mu, atol=1e-12
    )
    assert (t[["target_sx", "target_sy", "target_sz"]].to_numpy() > 0).all()


def test_constant_p_rates_by_hand():
    assert_allclose(constant_p_rates(-1.0), (-0.5, -0.5, 1.0))
    assert_allclose(constant_p_rates(1.0), (1.0, -2.0, 1.0))
    assert_allclose(constant_p_rates(0.0), (0.0, -1.0, 1.0))


def test_constant_p_stops_before_tension():
    t = stage_targets(scene(mu_sigma=1.0))
    assert (t["phase"] == "shear").sum() == 41
    assert t["target_sy"].iloc[-1] == pytest.approx(5.0 - 41 * 0.12)


def test_triaxial_and_stage_limit():
    t = stage_targets(
        scene(path="triaxial", p0=2.0, iso_increment=0.02, increment=0.006, max_stages=10)
    )
    shear = t[t["phase"] == "shear"]
    assert len(t) == 110 and len(shear) == 10
    assert (shear["target_sx"] == 2.0).all() and (shear["target_sy"] == 2.0).all()
    assert_allclose(shear["target_sz"], 2.0 + 0.006 * np.arange(1, 11))


def test_stress_paths_are_stress_controlled_with_zero_target_ez():
    """Every stage of a stress path: control "stress", target_ez exactly 0.0 (never NaN)."""
    for load in ({"path": "triaxial"}, {"mu_sigma": 0.5}, {"path": "isotropic"}):
        t = stage_targets(scene(**load))
        assert (t["control"] == "stress").all()
        assert (t["target_ez"] == 0.0).all()


def test_mixed_control_targets():
    """control = mixed (triaxial): 84 consolidation stages as before (stress), then k = 1…20
    mixed stages with σx = σy = σz-placeholder = p0 and target_ez = k·Δεz exactly."""
    t = stage_targets(scene(path="triaxial", control="mixed", strain_increment=1e-4, max_stages=20))
    iso, mixed = t[t["phase"] == "isotropic"], t[t["phase"] == "shear"]
    assert len(iso) == 84 and (iso["control"] == "stress").all() and (iso["target_ez"] == 0).all()
    assert len(mixed) == 20 and (mixed["control"] == "mixed").all()
    assert (mixed[["target_sx", "target_sy", "target_sz"]].to_numpy() == 5.0).all()
    assert_allclose(mixed["target_ez"], np.arange(1, 21) * 1e-4, rtol=1e-15)
    assert (t["stage"] == np.arange(1, 105)).all()
    assert not t.isna().any().any()
