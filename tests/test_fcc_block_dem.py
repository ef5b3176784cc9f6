"""YADE and LIGGGHTS on the n = 3 FCC block (docs/model.md, FCC blocks; DEM settings).

Problem: the committed block scene, consolidation to p0 = 5 and five triaxial stages
(Δσz = 0.06). Answer: every stage settles in both engines (LIGGGHTS did not settle stage 1
while its dt was 0.50·2/ω_max of the 12-coordinated network with the tangential dashpots;
the shared DEM layer caps dt at 0.4·2/ω_max), and the strains are the updated-geometry
affine lattice model's (gem.compare.lattice) within the DEM pre-slip bound of
gem/compare/tolerances.toml (2e-3 of the largest strain: stress_tol = 1e-4 p0 per stage).
"""

import numpy as np
import pytest

from conftest import ROOT, have
from gem.api import run
from gem.compare import lattice
from gem.core.loadpath import stage_targets
from gem.core.scene import load_scene

SCENE = ROOT / "reference_runs" / "scenes" / "fcc_block.toml"


@pytest.mark.parametrize("engine", ["liggghts", "yade"])
def test_block_settles_and_follows_the_lattice(tmp_path, engine):
    if not have(engine):
        pytest.skip(f"{engine} not installed")
    scene = load_scene(SCENE, ["loading.max_stages=5"])
    r = run(scene, engine, out_dir=tmp_path / "run")
    assert r.meta["end_reason"] == "max_stages" and len(r.stages) == 89
    model = lattice.affine_block_path(3, 142.2, 99.54, 25.0, stage_targets(scene))
    st = r.stages
    scale = np.abs(model[["ex", "ez"]].to_numpy()).max()
    for k in ("ex", "ey", "ez"):
        assert np.abs(st[k].to_numpy() - model[k].to_numpy()).max() < 2e-3 * scale


@pytest.mark.parametrize("engine", ["yade", "liggghts"])
def test_mixed_control_prescribes_ez_and_holds_the_lateral_stresses(tmp_path, engine):
    """fcc14, triaxial, loading.control = mixed, Δεz = 2e-5 per stage, 10 stages: the DEM
    servo holds σx = σy = p0 within stress_tol·p0 = 5e-4 while εz = εz(consolidated) +
    k·Δεz exactly (to 1e-12 of εz: the scripts prescribe it), σz rising with εz."""
    if not have(engine):
        pytest.skip(f"{engine} not installed")
    scene = load_scene(
        ROOT / "reference_runs" / "scenes" / "fcc14.toml",
        [
            "loading.path=triaxial",
            "loading.control=mixed",
            "loading.strain_increment=2e-5",
            "loading.max_stages=10",
        ],
    )
    st = run(scene, engine, out_dir=tmp_path / "run").stages.set_index("stage")
    assert len(st) == 94
    base = st.loc[84, "ez"]
    k = np.arange(1, 11)
    ez = st.loc[85:94, "ez"].to_numpy()
    assert np.abs(ez - (base + k * 2e-5)).max() < 1e-12 * ez.max()
    assert np.abs(st.loc[85:94, ["sx", "sy"]].to_numpy() - 5.0).max() <= 5e-4
    assert (np.diff(st.loc[84:94, "sz"].to_numpy()) > 0).all()


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["liggghts", "yade"])
def test_block_follows_the_deformed_lattice_plateau_past_the_peak(tmp_path, engine):
    """n = 3 block, mixed control: εz raised by 4e-5 per stage for 60 stages (Δεz = 2.4e-3,
    the peak is at 1.38e-3) with σx = σy = 5 held. Answer: σz/σx rises to the peak and then
    stays on the sliding-and-opening ratio of the deformed lattice, 2 tanθ tan(θ + φ) with
    tanθ = (1 − εz)/(1 − εx) (5.4727 at the peak, falling slowly as θ drops below 45°: the
    Thornton plateau of updated geometry), within the stage tolerance 2·stress_tol = 2e-4
    of the ratio, at every stage past the peak; the peak is within 2e-4 of it too."""
    if not have(engine):
        pytest.skip(f"{engine} not installed")
    scene = load_scene(
        SCENE,
        ["loading.control=mixed", "loading.strain_increment=4e-5", "loading.max_stages=60"],
    )
    st = run(scene, engine, out_dir=tmp_path / "run").stages
    shear = st[st["phase"] == "shear"]
    ratio = (shear["sz"] / shear["sx"]).to_numpy()
    deformed = lattice.peak_ratio_updated(25.0, shear["ex"], shear["ez"])
    past = np.arange(len(ratio)) > np.argmax(ratio)
    assert past.sum() >= 20 and (shear["n_sliding"].to_numpy()[past] == 504).all()
    assert np.abs(ratio[past] - deformed[past]).max() < 2e-4 * ratio.max()
    assert abs(ratio.max() - deformed[np.argmax(ratio)]) < 2e-4 * ratio.max()
