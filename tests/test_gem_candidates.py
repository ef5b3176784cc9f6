"""The candidate list of a stage is extended until no contact closes outside it.

Problem (issue 11, defect 3): fcc14 consolidated isotropically, 5 stages. The first
candidate list is made to miss four of the 36 touching pairs, and the new-contact check is
made to reveal them one per check, so the stage must be solved five times on a growing
list (the old solver stopped after three and returned forces of a shorter list than its
pairs: the next stage failed with IndexError).
Solution: every stage converges, each returned equilibrium has one force per pair, all 36
pairs are in the final list, and the strains equal those of the unmodified run (the same
equilibrium, to the Newton tolerance: 1e-9 relative).
"""

import numpy as np

import gem.solver.stage as stage
from gem.core.loadpath import stage_targets
from gem.core.packing import read_packing
from gem.engines.gem import scene_path


def strains(scene):
    pk = read_packing(scene.packing_path)
    out = []
    for res, _model in scene_path(scene, pk, stage_targets(scene)):
        assert res.converged, res.reason
        eq = res.equilibrium
        assert len(eq.pairs) == len(eq.ft) == len(eq.normal)
        out.append((eq.strain.copy(), eq.pairs.copy()))
    return out


def test_extension_until_no_contact_is_missing(fcc14_scene, monkeypatch):
    scene = fcc14_scene("loading.path=isotropic", "loading.iso_increment=1.0")
    reference = strains(scene)
    real = stage.candidate_pairs
    hidden: list = []

    def first_list_misses_four(pos, radius, margin):
        pairs = real(pos, radius, margin)
        if not hidden:
            # four touching pairs on four different face spheres (no sphere loses two)
            touching = real(pos, radius, 1e-9)
            chosen, used = [], set()
            for a, b in touching.tolist():
                if a not in used and b not in used:
                    chosen.append((a, b))
                    used |= {a, b}
                if len(chosen) == 4:
                    break
            hidden.extend(chosen)
            keep = [tuple(p) not in set(chosen) for p in pairs.tolist()]
            return pairs[np.array(keep)]
        return pairs

    checks = []

    def reveal_one_per_check(pos, radius, touch_tol):
        pairs = real(pos, radius, touch_tol)
        checks.append(len(hidden))
        if hidden:
            hidden.pop(0)
        still = set(hidden)
        return pairs[np.array([tuple(p) not in still for p in pairs.tolist()], bool)]

    monkeypatch.setattr(stage, "candidate_pairs", first_list_misses_four)
    monkeypatch.setattr(stage, "touching_pairs", reveal_one_per_check)
    # force the new-contact check after every solve (the Verlet bound would skip it)
    monkeypatch.setattr(stage.Workspace, "still_complete", lambda *a: False)
    modified = strains(scene)
    assert checks[:5] == [4, 3, 2, 1, 0]  # the first stage was solved five times
    assert len(modified) == len(reference) == 5
    full = {tuple(p) for p in reference[-1][1].tolist()}
    assert full <= {tuple(p) for p in modified[-1][1].tolist()}
    for (e_mod, _), (e_ref, _) in zip(modified, reference):
        assert np.max(np.abs(e_mod - e_ref)) <= 1e-9 * np.max(np.abs(e_ref))


def test_candidate_extensions_are_bounded(fcc14_scene, monkeypatch):
    """A new-contact check that keeps reporting a new pair (cannot happen physically, the
    list only grows) ends the stage with a reason instead of looping or falling through."""
    scene = fcc14_scene("loading.path=isotropic", "loading.iso_increment=1.0")
    pk = read_packing(scene.packing_path)
    gap = np.linalg.norm(pk.pos[:, None] - pk.pos[None], axis=2) - 2 * pk.radius.max()
    far = iter([(i, j) for i in range(pk.n) for j in range(i + 1, pk.n) if gap[i, j] > 0.5e-2])

    def always_new(pos, radius, touch_tol):
        return np.array([next(far)])  # a pair of non-touching spheres, new each time

    monkeypatch.setattr(stage, "touching_pairs", always_new)
    monkeypatch.setattr(stage.Workspace, "still_complete", lambda *a: False)
    monkeypatch.setattr(stage, "MAX_CANDIDATE_EXTENSIONS", 3)
    results = [r for r, _ in scene_path(scene, pk, stage_targets(scene))]
    assert not results[-1].converged
    assert "candidate list" in results[-1].reason
