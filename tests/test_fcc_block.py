"""FCC blocks on GEM against their closed-form answers (docs/model.md, FCC blocks).

n×n×n FCC cells of equal spheres (d = 0.02, kn = 142.2, kt = 99.54, φ = 25°), the spheres on
the block's faces driven by the boundary strain, triaxial path from isotropic p0 = 5:

- the affine field (every sphere at (I − E)X, no rotation) is an exact equilibrium before and
  after slip, so every contact of one of the six direction classes carries the same force
  and the strains are those of the six-class lattice model gem.compare.lattice (no solver
  code), at every n;
- small geometry: consolidation strain p0/((C11 + 2C12)(1 + 1/(2n))), pre-slip
  dσz/dεz = (C11 − 2C12²/(C11 + C12))(1 + 1/(2n)) (the hull-volume factor of a finite block),
  dεx/dεz = −(kn − kt)/(3kn + kt) = −3/37 exactly, and the path ends within one stage below
  Thornton's σz/σx = 2(1 + μ)/(1 − μ) = 5.49495;
- updated geometry shifts both, and the shift is predicted, not tolerated: the tangent
  ratio leaving p0 by the first-order prestress formula (turning normal forces soften kt by
  N0/|l|, the prestress adds p0/(1 − ε0) to C12), the whole path by the updated-geometry
  lattice model, the peak by the deformed-lattice ratio 2 tanθ tan(θ + φ),
  tanθ = (1 − εz)/(1 − εx).
"""

import math

import numpy as np
import pandas as pd
import pytest

from conftest import ROOT, write_scene
from gem.api import run
from gem.compare import lattice
from gem.core.loadpath import stage_targets
from gem.core.scene import load_scene
from gem.packings.lattice import fcc_block

KN, KT, PHI, D = 142.2, 99.54, 25.0, 0.02
SCENE = ROOT / "reference_runs" / "scenes" / "fcc_block.toml"


def block_run(tmp_path, cells, geometry, tolerance=1e-10, **load):
    kw = dict(p0=5.0, iso_increment=5.0, increment=1.0, max_stages=30)
    kw.update(load)
    path = write_scene(
        tmp_path,
        fcc_block(cells, D),
        name=f"b{cells}",
        kn=KN,
        kt=KT,
        friction_deg=PHI,
        path="triaxial",
        extra=f'[gem]\ngeometry = "{geometry}"\ntolerance = {tolerance!r}\n',
        **kw,
    )
    scene = load_scene(path)
    return scene, run(scene, "gem", out_dir=tmp_path / "run")


def class_spread(contacts: pd.DataFrame) -> float:
    """Largest difference of the force vector within a direction class (normal up to sign,
    the force taken along the same sign), over the largest force, per stage."""
    worst = 0.0
    for _, c in contacts.groupby("stage"):
        n = c[["nx", "ny", "nz"]].to_numpy()
        f = c[["fx", "fy", "fz"]].to_numpy()
        flip = np.where((n[np.arange(len(n)), np.argmax(np.abs(n) > 0.1, axis=1)] < 0), -1, 1)
        n, f = n * flip[:, None], f * flip[:, None]
        key = np.round(n * 2, 0).astype(int)
        scale = np.abs(f).max()
        for k in np.unique(key, axis=0):
            sel = (key == k).all(axis=1)
            worst = max(worst, float(np.abs(f[sel] - f[sel].mean(axis=0)).max() / scale))
    return worst


@pytest.mark.parametrize("cells", [2, 3, 4, 5, 6])
def test_affine_field_is_exact_before_and_after_slip(tmp_path, cells):
    """Small geometry, p0 = 5 in one stage, then Δσz = 4 to σz/σx = 5 (first slip at 3.39, so
    stages 3-5 slide): every stage has the six-class lattice model's strains (1e-12 of the
    largest) and equal forces within each class (1e-11 of the largest, with the Newton
    tolerance at 1e-13); the contact population's cubic symmetry makes n irrelevant."""
    scene, r = block_run(tmp_path, cells, "small", 1e-13, increment=4.0, max_stages=5)
    st = r.stages
    model = lattice.affine_block_path(cells, KN, KT, PHI, stage_targets(scene), geometry="small")
    assert len(st) == len(model) == 6 and (st["n_sliding"].to_numpy()[3:] > 0).all()
    scale = np.abs(st[["ex", "ey", "ez"]].to_numpy()).max()
    for k in ("ex", "ey", "ez"):
        assert np.abs(st[k].to_numpy() - model[k].to_numpy()).max() < 1e-12 * scale
    assert class_spread(r.contacts) < 1e-11


@pytest.mark.parametrize("cells", [2, 3, 6])
def test_small_geometry_moduli_and_strain_ratio(tmp_path, cells):
    """Small geometry, before slip: εiso = p0/((C11 + 2C12)·f_n), Δεz = Δσz/(E_ax·f_n),
    Δεx/Δεz = −(kn − kt)/(3kn + kt), f_n = 1 + 1/(2n) (1e-12)."""
    scene, r = block_run(tmp_path, cells, "small", max_stages=3)
    st = r.stages.set_index("stage")
    f = lattice.stress_factor(cells)
    c11, c12 = lattice.bulk_moduli(KN, KT, D / 2)
    assert st.loc[1, "ex"] == pytest.approx(5.0 / ((c11 + 2 * c12) * f), rel=1e-12)
    assert st.loc[1, "ez"] == pytest.approx(5.0 / lattice.bulk_modulus_3k(KN, KT, D / 2, cells))
    dez = st.loc[2, "ez"] - st.loc[1, "ez"]
    assert dez == pytest.approx(1.0 / lattice.axial_modulus(KN, KT, D / 2, cells), rel=1e-12)
    ratio = (st.loc[2, "ex"] - st.loc[1, "ex"]) / dez
    assert ratio == pytest.approx(-(KN - KT) / (3 * KN + KT), rel=1e-12)
    assert lattice.strain_ratio(KN, KT) == pytest.approx(-3 / 37, rel=1e-15)  # kt = 0.7 kn


@pytest.fixture(scope="module")
def committed_block_runs(tmp_path_factory):
    """The committed scene (n = 3, Δσz = 0.06) in small geometry (~15 s), and in updated
    geometry with Δσz = 0.24 (~12 s; the model check below holds at any increment)."""
    out = {}
    for geometry, extra in (("small", []), ("updated", ["loading.increment=0.24"])):
        d = tmp_path_factory.mktemp(geometry)
        scene = load_scene(SCENE, [f"gem.geometry={geometry}", *extra])
        out[geometry] = (scene, run(scene, "gem", out_dir=d / "run"))
    return out


def test_peak_within_one_stage_of_thornton_small_geometry(committed_block_runs):
    """Small geometry, n = 3: the ratio of the committed path is −3/37 to 1e-12 and the last
    converged stage is within one stage (Δσz/σx = 0.012) below 2(1 + μ)/(1 − μ), and the path
    ends there as a peak (the next stage's target exceeds the strength: the block flows)."""
    scene, r = committed_block_runs["small"]
    m = lattice.block_metrics(r.stages, scene)
    assert m["strain_ratio"] == pytest.approx(-3 / 37, rel=1e-12)
    assert m["thornton_ratio"] == pytest.approx(5.4949548, rel=1e-7)
    assert 0.0 < m["thornton_ratio"] - m["peak_ratio"] <= 0.06 / 5.0
    assert r.meta["end_reason"] == "peak"


def test_updated_geometry_shift_is_predicted(committed_block_runs):
    """Updated geometry, n = 3: (a) the tangent ratio leaving p0 is the first-order prestress
    formula (−0.081355, +0.34 % on −3/37) to 1e-4 relative (the next order is Δεz/ε0 of one
    stage, 1e-2 of the 3e-3 shift); (b) the whole path is the updated-geometry lattice model
    (strains 1e-9 of the largest, same first-slip and last stage; at Δσz = 0.06 the secant
    ratio is +0.43 % and the peak −0.56 %, as the issue measured); (c) the last stage is
    within one stage below 2 tanθ tan(θ + φ) at its own strains (θ below 45°)."""
    scene, r = committed_block_runs["updated"]
    st = r.stages.set_index("stage")
    n_iso = int((r.stages["phase"] == "isotropic").sum())
    tangent = (st.loc[n_iso + 1, "ex"] - st.loc[n_iso, "ex"]) / (
        st.loc[n_iso + 1, "ez"] - st.loc[n_iso, "ez"]
    )
    predicted = lattice.strain_ratio_prestressed(KN, KT, 5.0, 3)
    assert predicted / lattice.strain_ratio(KN, KT) - 1 == pytest.approx(0.00338, abs=5e-5)
    assert tangent == pytest.approx(predicted, rel=1e-4)
    assert st.loc[n_iso, "ex"] == pytest.approx(lattice.isotropic_prestrain(KN, 5.0, 3), 1e-9)

    model = lattice.affine_block_path(3, KN, KT, PHI, stage_targets(scene), geometry="updated")
    assert len(model) == len(st)
    scale = np.abs(st[["ex", "ez"]].to_numpy()).max()
    for k in ("ex", "ey", "ez"):
        assert np.abs(st[k].to_numpy() - model[k].to_numpy()).max() < 1e-9 * scale
    assert int(model[model.n_sliding_classes > 0].stage.min()) == int(
        r.stages[r.stages.n_sliding > 0].stage.min()
    )
    m = lattice.block_metrics(r.stages, scene)
    assert 0.004 < m["strain_ratio_rel"] < 0.0045
    assert 0.0 < m["peak_ratio_deformed"] - m["peak_ratio"] <= 0.24 / 5.0
    assert m["peak_ratio_deformed"] < m["thornton_ratio"]
    assert math.isclose(m["peak_ratio"], float(model.sz.iloc[-1] / model.sx.iloc[-1]), rel_tol=1e-9)
