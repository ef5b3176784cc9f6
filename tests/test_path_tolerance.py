"""The path tolerance sets GEM's path error, not the stress increment (docs/model.md, "The
stage solve: sub-stepping by the turn of the slip direction").

Problem: fcc14, μσ = −1, small-displacement geometry, to its peak. Between contact events
the exact small-displacement answer is piecewise linear except where a sliding contact's
slip direction turns; the Coulomb corrector (one backward-Euler update per step) is off by
O(turn) there, and ``gem.path_tolerance`` splits a step until no sliding force turns by more.
So the paths at the shipped increment Δσz = 0.06 and at ×4 must agree at their common stages
(every 4th) to within the tolerance, and the difference must fall with it.
Measured (γoct, max over common stages / max γoct): whole stages 1.2e-3, 1e-2 → 1.5e-4,
1e-3 → 1.1e-6. Asserted: below the tolerance itself, falling ≥ 4× (half the measured 8.5×)
from whole stages to 1e-2 and ≥ 10× (measured 130×) from 1e-2 to 1e-3.
"""

from __future__ import annotations

import numpy as np
import pytest

from gem.engines.gem import simulate

INC = 0.06


def _gamma_at_common_stages(fcc14_scene, tol: float) -> float:
    paths = {}
    for f in (1, 4):
        stages, _, _ = simulate(
            fcc14_scene(
                "gem.geometry=small",
                "loading.mu_sigma=-1.0",
                f"loading.increment={INC * f!r}",
                f"gem.path_tolerance={tol!r}",
            ),
            progress=False,
        )
        shear = stages[stages["phase"] == "shear"]
        paths[f] = shear.set_index(shear["target_sz"].round(9))["gamma_oct"]
    common = paths[4].index.intersection(paths[1].index)
    assert len(common) > 20
    d = (paths[4].loc[common] - paths[1].loc[common]).abs().max()
    return float(d / paths[1].abs().max())


@pytest.mark.slow
def test_difference_between_increments_falls_with_the_path_tolerance(fcc14_scene):
    whole, coarse, fine = (_gamma_at_common_stages(fcc14_scene, t) for t in (0.0, 1e-2, 1e-3))
    assert np.isfinite([whole, coarse, fine]).all()
    assert coarse < 1e-2 and fine < 1e-3
    assert coarse < whole / 4
    assert fine < coarse / 10
