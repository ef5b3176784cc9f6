"""Tests of the random141 packing generator (gem.packings.random, docs/decisions.md §3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from gem.packings import random as rp


@pytest.fixture(scope="module")
def packing():
    """The default packing (default seed and settings), generated once for the module."""
    return rp.generate()


def _fmt(a):
    return "\n".join("%.17g" % v for v in np.asarray(a, float).ravel())


# --- the default packing ------------------------------------------------------------------


def test_counts(packing):
    """141 spheres: 33 internal, 108 boundary; arrays shaped (141,3), (141,), (141,)."""
    assert packing["pos"].shape == (141, 3)
    assert packing["radius"].shape == (141,)
    assert packing["boundary"].dtype == bool and packing["boundary"].shape == (141,)
    assert int((~packing["boundary"]).sum()) == 33
    assert int(packing["boundary"].sum()) == 108


def test_diameters_are_the_drawn_sample(packing):
    """Diameters lie in [0.4, 0.8] cm and equal 0.5*default_rng(seed).uniform(0.4, 0.8, 141)
    (the first draw of the seed's stream) except for the rattlers resized to fill their
    cages, which stats["resized"] lists with their drawn radius: at most 8 of them, each
    among the 40 spheres nearest the centroid (Chebyshev) and changed by less than 50 %."""
    pos, r = packing["pos"], packing["radius"]
    d = 2.0 * r
    assert d.min() >= 0.4 and d.max() <= 0.8
    drawn = 0.5 * np.random.default_rng(rp.DEFAULT_SEED).uniform(0.4, 0.8, size=141)
    resized = packing["stats"]["resized"]
    ids = [g["id"] for g in resized]
    assert len(ids) <= 8
    same = np.ones(141, bool)
    same[ids] = False
    assert np.array_equal(r[same], drawn[same])
    rank = np.argsort(
        np.argsort(np.max(np.abs(pos - pos.mean(axis=0)), axis=1), kind="stable"), kind="stable"
    )
    for g in resized:
        assert g["drawn_radius"] == drawn[g["id"]]
        assert g["radius"] == r[g["id"]]
        assert abs(g["radius"] / g["drawn_radius"] - 1.0) < 0.5
        assert rank[g["id"]] < 40


def test_deterministic(packing):
    """Two calls with the same seed give byte-identical %.17g text for pos, radius, roles."""
    again = rp.generate()
    for key in ("pos", "radius", "boundary"):
        assert _fmt(again[key]) == _fmt(packing[key]), key


def test_shell_core_rule(packing):
    """Internal = the 33 centres nearest the centroid c of all centres in the Chebyshev
    distance max_k |x_k - c_k|: every internal centre is at most as far as every boundary
    centre; the internal centres lie inside the convex hull of the boundary centres (the
    shell encloses the core) and no internal sphere reaches the hull's faces."""
    pos, r, b = packing["pos"], packing["radius"], packing["boundary"]
    dist = np.max(np.abs(pos - pos.mean(axis=0)), axis=1)
    assert dist[~b].max() <= dist[b].min()
    hull = ConvexHull(pos[b])
    # signed distance to each facet plane (a·x + c, |a| = 1, negative inside)
    s = pos[~b] @ hull.equations[:, :3].T + hull.equations[:, 3]
    assert np.all(s < -r[~b][:, None])


def test_overlaps_small_and_positive(packing):
    """Every contact (overlap > 0) has overlap <= 1e-4 of the smaller radius and >= 1e-7 of it
    (engines see it as a contact); the mean overlap is 1e-5 of the mean radius (±10 %);
    no non-contact pair has a gap below 1e-6 (ri+rj) (no ambiguous near-contacts)."""
    pos, r = packing["pos"], packing["radius"]
    pairs, ov = rp.contact_pairs(pos, r)
    rmin = np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])
    assert len(pairs) > 200
    assert np.all(ov > 0)
    assert np.max(ov / rmin) <= 1e-4
    assert np.min(ov / rmin) >= 1e-7
    assert abs(ov.mean() / r.mean() / 1e-5 - 1.0) < 0.1
    _near, ovn = rp.contact_pairs(pos, r, tol=1e-6)
    assert np.sum(ovn <= 0) == 0


def test_overlap_stress_below_one_percent_of_p0(packing):
    """Love–Weber stress of the overlaps alone, fn = 1000*overlap, V = hull volume of the
    boundary centres: |p| < 0.01*p0 = 0.02 and every component |sigma_ij| < 0.02."""
    from gem.core.measures import hull_volume, love_weber_stress

    pos, r, b = packing["pos"], packing["radius"], packing["boundary"]
    pairs, ov = rp.contact_pairs(pos, r)
    l = pos[pairs[:, 1]] - pos[pairs[:, 0]]
    n = l / np.linalg.norm(l, axis=1)[:, None]
    sigma = love_weber_stress(1000.0 * ov[:, None] * n, l, hull_volume(pos[b]))
    p = np.trace(sigma) / 3.0
    assert 0 < p < 0.02
    assert np.max(np.abs(sigma)) < 0.02
    assert packing["stats"]["overlap_stress_fraction"] == pytest.approx(p / 2.0, rel=1e-9)


def test_no_internal_rattlers_default_seed(packing):
    """The default packing has no internal rattler (find_rattlers returns []), every internal
    sphere has >= 4 contacts and its contact normals enclose the origin (cage margin > 0)."""
    pos, r, b = packing["pos"], packing["radius"], packing["boundary"]
    assert list(rp.find_rattlers(pos, r, b)) == []
    st = packing["stats"]
    assert st["n_rattlers"] == 0
    assert st["coordination_internal_min"] >= 4
    assert st["min_cage_margin_internal"] > 0


def test_internal_coordination(packing):
    """Mean coordination of the internal spheres (all their contacts) is >= 4 (and below 8:
    a random packing, not the 12 of a close-packed lattice)."""
    z = packing["stats"]["coordination_internal"]
    assert 4.0 <= z < 8.0


def test_porosity_plausible(packing):
    """Porosity inside the convex hull of the boundary centres is that of a random packing of
    polydisperse spheres, between 0.33 (a generous lower bound: polydisperse random close
    packing of this size range is about 0.35) and 0.42 (random loose packing); the reported
    value matches an independent Monte Carlo
    estimate (200k points, fixed seed) within 0.01."""
    pos, r, b = packing["pos"], packing["radius"], packing["boundary"]
    por = packing["stats"]["porosity_hull"]
    assert 0.33 < por < 0.42
    from scipy.spatial import Delaunay, cKDTree

    pts = pos[b]
    g = np.random.default_rng(0).uniform(pts.min(axis=0), pts.max(axis=0), size=(200000, 3))
    g = g[Delaunay(pts).find_simplex(g) >= 0]
    d, idx = cKDTree(pos).query(g, k=8)
    mc = 1.0 - np.any(d < r[idx], axis=1).mean()
    assert abs(mc - por) < 0.01


def test_not_a_lattice(packing):
    """Bond-orientational order of the contact network: the global Steinhardt Q6 over all
    contact directions is < 0.2 (random packings: ~1/sqrt(N_contacts) ~ 0.05–0.1; FCC 0.575,
    simple cubic 0.354)."""
    pos, r = packing["pos"], packing["radius"]
    pairs, _ = rp.contact_pairs(pos, r)
    n = pos[pairs[:, 1]] - pos[pairs[:, 0]]
    n /= np.linalg.norm(n, axis=1)[:, None]
    cos = np.clip(n @ n.T, -1.0, 1.0)
    q6 = math.sqrt(np.polynomial.legendre.legval(cos, [0] * 6 + [1]).mean())
    assert q6 < 0.2


def test_stats_keys(packing):
    """stats reports the numbers the lead needs, consistent with the arrays."""
    st = packing["stats"]
    for key in (
        "n_contacts",
        "coordination_internal",
        "coordination_all",
        "porosity_hull",
        "max_overlap_over_rmin",
        "mean_overlap_over_rmean",
        "overlap_stress_fraction",
        "n_rattlers",
        "shell_core_rule",
        "porosity_definition",
    ):
        assert key in st, key
    pairs, _ = rp.contact_pairs(packing["pos"], packing["radius"])
    assert st["n_contacts"] == len(pairs)
    assert st["coordination_all"] == pytest.approx(2 * len(pairs) / 141)


# --- contact and rattler detection on hand-made cases -----------------------------------


def _cage(directions, dist=1.0 - 1e-6):
    """Unit sphere 0 (internal) at the origin, neighbours of radius 0.5 (boundary) at dist."""
    directions = np.asarray(directions, float)
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    pos = np.vstack([np.zeros(3), dist * directions])
    radius = np.full(len(pos), 0.5)
    boundary = np.ones(len(pos), bool)
    boundary[0] = False
    return pos, radius, boundary


FCC12 = (
    [(a, b, 0) for a in (-1, 1) for b in (-1, 1)]
    + [(a, 0, b) for a in (-1, 1) for b in (-1, 1)]
    + [(0, a, b) for a in (-1, 1) for b in (-1, 1)]
)
TETRA = [(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)]


def test_contact_pairs_simple():
    """Three spheres r=0.5 on a line at x=0, 0.999, 2.5: one contact (0,1) with overlap 0.001;
    with tol=0.5 the pair (1,2) (gap 0.501 = 0.501*(ri+rj)) is still out, with tol=0.6 in."""
    pos = np.array([[0, 0, 0], [0.999, 0, 0], [2.5, 0, 0]], float)
    r = np.full(3, 0.5)
    pairs, ov = rp.contact_pairs(pos, r)
    assert pairs.tolist() == [[0, 1]]
    assert ov[0] == pytest.approx(0.001)
    assert rp.contact_pairs(pos, r, tol=0.5)[0].tolist() == [[0, 1]]
    assert rp.contact_pairs(pos, r, tol=0.6)[0].tolist() == [[0, 1], [1, 2]]


def test_fcc_cage_is_not_a_rattler():
    """A sphere touching its 12 FCC neighbours (overlap 1e-6) is held: no rattler, and its
    cage margin is the inradius of the cuboctahedron of unit normals, sqrt(2/3)·... > 0.5."""
    pos, r, b = _cage(FCC12)
    assert list(rp.find_rattlers(pos, r, b)) == []
    n = pos[1:] / np.linalg.norm(pos[1:], axis=1)[:, None]
    assert rp.cage_margin(n) > 0.5


def test_tetrahedral_cage_is_not_a_rattler():
    """Four contacts at the vertices of a regular tetrahedron hold the sphere (margin 1/3)."""
    pos, r, b = _cage(TETRA)
    assert list(rp.find_rattlers(pos, r, b)) == []
    n = pos[1:] / np.linalg.norm(pos[1:], axis=1)[:, None]
    assert rp.cage_margin(n) == pytest.approx(1.0 / 3.0)


def test_isolated_sphere_is_a_rattler():
    """The FCC cage expanded by 10 % (gaps 0.1 = 0.1 (ri+rj)): the internal sphere has no
    contact -> [0]; with overlap_tol=0.11 those gaps count as contacts -> []."""
    pos, r, b = _cage(FCC12, dist=1.1)
    assert list(rp.find_rattlers(pos, r, b)) == [0]
    assert list(rp.find_rattlers(pos, r, b, overlap_tol=0.11)) == []


def test_three_contacts_is_a_rattler():
    """Three contacts (three tetrahedron vertices) are fewer than 4 -> rattler [0]."""
    pos, r, b = _cage(TETRA[:3])
    assert list(rp.find_rattlers(pos, r, b)) == [0]


def test_hemisphere_is_a_rattler():
    """Six contacts all with z > 0 (a hemispherical cup) cannot hold the sphere -> [0];
    five on the equator plus one at the pole (closed hemisphere, margin 0) can be held by
    friction, so the validation's default (open hemisphere) does not flag it, while the
    generator's strict cage (min_margin = 1e-3) does -> [0]."""
    cup = [
        (math.cos(a), math.sin(a), 0.3) for a in np.linspace(0, 2 * math.pi, 5, endpoint=False)
    ] + [(0, 0, 1)]
    pos, r, b = _cage(cup)
    assert list(rp.find_rattlers(pos, r, b)) == [0]
    flat = [
        (math.cos(a), math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, 5, endpoint=False)
    ] + [(0, 0, 1)]
    pos, r, b = _cage(flat)
    assert list(rp.find_rattlers(pos, r, b)) == []
    assert list(rp.find_rattlers(pos, r, b, min_margin=1e-3)) == [0]


def test_boundary_spheres_are_never_rattlers():
    """An isolated sphere flagged boundary is not reported (its motion is prescribed)."""
    pos, r, b = _cage(FCC12, dist=1.1)
    b[:] = True
    assert list(rp.find_rattlers(pos, r, b)) == []


# --- density control ------------------------------------------------------------------------


@pytest.mark.slow
def test_friction_loosens():
    """Density control: for seed 1 (measured: 0.369 at friction 0, 0.393 at 0.5), generation
    friction 0.5 gives a hull porosity at least 0.01 larger than frictionless generation. It
    holds on average over seeds (0.363 vs 0.386), not for every seed."""
    dense = rp.generate(generation_friction=0.0)["stats"]["porosity_hull"]
    loose = rp.generate(generation_friction=0.5)["stats"]["porosity_hull"]
    assert loose > dense + 0.01
