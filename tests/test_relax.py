"""Relaxation through a snap-through (newton.relax, path.reach, gem.snap_through).

Problems and the answers they must give:
- the cubic F(z) = z³ − z − c, c = 0.3, from z = 0, with damping M = 2: the damped motion
  M ż = −F starts upwards (ż(0) = c / M > 0) and comes to rest at the largest root of
  z³ − z − c (1.1254…, F' > 0: a stable equilibrium). relax() must end there to the
  tolerance; Newton from the same start converges to the root −0.3389…, where F' < 0 (an
  unstable equilibrium: why Newton alone cannot stand in for damped motion);
- the same with the Jacobian as a sparse matrix, solved by SuperLU: the same root (the
  pseudo-time shift J + M/δ is formed on sparse matrices too);
- F(z) = z² + 1 has no root: relax() gives up, after relax_stall steps without a lower
  residual or at relax_iterations, with a reason;
- random141 with kn = 3000 (σ/kn of its first consolidation steps a third of the
  shipped): stage 1 converges with three internal spheres left without a loaded contact,
  and stage 2 has no quasi-static continuation (the contact network buckles until near
  pairs close). With gem.snap_through = "end" the path ends there; with "relax" (the
  default) stage 2 is relaxed and the path goes on, stage 1 being the same in both. The
  relaxed stage is an equilibrium like every other: its Love–Weber stress is the target
  to 1e-9 p0, its residual below gem.tolerance; its strain is not the tangent's
  continuation (jump_ratio above gem.jump_factor), and it is the only stage marked relaxed;
- where no equilibrium exists (fcc14 μσ = −1 past its peak at stage 183) relaxation finds
  none either, and the path ends as without it: same stage, same τoct/p, same end reason;
- random141 consolidated in steps of 0.0035 (its first target a sixth of the shipped 0.02,
  far below the pressure it was generated at: the packing unloads toward jamming, about
  100 of its 266 contacts open, and under the default schedule the rest chatter between
  statuses without rest): the slower schedule (newton.PATIENT_RELAX) brings the first
  stage to rest, and the consolidation reaches p0 = 2 at every target with every stage an
  equilibrium, the same 276 contacts at p0 as the shipped consolidation, and strains
  within 5e-4 of its largest (measured 2.3e-4: a different load path, whose first step
  unloads the packing further; 0.002 … 0.006 lie on one monotone trend up to 3.7e-4).
"""

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
from numpy.testing import assert_allclose

from conftest import ROOT
from gem.core.scene import load_scene
from gem.engines.gem import simulate
from gem.solver import newton
from gem.solver.linear import LinearSolver

C = 0.3


class Cubic:
    """F(z) = z³ − z − C (one unknown), damping 2."""

    def evaluate(self, z):
        F = z**3 - z - C
        return SimpleNamespace(residual=F, norm=float(abs(F[0])))

    def jacobian(self, z, state):
        return np.array([[3.0 * z[0] ** 2 - 1.0]])

    def damping(self, diagonal):
        return np.array([2.0])

    def limit_step(self, z, dz):
        return dz

    def stop_reason(self, z, state):
        return ""

    def tangent_key(self, state):
        return None


class NoRoot(Cubic):
    def evaluate(self, z):
        F = z**2 + 1.0
        return SimpleNamespace(residual=F, norm=float(abs(F[0])))

    def jacobian(self, z, state):
        return np.array([[2.0 * z[0]]])


SETTINGS = newton.NewtonSettings(1e-12, 40, reuse_factor=False)


def test_relax_comes_to_rest_where_the_damped_motion_does():
    roots = np.sort(np.roots([1.0, 0.0, -1.0, -C]).real)
    res = newton.relax(Cubic(), np.zeros(1), SETTINGS, LinearSolver("lapack-lu"))
    assert res.converged
    assert_allclose(res.z[0], roots[-1], rtol=0, atol=1e-11)
    assert 3.0 * res.z[0] ** 2 - 1.0 > 0  # stable
    plain = newton.solve(Cubic(), np.zeros(1), SETTINGS, LinearSolver("lapack-lu"))
    assert plain.converged
    assert_allclose(plain.z[0], roots[1], rtol=0, atol=1e-11)
    assert 3.0 * plain.z[0] ** 2 - 1.0 < 0  # Newton's root is unstable


class SparseCubic(Cubic):
    def jacobian(self, z, state):
        return sp.csc_matrix(super().jacobian(z, state))


def test_relax_on_sparse_matrices():
    dense = newton.relax(Cubic(), np.zeros(1), SETTINGS, LinearSolver("lapack-lu"))
    sparse = newton.relax(SparseCubic(), np.zeros(1), SETTINGS, LinearSolver("superlu"))
    assert sparse.converged and sparse.iterations == dense.iterations
    assert_allclose(sparse.z, dense.z, rtol=0, atol=1e-13)
    J = sp.random(6, 6, density=0.5, format="csr", random_state=1) + sp.eye(6, format="csr")
    d = np.arange(1.0, 7.0)
    assert_allclose(newton.shifted(J, d).toarray(), J.toarray() + np.diag(d), rtol=0, atol=0)
    assert newton.shifted(J, d).format == "csr"


def test_relax_without_an_equilibrium_gives_up():
    """z² + 1 is least at the start (F = 1): the motion runs off, and relaxation gives up
    once relax_stall steps have not lowered the residual, or at relax_iterations."""
    res = newton.relax(NoRoot(), np.zeros(1), SETTINGS, LinearSolver("lapack-lu"))
    assert not res.converged and res.iterations == SETTINGS.relax_stall
    assert res.reason.startswith("no rest: the residual has not fallen below 1.00e+00")
    patient = replace(SETTINGS, relax_stall=10**9)
    res = newton.relax(NoRoot(), np.zeros(1), patient, LinearSolver("lapack-lu"))
    assert not res.converged and res.iterations == SETTINGS.relax_iterations
    assert res.reason.startswith("no rest in 200 pseudo-time steps")


def random141(*overrides):
    scene = load_scene(
        ROOT / "reference_runs" / "scenes" / "random141.toml",
        ["contact.kn=3000", "loading.max_stages=2", *overrides],
    )
    return simulate(scene, progress=False)


@pytest.fixture(scope="module")
def loose():
    return random141(), random141("gem.snap_through=end")


def test_without_relaxation_the_loose_packing_ends_at_its_snap_through(loose):
    _, (stages, _, meta) = loose
    assert meta["last_converged_stage"] == 1 and len(stages) == 1
    assert meta["end_reason"] in ("peak", "no_equilibrium")
    assert meta["end_of_path"]["relaxation"] == ""  # not tried
    assert meta["model"]["relaxed_stages"] == []


def test_relaxation_carries_the_loose_packing_through(loose):
    (stages, contacts, meta), (ended, _, _) = loose
    assert meta["end_reason"] == "max_stages" and len(stages) == 102
    assert meta["model"]["relaxed_stages"] == [2]
    assert stages["relaxed"].tolist() == [0, 1] + [0] * 100
    # before the snap-through the two runs are the same run
    assert stages.iloc[0].drop(["wall_s"]).equals(ended.iloc[0].drop(["wall_s"]))
    snap = stages.iloc[1]
    assert snap["jump_ratio"] > 10.0  # gem.jump_factor: not the tangent's continuation
    assert snap["residual"] <= 1e-10
    for axis in "xyz":
        assert abs(snap[f"s{axis}"] - snap[f"target_s{axis}"]) <= 1e-9 * 2.0  # p0 = 2
    numbers = stages.select_dtypes("number").drop(columns=["mu_sigma"])
    assert np.isfinite(numbers.to_numpy(float)).all()
    assert np.isfinite(contacts.select_dtypes("number").to_numpy(float)).all()


def test_where_no_equilibrium_exists_relaxation_changes_nothing():
    fcc14 = ROOT / "reference_runs" / "scenes" / "fcc14.toml"
    runs = [
        simulate(
            load_scene(fcc14, ["loading.mu_sigma=-1.0", f"gem.snap_through={mode}"]), progress=False
        )
        for mode in ("relax", "end")
    ]
    (a, _, ma), (b, _, mb) = runs
    assert ma["last_converged_stage"] == mb["last_converged_stage"] == 183
    assert ma["end_reason"] == mb["end_reason"] == "peak"
    assert a["stress_ratio"].iloc[-1] == b["stress_ratio"].iloc[-1]
    assert ma["end_of_path"]["relaxation"].startswith("no rest")
    assert ma["model"]["relaxed_stages"] == []


def test_relax_departs_from_an_unstable_rest_point_to_either_side():
    """The cubic's middle root z_u = −0.3389… is unstable for the damped motion 2 ż = −F
    (F'(z_u) = −0.655: a disturbance grows at the rate |F'| / M = 0.328). Newton from
    z_u + 1e-8 goes back to z_u; relax with depart = 0.328 from z_u ± 1e-8 moves away and
    comes to rest at the stable root on that side, the largest (1.1254…) above and the
    smallest (−0.7864…) below."""
    roots = np.sort(np.roots([1.0, 0.0, -1.0, -C]).real)
    z_u = roots[1]
    rate = -(3.0 * z_u**2 - 1.0) / 2.0
    solver = LinearSolver("lapack-lu")
    back = newton.solve(Cubic(), np.array([z_u + 1e-8]), SETTINGS, solver)
    assert back.converged
    assert_allclose(back.z[0], z_u, rtol=0, atol=1e-11)
    for side, root in ((1.0, roots[-1]), (-1.0, roots[0])):
        res = newton.relax(Cubic(), np.array([z_u + side * 1e-8]), SETTINGS, solver, rate)
        assert res.converged, res.reason
        assert_allclose(res.z[0], root, rtol=0, atol=1e-11)
        assert 3.0 * res.z[0] ** 2 - 1.0 > 0  # stable


def test_an_unloading_consolidation_comes_to_rest():
    def consolidated(*overrides):
        scene = load_scene(
            ROOT / "reference_runs" / "scenes" / "random141.toml",
            ["loading.max_stages=1", *overrides],
        )
        stages, _, meta = simulate(scene, progress=False)
        assert len(stages), meta["end_detail"]
        return stages[stages["phase"] == "isotropic"], meta

    fine, meta = consolidated("loading.iso_increment=0.0035")
    shipped, _ = consolidated()
    assert len(fine) == math.ceil(2.0 / 0.0035) and meta["end_reason"] == "max_stages"
    assert fine["relaxed"].iloc[0] == 1 and (fine["residual"] <= 1e-10).all()
    for axis in "xyz":
        assert_allclose(fine[f"s{axis}"], fine[f"target_s{axis}"], rtol=0, atol=1e-9 * 2.0)
    end, ref = fine.iloc[-1], shipped.iloc[-1]
    assert end["n_contacts"] == ref["n_contacts"] == 276
    strains = ["ex", "ey", "ez"]
    scale = np.abs(ref[strains].to_numpy(float)).max()
    assert np.abs(end[strains].to_numpy(float) - ref[strains].to_numpy(float)).max() < 5e-4 * scale
