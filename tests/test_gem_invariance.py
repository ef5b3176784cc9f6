"""What must not change the GEM answer: where the scene sits, how it is labelled, its symmetry.

Problems and exact answers:
- translating every sphere by a vector leaves all strains and forces unchanged;
- a 90° rotation of the scene that maps axes (x, y, z) → (y, z, x), loaded by the
  correspondingly permuted targets, gives the permuted strains (the boundary strain is
  tied to the lab axes, so only axis permutations are symmetries of the model);
- renumbering the spheres changes nothing (contacts match by mapped id pairs);
- fcc14 under μσ = −1 (σx = σy) gives εx = εy, and spheres on opposite faces move as
  mirror images.
Agreement is to the Newton tolerance (1e-10), i.e. 1e-8 relative to the largest strain
(the solver works about the boundary centre, so absolute coordinates cost no digits).
"""

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from conftest import rotated_octahedron
from gem.core.loadpath import stage_targets
from gem.core.packing import Packing, read_packing
from gem.engines.gem import scene_path


def path_strains(scene, packing, targets, with_pos=False):
    strains, positions, sliding = [], [], []  # positions are relative to the boundary centre
    for out, _model in scene_path(scene, packing, targets):
        if not out.converged:
            break
        strains.append(out.equilibrium.strain.copy())
        positions.append(out.equilibrium.pos.copy())
        eq = out.equilibrium
        sl = eq.contacts.sliding
        sliding.append({(int(a), int(b)) for a, b in eq.pairs[sl]})
    return np.array(strains), positions, sliding


def test_translation_changes_nothing(fcc14_scene):
    scene = fcc14_scene("loading.mu_sigma=0.5")
    pk = read_packing(scene.packing_path)
    targets = stage_targets(scene).iloc[:130]
    e0, _, s0 = path_strains(scene, pk, targets)
    shifted = Packing(
        pos=pk.pos + np.array([1.7, -3.1, 0.45]),
        radius=pk.radius,
        boundary=pk.boundary,
        rattlers=pk.rattlers,
    )
    e1, _, s1 = path_strains(scene, shifted, targets)
    assert len(e0) == len(e1) == 130
    assert_allclose(e1, e0, rtol=0, atol=1e-8 * np.abs(e0).max())
    assert s0 == s1 and any(s0)


def test_axis_permutation_permutes_the_answer(tmp_path, fcc14_scene):
    """The rotated-octahedron cage (not cubic-symmetric) under an unequal triaxial path."""
    scene = fcc14_scene("loading.mu_sigma=0.0")
    cage = rotated_octahedron(0.02)
    targets = pd.DataFrame(
        {
            "stage": [1, 2, 3, 4],
            "phase": ["isotropic"] * 4,
            "target_sx": [1.0, 2.0, 3.0, 4.0],
            "target_sy": [1.0, 1.5, 2.0, 2.5],
            "target_sz": [1.0, 2.5, 4.0, 5.5],
        }
    )
    e0, _, _ = path_strains(scene, cage, targets)
    perm = Packing(
        pos=cage.pos[:, [2, 0, 1]], radius=cage.radius, boundary=cage.boundary
    )  # (x,y,z) -> (y,z,x)
    t_perm = targets.copy()
    t_perm["target_sx"], t_perm["target_sy"], t_perm["target_sz"] = (
        targets["target_sz"],
        targets["target_sx"],
        targets["target_sy"],
    )
    e1, _, _ = path_strains(scene, perm, t_perm)
    assert len(e0) == len(e1) == 4
    assert_allclose(e1, e0[:, [2, 0, 1]], rtol=0, atol=1e-8 * np.abs(e0).max())
    assert np.ptp(e0[-1]) > 0.1 * np.abs(e0[-1]).max()  # the strains are really unequal


def test_renumbering_spheres_changes_nothing(fcc14_scene):
    scene = fcc14_scene("loading.mu_sigma=-0.5")
    pk = read_packing(scene.packing_path)
    targets = stage_targets(scene).iloc[:160]
    e0, _, s0 = path_strains(scene, pk, targets)
    order = np.random.default_rng(3).permutation(pk.n)  # new id k is old id order[k]
    new = Packing(pos=pk.pos[order], radius=pk.radius[order], boundary=pk.boundary[order])
    e1, _, s1 = path_strains(scene, new, targets)
    assert_allclose(e1, e0, rtol=0, atol=1e-8 * np.abs(e0).max())
    back = [{tuple(sorted((int(order[a]), int(order[b])))) for a, b in s} for s in s1]
    assert back == s0 and any(s0)


def test_fcc14_axisymmetric_path_is_symmetric(fcc14_scene):
    scene = fcc14_scene("loading.mu_sigma=-1")
    pk = read_packing(scene.packing_path)
    e, pos, sliding = path_strains(scene, pk, stage_targets(scene))
    assert len(e) > 150 and any(sliding)
    # the last stages before the limit point have a nearly singular stiffness that
    # amplifies round-off; the symmetry holds to 1e-8 up to there and to 1e-4 at the end
    assert_allclose(e[:-3, 0], e[:-3, 1], rtol=0, atol=1e-8 * np.abs(e).max())
    assert_allclose(e[-3:, 0], e[-3:, 1], rtol=1e-4)
    pos = pos[:-3]
    # faces -x (8) / +x (9), -y (10) / +y (11), -z (12) / +z (13): mirror images through the centre
    for p in pos:
        u = p - pk.pos  # fcc14 is centred on the origin
        for a, b in ((8, 9), (10, 11), (12, 13)):
            assert_allclose(u[a], -u[b], rtol=0, atol=1e-8 * np.abs(u).max() + 1e-300)


@pytest.mark.parametrize("mu", [-0.5, 0.0, 0.5])
def test_end_of_path_does_not_depend_on_sphere_numbering(tmp_path, mu):
    """Problem: fcc14 (the shipped scene's law and loading) at μσ = −0.5, 0, +0.5 over the
    whole path, once as given and once with the spheres renumbered (a random permutation:
    another summation order everywhere). These paths end where face spheres lose their
    contacts (detachment) or at the peak, the part of the path most sensitive to round-off.
    Solution: both numberings end at the same stage with the same end reason, and with the
    same τoct/p there to 1e-9."""
    from conftest import write_scene
    from gem.core.scene import load_scene
    from gem.engines.gem import simulate
    from gem.packings.lattice import fcc14

    pk = fcc14(0.02)
    order = np.random.default_rng(5).permutation(pk.n)
    renumbered = Packing(pos=pk.pos[order], radius=pk.radius[order], boundary=pk.boundary[order])
    law = dict(kn=142.2, kt=99.54, friction_deg=25.0, p0=5.0, iso_increment=0.06)
    load = dict(path="constant_p", increment=0.06, max_stages=2000, mu_sigma=mu)
    ends = []
    for name, p in (("given", pk), ("renumbered", renumbered)):
        scene = load_scene(write_scene(tmp_path, p, name=name, **law, **load))
        stages, _, meta = simulate(scene, progress=False)
        ends.append(
            (meta["end_reason"], int(stages["stage"].iloc[-1]), stages["stress_ratio"].iloc[-1])
        )
    (r0, n0, t0), (r1, n1, t1) = ends
    assert (r1, n1) == (r0, n0)
    assert abs(t1 - t0) <= 1e-9
