"""The sparse stage solves: PARDISO with the analysis kept, GMRES with the kept factor.

Problem: at 10⁴ spheres a factorisation costs seconds and most Newton iterations change the
status of a few contacts only, so refactorising every time they change dominates a stage.
Solution (gem.solver.linear): ``solve_near`` solves the new Jacobian by GMRES preconditioned
with the kept factor and refactorises only when that stalls. Checked here: the Krylov
answer is the direct one to the Krylov tolerance on a system a few rows off the factor's; a Jacobian
far from it falls back to a factorisation (still the right answer) which is then kept;
PARDISO analyses a pattern once; a dense solver never goes near Krylov (bit-identical to
``solve``); and a random141 path solved with PARDISO (with GMRES) reaches the equilibria the
dense LU reaches, to the Newton tolerance.
"""

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from gem.core.loadpath import stage_targets
from gem.core.packing import read_packing
from gem.core.scene import load_scene
from gem.engines.gem import scene_path, solver_model, solver_settings, solver_targets
from gem.solver.linear import KRYLOV_RTOL, LinearSolver, pardiso_available
from gem.solver.path import make_workspace, run_path
from tests.conftest import ROOT

SPARSE = ["superlu"] + (["pardiso"] if pardiso_available() else [])


def stiffness(n=600, seed=0):
    """An unsymmetric, diagonally dominant sparse matrix like a stage Jacobian (CSC)."""
    rng = np.random.default_rng(seed)
    lap = sp.diags([-1.0, 2.5, -1.0], [-1, 0, 1], shape=(n, n))
    far = sp.random(n, n, density=4.0 / n, random_state=seed)
    A = (lap + 0.1 * far + 0.05 * far.T).tocsc()
    A.sort_indices()
    return A, rng.standard_normal(n)


def perturbed(A, rows, factor=0.5):
    """Same pattern, a few columns scaled (a few contact statuses changed)."""
    B = A.copy()
    for k in rows:
        B.data[B.indptr[k] : B.indptr[k + 1]] *= factor
    return B


@pytest.mark.parametrize("kind", SPARSE)
def test_krylov_with_kept_factor_matches_fresh_factorisation(kind):
    A, b = stiffness()
    lin = LinearSolver(kind)
    lin.solve(A, b)
    refined = lin.krylov_solves  # a single-precision PARDISO factor's answer is refined
    B = perturbed(A, [3, 50, 51, 400])
    x = lin.solve_near(B, b, key=b"new")
    exact = spla.spsolve(B, b)
    assert lin.krylov_solves == refined + 1 and lin.krylov_fallbacks == 0
    assert lin.factorizations == 1  # the old factor was enough
    assert np.linalg.norm(B @ x - b) <= KRYLOV_RTOL * np.linalg.norm(b)
    np.testing.assert_allclose(x, exact, rtol=0, atol=1e2 * KRYLOV_RTOL * np.abs(exact).max())
    assert lin.key is None  # the kept factor is still the one of the first matrix


@pytest.mark.parametrize("kind", SPARSE)
def test_far_jacobian_falls_back_to_factorisation(kind):
    A, b = stiffness()
    lin = LinearSolver(kind)
    lin.solve(A, b)
    B = A.copy()  # every entry rescaled at random: nothing like A any more
    B.data *= np.random.default_rng(5).uniform(-3.0, 3.0, B.nnz)
    x = lin.solve_near(B, b, key=b"far")
    assert lin.krylov_fallbacks == 1 and lin.factorizations == 2
    assert lin.key == b"far"  # the new factor is kept, under the new key
    # a double-precision factor solves to round-off; a single-precision one's answers are
    # refined to KRYLOV_RTOL, the relative residual every refined answer is held to
    rel = KRYLOV_RTOL if lin.single else 1e-12
    assert np.linalg.norm(B @ x - b) <= rel * np.linalg.norm(b)
    # the kept factor is now B's: a back-substitution solves B
    assert np.linalg.norm(B @ lin.solve_again(b) - b) <= rel * np.linalg.norm(b)


@pytest.mark.skipif(not pardiso_available(), reason="pypardiso not installed")
def test_pardiso_analyses_a_pattern_once():
    A, b = stiffness()
    lin = LinearSolver("pardiso")
    lin.solve(A, b)
    x = lin.solve(perturbed(A, [7]), b)  # same pattern, new values: phase 22 only
    rel = KRYLOV_RTOL if lin.single else 1e-12  # (refined single-precision answers)
    assert np.linalg.norm(perturbed(A, [7]) @ x - b) <= rel * np.linalg.norm(b)
    assert lin._pardiso.analyses == 1
    C, c = stiffness(seed=1)  # another pattern
    assert np.linalg.norm(C @ lin.solve(C, c) - c) <= rel * np.linalg.norm(c)
    assert lin._pardiso.analyses == 2


@pytest.mark.skipif(not pardiso_available(), reason="pypardiso not installed")
def test_single_precision_factor_refined_to_double_precision_answers():
    """PARDISO factors in single precision: one raw back-substitution leaves a relative
    residual far above double round-off (it is a preconditioner), the solver's answer is
    refined by GMRES to KRYLOV_RTOL."""
    from gem.solver.linear import Pardiso

    A, b = stiffness()
    raw = Pardiso(single=True)
    raw.factorize(A)
    assert np.linalg.norm(A @ raw.solve(b) - b) > 1e-12 * np.linalg.norm(b)
    lin = LinearSolver("pardiso")
    x = lin.solve(A, b)
    assert lin.single and lin.krylov_solves == 1 and lin.precision_fallbacks == 0
    assert np.linalg.norm(A @ x - b) <= KRYLOV_RTOL * np.linalg.norm(b)


@pytest.mark.skipif(not pardiso_available(), reason="pypardiso not installed")
def test_single_precision_too_coarse_falls_back_to_double():
    """A 1-D Laplacian shifted to within 10⁻¹⁰ of singular (condition number ~4·10¹⁰,
    beyond single precision's 1/ε ≈ 1.7·10⁷): refinement of the single-precision factor
    fails, the solver refactorises in double precision and stays there."""
    n = 600
    lam_min = 2.0 - 2.0 * np.cos(np.pi / (n + 1))
    A = sp.diags([-1.0, 2.0 - lam_min + 1e-10, -1.0], [-1, 0, 1], shape=(n, n)).tocsc()
    A.sort_indices()
    b = np.random.default_rng(2).standard_normal(n)
    lin = LinearSolver("pardiso")
    x = lin.solve(A, b)
    assert lin.precision_fallbacks == 1 and not lin.single and not lin._pardiso.single
    assert np.linalg.norm(A @ x - b) <= 1e-6 * np.linalg.norm(b)


@pytest.mark.parametrize("kind", SPARSE)
def test_factor_refreshed_once_it_has_cost_a_factorisation(kind):
    """Ski rental: GMRES on the kept factor until its iterations add up to
    FACTOR_IN_SOLVES back-substitutions; the next Jacobian is factorised without trying."""
    from gem.solver.linear import FACTOR_IN_SOLVES

    A, b = stiffness()
    lin = LinearSolver(kind)
    lin.solve(A, b)
    B = perturbed(A, [3, 50, 51, 400])
    while lin.krylov_since_factor < FACTOR_IN_SOLVES:
        before = lin.krylov_solves
        lin.solve_near(B, b, key=b"near")
        assert lin.krylov_solves == before + 1 and lin.factorizations == 1
    x = lin.solve_near(B, b, key=b"near")
    assert lin.factorizations == 2 and lin.krylov_fallbacks == 0 and lin.key == b"near"
    assert lin.krylov_since_factor <= 3  # reset (a single-precision factor is refined)
    assert np.linalg.norm(B @ x - b) <= KRYLOV_RTOL * np.linalg.norm(b)


def test_dense_solver_never_uses_krylov():
    A, b = stiffness(200)
    lin, ref = LinearSolver("lapack-lu"), LinearSolver("lapack-lu")
    lin.solve(A.toarray(), b)
    B = perturbed(A, [3]).toarray()
    x = lin.solve_near(B, b, key=b"k")
    assert lin.krylov_solves == 0 and lin.factorizations == 2 and lin.key == b"k"
    assert np.array_equal(x, ref.solve(B, b))


def random141_short():
    """random141 in 4 consolidation stages and 6 shear stages: scene, packing, stage
    targets, the spheres that start detached (rattlers)."""
    scene = load_scene(
        ROOT / "reference_runs" / "scenes" / "random141.toml",
        ["loading.iso_increment=0.5", "loading.max_stages=6"],
    )
    pk = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    targets = stage_targets(scene)
    frozen = np.zeros(pk.n, bool)
    frozen[pk.rattlers] = True
    return scene, pk, targets, frozen


def random141_path(kind: str, **more):
    """random141_short() solved with the linear solver ``kind``: (outcomes, workspace)."""
    scene, pk, targets, frozen = random141_short()
    settings = replace(solver_settings(scene), linear_solver=kind, **more)
    ws = make_workspace(solver_model(scene, pk), settings, frozen)
    outs = [out for out, _m in scene_path(scene, pk, targets, ws)]
    assert all(o.converged for o in outs), [o.reason for o in outs]
    return outs, ws


def assert_same_equilibria(reference, other):
    """Stage by stage, strains to 1e-6 of their size and the boundary virial to 1e-8: the
    Newton tolerance, not round-off (the solvers take different Newton paths)."""
    assert len(reference) == len(other)
    for a, b in zip(reference, other):
        ea, eb = a.equilibrium, b.equilibrium
        scale = np.abs(ea.strain).max()
        np.testing.assert_allclose(eb.strain, ea.strain, rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(eb.Q, ea.Q, rtol=0, atol=1e-8 * np.abs(ea.Q).max())


@pytest.mark.skipif(not pardiso_available(), reason="pypardiso not installed")
def test_random141_path_same_equilibria_with_pardiso_and_krylov():
    """PARDISO path: GMRES with the kept factor and the sliding stiffness of Newton's
    tangent (both on by default for sparse systems) against the dense LU path."""
    dense, _ = random141_path("lapack-lu")
    sparse, ws = random141_path("pardiso")
    assert ws.linear.kind == "pardiso" and ws.linear.krylov_solves > 0
    assert_same_equilibria(dense, sparse)


def test_sliding_stiffness_changes_the_path_not_the_equilibria():
    """Newton's tangent with β·kt kept on sliding contacts (dense solver, β forced on)
    reaches the equilibria of the consistent tangent, to the Newton tolerance."""
    scene, pk, targets, frozen = random141_short()

    def run(beta):
        settings = replace(solver_settings(scene), sliding_stiffness=beta)
        model = solver_model(scene, pk)
        outs = list(run_path(model, settings, solver_targets(targets), frozen))
        assert all(o.converged for o in outs), [o.reason for o in outs]
        return outs

    exact, stiffened = run(None), run(0.01)  # None: 0 for the dense solver
    assert len(exact) == len(stiffened)
    for a, b in zip(exact, stiffened):
        ea, eb = a.equilibrium, b.equilibrium
        scale = np.abs(ea.strain).max()
        np.testing.assert_allclose(eb.strain, ea.strain, rtol=0, atol=1e-6 * scale)
        assert b.residual <= 1e-10


def test_forcing_term():
    """Eisenstat–Walker choice 2 within [0.1 tol / r, FORCING_MAX]."""
    from gem.solver.newton import FORCING_MAX, forcing

    assert forcing([1.0], 1e-10) == FORCING_MAX  # first step: loosest
    assert forcing([1.0, 0.1], 1e-10) == pytest.approx(0.5 * 0.1**2)
    assert forcing([1.0, 1e-3], 1e-10) == pytest.approx(0.5e-6)  # fast convergence: tight
    assert forcing([1e-6, 1e-8], 1e-10) == pytest.approx(1e-3)  # near the end: 0.1 tol / r
