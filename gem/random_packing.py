"""Deterministic random packing for scene ``random141`` (SPEC §3.2).

The paper's coordinates are not published, so we grow our own packing:

1. Diameters uniform in [d_min, d_max], drawn first from ``numpy.random.default_rng(seed)``.
2. Random sequential addition (RSA) of the spheres, without overlap, into a large cube
   (solid fraction ``_PHI_START``): a structureless gas, so no lattice can survive.
3. Quasi-static compression of the cube (frictionless rigid walls) with a small soft-sphere
   DEM: linear normal springs, Coulomb-capped incremental tangential springs with
   coefficient ``generation_friction``, Cundall local damping, and a servo that shrinks the
   cell (walls and an affine remap of the centres, so the compaction is homogeneous rather
   than wall-driven) until the walls carry the pressure that makes the mean contact
   overlap ``_GEN_STRAIN`` of the mean diameter. Friction is the density control: it lets
   the assembly lock up before it reaches random close packing, as real sand does
   (μ = 0 gives the densest, frictionless-jammed packing; μ ≳ 0.5 the loosest).
4. Deflation: the same servo, run backwards, lowers the pressure until the mean overlap is
   ``overlap_target`` × mean radius. The contact network is kept (the centres move by
   ~1e-3 r), so the final packing has exactly the contacts of the jammed state, each with
   a tiny positive overlap: it is a touching, nearly stress-free state.
5. The 33 spheres nearest the centroid of all centres (Euclidean, ties by id) are
   ``internal``; the rest ``boundary``.

Generation runs in its own units (kn = 1, unit masses: masses do not affect a static
equilibrium, equal masses just allow the largest stable time step). The output is
geometry only; contact forces are recomputed by each engine from the overlaps.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError, cKDTree

# --- generation constants (why these values: see comments) ----------------------------
_PHI_START = 0.25        # RSA solid fraction: far below RSA jamming (~0.38), placement is quick
_GEN_STRAIN = 1e-3       # mean overlap / mean diameter at the jammed state: stiff enough that
                         # the network is that of rigid grains, soft enough for a fast DEM
_KT_OVER_KN = 0.7        # as in the paper's random test (kt/kn = 700/1000)
_DT = 0.15               # time step in units of sqrt(m/kn); critical is ~0.3 at Z ~ 12
_INTEGRATOR = "cundall"
_DT_MAX = 0.25
_DAMPING = 0.7           # Cundall local damping: the usual quasi-static choice
_MAX_STRAIN_STEP = 1e-4  # largest cell strain per step: collisions then penetrate < _GEN_STRAIN
_SERVO_GAIN = 0.02       # fraction of the overlap scale the servo corrects per step
_DEADBAND = 0.3         # |ln(p/p_target)| within which the servo rests
_UNBALANCED_TOL = 1e-4   # mean |net force| / mean contact force for "static"
_SKIN = 0.05             # Verlet skin, in units of the mean radius
_MAX_STEPS = 60000       # hard cap per phase (never a hang)
_OVERLAP_FLOOR = 0.1     # least contact overlap, as a fraction of the mean target overlap
_REPAIR_ROUNDS = 8       # rattler repair passes (each: grow the loose ones, re-equilibrate)
_REPAIR_MIN_GROWTH = 0.02  # least relative growth per pass, so a pass always makes progress

SHELL_CORE_RULE = ("internal = the n_internal spheres whose centres are nearest (Euclidean) "
                   "to the centroid of all centres, ties broken by smaller id; the rest boundary")


# --- contacts and rattlers --------------------------------------------------------------

def contact_pairs(pos, radius, tol: float = 0.0):
    """Contacts of a packing: pairs (i<j) with overlap ri+rj-|xj-xi| > -tol*(ri+rj).

    ``tol = 0`` counts strictly positive overlaps only (SPEC §2: overlap > 0 is a contact);
    a positive ``tol`` also counts near-contacts with a gap up to tol*(ri+rj).
    Returns ``(pairs (m,2) int, overlaps (m,))``, pairs sorted lexicographically so the
    result does not depend on the k-d tree's traversal order.
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    radius = np.asarray(radius, float).ravel()
    if len(radius) < 2:
        return np.zeros((0, 2), dtype=np.intp), np.zeros(0)
    cut = 2.0 * radius.max() * (1.0 + max(tol, 0.0))
    pairs = cKDTree(pos).query_pairs(cut, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.intp), np.zeros(0)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    rsum = radius[pairs[:, 0]] + radius[pairs[:, 1]]
    overlap = rsum - np.linalg.norm(pos[pairs[:, 1]] - pos[pairs[:, 0]], axis=1)
    keep = overlap > -tol * rsum
    return pairs[keep], overlap[keep]


def cage_margin(normals) -> float:
    """How well a set of unit contact normals encloses a sphere.

    The distance from the origin to the boundary of the convex hull of the normals,
    positive when the origin is strictly inside (the normals are in no closed
    hemisphere, so some strictly positive normal forces balance each other and no
    translation can move the sphere away from all its neighbours), <= 0 otherwise.
    Fewer than 4 normals, or coplanar ones, cannot enclose the origin: returns -inf.
    """
    normals = np.asarray(normals, float).reshape(-1, 3)
    if len(normals) < 4:
        return -math.inf
    try:
        hull = ConvexHull(normals)
    except QhullError:  # coplanar / degenerate: the hull has no interior
        return -math.inf
    # Qhull facet equations a·x + b <= 0 inside, |a| = 1, so -b is the origin's distance.
    return float(np.min(-hull.equations[:, 3]))


def find_rattlers(pos, radius, boundary, overlap_tol: float = 0.0, min_margin: float = 0.0) -> np.ndarray:
    """Ids of internal spheres that their contacts cannot hold (rattlers), ascending.

    Definition: an internal sphere is a rattler when it has fewer than 4 contacts, or
    when all its contact normals lie in one closed hemisphere, i.e. ``cage_margin`` of its
    unit normals (sphere centre -> neighbour centre) is <= ``min_margin``. Four is the
    least number of point contacts that can enclose a sphere; normals in one hemisphere
    leave a direction in which it can move off every neighbour. Contacts as in
    ``contact_pairs(pos, radius, overlap_tol)``; boundary spheres are never rattlers
    (their motion is prescribed).
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    boundary = np.asarray(boundary, bool).ravel()
    pairs, _ = contact_pairs(pos, radius, overlap_tol)
    out = []
    for i in np.flatnonzero(~boundary):
        nbr = np.concatenate([pairs[pairs[:, 0] == i, 1], pairs[pairs[:, 1] == i, 0]])
        if len(nbr) < 4:
            out.append(i)
            continue
        nrm = pos[nbr] - pos[i]
        nrm /= np.linalg.norm(nrm, axis=1)[:, None]
        if cage_margin(nrm) <= min_margin:
            out.append(i)
    return np.array(out, dtype=np.intp)


def shell_core_split(pos, n_internal: int) -> np.ndarray:
    """``boundary`` mask: all but the n_internal centres nearest the centroid (ties by id)."""
    pos = np.asarray(pos, float)
    dist = np.linalg.norm(pos - pos.mean(axis=0), axis=1)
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
    masses, equal ones allow the largest stable step). Arrays are stored as (3, n) /
    (3, m) so that every vector operation works on contiguous rows: with ~500 pairs the
    cost is the number of numpy calls, not the arithmetic.
    """

    def __init__(self, pos, radius, half, mu):
        self.x = np.ascontiguousarray(pos.T)
        self.n = len(radius)
        self.h = half
        self.mu = mu
        self.kt = _KT_OVER_KN
        self.v = np.zeros_like(self.x)
        self.w = np.zeros_like(self.x)
        self.keys = np.zeros(0, np.int64)
        self.ft = np.zeros((3, 0))
        self.steps = 0
        self.dt, self.fire_a, self.fire_pos = _DT, 0.1, 0
        self.set_radius(radius)

    def set_radius(self, radius):
        self.r = np.array(radius, float)
        self.inv_inertia = 1.0 / (0.4 * self.r ** 2)  # solid sphere, unit mass
        self.skin = _SKIN * self.r.mean()
        self._rebuild()

    def _rebuild(self):
        """Verlet list of pairs closer than ri+rj+skin; carries the tangential springs over."""
        x = self.x.T
        pairs = cKDTree(x).query_pairs(2 * self.r.max() + self.skin, output_type="ndarray")
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        gap = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1) - self.r[pairs[:, 0]] - self.r[pairs[:, 1]]
        pairs = pairs[gap < self.skin]
        keys = pairs[:, 0].astype(np.int64) * self.n + pairs[:, 1]
        ft = np.zeros((3, len(pairs)))
        if len(self.keys) and len(keys):
            k = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
            hit = self.keys[k] == keys
            ft[:, hit] = self.ft[:, k[hit]]
        self.I, self.J, self.keys, self.ft = pairs[:, 0], pairs[:, 1], keys, ft
        # F_i = +f_c on the first sphere of pair c, -f_c on the second, for the three
        # components at once: one bincount over the flattened (3, n) result
        both = np.concatenate([self.I, self.J])
        self.scatter = np.concatenate([a * self.n + both for a in range(3)])
        self.rI, self.rJ = self.r[self.I], self.r[self.J]
        self.rsum = self.rI + self.rJ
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

    def forces(self, update=True):
        """Net forces and torques (3, n); updates the tangential springs unless update=False."""
        x, I, J = self.x, self.I, self.J
        dx = x.take(J, axis=1) - x.take(I, axis=1)
        dist = np.sqrt((dx * dx).sum(axis=0))
        ov = self.rsum - dist
        c = ov > 0
        nrm = dx / dist  # unit normal from I to J
        fn = np.where(c, ov, 0.0)  # kn = 1
        # relative velocity of J's contact point with respect to I's:
        #   vj - vi - (ri wi + rj wj) × n
        wr = self.w.take(I, axis=1) * self.rI + self.w.take(J, axis=1) * self.rJ
        vrel = self.v.take(J, axis=1) - self.v.take(I, axis=1) - _cross(wr, nrm)
        # ft is the tangential force on I (I is dragged along by J's relative motion);
        # projecting the old one onto the new tangent plane follows the rotating contact
        # (the |ft| lost per step is second order in the rotation: irrelevant here)
        ft = self.ft + (self.kt * self.dt) * vrel
        ft -= (ft * nrm).sum(axis=0) * nrm
        cap = self.mu * fn
        mag = np.sqrt((ft * ft).sum(axis=0))
        ft *= np.where(mag > cap, cap / np.where(mag > 0, mag, 1.0), 1.0)  # Coulomb (0 if open)
        if update:
            self.ft = ft
        f = ft - fn * nrm  # force on I
        F = np.bincount(self.scatter, np.concatenate([f, -f], axis=1).ravel(), 3 * self.n).reshape(3, -1)
        t = _cross(nrm, ft)  # torque (ri n) × ft on I and (-rj n) × (-ft) on J
        T = np.bincount(self.scatter, np.concatenate([t * self.rI, t * self.rJ], axis=1).ravel(), 3 * self.n).reshape(3, -1)
        # frictionless walls at ±h on every axis
        r = self.r
        lo = np.maximum(r - (x + self.h), 0.0)
        hi = np.maximum(r - (self.h - x), 0.0)
        F += lo - hi
        wall_force = lo.sum() + hi.sum()
        p_wall = wall_force / (24.0 * self.h * self.h)  # 6 walls of area (2h)^2
        return F, T, fn, c, p_wall, wall_force

    def _fire_step(self, F, T):
        """FIRE (Bitzek et al. 2006): steer the velocity along the force, stop on uphill."""
        dt = self.dt
        self.v += F * dt
        self.w += T * (self.inv_inertia * dt)
        power = float((F * self.v).sum() + (T * self.w).sum())
        if power > 0:
            vn = math.sqrt(float((self.v * self.v).sum() + (self.w * self.w).sum()))
            fnorm = math.sqrt(float((F * F).sum() + (T * T).sum()))
            if fnorm > 0:
                a = self.fire_a
                self.v = (1 - a) * self.v + (a * vn / fnorm) * F
                self.w = (1 - a) * self.w + (a * vn / fnorm) * T
            self.fire_pos += 1
            if self.fire_pos > 5:
                self.dt = min(dt * 1.1, _DT_MAX)
                self.fire_a *= 0.99
        else:
            self.v[:] = 0.0
            self.w[:] = 0.0
            self.dt = dt * 0.5
            self.fire_a = 0.1
            self.fire_pos = 0
        self.x += self.v * self.dt

    def run(self, p_target, strain_scale, tol, max_steps=_MAX_STEPS, min_steps=200):
        """Servo the cell to wall pressure ``p_target`` and relax until static.

        Per step the cell strain is gain * overlap scale * ln(p_target/p), capped: the
        log makes compression and deflation symmetric, and the overlap scale
        (strain_scale * max(1, p/p_target), proportional to the current mean overlap)
        makes each correction a fixed fraction of the overlaps, whatever their size. A
        dead band stops the servo near the target so the assembly can settle.
        Static: mean |net force| < tol * mean contact force. Returns True if reached.
        """
        for k in range(max_steps):
            if self._list_stale():
                self._rebuild()
            F, T, fn, c, p, wall_force = self.forces()
            if k % 50 == 0 and k >= min_steps:
                nc = int(c.sum())
                mean_f = (fn.sum() + wall_force) / max(nc, 1)
                unbal = np.sqrt((F * F).sum(axis=0)).mean() / mean_f if mean_f > 0 else math.inf
                if abs(math.log(max(p, 1e-300) / p_target)) < 2 * _DEADBAND and unbal < tol:
                    return True
            if _INTEGRATOR == "fire":
                self._fire_step(F, T)
            else:
                # Cundall local damping: oppose each velocity component with a share of |F|
                F -= _DAMPING * np.abs(F) * np.sign(self.v)
                T -= _DAMPING * np.abs(T) * np.sign(self.w)
                self.v += F * _DT
                self.w += T * (self.inv_inertia * _DT)
                self.x += self.v * _DT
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
            self.steps += 1
        return False


def _cross(a, b):
    """Row-wise cross product of (3, m) arrays (np.cross's fixed cost matters here)."""
    out = np.empty_like(a)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


def _deflate(pos, radius, pairs, overlap, target, gap, max_iter=20):
    """Move the centres so that contact c has overlap target[c], keeping its network.

    Gauss–Newton on the contact distances |xj - xi| = ri + rj - target: each step is
    the minimum-norm displacement (LSQR from zero) that corrects the distances to first
    order, so no rigid motion and no needless change creeps in. The contact network is
    that of the jammed state; only the overlaps shrink -- uniformly scaled forces of an
    equilibrated network stay balanced to first order. Pairs that were not in contact
    must stay apart: any that would come within ``gap`` of touching is held at that gap
    by an extra distance constraint, and the solve repeated.
    Returns (positions, number of held-apart pairs, final max distance residual).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.linalg import lsqr

    n = len(radius)
    x = pos.copy()
    cons = pairs.copy()
    dist_target = radius[pairs[:, 0]] + radius[pairs[:, 1]] - target
    held = 0
    for _outer in range(5):
        m = len(cons)
        rows = np.repeat(np.arange(m), 6)
        for _ in range(max_iter):
            d = x[cons[:, 1]] - x[cons[:, 0]]
            dist = np.linalg.norm(d, axis=1)
            g = dist - dist_target
            if np.max(np.abs(g)) < 1e-6 * gap:
                break
            nrm = d / dist[:, None]
            cols = np.concatenate([3 * cons[:, [0]] + np.arange(3), 3 * cons[:, [1]] + np.arange(3)], axis=1)
            vals = np.concatenate([-nrm, nrm], axis=1)
            jac = csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(m, 3 * n))
            dx = lsqr(jac, -g, atol=1e-14, btol=1e-14, iter_lim=20 * m)[0]
            x += dx.reshape(n, 3)
        # non-contacts that came (nearly) into contact: hold them apart and redo
        keys_all = cons[:, 0].astype(np.int64) * n + cons[:, 1]
        near, _ = contact_pairs(x, radius, gap / (2 * radius.min()))
        new = near[~np.isin(near[:, 0].astype(np.int64) * n + near[:, 1], keys_all)]
        if len(new) == 0:
            break
        held += len(new)
        cons = np.concatenate([cons, new])
        dist_target = np.concatenate([dist_target, radius[new[:, 0]] + radius[new[:, 1]] + gap])
    d = x[cons[:, 1]] - x[cons[:, 0]]
    resid = float(np.max(np.abs(np.linalg.norm(d, axis=1) - dist_target)))
    return x, held, resid


def _porosity_in_hull(pos, radius, hull_pts, n_grid=64):
    """Porosity of the convex hull of ``hull_pts`` by midpoint quadrature on a regular grid.

    Deterministic (no Monte Carlo); the error is ~ surface/volume * spacing^2, well below
    1e-3 at n_grid = 64 for this cell. A point is solid if it is inside any sphere; since
    spheres barely overlap, checking the 8 nearest centres is enough.
    """
    lo, hi = hull_pts.min(axis=0), hull_pts.max(axis=0)
    step = (hi - lo) / n_grid
    axes = [lo[a] + step[a] * (np.arange(n_grid) + 0.5) for a in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    g = g[Delaunay(hull_pts).find_simplex(g) >= 0]
    d, idx = cKDTree(pos).query(g, k=8)
    solid = np.any(d < radius[idx], axis=1)
    return 1.0 - solid.mean()


def packing_stats(pos, radius, boundary, kn: float = 1000.0, p0: float = 2.0, tol: float = 0.0) -> dict:
    """Contact and density statistics of a packing (the ``stats`` of ``generate``).

    - coordination: contacts per sphere, counting all contacts (boundary ones included);
    - porosity_hull: 1 - solid fraction inside the convex hull of the boundary centres;
    - overlap_stress_fraction: |mean stress| / p0 of the Love–Weber stress the overlaps
      alone carry with linear springs kn, V = hull volume of the boundary centres (SPEC §2).
    """
    pos = np.asarray(pos, float)
    radius = np.asarray(radius, float)
    boundary = np.asarray(boundary, bool)
    n = len(radius)
    pairs, ov = contact_pairs(pos, radius, tol)
    deg = np.bincount(pairs.ravel(), minlength=n)
    l = pos[pairs[:, 1]] - pos[pairs[:, 0]]
    dist = np.linalg.norm(l, axis=1)
    nrm = l / dist[:, None]
    f = kn * np.maximum(ov, 0.0)[:, None] * nrm  # force of A on B: pushes B along +n
    hull_vol = ConvexHull(pos[boundary]).volume
    sigma = f.T @ l / hull_vol
    p_ov = np.trace(sigma) / 3.0
    rmin_pair = np.minimum(radius[pairs[:, 0]], radius[pairs[:, 1]])
    internal = ~boundary
    rat = find_rattlers(pos, radius, boundary, tol)
    margins = []
    for i in np.flatnonzero(internal):
        nb = np.concatenate([pairs[pairs[:, 0] == i, 1], pairs[pairs[:, 1] == i, 0]])
        u = pos[nb] - pos[i]
        margins.append(cage_margin(u / np.linalg.norm(u, axis=1)[:, None]) if len(nb) else -math.inf)
    # near misses: gaps so small that an engine's own distance arithmetic might call them
    # contacts (the packing reader counts gaps <= 1e-9 (ri+rj) as touching)
    near, ovn = contact_pairs(pos, radius, 1e-6)
    n_near_gaps = int(np.sum(ovn <= 0))
    # internal spheres must be inside the shell: inside the hull of the boundary centres
    inside = Delaunay(pos[boundary]).find_simplex(pos[internal]) >= 0
    return {
        "n": int(n),
        "n_internal": int(internal.sum()),
        "n_boundary": int(boundary.sum()),
        "shell_core_rule": SHELL_CORE_RULE,
        "n_contacts": int(len(pairs)),
        "n_contacts_internal_internal": int(np.sum(internal[pairs[:, 0]] & internal[pairs[:, 1]])),
        "n_contacts_internal_boundary": int(np.sum(internal[pairs[:, 0]] ^ internal[pairs[:, 1]])),
        "coordination_internal": float(deg[internal].mean()),
        "coordination_internal_min": int(deg[internal].min()),
        "coordination_all": float(2.0 * len(pairs) / n),
        "min_cage_margin_internal": float(min(margins)),
        "porosity_hull": float(_porosity_in_hull(pos, radius, pos[boundary])),
        "porosity_definition": "1 - solid fraction inside the convex hull of the boundary centres (grid quadrature, 64^3)",
        "hull_volume": float(hull_vol),
        "max_overlap_over_rmin": float(np.max(ov / rmin_pair)) if len(ov) else 0.0,
        "min_overlap_over_rmin": float(np.min(ov / rmin_pair)) if len(ov) else 0.0,
        "mean_overlap_over_rmean": float(np.mean(ov) / radius.mean()) if len(ov) else 0.0,
        "n_near_gaps": n_near_gaps,
        "overlap_stress_p": float(p_ov),
        "overlap_stress_fraction": float(abs(p_ov) / p0),
        "overlap_stress_max_abs_component_fraction": float(np.max(np.abs(sigma)) / p0),
        "kn": kn,
        "p0": p0,
        "internal_inside_boundary_hull": bool(inside.all()),
        "n_rattlers": int(len(rat)),
        "rattlers": [int(i) for i in rat],
    }


def _internal_rattlers(x, radius, n_internal):
    """Rattlers among the would-be internal spheres of the current configuration."""
    return find_rattlers(x, radius, shell_core_split(x, n_internal))


def generate(seed: int = 1, n: int = 141, n_internal: int = 33, d_min: float = 0.4, d_max: float = 0.8,
             generation_friction: float = 0.1, overlap_target: float = 1e-5) -> dict:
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
    drawn = 0.5 * rng.uniform(d_min, d_max, size=n)
    radius = drawn.copy()
    vs = 4.0 / 3.0 * math.pi * np.sum(radius ** 3)
    half = 0.5 * (vs / _PHI_START) ** (1.0 / 3.0)
    pos = _rsa(rng, radius, half)

    dbar = 2.0 * radius.mean()
    dem = _Dem(pos, radius, half, generation_friction)
    # 1. jam: wall pressure ~ (kn/d)(mean overlap/d), as Love–Weber gives for Z·phi/pi ~ 1
    p_gen = _GEN_STRAIN / dbar
    converged = dem.run(p_gen, _GEN_STRAIN, _UNBALANCED_TOL)

    # 2. rattler repair: an internal sphere left loose in its cage is grown until its cage
    # holds it -- to the radius that reaches its 4th nearest neighbour's surface, capped
    # at d_max/2 -- and the assembly re-equilibrated. Only the few loose (small) spheres
    # change size; every change is reported in the stats.
    r_cap = 0.5 * d_max
    for _ in range(_REPAIR_ROUNDS):
        rat = _internal_rattlers(dem.x.T, dem.r, n_internal)
        rat = rat[dem.r[rat] < r_cap]
        if len(rat) == 0:
            break
        r_new = dem.r.copy()
        for i in rat:
            gaps = np.linalg.norm(dem.x.T - dem.x[:, i], axis=1) - dem.r
            gaps[i] = np.inf
            r4 = np.partition(gaps, 3)[3]
            r_new[i] = min(r_cap, max(r4 * (1.0 + _GEN_STRAIN), dem.r[i] * (1.0 + _REPAIR_MIN_GROWTH)))
        dem.set_radius(r_new)
        converged &= dem.run(p_gen, _GEN_STRAIN, _UNBALANCED_TOL)

    # 3. deflate by construction: same contacts, overlaps scaled to the target mean,
    # the weakest lifted to a floor so that every contact is unmistakably one
    radius = dem.r.copy()
    x = dem.x.T.copy()
    pairs, ov = contact_pairs(x, radius)
    target = overlap_target * radius.mean()
    tov = np.maximum(ov * (target / ov.mean()), _OVERLAP_FLOOR * target)
    x, n_held, resid = _deflate(x, radius, pairs, ov, tov, target)

    pos = x - x.mean(axis=0)
    boundary = shell_core_split(pos, n_internal)
    stats = packing_stats(pos, radius, boundary)
    grown = np.flatnonzero(radius != drawn)
    stats.update({
        "seed": int(seed),
        "generation_friction": float(generation_friction),
        "overlap_target": float(overlap_target),
        "dem_steps": int(dem.steps),
        "dem_converged": bool(converged),
        "n_held_apart": int(n_held),
        "deflation_residual": resid,
        "cell_half_width": float(dem.h),
        "solid_fraction_cell": float(4.0 / 3.0 * math.pi * np.sum(radius ** 3) / (2.0 * dem.h) ** 3),
        "n_grown": int(len(grown)),
        "grown": [{"id": int(i), "drawn_radius": float(drawn[i]), "radius": float(radius[i])} for i in grown],
    })
    return {"pos": pos, "radius": radius, "boundary": boundary, "stats": stats}
