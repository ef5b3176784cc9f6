"""Detachment and re-contact of spheres (docs/model.md, "The stage solve").

A sphere without a load-carrying contact has no stiffness: kept among the unknowns it makes
the stage system singular. GEM takes it out of the unknowns and holds it where it is (as a
damped DEM sphere floats at rest), keeps evaluating its candidate pairs, and takes it back
when one of its contacts carries load.
"""

import numpy as np
from numpy.testing import assert_allclose

from gem.core.loadpath import stage_targets
from gem.core.packing import Packing, read_packing
from gem.core.scene import load_scene
from gem.engines.gem import scene_path, simulate
from gem.packings.lattice import fcc14
from conftest import write_scene

D = 0.02  # fcc14 diameter


def path(scene, packing):
    return [out for out, _ in scene_path(scene, packing, stage_targets(scene))]


def test_floating_sphere_rejoins_when_its_cage_closes(tmp_path):
    """Problem: fcc14 (d = 0.02) plus a small sphere at the cell centre, the octahedral hole,
    whose gap to the six face spheres is 1e-6 (radius d/√2 − d/2 − 1e-6); isotropic
    consolidation to p0 = 5 in 84 stages (the face spheres move inward by ≈ 3e-6).
    Solution: while the gap is open the sphere is detached (n_detached = 1), stays exactly
    where it is, and the rest of the cell follows the fcc14 path exactly (strains equal to
    those of fcc14 alone); once the face spheres reach it, it rejoins (n_detached = 0), its
    six contacts carry load, equal by the cubic symmetry (1e-9 relative), and it stays at
    the centre (1e-12·d)."""
    base = fcc14(D)
    r_small = D / np.sqrt(2) - D / 2 - 1e-6
    pk = Packing(
        pos=np.vstack([base.pos, base.pos.mean(axis=0)]),
        radius=np.r_[base.radius, r_small],
        boundary=np.r_[base.boundary, False],
    )
    common = dict(kn=142.2, kt=99.54, p0=5.0, iso_increment=0.06, path="isotropic")
    with_sphere = load_scene(write_scene(tmp_path, pk, name="with", **common))
    alone = load_scene(write_scene(tmp_path, base, name="alone", **common))
    pk_with = read_packing(with_sphere.packing_path)
    assert list(pk_with.rattlers) == [14]
    out = path(with_sphere, pk_with)
    ref = path(alone, read_packing(alone.packing_path))
    assert len(out) == len(ref) == 84 and all(o.converged for o in out)
    detached = np.array([len(o.detached) for o in out])
    k = int(np.argmin(detached))  # first stage with the sphere back
    assert detached[k] == 0 and (detached[:k] == 1).all() and (detached[k:] == 0).all()
    assert 0 < k < 83
    centre = pk_with.pos[14] - pk_with.pos[pk_with.boundary].mean(axis=0)
    for o, r in zip(out[:k], ref[:k]):
        assert np.array_equal(o.equilibrium.pos[14], centre)  # held exactly where it was
        e, e0 = o.equilibrium.strain, r.equilibrium.strain
        assert_allclose(e, e0, rtol=0, atol=1e-12 * np.abs(e0).max())
    for o in out[k:]:
        eq = o.equilibrium
        mine = (eq.pairs == 14).any(axis=1) & (eq.contacts.fn > 0)
        assert mine.sum() == 6
        fn = eq.contacts.fn[mine]
        assert np.ptp(fn) <= 1e-9 * fn.max()
        assert np.max(np.abs(eq.pos[14] - centre)) <= 1e-12 * D


def test_spheres_losing_their_contacts_detach_and_the_path_goes_on(fcc14_scene):
    """Problem: fcc14 at μσ = +0.5 (σy falls to 0 at stage 144). Near the end the two y-face
    spheres (12, 13) lose every load-carrying contact; before detachment GEM stopped there.
    Solution: they detach, stay exactly where they are, and the path completes at stage 143
    like YADE and LIGGGHTS (σy → 0 next), with n_detached = 2 from then on and the detached
    spheres listed per stage range in meta."""
    scene = fcc14_scene("loading.mu_sigma=0.5")
    stages, contacts, meta = simulate(scene, progress=False)
    assert meta["end_reason"] == "path_complete"
    assert int(stages["stage"].iloc[-1]) == 143
    n = stages["n_detached"].to_numpy()
    first = int(np.argmax(n > 0))
    assert n[first] == 2 and (n[first:] == 2).all() and (n[:first] == 0).all()
    spans = meta["model"]["detached_spheres"]
    assert spans[-1]["spheres"] == [12, 13] and spans[-1]["to_stage"] == 143
    out = path(scene, read_packing(scene.packing_path))
    held = [o.equilibrium.pos[[12, 13]] for o in out[first:]]
    assert all(np.array_equal(h, held[0]) for h in held)
