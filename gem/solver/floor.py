"""The arithmetic floor of one stage solve, for the bench (the scene-level entry is
:func:`gem.engines.gem.measure_floor`).

Assemble the reduced stage Jacobian once and factor + solve it once with the library the
solver would choose for that size. The configuration is the packing as given (the
contacts of the first shear stage are those touching there, elastic, so pattern and
magnitudes are the representative ones) with the first shear stage's target; running the
consolidation first would make the floor cost more than what it measures.
"""

from __future__ import annotations

import time

import numpy as np

from gem.solver.linear import LinearSolver, choose, single_blas_thread
from gem.solver.path import initial_equilibrium, make_workspace
from gem.solver.settings import Settings
from gem.solver.stage import Model, StageProblem


def measure_floor_arrays(model: Model, settings: Settings, frozen, target) -> dict:
    """Floor for arrays: one assembly, one factorisation, one back-substitution."""
    ws = make_workspace(model, settings, frozen)
    eq = initial_equilibrium(model, settings)
    prob = StageProblem(model, settings, ws, eq, eq.pairs, np.asarray(target, float))
    state = prob.evaluate(prob.start())
    # once untimed: the first call loads the compiled assembly from numba's cache (7 ms on
    # random141, 20 times the assembly), which a run whose Newton loop is compiled (dense
    # systems) has not called by itself
    prob.jacobian(None, state)
    t = time.perf_counter()
    J = prob.jacobian(None, state)
    assemble_s = time.perf_counter() - t
    linear = LinearSolver(choose(ws.dofs.size, settings.linear_solver))
    with single_blas_thread(linear.kind):
        t = time.perf_counter()
        linear.solve(J, -state.residual)
        factor_solve_s = time.perf_counter() - t
        t = time.perf_counter()
        linear.solve_again(-state.residual)
        solve_s = time.perf_counter() - t
    nnz = int(np.count_nonzero(J)) if linear.dense else int(J.nnz)
    return {
        "assemble_s": assemble_s,
        "factor_s": max(factor_solve_s - solve_s, 0.0),
        "solve_s": solve_s,
        "n_unknowns": int(ws.dofs.size),
        "nnz": nnz,
        "library": linear.kind,
    }
