"""Invariants of eq. (10)–(14), the Love–Weber stress and the slip test, by hand.

Hand-computed answers:
- σ = (2, 1, 3): p = 2, τoct = sqrt(((0)² + (−1)² + 1²)/3) = sqrt(2/3), μσ = 2·1/2 − 1 = 0;
- σx = σy (μσ = −1, axisymmetric compression) and σx = σz (μσ = +1);
- with shear stresses (τxy, τyz, τzx) = (1, 0, 0) on an isotropic p: τoct = sqrt(2/3);
- ε = (1, 2, 3)·1e-3: εv = 6e-3, γoct(paper) = sqrt(2/3)/√3·1e-3·... (see test), and the
  usual octahedral shear strain is exactly twice the paper's;
- two spheres pressed by f along x with branch d in a volume V: σxx = f·d/V, others 0;
- a contact at |ft| = tanφ·fn slides, one at (1 − 1e-6)·tanφ·fn does not.
"""

import math

import numpy as np
from numpy.testing import assert_allclose

from gem.core import measures as m


def test_p_tau_oct_mu_sigma_by_hand():
    assert_allclose(m.mean_stress(2.0, 1.0, 3.0), 2.0)
    assert_allclose(m.tau_oct(2.0, 1.0, 3.0), math.sqrt(2.0 / 3.0))
    assert_allclose(m.stress_ratio(2.0, 1.0, 3.0), math.sqrt(2.0 / 3.0) / 2.0)
    assert_allclose(m.mu_sigma(2.0, 1.0, 3.0), 0.0, atol=1e-15)
    assert_allclose(m.mu_sigma(1.0, 1.0, 3.0), -1.0)
    assert_allclose(m.mu_sigma(3.0, 1.0, 3.0), 1.0)


def test_tau_oct_counts_shear_stresses_twice():
    assert_allclose(m.tau_oct(5.0, 5.0, 5.0, 1.0, 0.0, 0.0), math.sqrt(2.0 / 3.0))
    assert_allclose(m.tau_oct(5.0, 5.0, 5.0, 0.0, 1.0, 1.0), math.sqrt(4.0 / 3.0))


def test_mu_sigma_undefined_in_isotropic_state():
    """σz − σy = 0: μσ is 0/0 and is reported as missing, never as a number."""
    assert np.isnan(m.mu_sigma(5.0, 5.0, 5.0))
    assert np.isnan(m.mu_sigma(5.0, 5.0, 5.0 + 1e-6))


def test_volumetric_and_octahedral_strain():
    ex, ey, ez = 1e-3, 2e-3, 3e-3
    assert_allclose(m.eps_v(ex, ey, ez), 6e-3)
    # deviators (−1, 0, 1)e-3: γoct = sqrt((1 + 0 + 1)/3)·1e-3
    assert_allclose(m.gamma_oct(ex, ey, ez), math.sqrt(2.0 / 3.0) * 1e-3)
    # the usual definition (2/3)·sqrt(1 + 1 + 4)·1e-3 is exactly twice the paper's
    assert_allclose(m.gamma_oct_conventional(ex, ey, ez), (2.0 / 3.0) * math.sqrt(6.0) * 1e-3)
    assert_allclose(m.gamma_oct_conventional(ex, ey, ez), 2.0 * m.gamma_oct(ex, ey, ez))
    # engineering shear strains enter halved
    assert_allclose(m.gamma_oct(0, 0, 0, 1e-3, 0, 0), math.sqrt(0.5e-6 / 3.0))


def test_love_weber_two_spheres():
    f, d, V = 3.0, 0.5, 2.0
    s = m.love_weber_stress([[f, 0, 0]], [[d, 0, 0]], V)
    expected = np.zeros((3, 3))
    expected[0, 0] = f * d / V
    assert_allclose(s, expected)


def test_love_weber_asymmetry_diagnostic():
    """A tangential force f·y on a branch d·x gives σyx = f·d/V and σxy = 0: the symmetric
    part is f·d/(2V) off-diagonal and the skew part as large: |skew|/|σ| = √2/2."""
    s = m.love_weber_stress([[0, 2.0, 0]], [[1.0, 0, 0]], 1.0)
    assert_allclose(s[1, 0], 2.0)
    assert_allclose(m.symmetric_part(s)[0, 1], 1.0)
    assert_allclose(m.stress_asymmetry(s), math.sqrt(0.5))


def test_love_weber_isotropic_cage():
    """Six contacts of force f along ±x, ±y, ±z at branch d in V: σ = 2fd/V·I."""
    e = np.eye(3)
    branches = np.vstack([e, -e]) * 0.4
    forces = np.vstack([e, -e]) * 1.5
    assert_allclose(m.love_weber_stress(forces, branches, 3.0), 2 * 1.5 * 0.4 / 3.0 * np.eye(3))


def test_hull_volume_unit_cube():
    pts = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 2)], float)
    assert_allclose(m.hull_volume(pts), 2.0)


def test_slip_test_threshold():
    mu = math.tan(math.radians(25.0))
    fn = np.array([1.0, 1.0, 1.0, 0.0])
    ft = np.array([mu, mu * (1 - 1e-6), mu * (1 - 1e-10), 0.0])
    assert m.is_sliding(fn, ft, 25.0).tolist() == [True, False, True, False]
    # frictionless contacts under load are always at the limit
    assert m.is_sliding([1.0], [0.0], 0.0).tolist() == [True]


def test_spring_energy():
    assert_allclose(m.spring_energy([2.0], [1.0], kn=4.0, kt=2.0), 4 / 8 + 1 / 4)


def test_spring_energies_of_a_path_are_each_stages_energy():
    """Stages of 0, 1, 9 and 300 contacts at once: each value is spring_energy of its own rows
    to the bit (np.sum's pairwise order in the compiled loop), and the one-contact stage is
    the hand value fn²/(2kn) + ft²/(2kt) = 4/8 + 1/4; without tangential springs (kt = 0)
    only the normal part counts."""
    rng = np.random.default_rng(3)
    lengths = np.array([0, 1, 9, 300])
    fn, ft = rng.uniform(0, 5, lengths.sum()), rng.uniform(0, 2, lengths.sum())
    fn[0], ft[0] = 2.0, 1.0
    ends = np.cumsum(lengths)
    for kt in (2.0, 0.0):
        got = m.spring_energies(fn, ft, ends, 4.0, kt)
        each = [m.spring_energy(fn[a:b], ft[a:b], 4.0, kt) for a, b in zip(ends - lengths, ends)]
        assert got.tolist() == each
        assert got[0] == 0.0
        assert got[1] == 4 / 8 + (1 / 4 if kt else 0.0)
