"""DEM settings have one meaning each (docs/model.md, DEM settings): computed once in
gem.engines.dem and written as numbers into both standalone scripts.

- timestep: dt = timestep_factor · √(2 m_min / max(kn, 3.5 kt)) (m_min: lightest free sphere);
- density_scaling: every sphere gets the mass of the mean sphere volume;
- servo modulus: the largest eigenvalue of the affine stiffness
  D_ik = (1/V0) Σ |l|² [(kn − kt) n_i² n_k² + kt δ_ik n_i²] of the touching pairs.
For an FCC block with kt < kn the largest eigenvalue is the isotropic one,
4 kn d² N_c / (12 V0) (the deviatoric pair is kn + 3 kt per 12 directions, below 4 kn).
"""

import math
import re

import numpy as np
import pytest
from numpy.testing import assert_allclose

from conftest import ROOT
from gem.core.packing import read_packing
from gem.core.scene import load_scene
from gem.engines import liggghts, yade
from gem.engines.dem import derived_settings, servo_modulus
from gem.packings.lattice import fcc_block

SCENES = ROOT / "reference_runs" / "scenes"


def yade_numbers(script):
    text = script.read_text()

    def grab(name):
        return eval(re.search(rf"^{name} = (.+?)(\s+#.*)?$", text, re.M).group(1))

    return grab("DT"), grab("SERVO_MODULUS"), grab("SPHERE_MASS")


def liggghts_numbers(deck):
    text = deck.read_text()
    dt = float(re.search(r"^timestep\s+(\S+)", text, re.M).group(1))
    modulus = float(re.search(r"^variable\s+Mmod\s+equal\s+(\S+)", text, re.M).group(1))
    rows = (deck.parent / liggghts.DATA_NAME).read_text().split("Atoms")[1].split("\n")
    atoms = np.array([[float(v) for v in r.split()] for r in rows if r.strip()])
    mass = atoms[:, 3] * 4.0 / 3.0 * math.pi * (atoms[:, 2] / 2) ** 3
    return dt, modulus, mass


@pytest.mark.parametrize("scaling", [True, False])
@pytest.mark.parametrize("scene_name", ["random141", "fcc14"])
def test_both_scripts_carry_the_same_numbers(tmp_path, scene_name, scaling):
    """Same timestep_factor and density_scaling in [yade] and [liggghts]: the exported YADE
    script and LIGGGHTS deck hold the same dt, servo modulus and sphere masses."""
    flag = "true" if scaling else "false"
    sets = [f"{e}.{k}" for e in ("yade", "liggghts") for k in (f"density_scaling={flag}",)]
    sets += ["yade.timestep_factor=0.2", "liggghts.timestep_factor=0.2"]
    scene = load_scene(SCENES / f"{scene_name}.toml", sets)
    dt_y, m_y, mass_y = yade_numbers(yade.export(scene, tmp_path / "y"))
    dt_l, m_l, mass_l = liggghts_numbers(liggghts.export(scene, tmp_path / "l"))
    assert dt_y == dt_l and m_y == m_l
    packing = read_packing(scene.packing_path)
    if scaling:
        assert_allclose(mass_l, mass_y, rtol=1e-15)
    else:
        assert mass_y is None
        assert_allclose(mass_l, 2.65 * 4.0 / 3.0 * math.pi * packing.radius**3, rtol=1e-15)
    d = derived_settings(packing, scene.data["contact"], scene.data["yade"])
    kn, kt = scene.data["contact"]["kn"], scene.data["contact"]["kt"]
    m_min = d["mass_min"]
    assert dt_y == pytest.approx(0.2 * math.sqrt(2 * m_min / max(kn, 3.5 * kt)), rel=1e-15)


@pytest.mark.parametrize("cells", [2, 3, 5])
def test_servo_modulus_of_an_fcc_block_by_hand(cells):
    """FCC block, d = 0.02, kn = 142.2, kt = 99.54: M = 4 kn d² N_c / (12 V0), N_c =
    12 n²(2n+1), V0 = (n d √2)³ (to 1e-13: sums over N_c terms)."""
    d, kn, kt = 0.02, 142.2, 99.54
    p = fcc_block(cells, d)
    v0 = (cells * d * math.sqrt(2)) ** 3
    n_c = 12 * cells**2 * (2 * cells + 1)
    m, source = servo_modulus(p.pos, p.radius, kn, kt, v0)
    assert m == pytest.approx(4 * kn * d**2 * n_c / (12 * v0), rel=1e-13)
    assert f"{n_c} touching pairs" in source
    assert servo_modulus(p.pos, p.radius, kn, kt, v0, setting=7.0) == (7.0, "setting")


def test_highest_frequency_of_one_sphere_on_a_fixed_one():
    """One free sphere (mass m, I = 0.4 m r²) touching one fixed sphere: the normal mode has
    ω² = kn/m, the tangential spring couples translation and rotation with
    ω² = kt (1/m + r²/I) = 3.5 kt/m (the other mode is the rolling one, ω = 0)."""
    from gem.core.packing import Packing
    from gem.engines.dem import highest_frequency, sphere_masses

    p = Packing(
        pos=np.array([[0.0, 0, 0], [1.0, 0, 0]]),
        radius=np.array([0.5, 0.5]),
        boundary=np.array([True, False]),
    )
    mass = sphere_masses(p.radius, 2.0, False)
    for kn, kt in ((100.0, 10.0), (100.0, 70.0)):
        w = highest_frequency(p, kn, kt, mass, False)
        assert w**2 == pytest.approx(max(kn, 3.5 * kt) / mass[1], rel=1e-12)


def test_timestep_cap_only_where_the_network_needs_it():
    """dt = min(timestep_factor·dt_crit, 0.4·2/ω_max): inactive on fcc14 and random141 (their
    dt is timestep_factor·dt_crit), active on the 12-coordinated FCC block (0.452 → 0.4)."""
    for name, capped in (("fcc14", False), ("random141", False), ("fcc_block", True)):
        scene = load_scene(SCENES / f"{name}.toml")
        packing = read_packing(scene.packing_path)
        for engine in ("yade", "liggghts"):
            d = derived_settings(packing, scene.data["contact"], scene.data[engine])
            factor_dt = scene.data[engine]["timestep_factor"] * d["dt_crit"]
            assert d["dt_capped"] is capped
            if capped:
                assert d["dt"] == pytest.approx(0.4 * 2 / d["omega_max"], rel=1e-15)
                assert d["dt"] < factor_dt
            else:
                assert d["dt"] == factor_dt
