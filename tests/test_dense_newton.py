"""Newton's loop and the relaxation compiled for dense stage systems (gem.solver.dense_newton)
change how fast a stage is solved, never what it solves to, nor how.

Exact statements checked:

- its factorisation is LAPACK's dgetrf, the routine ``scipy.linalg.lapack.dgetrf`` calls:
  for random dense systems (n = 1, 7, 201) the same factor and pivots, bit for bit; a
  matrix with a zero pivot or a NaN is refused, as ``LinearSolver`` refuses it;
- a path solved with the compiled loop and with Newton's Python loop is the same path bit
  for bit: every stages.csv column (stresses, strains, residuals, iterations, sub-steps,
  slip counts), the end of path with its diagnosis (residual history, tangent ratios), and
  the linear solver's counts (factorisations, back-substitutions, regularised solves,
  modified steps). Cases: fcc14 μσ = −1 to its peak (failing sub-steps, line searches,
  relaxation at the end); small geometry (shift-regularised factorisations); mixed control
  (strain-controlled rows); friction 45° leaving an unstable equilibrium (stability test
  and departure between Newton solves); random141's first 50 shear stages (201 unknowns,
  sliding contacts); random141's loose start (kn = 3000: a snap-through relaxed to rest).
"""

import numpy as np
import pytest
from scipy.linalg import lapack

from gem import api
from gem.solver import dense_newton
from tests.conftest import ROOT

SCENES = ROOT / "reference_runs" / "scenes"


@pytest.mark.parametrize("n", [1, 7, 201])
def test_factorisation_is_lapack_dgetrf(n):
    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n)) + 0.1 * n * np.eye(n)
    lu, piv, info = lapack.dgetrf(A)
    assert info == 0
    ok, lu_jit, piv1 = dense_newton.factorise(np.ascontiguousarray(A))
    assert ok
    assert np.array_equal(lu_jit.T, lu)  # the C buffer holds the factor in Fortran order
    assert np.array_equal(piv1 - 1, piv)


def test_singular_and_non_finite_matrices_are_refused():
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    assert not dense_newton.factorise(singular)[0]
    assert not dense_newton.factorise(np.array([[1.0, np.nan], [0.0, 1.0]]))[0]


def _run(overrides, scene="fcc14.toml"):
    run = api.run(SCENES / scene, overrides=overrides)
    return run.stages.drop(columns=["wall_s"]), run.meta


COUNTS = ("factorizations", "solves", "iterations", "modified_steps")


@pytest.mark.parametrize(
    "scene, overrides, check",
    [
        ("fcc14.toml", ["loading.mu_sigma=-1.0"], "peak"),
        ("fcc14.toml", ["loading.mu_sigma=-1.0", "gem.geometry=small"], "regularised"),
        (
            "fcc14.toml",
            [
                "loading.path=triaxial",
                "loading.control=mixed",
                "loading.strain_increment=2e-5",
                "loading.max_stages=60",
            ],
            "mixed",
        ),
        (
            "fcc14.toml",
            ["loading.mu_sigma=0.0", "contact.friction_deg=45.0", "gem.unstable=leave"],
            "left",
        ),
        ("random141.toml", ["loading.max_stages=50"], "sliding"),
        ("random141.toml", ["contact.kn=3000.0", "loading.max_stages=40"], "relaxed"),
    ],
)
def test_same_path_compiled_and_in_python(scene, overrides, check, monkeypatch):
    compiled, meta = _run(overrides, scene)
    monkeypatch.setattr(dense_newton, "ENABLED", False)
    python, meta_python = _run(overrides, scene)
    assert meta["timing"]["newton_loop_s"] > 0.0 == meta_python["timing"]["newton_loop_s"]
    assert len(compiled) == len(python) > 50
    assert compiled.equals(python)
    for key in ("end_reason", "end_detail", "end_of_path"):
        assert meta[key] == meta_python[key]
    for key in COUNTS:
        assert meta["timing"][key] == meta_python["timing"][key], key
    assert meta["model"] == meta_python["model"]
    # the case exercises what it is there for
    if check == "peak":
        assert meta["end_reason"] == "peak" and meta["end_of_path"]["residual_history"]
    if check == "regularised":
        assert meta["model"]["regularised_linear_solves"] > 0
    if check == "mixed":
        assert (compiled["control"] == "mixed").any()
    if check == "left":
        assert meta["model"]["unstable_left_stages"]
    if check == "sliding":
        assert compiled["n_sliding"].max() > 0
    if check == "relaxed":
        assert meta["model"]["relaxed_stages"]
