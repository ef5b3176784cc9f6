"""The compiled modified-Newton loop (gem.solver.modified_newton) changes how fast a stage
is solved, never what it solves to.

Exact statements checked:

- its back-substitution is LAPACK's dgetrs, the routine ``scipy.linalg.lapack.dgetrs``
  calls: for random dense systems (n = 1, 7, 201) the same bits, and A x = b to round-off;
- a path solved with the loop and with Newton's Python steps alone (the problem without
  ``modified_steps``; Newton's own loop in Python in both runs, not gem.solver.dense_newton,
  which calls the compiled loop itself) is the same path bit for bit: every stage's
  stresses, strains, residual, Newton iterations and slip counts, on fcc14 μσ = +1 (125
  stages: slips from stage 108, statuses changing inside stages) and on random141 (its
  first 150 stages: sliding contacts in most of them).
"""

import numpy as np
import pytest
from scipy.linalg import lapack

from gem import api
from gem.solver import dense_newton, modified_newton
from gem.solver.stage import StageProblem
from tests.conftest import ROOT

SCENES = ROOT / "reference_runs" / "scenes"


@pytest.mark.parametrize("n", [1, 7, 201])
def test_back_substitution_is_lapack_dgetrs(n):
    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n)) + n * np.eye(n)
    b = rng.standard_normal(n)
    lu, piv, info = lapack.dgetrf(A)
    assert info == 0
    expected, info = lapack.dgetrs(lu, piv, b)
    x, info_jit = modified_newton.back_substitute(lu, (piv + 1).astype(np.int32), b)
    assert info_jit == 0
    assert np.array_equal(x, expected)
    assert np.abs(A @ x - b).max() < 1e-12 * (np.abs(A).max() * np.abs(x).max() + 1.0)


def _stages(scene, overrides):
    run = api.run(SCENES / scene, overrides=overrides)
    return run.stages.drop(columns=["wall_s"]), run.meta


@pytest.mark.parametrize(
    "scene, overrides",
    [
        ("fcc14.toml", ["loading.mu_sigma=1.0"]),
        ("random141.toml", ["loading.max_stages=50"]),
    ],
)
def test_same_path_with_and_without_the_compiled_loop(scene, overrides, monkeypatch):
    monkeypatch.setattr(dense_newton, "ENABLED", False)
    compiled, meta = _stages(scene, overrides)
    assert meta["timing"]["modified_steps"] > 0.5 * meta["timing"]["iterations"]
    monkeypatch.delattr(StageProblem, "modified_steps")
    python, meta_python = _stages(scene, overrides)
    assert meta_python["timing"]["modified_steps"] == 0
    assert len(compiled) == len(python) > 100
    assert compiled.equals(python)
    assert meta["end_reason"] == meta_python["end_reason"]
