"""GEM against closed-form answers on a cage of springs.

The problem (see ``conftest.rotated_octahedron``): an internal sphere held by six
boundary spheres at distance d along ±a1, ±a2, ±a3, a1 = (1,0,1)/√2, a3 = (−1,0,1)/√2,
a2 = y. Under E = diag(εx, εy, εz) the point symmetry keeps the internal sphere at the
centre without rotation; the four inclined contacts get normal overlap d(εx + εz)/2 and
tangential displacement d|εx − εz|/2, the two y contacts overlap d·εy. With V0 = (4/3)d³
(small displacement) the Love–Weber stress is exactly

    σx + σz = (3/2) kn (εx + εz)/d,   σx − σz = (3/2) kt (εx − εz)/d,   σy = (3/2) kn εy/d,

and the inclined contacts all reach Coulomb (|ft| = tanφ·fn) when
(σz − σx)/(σz + σx) = tanφ. Past that, nothing resists εz − εx: under a triaxial path
(σx = σy = p0, σz raised) σz cannot exceed p0(1 + tanφ)/(1 − tanφ), and GEM must
report a loss of stability there.
"""

import math

import numpy as np
from numpy.testing import assert_allclose

from conftest import rotated_octahedron, write_scene
from gem.engines.gem import simulate
from gem.core.scene import load_scene

KN, KT, D, P0 = 100.0, 70.0, 1.0, 1.0


def expected_strain(sx, sy, sz, kn=KN, kt=KT, d=D):
    plus = (sx + sz) * 2 * d / (3 * kn)
    minus = (sx - sz) * 2 * d / (3 * kt)
    return np.column_stack([(plus + minus) / 2, sy * 2 * d / (3 * kn), (plus - minus) / 2])


def run_cage(tmp_path, geometry="small", friction=25.0, increment=0.05, max_stages=60):
    scene = write_scene(
        tmp_path,
        rotated_octahedron(D),
        kn=KN,
        kt=KT,
        friction_deg=friction,
        p0=P0,
        increment=increment,
        max_stages=max_stages,
        extra=f'[gem]\ngeometry = "{geometry}"\n',
    )
    return simulate(load_scene(scene), progress=False)


def test_pre_slip_strains_match_spring_answer_exactly(tmp_path):
    """Small-displacement GEM, every stage before the first slip: ε equals the closed form
    above to round-off (1e-9 relative to the largest strain; Newton tolerance 1e-10)."""
    stages, _, _ = run_cage(tmp_path)
    pre = stages[stages["n_sliding"] == 0]
    assert len(pre) > 10
    exp = expected_strain(pre["target_sx"], pre["target_sy"], pre["target_sz"])
    got = pre[["ex", "ey", "ez"]].to_numpy()
    assert_allclose(got, exp, rtol=0, atol=1e-9 * np.abs(exp).max())


def test_coulomb_limit_ends_the_path_at_the_predicted_load(tmp_path):
    """The four inclined contacts slide together at σz/σx = (1 + tanφ)/(1 − tanφ) = 2.7475
    for φ = 25°; no stage beyond it is in equilibrium, so the last converged target
    (2.70) stays below the limit and the next one (2.75) is above it. At every stage the
    mobilised friction of the inclined contacts is |ft|/fn = (σz − σx)/(σz + σx)."""
    stages, contacts, meta = run_cage(tmp_path)
    mu = math.tan(math.radians(25.0))
    limit = P0 * (1 + mu) / (1 - mu)
    last = stages.iloc[-1]
    # a peak: with the four contacts sliding the stress-strain tangent is singular
    assert meta["end_reason"] == "peak"
    assert meta["end_of_path"]["tangent_ratio_next"] < 1e-6
    assert sorted(meta["end_of_path"]["starting_to_slide"]) == sorted(
        [list(p) for p in meta["end_of_path"]["sliding_contacts"]]
    )
    assert len(meta["end_of_path"]["sliding_contacts"]) == 4
    assert last["target_sz"] <= limit + 1e-9
    assert last["target_sz"] + 0.05 > limit
    assert (stages["n_sliding"] == 0).all()
    c = contacts[(contacts["stage"] == last["stage"]) & contacts["id1"].isin([0, 1, 4, 5])]
    assert len(c) == 4
    ratio = (last["target_sz"] - last["target_sx"]) / (last["target_sz"] + last["target_sx"])
    assert_allclose(c["ft"] / c["fn"], ratio, rtol=1e-8)


def test_updated_geometry_agrees_to_the_order_of_the_strain(tmp_path):
    """Updated geometry differs from small displacement by terms of order ε (≈1e-2 here):
    pre-slip strains agree to 3·max|ε| relative, and not exactly (geometry matters)."""
    (tmp_path / "s").mkdir()
    (tmp_path / "u").mkdir()
    small, _, _ = run_cage(tmp_path / "s")
    upd, _, _ = run_cage(tmp_path / "u", geometry="updated")
    n = min(len(small), len(upd), 20)
    a = small[["ex", "ey", "ez"]].to_numpy()[:n]
    b = upd[["ex", "ey", "ez"]].to_numpy()[:n]
    scale = np.abs(a).max()
    rel = np.abs(a - b).max() / scale
    assert rel < 3 * scale
    assert rel > 1e-8


def test_contact_forces_match_springs(tmp_path):
    """At each pre-slip stage the inclined contacts carry fn = kn·d(εx+εz)/2 and
    |ft| = kt·d|εx−εz|/2, the y contacts fn = kn·d·εy, |ft| = 0 (small displacement)."""
    stages, contacts, _ = run_cage(tmp_path)
    st = stages[stages["n_sliding"] == 0].iloc[-1]
    c = contacts[contacts["stage"] == st["stage"]]
    inclined = c[c["id1"].isin([0, 1, 4, 5])]
    ycont = c[c["id1"].isin([2, 3])]
    assert_allclose(inclined["fn"], KN * D * (st["ex"] + st["ez"]) / 2, rtol=1e-9)
    assert_allclose(inclined["ft"], KT * D * abs(st["ex"] - st["ez"]) / 2, rtol=1e-8)
    assert_allclose(ycont["fn"], KN * D * st["ey"], rtol=1e-9)
    assert_allclose(ycont["ft"], 0.0, atol=1e-12 * KN * D)
