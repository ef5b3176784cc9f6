"""A whole load path: stage after stage, with sub-stepping.

Each recorded stage is an equilibrium at its target. A stage that does not converge is
split in halves (up to ``max_halvings`` times); if even the smallest piece fails, the stage
is relaxed through the snap-through (``settings.snap_through``), and if that finds no
equilibrium either, the path ends there — the paper's curves end the same way ("the
unstable part is dropped").
Plain arrays in (a :class:`~gem.solver.stage.Model`, a settings record, the stage targets),
outcomes out; the engine adapter (gem.engines.gem) translates a scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from gem.solver import assembly, events, kinematics
from gem.solver.linear import LinearSolver, choose, single_blas_thread
from gem.solver.settings import Settings
from gem.solver.stability import unstable_mode
from gem.solver.stage import (
    at_rest,
    Equilibrium,
    Model,
    StageResult,
    StageProblem,
    Workspace,
    candidate_pairs,
    carry_history,
    match_pairs,
    same_pairs,
    solve_stage,
    stress_strain_tangent,
    touching_pairs,
)


def initial_equilibrium(model: Model, settings: Settings) -> Equilibrium:
    pairs = candidate_pairs(model.ref_pos, model.radius, settings.candidate_margin)
    branch = model.ref_pos[pairs[:, 1]] - model.ref_pos[pairs[:, 0]]
    return Equilibrium(
        pos=model.ref_pos.copy(),
        u=np.zeros_like(model.ref_pos),
        strain=np.zeros(3),
        pairs=pairs,
        ft=np.zeros((len(pairs), 3)),
        normal=branch / np.linalg.norm(branch, axis=1)[:, None],
    )


def closing_strain(model: Model, pairs: np.ndarray, touch_tol: float) -> float | None:
    """For a packing none of whose candidate pairs touches (gap > touch_tol·(r_a + r_b)):
    the isotropic strain ε (compression > 0) of the whole packing, u = −ε X, at which its
    first pair touches, |L|(1 − ε) = r_a + r_b, in either geometry (the linearised overlap
    r_a + r_b − |L| + ε|L| vanishes at the same ε). None when a pair touches already, or
    there is none.

    Why affine for every sphere: with no contact, the motion of the internal spheres is
    undetermined (zero energy); the affine one is the one a homogeneous compaction gives
    and keeps the packing's shape, so a packing scaled apart closes back onto itself."""
    if len(pairs) == 0:
        return None
    a, b = pairs[:, 0], pairs[:, 1]
    ratio = (model.radius[a] + model.radius[b]) / np.linalg.norm(
        model.ref_pos[b] - model.ref_pos[a], axis=1
    )
    if np.any(1.0 / ratio - 1.0 <= touch_tol):
        return None
    return float(np.min(1.0 - ratio))


def closed_equilibrium(model: Model, eq: Equilibrium, strain: float) -> Equilibrium:
    """``eq`` (the stress-free start) compressed isotropically by ``strain``, every sphere
    with the boundary: still stress-free, the first pair just touching."""
    u = -strain * model.ref_pos
    return replace(eq, pos=model.ref_pos + u, u=u, strain=np.full(3, strain))


def make_workspace(model: Model, settings: Settings, frozen: np.ndarray) -> Workspace:
    def dofs_for(held):
        return assembly.make_dofmap(
            model.boundary,
            model.ref_pos,
            np.zeros(3),
            rotations=settings.rotations,
            boundary_rotation_free=settings.boundary_rotation_free,
            frozen=held,
        )

    dofs = dofs_for(frozen)
    ws = Workspace(dofs, LinearSolver(choose(dofs.size, settings.linear_solver)), dofs_for)
    # for an AMG preconditioner: the rigid motions of the current unknowns
    ws.linear.near_nullspace = lambda: assembly.rigid_body_modes(
        ws.dofs, model.ref_pos, model.radius
    )
    return ws


def _per_sphere(model: Model, pairs: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """(N,) number of the chosen pairs (a mask) each sphere is in (bincount: np.add.at is ~10x
    slower; rows taken by index: a mask on (m, 2) costs twice as much)."""
    rows = pairs.take(np.flatnonzero(chosen), axis=0)
    return np.bincount(rows.ravel(), minlength=model.n).astype(int, copy=False)


def loaded_contacts(model: Model, pairs: np.ndarray, contacts) -> np.ndarray:
    """(N,) number of load-carrying contacts (fn > 0) of every sphere."""
    return _per_sphere(model, pairs, contacts.fn > 0)


def overlapping_contacts(model: Model, pairs: np.ndarray, contacts) -> np.ndarray:
    """(N,) number of contacts with positive overlap per sphere (geometry only: also those of
    detached spheres, whose contacts carry nothing while they are detached)."""
    return _per_sphere(model, pairs, contacts.overlap > 0)


def touching_contacts(model: Model, pairs: np.ndarray, contacts) -> np.ndarray:
    """(N,) number of touching or overlapping contacts (they carry stiffness) per sphere."""
    return _per_sphere(model, pairs, contacts.active)


@dataclass
class StageTarget:
    stage: int
    phase: str
    stress: np.ndarray  # (3,) target normal stresses
    strain_control: np.ndarray  # (3,) bool: axis prescribed by strain ("mixed" stages)
    strain: np.ndarray  # (3,) where strain_control: the prescribed strain's change since
    # the end of the last stress-controlled stage (docs/model.md, mixed control)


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
    coarse: int = 0  # sub-steps kept although their slip turn exceeds path_tolerance
    reason: str = ""
    jump_ratio: float = 0.0
    history: list | None = None
    detached: np.ndarray | None = None  # ids of spheres outside the unknowns after the stage
    end: tuple | None = None  # a failed stage: (reason, details) from classify_failure
    relaxed: bool = False  # reached by relaxation through a snap-through (reach)
    relax_failure: str = ""  # a failed stage: why its relaxation failed too (reach)
    departed: int = 0  # unstable equilibria left by relaxation in the stage (leave_unstable)
    events: int = 0  # contact events located inside the stage (by_events)


def fraction_target(start: StageTarget, target: StageTarget, eq, f: float) -> StageTarget:
    """The target a fraction ``f`` of the way from ``start`` (reached at ``eq``) to ``target``."""
    return StageTarget(
        target.stage,
        target.phase,
        start.stress + f * (target.stress - start.stress),
        target.strain_control,
        np.where(target.strain_control, eq.strain + f * (target.strain - eq.strain), target.strain),
    )


def advance(
    model: Model,
    settings: Settings,
    ws: Workspace,
    eq: Equilibrium,
    start: StageTarget,
    target: StageTarget,
    halvings_left: int,
    halve_failures: bool = True,
) -> tuple[StageResult, int]:
    """Reach ``target`` from ``eq`` (at ``start``) in sub-steps: halved when a step finds no
    equilibrium, split at its contact events with ``settings.events`` = "locate"
    (:func:`by_events`), and split into ⌈turn / path_tolerance⌉ equal pieces when a sliding
    contact's force turns by more than ``settings.path_tolerance`` (radians) in it
    (:func:`by_turn`). Returns the result and the number of sub-steps solved."""
    res = solve_detaching(model, settings, ws, eq, target)
    if res.converged and settings.events == "locate":
        return by_events(model, settings, ws, eq, start, target, res, halvings_left)
    return by_turn(model, settings, ws, eq, start, target, res, halvings_left, halve_failures)


def by_turn(
    model: Model,
    settings: Settings,
    ws: Workspace,
    eq: Equilibrium,
    start: StageTarget,
    target: StageTarget,
    res: StageResult,
    halvings_left: int,
    halve_failures: bool,
) -> tuple[StageResult, int]:
    """The step ``eq`` → ``target`` whose one-step solve gave ``res``, sub-stepped as
    :func:`advance` says. The Coulomb corrector integrates a step in one backward-Euler
    update, exact for a fixed slip direction and off by O(turn) otherwise, so the tolerance
    sets the path error (docs/model.md, "The stage solve"). No piece is finer than
    2^-max_halvings of the stage. Pieces of a converged step are not halved when they fail
    (``halve_failures``): the step is kept whole at once, instead of being searched below
    for an accuracy the contact statuses do not allow (random1k: 65 sub-steps per stage, 64
    of them discarded). A converged ``res`` gives a converged result."""
    frozen = ws.frozen.copy()
    tol = settings.path_tolerance
    turn = slip_turn(model, eq, res.equilibrium, settings.small) if res.converged else 0.0
    if tol <= 0 or turn <= tol:
        turn = 0.0
    if (
        (res.converged and not turn)
        or halvings_left == 0
        or res.reason == "wall-clock limit"
        or (not res.converged and not halve_failures)
    ):
        res.coarse += int(bool(turn))
        return res, 1
    k = 2 if not res.converged else min(math.ceil(turn / tol), 2**halvings_left)
    levels = max(1, math.ceil(math.log2(k)))
    spent, pieces, here, at, coarse, located = res.iterations, 1, eq, start, 0, 0
    piece = res
    for i in range(1, k + 1):
        step = fraction_target(start, target, eq, i / k)
        piece, more = advance(
            model, settings, ws, here, at, step, halvings_left - levels, not res.converged
        )
        spent, pieces = spent + piece.iterations, pieces + more
        if not piece.converged:
            break
        here, at = piece.equilibrium, step
        coarse, located = coarse + piece.coarse, located + piece.events
    if res.converged and not piece.converged:
        # the finer pieces found no equilibrium where the whole step did: typically
        # contacts sitting exactly at the Coulomb limit, which small steps flip between
        # stick and slip (a kink of the path). Keep the whole step
        return kept_whole(ws, res, spent, frozen), pieces
    if piece.converged:
        piece.coarse, piece.events = coarse, located
    piece.iterations = spent
    return piece, pieces


def kept_whole(ws: Workspace, res: StageResult, spent: int, frozen) -> StageResult:
    """The converged one-step solve ``res`` of a step whose pieces found no equilibrium,
    kept: an exact equilibrium at the target, integrated more coarsely than asked (counted
    in ``coarse``), with the spheres held when it converged (``frozen``) held again and
    the iterations of the pieces (``spent`` in all) counted."""
    res.iterations, res.coarse = spent, 1
    if not np.array_equal(ws.frozen, frozen):
        ws.set_frozen(frozen)
    return res


EVENT_TOLERANCE = 1e-3  # an event is located to this fraction of its step
EVENT_PROBES = 12  # solves spent locating one event, at most
MAX_EVENTS = 64  # events split off one step, at most (the rest is then one step)


def by_events(
    model: Model,
    settings: Settings,
    ws: Workspace,
    eq: Equilibrium,
    start: StageTarget,
    target: StageTarget,
    res: StageResult,
    halvings_left: int,
) -> tuple[StageResult, int]:
    """The converged step ``eq`` → ``target`` (``res``) advanced from contact event to contact
    event (``settings.events`` = "locate"): the first status change inside it is located
    (:func:`locate_event`), the step up to there is kept (sub-stepped by :func:`by_turn`),
    and the rest is solved again as one step, until no change is left inside it. A piece
    that finds no equilibrium where the whole step did keeps the whole step, as
    :func:`by_turn` does (counted in ``coarse``)."""
    frozen = ws.frozen.copy()
    here, at, whole = eq, start, res
    spent, pieces, coarse, located = res.iterations, 0, 0, 0
    while True:
        found, probes = (None, 0)
        if located < MAX_EVENTS:
            found, probes = locate_event(model, settings, ws, here, at, target, whole)
        spent += probes
        if found is None:
            piece, more = by_turn(
                model, settings, ws, here, at, target, whole, halvings_left, False
            )
            spent += piece.iterations - whole.iterations
            pieces, coarse = pieces + more, coarse + piece.coarse
            located += piece.events
            break
        f, first = found
        mid = fraction_target(at, target, here, f)
        piece, more = by_turn(model, settings, ws, here, at, mid, first, halvings_left, False)
        spent += piece.iterations - first.iterations
        pieces, coarse = pieces + more, coarse + piece.coarse
        located += piece.events + 1
        here, at = piece.equilibrium, mid
        whole = solve_detaching(model, settings, ws, here, target)
        spent += whole.iterations
        if not whole.converged:
            return kept_whole(ws, res, spent, frozen), pieces + 1
    piece.iterations, piece.coarse, piece.events = spent, coarse, located
    return piece, pieces


def locate_event(
    model: Model,
    settings: Settings,
    ws: Workspace,
    eq: Equilibrium,
    start: StageTarget,
    target: StageTarget,
    res: StageResult,
):
    """The first contact-status change (a pair starting or stopping to slide, opening or
    closing) inside the converged step ``eq`` → ``target`` (``res``), located on the
    equilibria of the step's fractions (gem.solver.events): ((fraction, the converged
    result there), probe iterations), the fraction within EVENT_TOLERANCE after the change;
    (None, iterations) when the step's changes all happen at its start or its end, or a
    probe finds no equilibrium or another candidate list."""
    end = res.equilibrium
    if eq.contacts is None or end is None:
        return None, 0
    pairs, law, radius = end.pairs, model.law, model.radius
    start_cs, active0, sliding0 = start_contacts(model, eq, pairs)
    if not events.changed(end.contacts, active0, sliding0).any():
        return None, 0

    def margins(cs):
        return events.margins(law, radius, pairs, cs, active0, sliding0)

    # a pair whose margin is this small at the start changes at the start, not inside the
    # step (a sliding pair that sticks at once): a change counts only where the pair's
    # margin was positive at the last fraction without one (``a``)
    floor = 1e-9 * max(law.mu * float(end.contacts.fn.max(initial=0.0)), 1e-300)
    m_0 = margins(start_cs)
    a, cs_a = 0.0, start_cs
    a1, cs_a1 = 0.0, start_cs  # the fraction without a change before ``a`` (secant)
    b, cs_b, best, frozen_b = 1.0, end.contacts, res, ws.frozen.copy()
    spent, after = 0, 0
    for _probe in range(EVENT_PROBES):
        m_a = margins(cs_a)
        crossing = events.changed(cs_b, active0, sliding0) & (m_a > floor)
        if not crossing.any() or b - a <= EVENT_TOLERANCE:
            break
        f = np.inf
        if after < 2:  # (two tries in a row after the change: bisect instead)
            f = events.predicted_fraction(law, radius, pairs, cs_a1, a1, cs_a, a, active0, crossing)
        if a == 0.0 and after < 2:
            # nothing known inside the step before the change yet: halfway to the chord's zero
            f = 0.5 * events.chord_fraction(m_0, margins(cs_b), b, crossing)
        elif f < b:
            # just after the predicted change, then just before it: an exact prediction (a
            # linear regime) is bracketed to the tolerance in two solves
            tol = EVENT_TOLERANCE
            f = f + 0.5 * tol if f + 0.5 * tol < b else b - 0.999 * tol
        if not a < f < b:
            f = 0.5 * (a + b)
        probe = solve_detaching(model, settings, ws, eq, fraction_target(start, target, eq, f))
        spent += probe.iterations
        if not probe.converged or not same_pairs(probe.equilibrium.pairs, pairs):
            return None, spent
        cs = probe.equilibrium.contacts
        if (events.changed(cs, active0, sliding0) & (m_a > floor)).any():
            b, cs_b, best, frozen_b, after = f, cs, probe, ws.frozen.copy(), after + 1
        else:
            a1, cs_a1, a, cs_a, after = a, cs_a, f, cs, 0
    if not np.array_equal(ws.frozen, frozen_b):
        ws.set_frozen(frozen_b)  # the spheres held in the state kept
    if best is res or b - a > EVENT_TOLERANCE:
        return None, spent
    return (b, best), spent


def start_contacts(model: Model, eq: Equilibrium, pairs: np.ndarray):
    """What the event margins read at the step's start, for ``pairs``: overlap, fn and the
    trial force (there the force carried from ``eq``), and each pair's status at ``eq``
    (active, sliding). A pair outside ``eq``'s list was farther apart than the candidate
    margin: open, its overlap from the centres."""
    from types import SimpleNamespace

    cs = eq.contacts
    if same_pairs(eq.pairs, pairs):
        at_start = SimpleNamespace(overlap=cs.overlap, fn=cs.fn, ft_trial=eq.ft)
        return at_start, cs.active.copy(), cs.sliding.copy()
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = model.radius[i] + model.radius[j] - np.linalg.norm(eq.pos[j] - eq.pos[i], axis=1)
    m = len(pairs)
    fn, ft, active, sliding = np.zeros(m), np.zeros((m, 3)), np.zeros(m, bool), np.zeros(m, bool)
    hit, at = match_pairs(eq.pairs, pairs, model.n)
    overlap[hit], fn[hit], ft[hit] = cs.overlap[at], cs.fn[at], eq.ft[at]
    active[hit], sliding[hit] = cs.active[at], cs.sliding[at]
    return SimpleNamespace(overlap=overlap, fn=fn, ft_trial=ft), active, sliding


def solve_to(
    model, settings, ws, eq, target: StageTarget, relax: bool = False, depart=None, patient=False
) -> StageResult:
    """solve_stage from ``eq`` to a :class:`StageTarget` (its stresses and strain control)."""
    return solve_stage(
        model,
        settings,
        ws,
        eq,
        target.stress,
        strain_control=target.strain_control,
        target_strain=target.strain,
        relax=relax,
        depart=depart,
        patient=patient,
    )


MAX_DEPARTURES = 3


def leave_unstable(
    model: Model, settings: Settings, ws: Workspace, res: StageResult, target: StageTarget
) -> StageResult:
    """A converged stage whose equilibrium damped motion would not stay at (stability.
    unstable_mode) is relaxed on from there, disturbed along its fastest-growing mode, to the
    equilibrium at the same target that the motion comes to rest at — as damped DEM leaves
    it, where Newton stays (fcc14 μσ = 0 with friction 45°: Newton's stage 163 has two
    growing modes, and the path it continues ends at a peak at stage 166, where YADE and
    LIGGGHTS go on to 167). At most MAX_DEPARTURES in a row; a departure that finds no rest
    keeps Newton's equilibrium. ``res.departed`` counts the departures taken."""
    for _ in range(MAX_DEPARTURES):
        mode = unstable_mode(model, settings, ws, res.equilibrium, target)
        if mode is None:
            break
        left = solve_to(model, settings, ws, res.equilibrium, target, relax=True, depart=mode)
        if not left.converged:
            res.iterations += left.iterations
            break
        left.iterations += res.iterations
        left.departed = res.departed + 1
        res = left
    return res


def reach(
    model: Model,
    settings: Settings,
    ws: Workspace,
    eq: Equilibrium,
    start: StageTarget,
    target: StageTarget,
) -> tuple[StageResult, int]:
    """:func:`advance` to ``target``; when no sub-step has a quasi-static equilibrium and
    ``settings.snap_through`` is "relax", relax from ``eq`` to the equilibrium at the target
    that damped motion comes to rest at (newton.relax), as damped DEM does through a
    snap-through: a packing that is not rigid under its first load (random141 with
    kn = 3000–10000 or a fifth of its consolidation step: it buckles, near pairs close,
    and it carries load again) or a contact network that buckles. The relaxed equilibrium
    need not continue the last one; it must still be within ``max_strain_increment`` of it
    (a larger jump is a loss of stability of the assembly, and at a peak no equilibrium is
    found anyway). A failed relaxation leaves advance's failure, the one that is
    classified. No detachment rounds (solve_detaching): spheres the relaxation leaves
    without a loaded contact detach after it (_stages), and on the measured loose starts
    the rounds changed nothing while at a peak they doubled the relaxation's cost. Returns
    the result and the number of sub-steps solved."""
    res, pieces = advance(model, settings, ws, eq, start, target, settings.max_halvings)
    if res.converged or settings.snap_through != "relax" or res.reason == "wall-clock limit":
        return res, pieces
    relaxed = solve_to(model, settings, ws, eq, target, relax=True)
    consolidating = target.phase == "isotropic"
    if not relaxed.converged and relaxed.reason != "wall-clock limit" and consolidating:
        # under isotropic load there is no strength to have reached: a consolidation stage
        # without rest is the relaxation's failure, so once more with the slower schedule
        # (newton.PATIENT_RELAX: contacts chattering between statuses in an unloading packing)
        slower = solve_to(model, settings, ws, eq, target, relax=True, patient=True)
        slower.iterations += relaxed.iterations
        if not slower.converged and slower.reason != "wall-clock limit":
            slower.reason = f"{relaxed.reason}; with the slower schedule, {slower.reason}"
        relaxed = slower
    if not relaxed.converged and relaxed.reason == "wall-clock limit":
        relaxed.iterations += res.iterations
        return relaxed, pieces
    if not relaxed.converged:
        res.iterations += relaxed.iterations
        res.relax_failure = relaxed.reason
        return res, pieces
    relaxed.iterations += res.iterations
    return relaxed, pieces + 1


MAX_DETACH_ROUNDS = 4


def solve_detaching(
    model: Model, settings: Settings, ws: Workspace, eq: Equilibrium, target: StageTarget
) -> StageResult:
    """One step to ``target``; if it finds no equilibrium and internal spheres have lost
    every contact in the last trial, hold them where they were (``ws.frozen``) and solve
    again — a singular system, not a loss of stability of the assembly. A detachment is
    kept only if it gives an equilibrium; otherwise the held set is restored and the
    first failure returned (so halving sees the system as it was)."""

    def solve():
        return solve_to(model, settings, ws, eq, target)

    def lost_in(st):  # moving internal spheres without a touching contact in state st
        return ~model.boundary & ~ws.frozen & (touching_contacts(model, st.pairs, st.contacts) == 0)

    first = res = solve()
    before = ws.frozen.copy()
    for _round in range(MAX_DETACH_ROUNDS):
        if res.converged or res.last_state is None or res.reason == "wall-clock limit":
            break
        lost = lost_in(res.last_state)
        if not lost.any() and _round == 0:
            # Newton may fail near the loss of contact without its last trial showing it
            # (short line-search steps): ask the tangent step from the start instead
            lost = lost_in(next_statuses(model, settings, ws, eq, target))
        if not lost.any():
            break
        ws.set_frozen(ws.frozen | lost)
        res = solve()
        res.iterations += first.iterations
    if res.converged and res is not first:
        # a sphere held out must be free at the equilibrium found: if one of its contacts
        # is closed there it would carry load, and the "equilibrium" is an artefact of
        # holding it (a Newton trial that wandered off had opened its contacts)
        new = res.equilibrium
        held = ws.frozen & ~before
        closed = overlapping_contacts(model, new.pairs, new.contacts)
        if (closed[held] > 0).any():
            res = replace(res, converged=False)
    if res.converged or res is first:
        return res
    ws.set_frozen(before)
    first.iterations = res.iterations
    return first


def slip_turn(model: Model, before: Equilibrium, after: Equilibrium, small: bool) -> float:
    """Largest angle (radians) between a contact's tangential force at ``before`` (carried
    to its frame at ``after``) and at ``after``, over the contacts sliding at ``after``,
    each weighted by its |ft| relative to the mean contact force (capped at 1): the force
    error of the corrector is |ft|·angle, and a nearly unloaded contact, whose direction
    may swing by any angle in any step, would otherwise ask for sub-steps without end
    (random1k: every stage split to the 2^-6 cap, 65 sub-steps, at unchanged accuracy)."""
    cs = after.contacts
    if not cs.sliding.any():
        return 0.0
    ft0, n0 = carry_history(before, after.pairs, model.n)
    return float(kinematics.slip_turn(ft0, n0, cs.normal, cs.ft, cs.fn, cs.sliding, bool(small)))


def run_path(model: Model, settings: Settings, targets, frozen: np.ndarray, ws=None):
    """Yield a :class:`StageOutcome` per :class:`StageTarget` until the path ends (the last
    may be failed). ``frozen``: spheres that start detached (the packing's rattlers)."""
    ws = ws or make_workspace(model, settings, frozen)
    with single_blas_thread(ws.linear.kind):
        yield from _stages(model, settings, ws, targets, np.asarray(frozen, bool).copy())


def _stages(model: Model, settings: Settings, ws: Workspace, targets, detached):
    """Stage after stage, with detachment and re-contact (docs/model.md, "The stage solve:
    detachment, end of path, sub-steps"): a sphere left without a load-carrying contact leaves the
    unknowns and stays where it is, as it floats at rest in damped DEM; its candidate pairs
    are still evaluated (they act on its neighbours once they close); when one of its
    contacts carries load again it rejoins the unknowns, if the stage then still has an
    equilibrium; if it has none, the sphere stays out and its contacts carry nothing (it
    overlaps its neighbours: reported, as the detached spheres are)."""
    eq = initial_equilibrium(model, settings)
    touch_tol = model.law.touch_tol
    ws.closing_strain = closing_strain(model, eq.pairs, touch_tol)
    if ws.closing_strain is not None:
        # nothing touches, so nothing could carry the first target: close the gaps first,
        # as a DEM servo compacts a loose packing until it carries load (no stage recorded);
        # the spheres that touch there are no longer rattlers
        eq = closed_equilibrium(model, eq, ws.closing_strain)
        detached = detached.copy()
        detached[touching_pairs(eq.pos, model.radius, touch_tol).ravel()] = False
    start = StageTarget(0, "start", np.zeros(3), np.zeros(3, bool), np.zeros(3))
    internal = ~model.boundary
    refused = np.full(model.n, -1)  # loaded-contact count at a refused rejoin
    ws.set_frozen(detached)
    base = eq.strain.copy()  # the strain at the end of the last stress-controlled stage
    for target in targets:
        if target.strain_control.any():
            target = replace(
                target, strain=np.where(target.strain_control, base + target.strain, 0.0)
            )
        res, pieces = reach(model, settings, ws, eq, start, target)
        if res.converged and settings.unstable == "leave":
            res = leave_unstable(model, settings, ws, res, target)
        detached = ws.frozen.copy()  # spheres that lost their contacts within the stage
        if res.converged:
            new = res.equilibrium
            loads = loaded_contacts(model, new.pairs, new.contacts)
            back = np.zeros(model.n, bool)
            if detached.any():  # (most stages have no detached sphere to bring back)
                closed = overlapping_contacts(model, new.pairs, new.contacts)
                back = detached & internal & (closed > 0) & (closed != refused)
            if back.any():
                # a contact of a detached sphere closed: rejoin, if the stage still converges
                trial = detached & ~back
                ws.set_frozen(trial)
                again, more = reach(model, settings, ws, eq, start, target)
                pieces += more
                if again.converged:
                    res, detached = again, trial
                    new = res.equilibrium
                    loads = loaded_contacts(model, new.pairs, new.contacts)
                else:
                    # no equilibrium with it: it stays out until its contacts change
                    refused = np.where(back, closed, refused)
                    ws.set_frozen(detached)
            left = internal & ~detached & (loads == 0)
            if left.any():
                # no load-carrying contact at equilibrium: its position is undetermined
                # (it only touches); from now on it stays where it is
                detached = detached | left
                ws.set_frozen(detached)
        out = StageOutcome(
            stage=target.stage,
            phase=target.phase,
            target=target.stress,
            converged=res.converged,
            iterations=res.iterations,
            residual=res.residual,
            substeps=pieces,
            equilibrium=res.equilibrium,
            coarse=res.coarse,
            reason=res.reason,
            jump_ratio=res.jump_ratio,
            history=res.history,
            detached=np.flatnonzero(detached),
            relaxed=res.relaxed,
            relax_failure=res.relax_failure,
            departed=res.departed,
            events=res.events,
        )
        if not res.converged and res.reason != "wall-clock limit":
            try:
                out.end = classify_failure(model, settings, ws, eq, out, target)
            except Exception as exc:  # the diagnosis must not hide the failure itself
                out.end = ("no_equilibrium", {"failure": res.reason, "diagnosis_error": str(exc)})
        yield out
        if not res.converged:
            return
        eq, start = res.equilibrium, target
        if not target.strain_control.any():
            base = eq.strain.copy()


PEAK_TANGENT_RATIO = 0.05  # smallest tangent eigenvalue / elastic one below this: a peak
INTERNAL_SINGULAR = 1e-6  # internal stiffness eigenvalue / kn at or below this: a mechanism


def next_statuses(model: Model, settings: Settings, ws: Workspace, eq, target: StageTarget):
    """Contact states one tangent (predictor) step from ``eq`` towards ``target``: the
    statuses the path takes after its next contact event (e.g. contacts reaching the
    Coulomb cone together). None when the step cannot be taken."""
    prob, z0, state = at_rest(model, settings, ws, eq, target)
    ws.linear.key = None
    dz = ws.linear.solve(prob.jacobian(z0, state), -state.residual)
    if dz is None or not np.all(np.isfinite(dz)):
        return state
    return prob.evaluate(z0 + prob.limit_step(z0, dz))


def classify_failure(
    model: Model, settings: Settings, ws: Workspace, eq, failed: StageOutcome, target: StageTarget
):
    """Why the path ended at ``failed`` after the equilibrium ``eq`` (docs/model.md, "End of
    path"): ``peak`` when the stress–strain tangent (internal DOFs condensed out) has become
    (nearly) singular — its smallest eigenvalue below PEAK_TANGENT_RATIO of the all-sticking
    one — either at ``eq`` or with the contact statuses of the tangent step beyond it (a
    non-smooth peak: contacts that start sliding together), or when the internal stiffness
    is no longer positive definite (a bifurcation, or a mechanism: smallest eigenvalue of
    its symmetric part ≤ INTERNAL_SINGULAR·kn), or when every sub-step of the failed stage
    asked for a strain jump beyond the limit (the assembly flows); else ``no_equilibrium``.
    Returns (reason, details): both ratios, the mechanism (contacts sliding, contacts
    opening with the step), the detached spheres and the residual history."""
    unloaded = eq.contacts is None  # failed at the first stage: the packing as given
    if unloaded:
        prob = StageProblem(model, settings, ws, eq, eq.pairs, np.zeros(3))
        eq.contacts = prob.evaluate(prob.start()).contacts
    tangent, elastic, internal = stress_strain_tangent(model, settings, ws, eq)
    beyond = next_statuses(model, settings, ws, eq, target)
    cs_next = beyond.contacts
    after = Equilibrium(
        eq.pos, eq.u, eq.strain, eq.pairs, eq.ft, eq.normal, Q=eq.Q, contacts=cs_next
    )
    tangent_next, _, internal_next = stress_strain_tangent(model, settings, ws, after)
    ratio = tangent / elastic if elastic > 0 else 0.0
    ratio_next = tangent_next / elastic if elastic > 0 else 0.0
    cs = eq.contacts
    details = {
        "tangent_ratio": float(ratio),
        "tangent_ratio_next": float(ratio_next),
        "elastic_min_eig": float(elastic),
        "internal_min_eig": internal,
        "internal_min_eig_next": internal_next,
        "sliding_contacts": [[int(a), int(b)] for a, b in eq.pairs[cs_next.sliding]],
        "starting_to_slide": [[int(a), int(b)] for a, b in eq.pairs[cs_next.sliding & ~cs.sliding]],
        "opening_contacts": [
            [int(a), int(b)] for a, b in eq.pairs[(cs.fn > 0) & (cs_next.fn <= 0)]
        ],
        "detached_spheres": [
            int(i) for i in (failed.detached if failed.detached is not None else [])
        ],
        "residual_history": [float(r) for r in (failed.history or [])],
        "failure": failed.reason,
        "relaxation": failed.relax_failure,  # "" when not tried (gem.snap_through = "end")
    }
    # internal stiffness a millionth of one contact's kn or less: a mechanism (fcc14
    # mu_sigma = -0.5 ends with 9.5e-6 = 7e-8 kn once its y-face spheres detach)
    soft = INTERNAL_SINGULAR * model.law.kn
    unstable = any(v is not None and v <= soft for v in (internal, internal_next))
    # every sub-step of the stage asked for a strain jump beyond settings.max_strain_increment
    # (stage strains are ~1e-5): the compliance is unbounded at this load, the assembly flows
    # — a non-smooth peak whose mechanism the tangent at the last equilibrium cannot show
    # (FCC block: inclined contacts sliding and in-plane ones opening at once at Thornton's
    # ratio, one stage above the last equilibrium, whose tangent is still 0.42 elastic)
    flows = (failed.reason or "").startswith("strain jump")
    details["flows"] = bool(flows)
    details["before_any_load"] = bool(unloaded)
    # before any stage has carried load there is no peak to reach: a first stage without
    # equilibrium is the packing as given failing under its first load step (random141
    # with a fifth of its consolidation step: 106 contacts open in the tangent step and
    # the rest is a mechanism until near pairs close), or numbers beyond float64 (kn = 1e300)
    peak = not unloaded and (min(ratio, ratio_next) < PEAK_TANGENT_RATIO or unstable or flows)
    return ("peak" if peak else "no_equilibrium"), details
