"""The solver's settings: one typed record, filled by the engine adapter from a scene."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Settings:
    tolerance: float = 1e-10  # Newton: force / mean contact force and stress / p0
    max_iterations: int = 40  # per (sub)stage
    max_halvings: int = 6  # sub-stepping of a failing stage
    small: bool = False  # small-displacement analysis (reference geometry throughout)
    max_strain_increment: float = 0.01  # larger strain jump in one stage: loss of stability
    jump_factor: float = 10.0  # converged strain off the tangent prediction by more: a snap
    candidate_margin: float = 0.1  # candidate pairs: gap < margin·(r1+r2)
    rotations: bool = True  # rotational DOFs carry stiffness (friction > 0 and kt > 0)
    boundary_rotation_free: bool = False
    linear_solver: str = "auto"  # see gem.solver.linear.choose
    path_tolerance: float = 0.0  # largest slip-direction turn (rad) per sub-step; 0: off
    # "locate": a converged step is advanced from contact-status change to change
    # (path.by_events); "off": each step in one backward-Euler update
    events: str = "off"
    reuse_factor: bool = True  # modified Newton while contact statuses do not change
    # Newton's tangent of a sliding contact gets this × kt across the normal while statuses
    # change (docs/model.md, "GEM stage solve"); None: SLIDING_STIFFNESS for systems
    # solved sparse (above gem.solver.linear.DENSE_UP_TO unknowns), 0 for dense ones
    sliding_stiffness: float | None = None
    # a stage without a quasi-static equilibrium: "relax" through the snap-through to the
    # equilibrium damped motion comes to rest at (path.reach), or "end" the path there
    snap_through: str = "relax"
    # a converged stage at an equilibrium damped motion would not stay at: "keep" it (Newton's
    # answer), or "leave" it by relaxation along its fastest-growing mode (path.leave_unstable)
    unstable: str = "keep"
    deadline: float | None = None  # time.monotonic() at which to give up
