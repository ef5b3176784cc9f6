"""gem.path_tolerance: sub-stepping sliding contacts by the turn of their slip direction.

Problem: fcc14 in small-displacement mode (reference normals and branches, so the answer
between contact events depends only on the Coulomb integration), μσ = +1, the shipped
increment Δσz = 0.06 and four times that (0.24): the ×4 run's stages are every fourth
target of the ×1 run. With whole stages the backward-Euler Coulomb corrector is exact for
a fixed slip direction and off by O(turn) when the direction turns within a stage, so the
two increments disagree (measured 4.2e-3 of max γoct).
Solution: with path_tolerance = 0.01 rad every sub-step turns a sliding force by less
than 0.01, and the ×1 / ×4 difference at common targets falls by more than 10× (measured
1.4e-4), and the sub-steps are really taken (more pieces than stages).
"""

import numpy as np

from gem.engines.gem import simulate


def gamma_difference(fcc14_scene, tol):
    runs = {}
    for factor in (1, 4):
        scene = fcc14_scene(
            "loading.mu_sigma=1",
            "gem.geometry=small",
            f"gem.path_tolerance={tol}",
            f"loading.increment={0.06 * factor!r}",
        )
        stages, _, meta = simulate(scene, progress=False)
        runs[factor] = stages[stages["phase"] == "shear"]
    a, b = runs[1], runs[4]
    ka = np.round(a["target_sz"].to_numpy() / 0.06).astype(int)
    kb = np.round(b["target_sz"].to_numpy() / 0.06).astype(int)
    common, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    assert len(common) >= 5
    g1, g4 = a["gamma_oct"].to_numpy()[ia], b["gamma_oct"].to_numpy()[ib]
    return np.max(np.abs(g1 - g4)) / np.max(np.abs(a["gamma_oct"])), runs


def test_sub_stepping_removes_the_increment_error(fcc14_scene):
    whole, _ = gamma_difference(fcc14_scene, 0.0)
    fine, runs = gamma_difference(fcc14_scene, 0.01)
    assert whole > 1e-3
    assert fine < whole / 10
    assert runs[1]["substeps"].sum() > len(runs[1])
