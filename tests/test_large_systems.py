"""What lets a stage system reach 10⁵ spheres (gem.solver.assembly, linear; gem.core.packing).

Problem: at 10⁵ spheres the stage system has 5.6·10⁵ unknowns and 4·10⁷ nonzeros. A direct
factorisation no longer fits in memory or time, the sparsity pattern built by one global
sort of 8.6·10⁷ entry keys took 11 GB, and one Qhull call per sphere to find rattlers 40 s.
Solutions, checked here against exact answers:

- rigid-body modes (the AMG near null space) are the null space of the contact stiffness of
  a free cluster of touching spheres: K·modes = 0 to round-off;
- AMG-preconditioned Krylov reaches the equilibria dense LU reaches, on a random141 path
  with sliding contacts (unsymmetric Jacobian) and stress control (the strain unknowns go
  through the preconditioner's Schur complement), to the Newton tolerance; and on random1k,
  where the AMG hierarchy has several levels;
- the compiled hull margin equals Qhull's on random normal sets (inside and outside).
"""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import ConvexHull, QhullError

from gem.core.packing import cage_margin, contact_pairs
from gem.engines.gem import scene_path, solver_model, solver_settings
from gem.packings.lattice import fcc_block
from gem.solver import assembly
from gem.solver.kinematics import ContactState
from gem.solver.linear import AmgPreconditioner
from gem.solver.path import make_workspace
from tests.test_gem_linear import assert_same_equilibria, random141_path, random141_short


def test_rigid_body_modes_are_the_null_space_of_a_free_cluster():
    """A 2×2×2-cell FCC block (63 touching spheres), every sphere free, elastic contacts
    (kn n n + kt (I − n n), no force so no geometric term): the reduced stiffness
    annihilates the three translations and the three rotations (Θ = r ω scaled)."""
    pk = fcc_block(2)
    pairs, _ = contact_pairs(pk.pos, pk.radius, 1e-9)
    n = pk.pos[pairs[:, 1]] - pk.pos[pairs[:, 0]]
    n /= np.linalg.norm(n, axis=1)[:, None]
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    D = 142.2 * n[:, :, None] * n[:, None, :] + 99.54 * P
    m = len(pairs)
    z = np.zeros(m)
    st = ContactState(
        n, n, z + 0.02, z, z == 0, z, np.zeros((m, 3)), np.zeros((m, 3)), z != 0, z, D, z
    )
    free = np.zeros(pk.n, bool)
    dofs = assembly.make_dofmap(
        free, pk.pos, np.zeros(3), rotations=True, boundary_rotation_free=False
    )
    J = assembly.ReducedPattern(dofs, pairs).matrix(st, True, np.eye(3), dense=False)
    nf = dofs.n_free
    K = -J[:nf, :nf]
    modes = assembly.rigid_body_modes(dofs, pk.pos, pk.radius)
    assert modes.shape == (6 * pk.n, 6) and np.linalg.matrix_rank(modes) == 6
    scale = abs(K).max() * np.abs(modes).max()
    assert np.abs(K @ modes).max() <= 1e-12 * scale
    # and a DOF-wise perturbation of a mode is not in the null space
    wrong = modes[:, 3].copy()
    wrong[3::6] *= 2.0
    assert np.abs(K @ wrong).max() > 1e-3 * scale


def test_amg_krylov_reaches_the_dense_equilibria_on_random141():
    """random141, 4 consolidation and 6 shear stages (contacts slide): every equilibrium
    of AMG-Krylov is dense LU's to the Newton tolerance (strains to 1e-6 of their size,
    the boundary virial to 1e-8), and its residual is below the tolerance."""
    dense, _ = random141_path("lapack-lu")
    amg, ws = random141_path("amg-krylov")
    assert ws.linear.kind == "amg-krylov" and ws.linear.krylov_iterations > 0
    assert_same_equilibria(dense, amg)
    assert all(b.residual <= 1e-10 for b in amg)  # the scene's Newton tolerance


def test_amg_preconditioner_is_multilevel_and_solves_random1k():
    """random1k's first stage system (3·10³ unknowns, stress control): the AMG hierarchy
    has more than one level, and right-preconditioned FGMRES with it solves the system to
    1e-10 relative residual (checked on the true residual) in far fewer iterations than
    unknowns."""
    from gem.core.packing import read_packing
    from gem.core.scene import load_scene
    from gem.solver.linear import LinearSolver
    from gem.solver.path import initial_equilibrium
    from gem.solver.stage import StageProblem
    from tests.conftest import ROOT

    scene = load_scene(ROOT / "reference_runs" / "scenes" / "random1k.toml", [])
    pk = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    settings = replace(solver_settings(scene), linear_solver="amg-krylov")
    frozen = np.zeros(pk.n, bool)
    frozen[pk.rattlers] = True
    model = solver_model(scene, pk)
    ws = make_workspace(model, settings, frozen)
    eq = initial_equilibrium(model, settings)
    p0 = scene.data["loading"]["p0"]
    prob = StageProblem(model, settings, ws, eq, eq.pairs, np.full(3, p0))
    state = prob.evaluate(prob.start())
    J = prob.jacobian(None, state)
    M = AmgPreconditioner(J, ws.linear.near_nullspace())
    assert M.levels >= 2
    linear = LinearSolver("amg-krylov")
    linear.near_nullspace = ws.linear.near_nullspace
    b = -state.residual
    x = linear.solve(J, b, rtol=1e-10)
    assert x is not None
    assert np.linalg.norm(J @ x - b) <= 1e-10 * np.linalg.norm(b)
    assert 0 < linear.krylov_iterations < J.shape[0] / 20


def _qhull_margin(normals):
    if len(normals) < 4:
        return -math.inf
    try:
        hull = ConvexHull(normals)
    except QhullError:
        return -math.inf
    return float(np.min(-hull.equations[:, 3]))


@pytest.mark.parametrize("hemisphere", [False, True])
def test_hull_margin_is_qhulls(hemisphere):
    """4–14 random unit normals (as contact normals), in all directions (origin mostly
    inside) or in one half space (origin outside: negative margin): the compiled facet
    enumeration gives Qhull's distance to round-off; the 12 FCC neighbours give 1/√2,
    the 9 of a face sphere exactly 0 (closed hemisphere), coplanar normals −∞."""
    rng = np.random.default_rng(3)
    for _ in range(400):
        v = rng.standard_normal((int(rng.integers(4, 15)), 3))
        if hemisphere:
            v[:, 2] = np.abs(v[:, 2]) + 0.01
        v /= np.linalg.norm(v, axis=1)[:, None]
        expected = _qhull_margin(v)
        assert cage_margin(v) == pytest.approx(expected, abs=1e-14)
        if hemisphere:
            assert cage_margin(v) < 0
    s = 1 / math.sqrt(2)
    fcc = np.array(
        [(x, y, 0) for x in (-s, s) for y in (-s, s)]
        + [(x, 0, z) for x in (-s, s) for z in (-s, s)]
        + [(0, y, z) for y in (-s, s) for z in (-s, s)]
    )
    assert cage_margin(fcc) == pytest.approx(s, abs=1e-15)
    assert abs(cage_margin(fcc[fcc[:, 2] >= 0])) <= 1e-15
    assert cage_margin(fcc[fcc[:, 2] == 0]) == -math.inf


def test_amg_companion_is_spd_and_is_the_jacobian_without_sliding():
    """The matrix the AMG hierarchy is built on (StageProblem.preconditioner): on random141
    at a trial point where contacts slide, the symmetric part of its stiffness block is
    positive definite; at the unloaded fcc14 cell in small geometry (nothing slides) it is the
    Jacobian itself (to round-off)."""
    from gem.core.packing import read_packing
    from gem.core.scene import load_scene
    from gem.solver.path import initial_equilibrium
    from gem.solver.stage import StageProblem
    from tests.conftest import ROOT

    scene, pk, targets, frozen = random141_short()
    settings = replace(solver_settings(scene), linear_solver="superlu")
    model = solver_model(scene, pk)
    ws = make_workspace(model, settings, frozen)
    outs = [out for out, _m in scene_path(scene, pk, targets, ws)]
    eq = outs[-1].equilibrium
    # a trial point one elastic step towards twice the last σz: contacts slide
    prob = StageProblem(model, settings, ws, eq, eq.pairs, eq.target * [1.0, 1.0, 2.0])
    z0 = prob.start()
    state = prob.evaluate(z0)
    dz = np.linalg.solve(prob.jacobian(z0, state).toarray(), -state.residual)
    z0 = z0 + dz
    state = prob.evaluate(z0)
    assert state.contacts.sliding.sum() >= 3
    nf = ws.dofs.n_free
    P = prob.preconditioner(z0, state).toarray()[:nf, :nf]
    # unsymmetric only by the rotating-normal term (fn/ℓ ≪ kn); the hierarchy is built on
    # the symmetric part, which is positive definite
    assert np.abs(P - P.T).max() <= 1e-3 * np.abs(P).max()
    assert np.linalg.eigvalsh(-0.5 * (P + P.T)).min() > 0

    scene = load_scene(ROOT / "reference_runs" / "scenes" / "fcc14.toml", ["gem.geometry=small"])
    pk = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    settings = replace(solver_settings(scene), linear_solver="superlu")
    model = solver_model(scene, pk)
    ws = make_workspace(model, settings, np.zeros(pk.n, bool))
    eq = initial_equilibrium(model, settings)
    prob = StageProblem(model, settings, ws, eq, eq.pairs, np.full(3, 0.06))
    z0 = prob.start()
    state = prob.evaluate(z0)
    assert not state.contacts.sliding.any()
    J = prob.jacobian(z0, state).toarray()
    P = prob.preconditioner(z0, state).toarray()
    assert np.abs(J - P).max() <= 1e-14 * np.abs(J).max()  # the same D, rounded apart


def test_every_linear_solver_is_a_scene_choice():
    """gem.linear_solver accepts exactly "auto" and the solver's kinds (gem.core cannot
    import gem.solver, so the scene schema lists them itself: this keeps the two lists one),
    and "auto" chooses one of them at every size."""
    from gem.core.errors import BadInput
    from gem.core.scene import load_scene
    from gem.solver.linear import DENSE_UP_TO, ITERATIVE_FROM, KINDS, choose
    from tests.conftest import ROOT

    path = ROOT / "reference_runs" / "scenes" / "fcc14.toml"
    for kind in ("auto",) + KINDS:
        assert load_scene(path, [f"gem.linear_solver={kind}"]).data["gem"]["linear_solver"] == kind
    with pytest.raises(BadInput):
        load_scene(path, ["gem.linear_solver=cholmod"])
    for size in (3, DENSE_UP_TO, DENSE_UP_TO + 1, ITERATIVE_FROM - 1, ITERATIVE_FROM):
        assert choose(size) in KINDS
