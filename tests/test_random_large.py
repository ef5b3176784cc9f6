"""Large random packings with a one-layer boundary shell (``gemwb pack random --n N``).

The generator (gem.packings.random.generate_large) draws N diameters uniform in
[0.4, 0.8], places them by RSA, jams them with the small DEM between rigid walls, cages
or removes the internal rattlers and deflates the contacts to a mean overlap of 1e-5 r.
Boundary = the spheres whose gap to the bounding box of the jammed packing (of the
sphere surfaces) is below d_min, decided before deflation; deflation then moves each
centre by at most stats["deflation_max_move"], and spheres it brings within d_min of the
box join the shell. Internal rattlers that six rounds of caging could not repair are
pinned (made boundary: prescribed, no equilibrium asked of them), at most 0.5 % of the
spheres. So in the file every internal sphere is at least d_min from the box (exactly),
and every boundary sphere but the pinned ones less than d_min + 2 x move (the sphere
and the box face each move; one layer up to that).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from conftest import ROOT, assert_regenerates
from gem.core.packing import contact_pairs, find_rattlers, read_packing
from gem.packings import random as rp

D_MIN, D_MAX = 0.4, 0.8


def rp_pardiso() -> bool:
    from gem.core.pardiso import pardiso_available

    return pardiso_available()


PACKINGS = ROOT / "reference_runs" / "packings"
MOVE_BOUND = 0.025  # cm (6 % of d_min): deflation relaxes the jamming overlaps (mean 1e-3 d);
# measured deflation_max_move 0.0072 (n = 250, seed 7), 0.0096 (1000), 0.021 (10^4, seed 1)


@pytest.fixture(scope="module")
def small():
    return rp.generate_large(250, seed=7)


def _fmt(a):
    return "\n".join("%.17g" % v for v in np.asarray(a, float).ravel())


def _box_gap(pos, radius):
    """Gap of each sphere to the nearest face of the packing's bounding box."""
    lo = (pos - radius[:, None]).min(axis=0)
    hi = (pos + radius[:, None]).max(axis=0)
    return np.minimum(pos - radius[:, None] - lo, hi - pos - radius[:, None]).min(axis=1)


def check_packing(pos, radius, boundary, label, move=MOVE_BOUND, pinned=None):
    """The properties every generated packing must have (see the module docstring)."""
    internal = ~boundary
    # contacts: small positive overlaps, no gross ones
    pairs, ov = contact_pairs(pos, radius, 0.0)
    rmin = np.minimum(radius[pairs[:, 0]], radius[pairs[:, 1]])
    assert ov.min() > 0 and (ov / rmin).max() < 1e-4, label
    assert 0.5e-5 < ov.mean() / radius.mean() < 2e-5, label
    # coordination: every internal sphere has >= 4 contacts, the mean is that of a
    # frictional jammed packing (isostatic frictionless 6, frictional 4..6)
    deg = np.bincount(pairs.ravel(), minlength=len(radius))
    assert deg[internal].min() >= 4, label
    assert 5.0 < deg[internal].mean() < 6.5, label
    # no internal rattlers (gem.core.packing.find_rattlers, the rule every engine uses)
    assert len(find_rattlers(pos, radius, boundary, 0.0)) == 0, label
    # one-layer shell: boundary spheres are within d_min of the box, internal ones are
    # not (exact), up to the deflation's moves (the sphere and the box face: 2 x move)
    gap = _box_gap(pos, radius)
    far = np.flatnonzero(boundary & (gap >= D_MIN + 2 * move))  # pinned rattlers only
    assert len(far) <= 0.005 * len(radius), label
    if pinned is not None:
        assert set(far.tolist()) <= set(pinned), label
    assert gap[internal].min() >= D_MIN, label
    # the shell encloses the core: internal centres inside the boundary centres' hull
    hull = ConvexHull(pos[boundary])
    assert np.all(pos[internal] @ hull.equations[:, :3].T + hull.equations[:, 3] < 0), label
    # diameters within the drawn range
    assert 2 * radius.min() >= D_MIN and 2 * radius.max() <= D_MAX, label


def test_small_packing_properties(small):
    """N = 250, seed 7: the checks of check_packing; porosity in the hull of the boundary
    centres 0.33..0.42 (random141: 0.375); at most 2 % of the drawn spheres removed."""
    st = small["stats"]
    assert st["deflation_max_move"] < MOVE_BOUND
    check_packing(
        small["pos"],
        small["radius"],
        small["boundary"],
        "n=250",
        st["deflation_max_move"],
        st["pinned"],
    )
    assert 0.33 < st["porosity_hull"] < 0.42
    assert st["n_removed"] <= 0.02 * 250 and st["n"] == 250 - st["n_removed"]
    assert st["n_rattlers"] == 0 and st["internal_inside_boundary_hull"]


def test_deterministic_per_seed(small):
    """Same seed: byte-identical %.17g text; another seed: a different packing."""
    again = rp.generate_large(250, seed=7)
    for key in ("pos", "radius", "boundary"):
        assert _fmt(again[key]) == _fmt(small[key]), key
    other = rp.generate_large(250, seed=8)
    assert _fmt(other["radius"]) != _fmt(small["radius"])


def test_drawn_diameters_kept_except_caged(small):
    """Radii are the seed's first draw, 0.5*default_rng(seed).uniform(0.4, 0.8, N), for
    every sphere that was neither caged (resized) nor removed."""
    st = small["stats"]
    drawn = 0.5 * np.random.default_rng(7).uniform(D_MIN, D_MAX, size=250)
    kept = np.delete(drawn, st["removed"])
    same = small["radius"] == kept
    assert np.sum(~same) == st["n_resized"]
    assert st["n_resized"] <= 0.2 * 250


@pytest.mark.parametrize("name", ["random1k", "random10k"])
def test_committed_packings(name):
    """The committed random1k / random10k packings pass check_packing; at 10^4 most
    spheres are internal (> 70 %)."""
    path = PACKINGS / f"{name}.csv"
    if not path.exists():
        pytest.skip(f"{path} not generated yet")
    p = read_packing(path)
    check_packing(p.pos, p.radius, p.boundary, name)
    assert len(p.rattlers) == 0
    if name == "random10k":
        assert p.internal.mean() > 0.7


@pytest.mark.slow
def test_cli_reproduces_random1k(tmp_path):
    """gemwb pack random --n 1000 --seed 1 reproduces the committed random1k.csv
    (conftest.assert_regenerates)."""
    committed = PACKINGS / "random1k.csv"
    out = tmp_path / "r.csv"
    r = subprocess.run(
        [sys.executable, "-m", "gem", "pack", "random", "--n", "1000", "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert_regenerates(out, committed)


def test_cli_needs_n(capsys):
    from gem.cli import main

    assert main(["pack", "random", "-o", "/nonexistent/x.csv"]) == 2
    err = capsys.readouterr().err
    assert "--n" in err and len(err.strip().splitlines()) == 1


def _clearances(x, radius, pairs):
    """(the overlaps of the contacts ``pairs``, in their sorted order; the least gap of the
    non-contacts)."""
    n = len(radius)
    near, ov = contact_pairs(x, radius, 1e-2)
    contact = np.isin(rp._pair_keys(near, n), rp._pair_keys(pairs, n))
    return ov[contact], -ov[~contact].max()


@pytest.mark.skipif(not rp_pardiso(), reason="PARDISO (pypardiso) not installed")
def test_deflation_methods_meet_the_same_constraints():
    """The deflation holds non-contacts apart two ways: equalities for good, by LSQR
    (below _ACTIVE_SET_FROM spheres), or an active set by a damped sparse Cholesky (above).
    Problem: random1k's centres moved by uniform noise of 2e-3 cm, deflated back to its own
    contact overlaps with gap = 1e-5 r. Both must meet every contact's overlap to
    round-off (1e-13 cm) and end every non-contact at least the gap from touching (less
    1e-6 gap: the convergence test); the active set holds fewer pairs (only those that
    push). Their centres are not compared: the network has soft modes, so the same
    distances are met by placements that differ by the order of the noise (2e-3 cm here)
    once the two hold different pairs."""
    p = read_packing(PACKINGS / "random1k.csv")
    pairs, ov = contact_pairs(p.pos, p.radius, 0.0)
    start = p.pos + np.random.default_rng(3).uniform(-2e-3, 2e-3, p.pos.shape)
    gap = 1e-5 * p.radius.mean()
    rounds = rp._deflate(start, p.radius, pairs, ov, gap, active_set=False)
    active = rp._deflate(start, p.radius, pairs, ov, gap, active_set=True)
    for x, held, resid in (rounds, active):
        assert resid < 1e-13
        overlaps, least_gap = _clearances(x, p.radius, pairs)
        assert np.abs(overlaps - ov).max() < 1e-13
        assert least_gap > gap * (1 - 1e-6)
    assert 0 < active[1] <= rounds[1]  # the noise brings pairs into contact: both hold some


@pytest.mark.skipif(not rp_pardiso(), reason="PARDISO (pypardiso) not installed")
def test_active_set_releases_a_pair_the_step_parts():
    """Unit spheres A = 0 and B = (1.99, 0, 0) overlap by 0.01 and must just touch (target
    0); C, not in contact, starts at B + (2 + gap/2) u, u = (-0.3, 0.954, 0)/|.|, within
    the gap of B. Parting A and B moves B along +x, away from C (u has a -x part), so the
    pair B–C needs no holding. The active set holds it when solving the first step, finds
    its multiplier pulling, and re-solves that step without it: C, then bound by nothing,
    does not move at all, no pair is held at the end, A–B touch to round-off and B–C end
    more than the gap apart."""
    u = np.array([-0.3, 0.954, 0.0]) / np.linalg.norm([-0.3, 0.954, 0.0])
    gap = 1e-6
    pos = np.array([[0.0, 0.0, 0.0], [1.99, 0.0, 0.0], [0.0, 0.0, 0.0]])
    pos[2] = pos[1] + (2 + gap / 2) * u
    radius = np.ones(3)
    pairs, target = np.array([[0, 1]]), np.array([0.0])
    x, held, resid = rp._deflate(pos, radius, pairs, target, gap, active_set=True)
    assert held == 0 and resid < 1e-12
    assert abs(np.linalg.norm(x[1] - x[0]) - 2.0) < 1e-12
    assert np.linalg.norm(x[2] - x[1]) > 2 + gap
    assert np.array_equal(x[2], pos[2])


@pytest.mark.parametrize("active_set", [False, True])
def test_deflation_reports_inconsistent_constraints(active_set):
    """Distances no placement can meet: three unit spheres asked to touch pairwise in a chain
    (0–1 and 1–2 at 2) with 0–2 at 5 > 2 + 2 (the triangle inequality). Whatever the method,
    the deflation's residual must say so (at least a third of the 1 cm excess stays in some
    distance) instead of a converged-looking 1e-15."""
    if active_set and not rp_pardiso():
        pytest.skip("PARDISO (pypardiso) not installed")
    pos = np.array([[0.0, 0.0, 0.0], [2.0, 0.1, 0.0], [4.0, 0.0, 0.0]])
    radius = np.ones(3)
    pairs = np.array([[0, 1], [1, 2], [0, 2]])
    target = np.array([0.0, 0.0, -3.0])  # overlap = r_i + r_j - distance
    _, _, resid = rp._deflate(pos, radius, pairs, target, 1e-6, active_set=active_set)
    assert resid > 0.3


def test_cli_reports_a_failed_deflation(monkeypatch, capsys, tmp_path):
    """A deflation that did not converge ends `gemwb pack random` with exit 1, one line
    naming the residual and no packing written (simulated: _deflate's residual replaced)."""
    from gem.cli import main

    real = rp._deflate
    monkeypatch.setattr(rp, "_deflate", lambda *a, **k: (*real(*a, **k)[:2], 0.5))
    out = tmp_path / "p.csv"
    assert main(["pack", "random", "--n", "60", "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "deflation did not converge" in err and "Traceback" not in err
    assert not out.exists()
