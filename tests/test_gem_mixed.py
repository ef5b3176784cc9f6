"""Mixed control (docs/model.md, "Load paths"): εz prescribed, σx and σy held at targets.

Problem: fcc14, consolidated to p0 = 5, then 60 triaxial shear stages (σx = σy = p0,
σz += 0.06) under stress control, including stages past the first slips; then the same
path with every shear stage "mixed": εz prescribed as the value the stress-controlled run
reached (given as its change since the end of consolidation, as the stage table gives
target_ez), σx, σy held. Each stage's equilibrium follows from the previous one by the same
equations, only which of (σz, εz) is given differs.
Solution: the mixed run reproduces the stress-controlled run — σz equal to the stress
targets, εx and εy equal — to the Newton tolerance (1e-8 relative), stage by stage.
The targets frame is built by hand (columns ``control`` and ``target_ez``, as
gem.core.loadpath.stage_targets provides them for loading.control = "mixed").
"""

import numpy as np

from gem.core.loadpath import stage_targets
from gem.core.packing import read_packing
from gem.engines.gem import scene_path
from gem.solver.stage import weights


def run(scene, targets):
    pk = read_packing(scene.packing_path)
    rows = []
    for out, model in scene_path(scene, pk, targets):
        assert out.converged, out.reason
        eq = out.equilibrium
        W, _ = weights(model, eq.strain, small=False)
        rows.append((eq.strain.copy(), eq.Q / W, eq.contacts.sliding.sum()))
    return rows


def test_mixed_control_reproduces_stress_control(fcc14_scene):
    scene = fcc14_scene("loading.path=triaxial", "loading.max_stages=60")
    targets = stage_targets(scene)
    stress = run(scene, targets)
    assert max(s for _, _, s in stress) > 0  # the comparison goes past the first slips
    mixed = targets.copy()
    shear = (mixed["phase"] == "shear").to_numpy()
    mixed["control"] = np.where(shear, "mixed", "stress")
    ez = np.array([e[2] for e, _, _ in stress])
    ez_consolidated = ez[np.flatnonzero(~shear)[-1]]
    mixed["target_ez"] = np.where(shear, ez - ez_consolidated, 0.0)
    previous_sz = mixed["target_sz"].where(~shear).ffill()
    mixed["target_sz"] = np.where(shear, previous_sz, mixed["target_sz"])  # a placeholder
    out = run(scene, mixed)
    assert len(out) == len(stress)
    for (e, s, _), (e0, s0, _), t in zip(out, stress, targets.itertuples()):
        assert abs(s[2] - t.target_sz) <= 1e-8 * t.target_sz
        assert np.max(np.abs(s[:2] - s0[:2])) <= 1e-8 * 5.0
        assert np.max(np.abs(e - e0)) <= 1e-8 * np.max(np.abs(e0))
