"""The generator's compiled DEM kernels (gem.packings.dem_kernels) against the whole-array
numpy arithmetic they replaced, bit for bit.

Exact equality, not a tolerance: the kernels promise to round every operation as the
numpy code did, in the same order, so that a seed gives the same packing bytes as before
(tests/test_random_large.py regenerates the committed random1k). Problems: a random cloud
of 1500 spheres (diameters in [0.4, 0.8], solid fraction ~0.4) with random velocities,
spins and tangential springs.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gem.packings import dem_kernels as dk


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(3)
    n = 1500
    r = 0.5 * rng.uniform(0.4, 0.8, n)
    half = 0.5 * (4.0 / 3.0 * np.pi * np.sum(r**3) / 0.4) ** (1.0 / 3.0)
    x = rng.uniform(-half, half, (n, 3))
    return rng, x, r


def _numpy_pairs(x, r, skin):
    """The k-d tree Verlet list the numpy DEM built."""
    pairs = cKDTree(x).query_pairs(2 * r.max() + skin, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    gap = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1) - r[pairs[:, 0]] - r[pairs[:, 1]]
    return pairs[gap < skin]


@pytest.mark.parametrize("skin", [0.0, 0.015, 0.2])
def test_near_pairs_is_the_kd_tree_list(cloud, skin):
    """Cell list = k-d tree + numpy filter: same pairs, same lexicographic order."""
    _, x, r = cloud
    got = dk.near_pairs(x, r, np.arange(len(r)), 2 * r.max() + skin, skin)
    want = _numpy_pairs(x, r, skin)
    assert len(want) > 1000
    np.testing.assert_array_equal(got, want)


def test_gather_sums_as_bincount(cloud):
    """Net force and torque per sphere equal numpy.bincount over (first, second) entries
    (+f and t·r_first on the first sphere, -f and t·r_second on the second), bit for bit."""
    rng, x, r = cloud
    n = len(r)
    pairs = _numpy_pairs(x, r, 0.2)
    first, second = pairs[:, 0], pairs[:, 1]
    m = len(pairs)
    f = rng.standard_normal((m, 3)) * rng.uniform(1e-6, 1.0, (m, 1))
    t = rng.standard_normal((m, 3))
    start, entry = dk.incidence(first, second, np.arange(n))
    force, torque = np.empty((n, 3)), np.empty((n, 3))
    dk.gather(start, entry, f, t, r[first], r[second], force, torque)
    both = np.concatenate([first, second])
    for a in range(3):
        want_f = np.bincount(both, np.concatenate([f[:, a], -f[:, a]]), n)
        want_t = np.bincount(both, np.concatenate([t[:, a] * r[first], t[:, a] * r[second]]), n)
        np.testing.assert_array_equal(force[:, a], want_f)
        np.testing.assert_array_equal(torque[:, a], want_t)


def _numpy_pair_forces(x, v, w, first, second, r, ft, kt_dt, mu):
    """The numpy DEM's force step on (3, m) arrays (its arithmetic, as it was written)."""

    def cross(a, b):
        return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                         a[0] * b[1] - a[1] * b[0]])  # fmt: skip

    x, v, w, ft = x.T, v.T, w.T, ft.T
    r_first, r_second = r[first], r[second]
    dx = x.take(second, axis=1) - x.take(first, axis=1)
    dist = np.sqrt((dx * dx).sum(axis=0))
    ov = (r_first + r_second) - dist
    nrm = dx / dist
    fn = np.where(ov > 0, ov, 0.0)
    wr = w.take(first, axis=1) * r_first + w.take(second, axis=1) * r_second
    vrel = v.take(second, axis=1) - v.take(first, axis=1) - cross(wr, nrm)
    ft = ft + kt_dt * vrel
    ft -= (ft * nrm).sum(axis=0) * nrm
    cap = mu * fn
    mag = np.sqrt((ft * ft).sum(axis=0))
    ft *= np.where(mag > cap, cap / np.where(mag > 0, mag, 1.0), 1.0)
    return fn, ft.T, (ft - fn * nrm).T, cross(nrm, ft).T


def test_pair_forces_as_numpy(cloud):
    """Normal force, capped tangential spring, force on the first sphere and n × ft of
    every Verlet pair (touching or not, sliding or sticking) equal the numpy step's."""
    rng, x, r = cloud
    pairs = _numpy_pairs(x, r, 0.2)
    first, second = pairs[:, 0], pairs[:, 1]
    m, n = len(pairs), len(r)
    v, w = rng.standard_normal((n, 3)) * 1e-3, rng.standard_normal((n, 3)) * 1e-2
    ft0 = rng.standard_normal((m, 3)) * 1e-3
    ft, f, t, fn = ft0.copy(), np.empty((m, 3)), np.empty((m, 3)), np.empty(m)
    rf, rs = r[first], r[second]
    dk.pair_forces(x, v, w, first, second, rf, rs, rf + rs, ft, 0.7 * 0.15, 0.1, f, t, fn)
    want = _numpy_pair_forces(x, v, w, first, second, r, ft0, 0.7 * 0.15, 0.1)
    assert 0 < np.sum(fn > 0) < m  # open and closed pairs both present
    for got, exp in zip((fn, ft, f, t), want):
        np.testing.assert_array_equal(got, exp)


def test_carry_springs_keeps_surviving_pairs():
    """Springs of pairs still in the list are carried over, new pairs start at zero."""
    old_keys = np.array([3, 7, 9, 20], np.int64)
    old_ft = np.arange(12, dtype=float).reshape(4, 3) + 1.0
    new_keys = np.array([1, 7, 8, 20, 25], np.int64)
    got = dk.carry_springs(old_keys, old_ft, new_keys)
    want = np.zeros((5, 3))
    want[1], want[3] = old_ft[1], old_ft[3]
    np.testing.assert_array_equal(got, want)


def test_integrate_as_numpy(cloud):
    """Cundall-damped step: F - 0.7 |F| sign(v), then v, w and x, as the numpy step did."""
    rng, x, r = cloud
    n = len(r)
    force, torque = rng.standard_normal((n, 3)), rng.standard_normal((n, 3))
    v, w = rng.standard_normal((n, 3)), rng.standard_normal((n, 3))
    v[::7] = 0.0  # sign(0) = 0: no damping on a component at rest
    inv_inertia_dt = 1.0 / (0.4 * r**2) * 0.15
    want_v = v + (force - 0.7 * np.abs(force) * np.sign(v)) * 0.15
    want_w = w + (torque - 0.7 * np.abs(torque) * np.sign(w)) * inv_inertia_dt[:, None]
    want_x = x + want_v * 0.15
    x1 = x.copy()
    dk.integrate(force, torque, v, w, x1, inv_inertia_dt, 0.15, 0.7)
    for got, exp in ((v, want_v), (w, want_w), (x1, want_x)):
        np.testing.assert_array_equal(got, exp)


def test_spatial_order_changes_no_bit():
    """The DEM keeps its rows in a spatial order for speed; 400 steps of compression of a
    300-sphere gas from that order and from the drawn order end at the same bytes."""
    from gem.packings import random as rp

    rng = np.random.default_rng(5)
    r = 0.5 * rng.uniform(0.4, 0.8, 300)
    half = 0.5 * (4.0 / 3.0 * np.pi * np.sum(r**3) / 0.25) ** (1.0 / 3.0)
    x = rp._rsa_batched(rng, r, half)
    runs = []
    for spatial in (True, False):
        dem = rp._Dem(x, r, half, 0.1, spatial=spatial)
        dem.run(1e-3, 1e-3, 0.0, max_steps=4000, min_steps=0)  # tol 0: never static
        runs.append((dem.positions(), dem.radii(), dem.h, len(dem.I)))
    assert not np.array_equal(rp._Dem(x, r, half, 0.1).order, np.arange(300))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert runs[0][2:] == runs[1][2:] and runs[0][3] > 300  # jammed: a contact network
