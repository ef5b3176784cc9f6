"""A whole load path: consolidation then shear, stage by stage, with sub-stepping.

Each recorded stage is an equilibrium at its target stress. A stage that does not
converge is split in halves (up to ``max_halvings`` times); if even the smallest piece
fails, the assembly has lost stability there and the path ends — the paper's curves end
the same way ("the unstable part is dropped").
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from gem.loadpath import boundary_centre
from gem.measures import friction_coefficient, hull_volume
from gem.solver import assembly, kinematics
from gem.solver.newton import Equilibrium, Problem, StageResult, candidate_pairs, solve_stage


def models_rotations(scene) -> bool:
    """Rotations carry stiffness only through tangential springs: without friction or kt,
    the rotational DOFs are not modelled at all (no regularisation of a null space)."""
    c = scene.data["contact"]
    return scene.data["gem"]["rotations"] == "always" or (c["kt"] > 0 and c["friction_deg"] > 0)


def build_problem(scene, packing) -> Problem:
    g = scene.data["gem"]
    c = scene.data["contact"]
    # Work in coordinates about the boundary centre: overlaps are differences of nearly
    # equal distances, and a scene placed far from the origin would otherwise lose
    # digits to the absolute coordinates (the residual floor rises as eps·|x|/overlap).
    centre = boundary_centre(packing)
    ref = packing.pos - centre
    rotations = models_rotations(scene)
    frozen = np.zeros(packing.n, bool)
    frozen[packing.rattlers] = True
    dofs = assembly.make_dofmap(packing.boundary, ref, np.zeros(3), rotations=rotations,
                                boundary_rotation_free=scene.data["boundary"]["rotation"] == "free", frozen=frozen)
    law = kinematics.ContactLaw(kn=c["kn"], kt=c["kt"], mu=friction_coefficient(c["friction_deg"]), touch_tol=g["touch_tol"])
    return Problem(radius=packing.radius, boundary=packing.boundary, ref_pos=ref, centre=np.zeros(3),
                   volume0=hull_volume(ref[packing.boundary]), law=law, dofs=dofs,
                   small=g["geometry"] == "small", tolerance=g["tolerance"], max_iterations=g["max_iterations"],
                   max_strain_increment=g["max_strain_increment"], p_scale=scene.data["loading"]["p0"],
                   jump_factor=g["jump_factor"])


def initial_equilibrium(prob: Problem) -> Equilibrium:
    pairs = candidate_pairs(prob.ref_pos, prob.radius, prob.candidate_margin)
    l = prob.ref_pos[pairs[:, 1]] - prob.ref_pos[pairs[:, 0]]
    return Equilibrium(pos=prob.ref_pos.copy(), u=np.zeros_like(prob.ref_pos), strain=np.zeros(3), pairs=pairs, ft=np.zeros((len(pairs), 3)),
                       normal=l / np.linalg.norm(l, axis=1)[:, None])


@dataclass
class StageOutcome:
    stage: int
    phase: str
    target: np.ndarray
    converged: bool
    iterations: int
    residual: float
    substeps: int
    equilibrium: Equilibrium | None
    reason: str = ""
    jump_ratio: float = 0.0


def advance(prob: Problem, eq: Equilibrium, start: np.ndarray, target: np.ndarray, halvings_left: int,
            deadline: float | None) -> tuple[StageResult, int]:
    """Reach ``target`` from ``eq`` (at stress ``start``), halving the step on failure."""
    res = solve_stage(prob, eq, target, deadline=deadline)
    if res.converged or halvings_left == 0 or res.reason == "wall-clock limit":
        return res, 1
    mid = 0.5 * (start + target)
    first, n1 = advance(prob, eq, start, mid, halvings_left - 1, deadline)
    if not first.converged:
        first.iterations += res.iterations
        return first, n1 + 1
    second, n2 = advance(prob, first.equilibrium, mid, target, halvings_left - 1, deadline)
    second.iterations += res.iterations + first.iterations
    return second, n1 + n2 + 1


def run_path(scene, packing, targets, *, timeout_s: float | None = None):
    """Yield a :class:`StageOutcome` per stage until the path ends (the last may be failed)."""
    prob = build_problem(scene, packing)
    eq = initial_equilibrium(prob)
    halvings = scene.data["gem"]["max_halvings"]
    deadline = time.monotonic() + timeout_s if timeout_s else None
    start = np.zeros(3)
    for row in targets.itertuples(index=False):
        target = np.array([row.target_sx, row.target_sy, row.target_sz], float)
        res, pieces = advance(prob, eq, start, target, halvings, deadline)
        out = StageOutcome(stage=int(row.stage), phase=row.phase, target=target, converged=res.converged,
                           iterations=res.iterations, residual=res.residual, substeps=pieces,
                           equilibrium=res.equilibrium, reason=res.reason, jump_ratio=res.jump_ratio)
        yield out, prob
        if not res.converged:
            return
        eq, start = res.equilibrium, target
