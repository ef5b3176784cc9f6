"""GEM at the extremes: every case has a clear outcome, never a NaN, never a hang.

Problems (fcc14, μσ = 0 unless stated) and the outcome each must give:
- friction 0: tangential forces vanish, so rotations carry no stiffness and are not
  modelled at all (meta model.rotational_dofs = false). The isolated FCC cell is then a
  mechanism — a face sphere is pushed out of the cell by its four face neighbours and
  nothing resists along its face normal — so stage 1 already has no equilibrium: a
  reported loss of stability with nothing recorded, not a regularised answer;
- friction 89°: nothing slides before the path completes (σy → 0);
- kt/kn = 1e-6: the face spheres are held along their face normal only by kt, so the
  cell again cannot be held: loss of stability at stage 1; kt/kn = 10: converges;
- kn, kt, p0 and the increments all scaled by 1e-6 or 1e+6: the same dimensionless
  answer (strains, stress ratios) to 1e-8, as kn/(p0·d) is unchanged;
- an increment 100× the scene's (Δσz = 6): the one shear stage is past the peak, the
  sub-steps cannot reach it, the path ends cleanly after consolidation;
- loading well past the peak: the path ends at a recorded stage, nothing after it;
- barely separated spheres (gaps 1e-6·d): the gaps are closed by an isotropic compression
  of the whole packing first, and the path is the touching cell's.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from conftest import ROOT, write_scene
from gem.engines.gem import simulate
from gem.core.packing import Packing
from gem.packings.lattice import fcc14
from gem.core.scene import load_scene


def run(fcc14_scene, *ov):
    return simulate(fcc14_scene(*ov, "loading.mu_sigma=0"), progress=False)


def no_nan(stages, contacts):
    for df in (stages, contacts):
        num = df.select_dtypes("number").drop(columns=["mu_sigma"], errors="ignore")
        assert np.isfinite(num.to_numpy(dtype=float)).all()


def test_frictionless_fcc_cell_is_a_mechanism(fcc14_scene):
    stages, contacts, meta = run(fcc14_scene, "contact.friction_deg=0")
    assert meta["model"]["rotational_dofs"] is False
    assert meta["end_reason"] in ("peak", "no_equilibrium") and len(stages) == 0
    assert "stage 1 " in meta["end_detail"]


def test_friction_89_never_slides(fcc14_scene):
    stages, contacts, meta = run(fcc14_scene, "contact.friction_deg=89")
    no_nan(stages, contacts)
    assert meta["end_reason"] == "path_complete"
    assert (stages["n_sliding"] == 0).all()


def test_tiny_kt_cannot_hold_the_cell(fcc14_scene):
    stages, contacts, meta = run(fcc14_scene, "contact.kt=1.422e-4")
    assert meta["end_reason"] in ("peak", "no_equilibrium") and len(stages) == 0


def test_large_kt_converges(fcc14_scene):
    stages, contacts, meta = run(fcc14_scene, "contact.kt=1422.0")
    no_nan(stages, contacts)
    assert len(stages) > 84 and (stages["residual"] <= 1e-10).all()


@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_stiffness_scale_gives_the_same_dimensionless_answer(fcc14_scene, scale):
    def scaled(s):
        return [
            f"contact.kn={142.2 * s!r}",
            f"contact.kt={99.54 * s!r}",
            f"loading.p0={5.0 * s!r}",
            f"loading.iso_increment={0.06 * s!r}",
            f"loading.increment={0.06 * s!r}",
            "loading.max_stages=60",
        ]

    base, _, _ = run(fcc14_scene, *scaled(1.0))
    other, c, _ = run(fcc14_scene, *scaled(scale))
    no_nan(other, c)
    assert len(base) == len(other) == 144
    e0, e1 = base[["ex", "ey", "ez"]].to_numpy(), other[["ex", "ey", "ez"]].to_numpy()
    assert_allclose(e1, e0, rtol=0, atol=1e-8 * np.abs(e0).max())
    assert_allclose(other["stress_ratio"], base["stress_ratio"], rtol=0, atol=1e-9)
    assert (other["n_sliding"].to_numpy() == base["n_sliding"].to_numpy()).all()


def test_huge_increment_ends_cleanly(fcc14_scene):
    stages, contacts, meta = simulate(
        fcc14_scene("loading.increment=6.0", "loading.mu_sigma=-1"), progress=False
    )
    no_nan(stages, contacts)
    assert meta["end_reason"] in ("peak", "no_equilibrium")
    assert len(stages) == 84 and (stages["phase"] == "isotropic").all()


def test_loading_past_the_peak_stops_at_the_last_equilibrium(fcc14_scene):
    stages, contacts, meta = simulate(fcc14_scene("loading.mu_sigma=-1"), progress=False)
    assert meta["end_reason"] in ("peak", "no_equilibrium")
    assert meta["end_of_path"]["residual_history"]
    assert meta["last_converged_stage"] == stages["stage"].max() == len(stages)
    assert contacts["stage"].max() == len(stages)
    assert stages["stress_ratio"].iloc[-1] > 0.5


def test_barely_separated_spheres_close_onto_the_touching_path(tmp_path):
    """fcc14 scaled apart by 1 + δ, δ = 1e-6 (no pair touches): GEM first compresses the
    whole packing isotropically by ε* = δ/(1 + δ), which makes it exactly the touching cell,
    then follows that cell's path. Positions X(1 + δ)(1 − e) = X(1 − e_touch), so the strains
    are e = ε* + e_touch/(1 + δ), and τoct/p and the end are the touching cell's."""
    p, delta = fcc14(0.02), 1e-6
    sep = Packing(pos=p.pos * (1 + delta), radius=p.radius, boundary=p.boundary)
    common = dict(kn=142.2, kt=99.54, p0=5.0, iso_increment=0.5, max_stages=60)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    touching = simulate(load_scene(write_scene(tmp_path / "a", p, **common)), progress=False)
    apart = simulate(load_scene(write_scene(tmp_path / "b", sep, **common)), progress=False)
    (st_t, _, meta_t), (st_s, contacts, meta_s) = touching, apart
    eps = delta / (1 + delta)
    assert meta_t["model"]["closing_strain"] is None
    assert meta_s["model"]["closing_strain"] == pytest.approx(eps, rel=1e-9)
    assert meta_s["end_reason"] == meta_t["end_reason"] and len(st_s) == len(st_t) > 60
    assert_allclose(st_s["stress_ratio"], st_t["stress_ratio"], rtol=0, atol=1e-9)
    for k in ("ex", "ey", "ez"):
        scale = np.abs(st_t[k]).max()
        assert_allclose(st_s[k], eps + st_t[k] / (1 + delta), rtol=0, atol=1e-8 * scale)
    no_nan(st_s, contacts)


def test_a_first_stage_without_equilibrium_is_not_a_peak():
    """random141 from its touching state with a fifth of its consolidation step (0.004),
    without relaxation through snap-throughs (gem.snap_through = "end"): the first tangent
    step opens about a hundred contacts, the rest is a mechanism, and Newton finds no
    equilibrium at stage 1. Nothing has carried load, so the end is ``no_equilibrium`` (it
    was labelled a peak: the tangent with the statuses one step on is singular), flagged
    ``before_any_load``, with the mechanism reported. (With the default, "relax", the
    packing snaps through and the path goes on: tests/test_relax.py.)"""
    scene = load_scene(
        ROOT / "reference_runs" / "scenes" / "random141.toml",
        ["loading.iso_increment=0.004", "loading.max_stages=1", "gem.snap_through=end"],
    )
    stages, _, meta = simulate(scene, progress=False)
    assert len(stages) == 0
    assert meta["end_reason"] == "no_equilibrium"
    end = meta["end_of_path"]
    assert end["before_any_load"] is True
    assert end["tangent_ratio"] > 0.99 and end["tangent_ratio_next"] < 0.05
    assert len(end["opening_contacts"]) > 50
