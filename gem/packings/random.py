"""Deterministic random packing for scene ``random141`` (docs/decisions.md §3).

The paper's coordinates are not published, so we grow our own packing:

1. Diameters uniform in [d_min, d_max], the first draw of ``numpy.random.default_rng(seed)``
   (changed afterwards only for the few rattlers caged below).
2. Random sequential addition (RSA) of the spheres, without overlap, into a large cube
   (solid fraction ``_PHI_START``): a structureless gas, so no lattice can survive.
3. Jamming: quasi-static compression of the cube (frictionless rigid walls) with a small
   soft-sphere DEM -- linear normal springs, Coulomb-capped incremental tangential springs
   with coefficient ``generation_friction``, Cundall local damping, and a servo that
   shrinks the cell (walls *and* an affine remap of the centres, so the compaction is
   homogeneous rather than wall-driven) until the walls carry the pressure at which the
   mean contact overlap is ``_GEN_STRAIN`` of the mean diameter (about the overlap the
   packing will carry at p0 = 2 with kn = 1000), and the assembly is static.
   Friction is the density control: it lets the assembly lock up before it reaches random
   close packing, as sand does. Hull porosity, mean of seeds 1-12 / 1-6: μ = 0: 0.363,
   μ = 0.1 (default): 0.371, μ = 0.3: 0.383, μ = 0.5: 0.386. The default is the loosest
   setting at which caging the rattlers stays a minor touch (1-7 spheres resized); at
   μ = 0.3-0.5 it takes 5-21 and a few seeds keep a rattler.
4. Deflation by construction: the contact network of the jammed state is kept and the
   centres are moved (minimum-norm Gauss–Newton on the contact distances) so that each
   contact's overlap is its jammed overlap scaled down to a mean of ``overlap_target`` ×
   mean radius (the weakest lifted to a floor of 0.1 of that, so that no contact is
   ambiguous). Scaled forces of an equilibrated network remain balanced to first order,
   so the result is a touching, nearly stress-free state with an honest contact network.
   (Releasing the pressure dynamically instead loses contacts to creep and frees spheres.)
5. Shell/core split: the ``n_internal`` centres nearest the centroid of all centres in the
   Chebyshev distance (a cubic core in the cubic cell; ties by id) are ``internal``; the
   rest ``boundary``.

Rattlers (internal spheres with fewer than 4 contacts or all contact normals in one closed
hemisphere, see ``find_rattlers``) are unavoidable in a jammed packing of this size range:
about one sphere in ten (mostly small ones in cages of big ones; more with friction, as a
sphere resting on 3 contacts is stable with friction but not caged). Between steps 3 and
4 each would-be internal rattler (among the n_internal + 3 spheres nearest the centre, so
that the final split cannot pick an unrepaired one) is therefore moved to the point of its cage with
the
most room and resized to fill it (it then touches >= 4 neighbours that enclose it,
overlaps none and carries no force, so the jammed network is untouched). That is the
only change to the drawn sizes: a few spheres, all within [d_min, d_max], listed in
``stats["resized"]``. Moving or resizing them *into* the network (re-jamming) was tried
and rejected: in frictional packings each repair frees other spheres.

Generation runs in its own units (kn = 1, unit masses: a static state does not depend on
the masses; equal ones allow the largest stable time step). The output is geometry only:
each engine recomputes contact forces from the overlaps.
"""

from __future__ import annotations

import math

import numpy as np
from gem.core.errors import EngineError
from gem.core.packing import (  # noqa: F401
    cage_margin,
    cage_margins,
    contact_pairs,
    find_rattlers,
    neighbour_lists,
)
from gem.packings.dem_kernels import (
    carry_springs,
    gather,
    incidence,
    integrate,
    near_pairs,
    pair_forces,
    wall_overlaps,
)
from scipy.spatial import ConvexHull, Delaunay, QhullError, cKDTree

# --- generation constants (why these values: see comments) ----------------------------
_PHI_START = 0.25  # RSA solid fraction: far below RSA jamming (~0.38), placement is quick
_GEN_STRAIN = 1e-3  # mean overlap / mean diameter at the jammed state: stiff enough that
# the network is that of rigid grains, soft enough for a fast DEM
_KT_OVER_KN = 0.7  # as in the paper's random test (kt/kn = 700/1000)
_DT = 0.15  # time step in units of sqrt(m/kn); critical is ~0.3 at Z ~ 12
_DAMPING = 0.7  # Cundall local damping: the usual quasi-static choice
_MAX_STRAIN_STEP = 1e-4  # largest cell strain per step: collisions then penetrate < _GEN_STRAIN
_SERVO_GAIN = 0.02  # fraction of the overlap scale the servo corrects per step
_DEADBAND = 0.3  # |ln(p/p_target)| within which the servo rests
_UNBALANCED_TOL = 1e-4  # mean |net force| / mean contact force for "static"
_SKIN = 0.05  # Verlet skin, in units of the mean radius
_MAX_STEPS = 60000  # hard cap per phase (never a hang)
_PROGRESS_STEPS = 2000  # jamming steps between progress messages
_OVERLAP_FLOOR = 0.1  # least contact overlap, as a fraction of the mean target overlap
_SPLIT_BUFFER = 3  # cage the n_internal+3 nearest: the final split cannot pick a loose one
_TOUCH_TOL = 1e-9  # gap/(ri+rj) below which a pair touches (a fitted sphere's contacts)
_CAGE_MARGIN = 1e-3  # cage margin demanded when repairing: survives the deflation's moves

SHELL_CORE_RULE = (
    "internal = the n_internal spheres whose centres are nearest to the centroid c of "
    "all centres in the Chebyshev distance max_k |x_k - c_k| (a cubic core, like the "
    "cell), ties broken by smaller id; the rest boundary"
)

RATTLER_RULE = (
    "internal sphere with fewer than 4 contacts, or whose unit contact normals all lie in one "
    "open hemisphere (gem.core.packing.find_rattlers); the generator demands more: every internal "
    "sphere strictly caged (origin inside the normals' hull by a margin of 1e-3)"
)


# --- contacts and rattlers --------------------------------------------------------------

# contact_pairs, cage_margin and find_rattlers live in gem.core.packing (one implementation,
# shared with the packing validation); re-exported here for the generator's callers.


def shell_core_split(pos, n_internal: int) -> np.ndarray:
    """``boundary`` mask: all but the n_internal centres nearest the centroid (ties by id).

    Nearest in the Chebyshev (max-coordinate) distance |x - c|_inf, c the centroid of all
    centres: the core is then a cube like the cell, so the shell around it is equally
    thick on every side (about one layer). A Euclidean ball core would reach within one
    radius of the cell's faces -- internal spheres with no shell sphere beyond them --
    while the corners got three layers.
    """
    pos = np.asarray(pos, float)
    dist = np.max(np.abs(pos - pos.mean(axis=0)), axis=1)
    order = np.lexsort((np.arange(len(pos)), dist))  # by distance, then id
    boundary = np.ones(len(pos), bool)
    boundary[order[:n_internal]] = False
    return boundary


# --- generation ---------------------------------------------------------------------------


def _rsa(rng, radius, half):
    """Random sequential addition into the cube [-half, half]^3, biggest spheres first.

    Biggest first because a late big sphere is the one that fails to find a hole; the
    order is fixed by the radii (ties by id), so it is reproducible.
    """
    n = len(radius)
    pos = np.zeros((n, 3))
    placed = []
    for i in np.lexsort((np.arange(n), -radius)):
        r = radius[i]
        for _ in range(1000):
            cand = rng.uniform(-half + r, half - r, size=(64, 3))
            if placed:
                p = pos[placed]
                d = np.linalg.norm(cand[:, None, :] - p[None, :, :], axis=2)
                ok = np.all(d >= r + radius[placed][None, :], axis=1)
            else:
                ok = np.ones(len(cand), bool)
            if ok.any():
                pos[i] = cand[np.argmax(ok)]
                placed.append(i)
                break
        else:  # pragma: no cover - at _PHI_START this does not happen
            raise RuntimeError("random sequential addition failed; lower _PHI_START")
    return pos


class _Dem:
    """Minimal frictional soft-sphere DEM in a cube with servo-controlled size.

    Units: kn = 1, unit masses (mass scaling: a static state does not depend on the
    masses, equal ones allow the largest stable step). The work per step is in compiled
    kernels (gem.packings.dem_kernels), over rows (n, 3) / (m, 3) kept in a spatial order
    (``order``: the spheres sorted by cell of a grid of 2 r_max), so that neighbours are
    near in memory: at 10⁵ spheres the step was bound by cache misses, 2.5 times slower
    in drawn order. The arithmetic is the drawn order's: a pair is oriented from its
    smaller drawn id, each sphere sums its pair forces as numpy.bincount over the pair
    list in drawn-id order did, and every sum over all spheres or pairs (wall force,
    static test) runs over arrays in drawn order. ``positions()`` and ``radii()`` are in
    drawn order.
    """

    def __init__(self, pos, radius, half, mu, spatial=True):
        pos = np.asarray(pos, float)
        self.n = len(radius)
        cell = np.floor((pos - pos.min(axis=0)) / (2.0 * np.max(radius))).astype(np.int64)
        self.order = (
            np.lexsort((np.arange(self.n), cell[:, 2], cell[:, 1], cell[:, 0]))
            if spatial
            else np.arange(self.n)
        )
        self.rank = np.argsort(self.order)  # drawn id -> row
        self.x = pos[self.order]
        self.h = half
        self.mu = mu
        self.kt = _KT_OVER_KN
        self.v = np.zeros_like(self.x)
        self.w = np.zeros_like(self.x)
        self.keys = np.zeros(0, np.int64)
        self.ft = np.zeros((0, 3))
        self.steps = 0
        self.set_radius(radius)

    def positions(self):
        return self.x[self.rank]

    def radii(self):
        return self.r[self.rank]

    def set_radius(self, radius):
        radius = np.asarray(radius, float)
        self.skin = _SKIN * radius.mean()  # the mean over drawn order, as it always was
        self.r = radius[self.order]
        self.inv_inertia_dt = 1.0 / (0.4 * self.r**2) * _DT  # solid sphere, unit mass
        self._rebuild()

    def _rebuild(self):
        """Verlet list of pairs closer than ri+rj+skin; carries the tangential springs over."""
        pairs = near_pairs(self.x, self.r, self.order, 2 * self.r.max() + self.skin, self.skin)
        keys = pairs[:, 0] * self.n + pairs[:, 1]  # rows, ascending: the springs' identity
        ft = carry_springs(self.keys, self.ft, keys)
        swap = self.order[pairs[:, 0]] > self.order[pairs[:, 1]]
        self.I = np.where(swap, pairs[:, 1], pairs[:, 0])  # the smaller drawn id first
        self.J = np.where(swap, pairs[:, 0], pairs[:, 1])
        self.keys, self.ft = keys, ft
        # F_i = +f_c on the first sphere of pair c, -f_c on the second, summed in the
        # order numpy.bincount over the pair list in drawn-id order summed them
        self.start, self.entry = incidence(self.I, self.J, self.order)
        self.rI, self.rJ = self.r[self.I], self.r[self.J]
        self.rsum = self.rI + self.rJ
        m = len(pairs)
        self.f, self.t, self.fn = np.empty((m, 3)), np.empty((m, 3)), np.empty(m)
        self.drawn_pair_order = None  # for the static test, computed when needed
        self.x_ref = self.x.copy()
        self.h_ref = self.h

    def _list_stale(self):
        """True when a pair outside the Verlet list might have come into contact.

        The affine part of the motion (cell strain s) changes a pair distance by at most
        |1 - s| times the distance, so only the non-affine displacement u has to be
        tracked: rebuild when 2 max|u| + |1 - s| (2 r_max + skin) reaches the skin.
        Tracking total displacement instead would rebuild every few steps while the
        cell shrinks fast.
        """
        s = self.h / self.h_ref
        u = np.max(np.abs(self.x - s * self.x_ref)) * math.sqrt(3.0)
        return 2.0 * u + abs(1.0 - s) * (2.0 * self.r.max() + self.skin) >= self.skin

    def forces(self):
        """Net forces and torques (n, 3), the pairs' normal forces and the wall force;
        advances the tangential springs by one step of relative motion."""
        x = self.x
        pair_forces(
            x, self.v, self.w, self.I, self.J, self.rI, self.rJ, self.rsum, self.ft,
            self.kt * _DT, self.mu, self.f, self.t, self.fn,
        )  # fmt: skip
        F, T = np.empty_like(x), np.empty_like(x)
        gather(self.start, self.entry, self.f, self.t, self.rI, self.rJ, F, T)
        # frictionless walls at ±h on every axis; the total summed over (3, n) in drawn
        # order, as the numpy DEM did
        lo, hi = wall_overlaps(x, self.r, self.h, self.order, F)
        return F, T, lo.sum() + hi.sum()

    def unbalanced(self, F, wall_force):
        """Mean |net force| / mean contact force (walls included), summed over drawn order
        as the numpy DEM summed them."""
        if self.drawn_pair_order is None:
            self.drawn_pair_order = np.lexsort((self.order[self.J], self.order[self.I]))
        fn = self.fn[self.drawn_pair_order]
        mean_f = (fn.sum() + wall_force) / max(int(np.count_nonzero(fn > 0)), 1)
        Fd = F[self.rank]
        return np.sqrt((Fd * Fd).sum(axis=1)).mean() / mean_f if mean_f > 0 else math.inf

    def run(
        self,
        p_target,
        strain_scale,
        tol,
        max_steps=_MAX_STEPS,
        min_steps=200,
        servo=True,
        progress=None,
    ):
        """Servo the cell to wall pressure ``p_target`` and relax until static.

        Per step the cell strain is gain * overlap scale * ln(p_target/p), capped: the
        log makes compression and deflation symmetric, and the overlap scale
        (strain_scale * max(1, p/p_target), proportional to the current mean overlap)
        makes each correction a fixed fraction of the overlaps, whatever their size. A
        dead band stops the servo near the target so the assembly can settle; with
        ``servo=False`` the cell is held. Static: mean |net force| < tol * mean contact
        force (checked every 50 steps). Returns True if reached within max_steps.
        ``progress``: callable taking a message, called every ``_PROGRESS_STEPS`` steps.
        """
        unbal = math.inf
        for k in range(max_steps):
            if self._list_stale():
                self._rebuild()
            F, T, wall_force = self.forces()
            p = wall_force / (24.0 * self.h * self.h)  # 6 walls of area (2h)^2
            if k % 50 == 0 and k >= min_steps:
                unbal = self.unbalanced(F, wall_force)
                if unbal < tol and (
                    not servo or abs(math.log(max(p, 1e-300) / p_target)) < 2 * _DEADBAND
                ):
                    return True
            if progress and k % _PROGRESS_STEPS == 0 and k:
                progress(
                    f"  jamming step {k}: wall pressure {p / p_target:.3g} x target, "
                    f"unbalanced force {unbal:.2g} (static below {tol:g})"
                )
            # Cundall local damping: oppose each velocity component with a share of |F|
            integrate(F, T, self.v, self.w, self.x, self.inv_inertia_dt, _DT, _DAMPING)
            self.steps += 1
            if not servo:
                continue
            # servo: homogeneous (affine) strain of centres and walls together
            lnr = math.log(p_target / p) if p > 0 else math.inf
            if lnr > 1.0:  # far below the target (a gas): compress at the full rate
                d_eps = _MAX_STRAIN_STEP
            elif abs(lnr) < _DEADBAND:
                d_eps = 0.0
            else:
                scale = strain_scale * max(1.0, p / p_target)
                d_eps = min(_SERVO_GAIN * scale * max(lnr, -1.0), _MAX_STRAIN_STEP)
            if d_eps:
                self.x *= 1.0 - d_eps
                self.h *= 1.0 - d_eps
        return False


def _min_norm_in_hull(g):
    """Point of the convex hull of the rows of g (at most a few) nearest the origin.

    Exhaustive over the faces (subsets of 1 to 3 rows, in a fixed order): the nearest
    point of each face's affine hull, kept if its barycentric weights are >= 0. Returns
    (point, inside) with inside True when the origin is in the hull itself (then the
    point is the origin). Small and branch-free enough to be exactly reproducible.
    """
    from itertools import combinations

    m = len(g)
    if m >= 4:
        try:
            hull = ConvexHull(g)
            if np.all(hull.equations[:, 3] < 0):
                return np.zeros(3), True
        except QhullError:
            pass
    best, best_n = None, math.inf
    for k in (1, 2, 3):
        for sub in combinations(range(m), k):
            q = g[list(sub)]
            if k == 1:
                lam = np.ones(1)
            else:
                # minimise |sum lam q|^2 with sum lam = 1 (KKT system of size k+1)
                a = np.zeros((k + 1, k + 1))
                a[:k, :k] = q @ q.T
                a[:k, k] = 1.0
                a[k, :k] = 1.0
                rhs = np.zeros(k + 1)
                rhs[k] = 1.0
                try:
                    lam = np.linalg.solve(a, rhs)[:k]
                except np.linalg.LinAlgError:
                    continue
                if np.any(lam < -1e-12):
                    continue
            w = lam @ q
            nw = float(np.sqrt(w @ w))
            if nw < best_n - 1e-15:
                best, best_n = w, nw
    return best, False


def _fit_in_cage(x, radius, i, k=24, max_iter=200):
    """Largest sphere that fits in the cage around sphere i: centre and radius.

    Maximises the clearance t(p) = min_j (|p - x_j| - r_j) over the k nearest other
    spheres, starting from x_i: steepest ascent of the min (direction = the point of the
    convex hull of the active gradients nearest the origin, step = to the next
    linearised breakpoint), then Newton on the 4 active equalities. At the maximum the
    touching neighbours enclose p (otherwise moving away from all of them would raise
    t), so a sphere of radius t at p touches >= 4 neighbours with normals in no
    hemisphere and overlaps none: it is caged and carries no force, so the rest of the
    network is unaffected. Hand-written (numpy only) so that the result does not depend
    on BLAS threading, as a library optimiser's does.
    """
    others = np.flatnonzero(np.arange(len(radius)) != i)
    gaps = np.linalg.norm(x[others] - x[i], axis=1) - radius[others]
    if len(gaps) > 4 * k:  # the k smallest in stable order without sorting them all
        near = np.flatnonzero(gaps <= np.partition(gaps, k - 1)[k - 1])
        nb = others[near[np.argsort(gaps[near], kind="stable")[:k]]]
    else:
        nb = others[np.argsort(gaps, kind="stable")[:k]]
    xn, rn = x[nb], radius[nb]
    p = x[i].copy()
    tol = 1e-12 * radius.mean()
    for _ in range(max_iter):
        d = p - xn
        dist = np.sqrt((d * d).sum(axis=1))
        c = dist - rn
        t = c.min()
        grad = d / dist[:, None]
        act = np.flatnonzero(c - t <= 1e-9 * radius.mean())
        w, inside = _min_norm_in_hull(grad[act])
        if inside:
            break
        v = float(np.sqrt(w @ w))
        if v < 1e-12:
            break
        u = w / v
        slope = grad @ u
        cand = (slope < v - 1e-12) & (c - t > 1e-9 * radius.mean())
        if not np.any(cand):
            break
        step = float(np.min((c[cand] - t) / (v - slope[cand])))
        p = p + step * u
        if step < tol:
            break
    # Newton polish on the 4 (or more: least-squares) active equalities |p-x_j|-r_j = t
    d = p - xn
    dist = np.sqrt((d * d).sum(axis=1))
    c = dist - rn
    act = np.argsort(c - c.min(), kind="stable")[:4]
    z = np.append(p, c.min())
    for _ in range(20):
        d = z[:3] - xn[act]
        dist = np.sqrt((d * d).sum(axis=1))
        res = dist - rn[act] - z[3]
        jac = np.hstack([d / dist[:, None], -np.ones((4, 1))])
        try:
            dz = np.linalg.solve(jac, -res)
        except np.linalg.LinAlgError:
            break
        z = z + dz
        if np.max(np.abs(dz)) < tol:
            break
    if np.linalg.norm(z[:3] - p) < 0.5 * radius.min():  # accept the polish only if it stayed local
        p = z[:3]
    t = float(np.min(np.linalg.norm(x[others] - p, axis=1) - radius[others]))  # against all
    return p, t


_ACTIVE_SET_FROM = 20_000  # spheres; below, equalities by LSQR (the committed packings' bytes)


_DIVERGED = 10.0  # a deflation whose distance error grows this much has failed
_DAMPING_REL = 1e-9  # of the largest diagonal entry of jacᵀ jac: the damped step's shift
_HELD_MARGIN = 2.0  # a held pair is pushed to this many gaps: once released it has room
_ACTIVE_SET_STEPS = 60  # 7 at random10k's jammed state
_RELEASE_ROUNDS = 8  # solves of one step, each without the last one's pulling pairs (≤ 5 seen)
_RELEASE_FEW = 0.01  # of the held pairs: so few pulling that the step is not re-solved


def _pair_keys(pairs, n: int) -> np.ndarray:
    return pairs[:, 0].astype(np.int64) * n + pairs[:, 1]


def _pair_jacobian(x, cons):
    """The distances |xj − xi| of the pairs ``cons`` and their gradient in the 3n
    coordinates (one row per pair: −nᵢⱼ at sphere i, +nᵢⱼ at j)."""
    from scipy.sparse import csr_matrix

    d = x[cons[:, 1]] - x[cons[:, 0]]
    dist = np.linalg.norm(d, axis=1)
    nrm = d / dist[:, None]
    rows = np.repeat(np.arange(len(cons)), 6)
    xyz = np.arange(3)
    cols = np.concatenate([3 * cons[:, [0]] + xyz, 3 * cons[:, [1]] + xyz], axis=1)
    vals = np.concatenate([-nrm, nrm], axis=1)
    return dist, csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(len(cons), x.size))


def _lsqr_step(jac, rhs):
    """The least-norm dx with jac·dx = rhs, by LSQR from zero (~10³ iterations per step at
    10⁴ spheres; beyond 44 minutes for a deflation at 10⁵)."""
    from scipy.sparse.linalg import lsqr

    return lsqr(jac, rhs, atol=1e-14, btol=1e-14, iter_lim=20 * jac.shape[0])[0]


def _damped_step(jac, rhs, lu):
    """(dx, force): the damped least-squares correction (jacᵀ jac + λ I) dx = jacᵀ rhs,
    λ = _DAMPING_REL · max diag, factorised by ``lu`` (a :class:`gem.core.pardiso.Pardiso`),
    and the constraints' multipliers force = (rhs − jac dx)/λ, for which dx = jacᵀ force
    exactly: the push each constraint gives its pair in the step (> 0 apart, < 0 together).

    Damped, because the constraints need not be independent; rigid and floppy motions get
    no displacement (jacᵀ rhs has none). λ = 10⁻⁹ was chosen with the held pairs as
    equalities on random10k's jammed state: the centres then came 4·10⁻⁹ cm from LSQR's
    least-norm ones (10⁻¹²: 10⁻⁶ cm, the factor's round-off in the soft directions; 10⁻⁶:
    4·10⁻⁶ cm, the damping's bias). The forces are accurate although the step's residual
    is small: the factor's round-off lies in the soft directions, which jac maps to almost
    nothing."""
    from scipy.sparse import identity

    normal = jac.T @ jac
    shift = _DAMPING_REL * normal.diagonal().max()
    lu.factorize(normal + shift * identity(normal.shape[0], format="csr"))  # converts once
    dx = lu.solve(jac.T @ rhs)
    return dx, (rhs - jac @ dx) / shift


def _pairs_within(x, radius, gap, exclude) -> np.ndarray:
    """Pairs (i < j) closer than ``gap`` to touching whose keys are not in ``exclude``."""
    near, _ = contact_pairs(x, radius, gap / (2 * radius.min()))
    near = near[~np.isin(_pair_keys(near, len(radius)), exclude)]
    dist = np.linalg.norm(x[near[:, 1]] - x[near[:, 0]], axis=1)
    return near[dist < radius[near[:, 0]] + radius[near[:, 1]] + gap]


def _deflate(pos, radius, pairs, target, gap, max_iter=20, active_set=None):
    """Move the centres so that contact c has overlap target[c], keeping its network.

    Gauss–Newton on the contact distances |xj - xi| = ri + rj - target: each step
    corrects the distances to first order with the least displacement, so no rigid motion
    and no needless change creeps in. The contact network is that of the jammed state;
    only the overlaps shrink -- uniformly scaled forces of an equilibrated network stay
    balanced to first order. Pairs that were not in contact must stay apart: any that
    comes within ``gap`` of touching is held apart by an extra distance constraint.

    Two ways to hold them (``active_set``; None: the second from ``_ACTIVE_SET_FROM``
    spheres). Below it (the committed packings): held for good at the gap (an equality),
    the steps by LSQR, in rounds (converge, add the pairs that came near, repeat).
    Above it :func:`_deflate_active_set`: held only while the constraint pushes. Equalities
    for good failed at 10⁵ spheres: by the third round 14 542 of them over-constrained
    clusters, the steps had no solution, and the error grew from 0.055 to 8.7 cm.
    Returns (positions, number of pairs held apart at the end, max distance residual).
    """
    from gem.core.pardiso import Pardiso, pardiso_available

    if active_set is None:
        active_set = len(radius) >= _ACTIVE_SET_FROM
    if not active_set:
        return _deflate_by_rounds(pos, radius, pairs, target, gap, max_iter)
    if not pardiso_available():
        raise EngineError("the deflation of a large packing needs PARDISO (pypardiso)")
    lu = Pardiso(spd=True)  # the damped normal equations: Cholesky, half the LU's time
    try:
        return _deflate_active_set(pos, radius, pairs, target, gap, lu)
    finally:
        lu.release()


def _deflate_by_rounds(pos, radius, pairs, target, gap, max_iter):
    """:func:`_deflate` with held pairs as equalities for good, each step by LSQR."""
    n = len(radius)
    x = pos.copy()
    cons = pairs.copy()
    dist_target = radius[pairs[:, 0]] + radius[pairs[:, 1]] - target
    held = 0
    for _outer in range(5):
        first = None
        for _ in range(max_iter):
            dist, jac = _pair_jacobian(x, cons)
            g = dist - dist_target
            worst = np.max(np.abs(g))
            if worst < 1e-6 * gap:
                break
            first = worst if first is None else first
            if worst > _DIVERGED * first:
                # inconsistent constraints (held-apart pairs against contacts): the steps
                # throw spheres apart; the caller reports it (the residual returned)
                return x, held, float(worst)
            x += _lsqr_step(jac, -g).reshape(n, 3)
        # non-contacts that came (nearly) into contact: hold them apart and redo
        near, _ = contact_pairs(x, radius, gap / (2 * radius.min()))
        new = near[~np.isin(_pair_keys(near, n), _pair_keys(cons, n))]
        if len(new) == 0:
            break
        held += len(new)
        cons = np.concatenate([cons, new])
        dist_target = np.concatenate([dist_target, radius[new[:, 0]] + radius[new[:, 1]] + gap])
    d = x[cons[:, 1]] - x[cons[:, 0]]
    resid = float(np.max(np.abs(np.linalg.norm(d, axis=1) - dist_target)))
    return x, held, resid


def _deflate_active_set(pos, radius, pairs, target, gap, lu, max_steps=_ACTIVE_SET_STEPS):
    """:func:`_deflate` with the held-apart pairs as inequalities, by an active set.

    Before each step every non-contact that came within ``gap`` of touching joins the
    held set. The step is :func:`_damped_step` on the contacts and the held pairs (a held
    pair pushed to ``_HELD_MARGIN`` gaps), re-solved without the held pairs whose
    multiplier pulls (the constraint would hold together a pair the step parts) until
    at most ``_RELEASE_FEW`` of them pull: the step of the inequalities, not of
    equalities. Converged when every distance is met to 10⁻⁶ gap and no free pair is
    within the gap, so every non-contact ends at least ``gap`` from touching. On
    random10k's jammed state: 19 factorisations, 43 pairs held at the end (equalities for
    good: 767); at 10⁵ spheres 44 factorisations, 171 held.
    """
    n = len(radius)
    x = pos.copy()
    n_contacts = len(pairs)
    contact_target = radius[pairs[:, 0]] + radius[pairs[:, 1]] - target
    contact_keys = _pair_keys(pairs, n)
    held = np.zeros((0, 2), dtype=pairs.dtype)
    first = None
    for step in range(max_steps + 1):
        new = _pairs_within(x, radius, gap, np.concatenate([contact_keys, _pair_keys(held, n)]))
        held = np.concatenate([held, new])
        jac, g = _held_residual(x, radius, pairs, held, contact_target, gap)
        worst = float(np.max(np.abs(g)))
        if worst < 1e-6 * gap and len(new) == 0:
            break
        # diverging: judged on the contacts alone, since pairs that have just run into each
        # other join the held set with their whole overlap (at 10⁵ spheres, after the first
        # step, 14 times the contacts' error, while that fell)
        contacts_off = float(np.max(np.abs(g[:n_contacts])))
        first = contacts_off if first is None else first
        if contacts_off > _DIVERGED * first or step == max_steps:
            break  # the caller reports the residual (diverged: the steps threw spheres apart)
        for release in range(_RELEASE_ROUNDS):
            dx, force = _damped_step(jac, -g, lu)
            pulls = force[n_contacts:] < 0
            # a handful pulls: not worth a factorisation (released after the step); the
            # last round's step is taken as it is, so force stays aligned with held
            if pulls.sum() <= _RELEASE_FEW * len(held) or release == _RELEASE_ROUNDS - 1:
                break
            held = held[~pulls]
            jac, g = _held_residual(x, radius, pairs, held, contact_target, gap)
        x += dx.reshape(n, 3)
        held = held[force[n_contacts:] >= 0]
    return x, len(held), worst


def _held_residual(x, radius, pairs, held, contact_target, gap):
    """The distance Jacobian and the residuals of the contacts and the held pairs."""
    held_target = radius[held[:, 0]] + radius[held[:, 1]] + _HELD_MARGIN * gap
    dist, jac = _pair_jacobian(x, np.concatenate([pairs, held]))
    return jac, dist - np.concatenate([contact_target, held_target])


def _porosity_in_hull(pos, radius, hull_pts, n_grid=48):
    """Porosity of the convex hull of ``hull_pts`` by midpoint quadrature on a regular grid.

    Deterministic (no Monte Carlo); at n_grid = 48 it agrees with a 128^3 grid within
    1e-3 for this cell. A point is solid if it is inside any sphere; since spheres
    barely overlap, checking the 8 nearest centres is enough.
    """
    lo, hi = hull_pts.min(axis=0), hull_pts.max(axis=0)
    step = (hi - lo) / n_grid
    axes = [lo[a] + step[a] * (np.arange(n_grid) + 0.5) for a in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    g = g[Delaunay(hull_pts).find_simplex(g) >= 0]
    d, idx = cKDTree(pos).query(g, k=8)
    solid = np.any(d < radius[idx], axis=1)
    return 1.0 - solid.mean()


def packing_stats(
    pos, radius, boundary, kn: float = 1000.0, p0: float = 2.0, tol: float = 0.0
) -> dict:
    """Contact and density statistics of a packing (the ``stats`` of ``generate``).

    - coordination: contacts per sphere, counting all contacts (boundary ones included);
    - porosity_hull: 1 - solid fraction inside the convex hull of the boundary centres;
    - overlap_stress_fraction: |mean stress| / p0 of the Love–Weber stress the overlaps
      alone carry with linear springs kn, V = hull volume of the boundary centres
      (docs/model.md §6).
    """
    pos = np.asarray(pos, float)
    radius = np.asarray(radius, float)
    boundary = np.asarray(boundary, bool)
    n = len(radius)
    pairs, ov = contact_pairs(pos, radius, tol)
    deg = np.bincount(pairs.ravel(), minlength=n)
    internal = ~boundary
    rat = find_rattlers(pos, radius, boundary, tol)
    margins = []
    for i in np.flatnonzero(internal):
        nb = np.concatenate([pairs[pairs[:, 0] == i, 1], pairs[pairs[:, 1] == i, 0]])
        u = pos[nb] - pos[i]
        margins.append(
            cage_margin(u / np.linalg.norm(u, axis=1)[:, None]) if len(nb) else -math.inf
        )
    return {
        **_contact_stats(pos, radius, boundary, pairs, ov, deg, kn, p0, rat),
        "shell_core_rule": SHELL_CORE_RULE,
        "min_cage_margin_internal": float(min(margins)),
        "porosity_hull": float(_porosity_in_hull(pos, radius, pos[boundary])),
        "porosity_definition": "1 - solid fraction inside the convex hull of the boundary "
        "centres (midpoint grid quadrature, 48^3 over the bounding box, error ~1e-3)",
    }


def _contact_stats(pos, radius, boundary, pairs, ov, deg, kn, p0, rattlers) -> dict:
    """The stats both generators report from the contact list: counts, coordination,
    overlaps and the stress they carry (docs/model.md §6 Love–Weber), near misses, the
    shell check and the rattlers."""
    n = len(radius)
    internal = ~boundary
    branch = pos[pairs[:, 1]] - pos[pairs[:, 0]]
    nrm = branch / np.linalg.norm(branch, axis=1)[:, None]
    f = kn * np.maximum(ov, 0.0)[:, None] * nrm  # force of A on B: pushes B along +n
    hull_vol = ConvexHull(pos[boundary]).volume
    sigma = np.einsum("ci,cj->ij", f, branch) / hull_vol
    p_ov = np.trace(sigma) / 3.0
    rmin_pair = np.minimum(radius[pairs[:, 0]], radius[pairs[:, 1]])
    # near misses: gaps so small that an engine's own distance arithmetic might call them
    # contacts (the packing reader counts gaps <= 1e-9 (ri+rj) as touching)
    _, ovn = contact_pairs(pos, radius, 1e-6)
    # internal spheres must be inside the shell: inside the hull of the boundary centres
    inside = Delaunay(pos[boundary]).find_simplex(pos[internal]) >= 0
    return {
        "n": int(n),
        "n_internal": int(internal.sum()),
        "n_boundary": int(boundary.sum()),
        "n_contacts": int(len(pairs)),
        "n_contacts_internal_internal": int(np.sum(internal[pairs[:, 0]] & internal[pairs[:, 1]])),
        "n_contacts_internal_boundary": int(np.sum(internal[pairs[:, 0]] ^ internal[pairs[:, 1]])),
        "coordination_internal": float(deg[internal].mean()),
        "coordination_internal_min": int(deg[internal].min()),
        "coordination_all": float(2.0 * len(pairs) / n),
        "hull_volume": float(hull_vol),
        "max_overlap_over_rmin": float(np.max(ov / rmin_pair)) if len(ov) else 0.0,
        "min_overlap_over_rmin": float(np.min(ov / rmin_pair)) if len(ov) else 0.0,
        "mean_overlap_over_rmean": float(np.mean(ov) / radius.mean()) if len(ov) else 0.0,
        "n_near_gaps": int(np.sum(ovn <= 0)),
        "overlap_stress_p": float(p_ov),
        "overlap_stress_fraction": float(abs(p_ov) / p0),
        "overlap_stress_max_abs_component_fraction": float(np.max(np.abs(sigma)) / p0),
        "kn": kn,
        "p0": p0,
        "internal_inside_boundary_hull": bool(inside.all()),
        "rattler_rule": RATTLER_RULE,
        "n_rattlers": int(len(rattlers)),
        "rattlers": [int(i) for i in rattlers],
    }


DEFAULT_SEED = 1
DEFAULT_FRICTION = 0.1


def generate(
    seed: int = DEFAULT_SEED,
    n: int = 141,
    n_internal: int = 33,
    d_min: float = 0.4,
    d_max: float = 0.8,
    generation_friction: float = DEFAULT_FRICTION,
    overlap_target: float = 1e-5,
) -> dict:
    """Generate the random141 packing (see the module docstring for the method).

    Parameters: ``seed`` of ``numpy.random.default_rng`` (diameters first, then RSA
    positions); ``n`` spheres, ``n_internal`` of them internal; diameters uniform in
    [d_min, d_max] (cm); ``generation_friction`` the Coulomb coefficient during compression
    (the density control: larger is looser); ``overlap_target`` the final mean contact
    overlap over the mean radius.

    Returns ``{"pos": (n,3), "radius": (n,), "boundary": (n,) bool, "stats": dict}``,
    centred so that the centroid of all centres is the origin. Same arguments, same
    bytes (pure numpy/scipy arithmetic, no threads, no clock).
    """
    if not (0 < n_internal < n):
        raise ValueError("need 0 < n_internal < n")
    if not (0 < d_min <= d_max):
        raise ValueError("need 0 < d_min <= d_max")
    if not (generation_friction >= 0 and overlap_target > 0):
        raise ValueError("need generation_friction >= 0 and overlap_target > 0")
    rng = np.random.default_rng(seed)
    radius = 0.5 * rng.uniform(d_min, d_max, size=n)
    vs = 4.0 / 3.0 * math.pi * np.sum(radius**3)
    half = 0.5 * (vs / _PHI_START) ** (1.0 / 3.0)
    pos = _rsa(rng, radius, half)

    dbar = 2.0 * radius.mean()
    dem = _Dem(pos, radius, half, generation_friction)
    # 1. jam: wall pressure ~ (kn/d)(mean overlap/d), as Love–Weber gives for Z·phi/pi ~ 1
    p_gen = _GEN_STRAIN / dbar
    converged = dem.run(p_gen, _GEN_STRAIN, _UNBALANCED_TOL)

    # 2. cage the rattlers: a would-be internal sphere that its contacts do not hold is
    # moved to the point of its cage with the most room and resized to fill it (touching
    # >= 4 neighbours, overlapping none, carrying no force). This is the one change to
    # the drawn sizes; it is local, leaves the jammed network as it is, and is reported.
    x = dem.positions()
    radius = dem.radii()
    drawn = radius.copy()
    r_cap, r_low = 0.5 * d_max, 0.5 * d_min
    for _ in range(4):  # the split can shift by a sphere as centres move: re-check
        near = shell_core_split(x, min(n_internal + _SPLIT_BUFFER, n - 1))
        rat = find_rattlers(x, radius, near, overlap_tol=_TOUCH_TOL, min_margin=_CAGE_MARGIN)
        fixed = False
        for i in rat:
            p, t = _fit_in_cage(x, radius, i)
            # a squeezed sphere (cage tighter than it by about the jamming overlap) may
            # shrink by that much; otherwise only growth, and within [d_min, d_max]
            if max(radius[i] - 2.0 * _GEN_STRAIN * dbar, r_low) <= t <= r_cap and t != radius[i]:
                x[i], radius[i] = p, t
                fixed = True
        if not fixed:
            break

    # 3. deflate by construction: same contacts, overlaps scaled to the target mean,
    # the weakest lifted to a floor so that every contact is unmistakably one
    pairs, ov = contact_pairs(x, radius, _TOUCH_TOL)
    target = overlap_target * radius.mean()
    tov = np.maximum(ov * (target / ov[ov > 0].mean()), _OVERLAP_FLOOR * target)
    x, n_held, resid = _deflate(x, radius, pairs, tov, target)

    pos = x - x.mean(axis=0)
    boundary = shell_core_split(pos, n_internal)
    stats = packing_stats(pos, radius, boundary)
    stats.update(
        {
            "seed": int(seed),
            "generation_friction": float(generation_friction),
            "overlap_target": float(overlap_target),
            "dem_steps": int(dem.steps),
            "dem_converged": bool(converged),
            "n_held_apart": int(n_held),
            "n_resized": int(np.sum(radius != drawn)),
            "resized": [
                {"id": int(j), "drawn_radius": float(drawn[j]), "radius": float(radius[j])}
                for j in np.flatnonzero(radius != drawn)
            ],
            "deflation_residual": resid,
            "cell_half_width_at_jamming": float(dem.h),
            "solid_fraction_cell_at_jamming": float(
                4.0 / 3.0 * math.pi * np.sum(radius**3) / (2.0 * dem.h) ** 3
            ),
        }
    )
    return {"pos": pos, "radius": radius, "boundary": boundary, "stats": stats}


# --- large packings with a one-layer boundary shell (``gemwb pack random``) ---------------
#
# random141 keeps its own path above (byte-identical output). For thousands of spheres the
# same recipe is used -- RSA, jamming with the small DEM, rattler caging, deflation -- with
# the per-sphere Python work replaced by array operations (batched RSA against a k-d tree,
# neighbour lists in CSR form), and a different shell: the spheres the jamming walls hold
# form the boundary, so the shell is one layer thick whatever N is.

_BATCH = 2048  # RSA candidates tried at once: one k-d tree query per batch, not per sphere
_WALL_LAYER = 1.0  # boundary iff the gap to the jammed packing's box < this x d_min
_CAGE_ROUNDS = 6  # rounds of rattler caging; what is still loose after them is pinned


def _rsa_batched(rng, radius, half):
    """Random sequential addition, biggest first, a batch of candidates per tree query.

    Each pass draws one candidate centre for each of the next ``_BATCH`` unplaced spheres
    (in the biggest-first order), rejects those that overlap an already placed sphere
    (one k-d tree query) and, among the rest, every one that overlaps an earlier
    candidate of the same pass; the survivors are placed. Deterministic for a seed.
    """
    n = len(radius)
    order = np.lexsort((np.arange(n), -radius))
    pos = np.zeros((n, 3))
    placed = np.zeros(n, bool)
    todo = order.copy()
    r_max = float(radius.max())
    for _ in range(100000):
        if len(todo) == 0:
            return pos
        batch = todo[:_BATCH]
        rb = radius[batch]
        cand = rng.uniform(-half, half, size=(len(batch), 3))
        cand = np.clip(cand, -half + rb[:, None], half - rb[:, None])
        ok = np.ones(len(batch), bool)
        idx = np.flatnonzero(placed)
        if len(idx):
            tree = cKDTree(pos[idx])
            hits = tree.query_ball_point(cand, rb + r_max)
            lens = np.fromiter((len(h) for h in hits), int, len(batch))
            if lens.sum():
                rows = np.repeat(np.arange(len(batch)), lens)
                cols = idx[np.concatenate([np.asarray(h, int) for h in hits if len(h)])]
                dist = np.linalg.norm(cand[rows] - pos[cols], axis=1)
                bad = dist < rb[rows] + radius[cols]
                ok[np.unique(rows[bad])] = False
        pairs = cKDTree(cand).query_pairs(2 * r_max, output_type="ndarray")
        if len(pairs):
            a, b = pairs.min(axis=1), pairs.max(axis=1)  # b comes later in the order
            dist = np.linalg.norm(cand[a] - cand[b], axis=1)
            clash = dist < rb[a] + rb[b]
            ok[np.unique(b[clash])] = False  # keep the earlier one (may reject a bit more)
        pos[batch[ok]] = cand[ok]
        placed[batch[ok]] = True
        todo = np.concatenate([batch[~ok], todo[_BATCH:]])
    raise RuntimeError("random sequential addition failed; lower _PHI_START")  # pragma: no cover


def box_gap(pos, radius):
    """Gap between each sphere and the nearest face of the packing's bounding box (the box
    of the sphere surfaces; after jamming it is the walls, less their overlaps)."""
    lo = (pos - radius[:, None]).min(axis=0)
    hi = (pos + radius[:, None]).max(axis=0)
    return np.minimum(pos - radius[:, None] - lo, hi - pos - radius[:, None]).min(axis=1)


def shell_by_box(pos, radius, layer: float) -> np.ndarray:
    """``boundary`` mask: spheres whose gap to the packing's bounding box is below
    ``layer`` (a length). With layer = the smallest diameter no sphere fits between a
    boundary sphere and the box: the shell is the one layer of spheres the walls held."""
    return box_gap(pos, radius) < layer


LARGE_SHELL_RULE = (
    "boundary = the spheres whose gap to the bounding box of the jammed packing (the box "
    "of the sphere surfaces, i.e. the jamming walls less their overlaps) is below the "
    "smallest diameter d_min (no sphere fits between them and the box: one layer); the "
    "rest internal. Decided before deflation, which moves spheres by at most "
    "stats['deflation_max_move']; spheres it brings within d_min of the box join the shell, "
    "and so do the internal rattlers caging could not repair (stats['pinned'])"
)


def generate_large(
    n: int,
    seed: int = DEFAULT_SEED,
    d_min: float = 0.4,
    d_max: float = 0.8,
    generation_friction: float = DEFAULT_FRICTION,
    overlap_target: float = 1e-5,
    progress=None,
) -> dict:
    """A random packing of ``n`` drawn spheres with a one-layer boundary shell.

    Same recipe as :func:`generate` (RSA at solid fraction ``_PHI_START``, jamming with
    the small DEM to a mean overlap of ``_GEN_STRAIN`` d, rattler caging, deflation to a
    mean overlap of ``overlap_target`` r), with three differences: the RSA is batched;
    the shell is :data:`LARGE_SHELL_RULE` (the spheres against the jamming walls), so
    most spheres are internal once n is in the thousands; and an internal rattler that
    no cage fit within [d_min, d_max] repairs is removed (it carries no force, so the
    network does not notice) -- the packing then has fewer than ``n`` spheres, listed
    in ``stats["removed"]`` by drawn index. ``progress``: callable taking a message.
    Same arguments, same bytes.
    """
    import time

    say = progress or (lambda msg: None)
    if n < 20:
        raise ValueError("need n >= 20 for a shell and a core")
    if not (0 < d_min <= d_max):
        raise ValueError("need 0 < d_min <= d_max")
    t0 = time.perf_counter()
    times = {}
    rng = np.random.default_rng(seed)
    radius = 0.5 * rng.uniform(d_min, d_max, size=n)
    vs = 4.0 / 3.0 * math.pi * np.sum(radius**3)
    half = 0.5 * (vs / _PHI_START) ** (1.0 / 3.0)
    pos = _rsa_batched(rng, radius, half)
    times["rsa_s"] = time.perf_counter() - t0
    say(f"RSA: {n} spheres in {times['rsa_s']:.1f} s")

    dbar = 2.0 * radius.mean()
    dem = _Dem(pos, radius, half, generation_friction)
    p_gen = _GEN_STRAIN / dbar
    converged = dem.run(p_gen, _GEN_STRAIN, _UNBALANCED_TOL, progress=progress)
    times["dem_s"] = time.perf_counter() - t0 - times["rsa_s"]
    say(f"jamming DEM: {dem.steps} steps in {times['dem_s']:.1f} s (converged {converged})")

    x = dem.positions()
    radius = dem.radii()
    drawn = radius.copy()
    boundary = shell_by_box(x, radius, _WALL_LAYER * d_min)
    keep = np.ones(n, bool)
    r_cap, r_low = 0.5 * d_max, 0.5 * d_min
    t1 = time.perf_counter()
    # caging moves a sphere (its old contacts may have caged others) and removal takes
    # contacts away, so re-check a few rounds; what is still loose then is pinned: made a
    # boundary sphere (prescribed, so no equilibrium is asked of it; it still cages its
    # neighbours). Removing those instead cascades -- each removal looses its neighbours'
    # cages: at 1e4 spheres that emptied the packing's whole interior.
    pinned = np.zeros(n, bool)
    for rnd in range(_CAGE_ROUNDS + 1):
        sub = np.flatnonzero(keep)
        rat = sub[
            find_rattlers(
                x[sub], radius[sub], boundary[sub], overlap_tol=_TOUCH_TOL, min_margin=_CAGE_MARGIN
            )
        ]
        say(f"  rattler round {rnd + 1}: {len(rat)} internal rattlers")
        if len(rat) == 0:
            break
        if rnd == _CAGE_ROUNDS:
            boundary[rat] = pinned[rat] = True
            break
        x_sub, r_sub = x[sub], radius[sub]  # kept in step with x and radius below
        for i in rat:  # a few per cent of the spheres; each fit is local (k nearest)
            row = int(np.searchsorted(sub, i))
            p, t = _fit_in_cage(x_sub, r_sub, row)
            lo = max(radius[i] - 2.0 * _GEN_STRAIN * dbar, r_low)
            if lo <= t <= r_cap and t != radius[i]:
                x[i], radius[i] = p, t
                x_sub[row], r_sub[row] = p, t
            else:
                keep[i] = False  # not repairable within the size range: take it out
    times["rattlers_s"] = time.perf_counter() - t1
    say(
        f"rattlers: {int(np.sum(radius != drawn))} caged, {int(np.sum(~keep))} removed, "
        f"{int(pinned.sum())} pinned"
    )

    x, radius, drawn_kept, boundary = x[keep], radius[keep], drawn[keep], boundary[keep]
    pinned = pinned[keep]
    t2 = time.perf_counter()
    pairs, ov = contact_pairs(x, radius, _TOUCH_TOL)
    target = overlap_target * radius.mean()
    tov = np.maximum(ov * (target / ov[ov > 0].mean()), _OVERLAP_FLOOR * target)
    x_before = x.copy()
    x, n_held, resid = _deflate(x, radius, pairs, tov, target)
    if not resid <= 0.1 * target:
        raise EngineError(
            f"pack random --n {n}: the deflation did not converge (contact distances off by "
            f"up to {resid:.3g} cm after {time.perf_counter() - t2:.0f} s, {n_held} pairs held "
            f"apart; tolerance {0.1 * target:.3g} cm): contacts and held-apart pairs could not "
            "be met together (docs/decisions.md §11)"
        )
    # the shell stays the one decided on the jammed state: deflation moves spheres by
    # ~1e-2 d at 1e4 and 0.1 d at 1e5 (stats["deflation_max_move"]), and re-deciding it
    # on the final geometry turned uncaged wall spheres internal (a cascade of removals).
    move = float(np.max(np.abs(x - x_before)))
    # spheres that deflation brought within d_min of the box join the shell (prescribed:
    # no rattler question), so in the file every internal sphere is >= d_min from it
    boundary = boundary | shell_by_box(x, radius, _WALL_LAYER * d_min)
    # deflation keeps every contact, but a sphere caged with no margin to spare may end
    # with its normals in a hemisphere: pin such spheres too (pinning frees nobody)
    rat = find_rattlers(x, radius, boundary, 0.0)
    boundary[rat] = pinned[rat] = True
    removed = np.flatnonzero(~keep)
    times["deflate_s"] = time.perf_counter() - t2
    say(f"deflation: {len(pairs)} contacts in {times['deflate_s']:.1f} s")

    pos = x - x.mean(axis=0)
    t3 = time.perf_counter()
    stats = packing_stats_fast(pos, radius, boundary)
    times["stats_s"] = time.perf_counter() - t3
    times["total_s"] = time.perf_counter() - t0
    resized = np.flatnonzero(radius != drawn_kept)
    stats.update(
        {
            "seed": int(seed),
            "n_drawn": int(n),
            "shell_core_rule": LARGE_SHELL_RULE,
            "generation_friction": float(generation_friction),
            "overlap_target": float(overlap_target),
            "dem_steps": int(dem.steps),
            "dem_converged": bool(converged),
            "jamming_wall_pressure": float(p_gen),
            "n_held_apart": int(n_held),
            "n_resized": int(len(resized)),
            "n_removed": int(len(removed)),
            "n_pinned": int(pinned.sum()),
            "pinned": [int(i) for i in np.flatnonzero(pinned)],
            "removed": [int(i) for i in removed],
            "deflation_residual": resid,
            "deflation_max_move": move,
            "cell_half_width_at_jamming": float(dem.h),
            "timing_s": {k: round(v, 3) for k, v in times.items()},
        }
    )
    return {"pos": pos, "radius": radius, "boundary": boundary, "stats": stats}


def packing_stats_fast(pos, radius, boundary, kn: float = 1000.0, p0: float = 2.0) -> dict:
    """:func:`packing_stats` for large packings (CSR neighbour lists, coarser porosity grid
    only where the hull is big). Same keys."""
    pos = np.asarray(pos, float)
    radius = np.asarray(radius, float)
    boundary = np.asarray(boundary, bool)
    n = len(radius)
    pairs, ov = contact_pairs(pos, radius, 0.0)
    start, nbr = neighbour_lists(pairs, n)
    deg = np.diff(start)
    internal = ~boundary
    ids = np.flatnonzero(internal & (deg >= 4))
    margins = cage_margins(pos, start, nbr, ids)
    min_margin = float(margins.min()) if (deg[internal] >= 4).all() else -math.inf
    rat = find_rattlers(pos, radius, boundary, 0.0)
    n_grid = int(min(160, max(48, round(48 * (n / 141) ** (1 / 3) / 2))))
    return {
        **_contact_stats(pos, radius, boundary, pairs, ov, deg, kn, p0, rat),
        "min_cage_margin_internal": min_margin,
        "porosity_hull": float(_porosity_in_hull(pos, radius, pos[boundary], n_grid)),
        "porosity_definition": (
            f"1 - solid fraction inside the convex hull of the boundary centres "
            f"(midpoint grid quadrature, {n_grid}^3 over the bounding box)"
        ),
    }
