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
import scipy.sparse as sp
from scipy.spatial import ConvexHull, Delaunay, QhullError, cKDTree

# --- generation constants (why these values: see comments) ----------------------------
_PHI_START = 0.25        # RSA solid fraction: far below RSA jamming (~0.38), placement is quick
_GEN_STRAIN = 1e-3       # mean overlap / mean diameter at the jammed state: stiff enough that
                         # the network is that of rigid grains, soft enough for a fast DEM
_KT_OVER_KN = 0.7        # as in the paper's random test (kt/kn = 700/1000)
_DT = 0.15               # time step in units of sqrt(m/kn); critical is ~0.3 at Z ~ 12
_DAMPING = 0.7           # Cundall local damping: the usual quasi-static choice
_MAX_STRAIN_STEP = 1e-4  # largest cell strain per step: collisions then penetrate < _GEN_STRAIN
_SERVO_GAIN = 0.005      # fraction of the overlap scale the servo corrects per step
_DEADBAND = 0.05        # |ln(p/p_target)| within which the servo rests
_UNBALANCED_TOL = 1e-4   # mean |net force| / mean contact force for "static"
_SKIN = 0.05             # Verlet skin, in units of the mean radius
_MAX_STEPS = 60000       # hard cap per phase (never a hang)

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


def _cross(a, b):
    # np.cross has a large fixed cost on small arrays; this is the hot path.
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


class _Dem:
    """Minimal frictional soft-sphere DEM in a shrinking/expanding cube (kn = 1, m = 1)."""

    def __init__(self, pos, radius, half, mu):
        self.x = pos.copy()
        self.r = radius
        self.n = len(radius)
        self.h = half
        self.mu = mu
        self.kt = _KT_OVER_KN
        self.v = np.zeros_like(self.x)
        self.w = np.zeros_like(self.x)
        self.inertia = (0.4 * radius ** 2)[:, None]  # solid sphere, unit mass
        self.skin = _SKIN * radius.mean()
        self.keys = np.zeros(0, np.int64)
        self.ft = np.zeros((0, 3))
        self.steps = 0
        self._rebuild()

    def _rebuild(self):
        """Verlet list of pairs within ri+rj+skin; carries the tangential springs over."""
        tree = cKDTree(self.x)
        pairs = tree.query_pairs(2 * self.r.max() + self.skin, output_type="ndarray")
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        gap = np.linalg.norm(self.x[pairs[:, 1]] - self.x[pairs[:, 0]], axis=1) - self.r[pairs[:, 0]] - self.r[pairs[:, 1]]
        pairs = pairs[gap < self.skin]
        keys = pairs[:, 0].astype(np.int64) * self.n + pairs[:, 1]
        ft = np.zeros((len(pairs), 3))
        if len(self.keys) and len(keys):
            k = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
            hit = self.keys[k] == keys
            ft[hit] = self.ft[k[hit]]
        self.I, self.J, self.keys, self.ft = pairs[:, 0], pairs[:, 1], keys, ft
        m = len(pairs)
        cols = np.concatenate([np.arange(m), np.arange(m)])
        rows = np.concatenate([self.I, self.J])
        # F_i = sum_c (+f_c) for the first sphere, (-f_c) for the second: one sparse product
        self.A = sp.csr_matrix((np.concatenate([np.ones(m), -np.ones(m)]), (rows, cols)), shape=(self.n, m))
        # torque on both spheres is r_k (n × ft) (see step): weights are the radii
        self.B = sp.csr_matrix((np.concatenate([self.r[self.I], self.r[self.J]]), (rows, cols)), shape=(self.n, m))
        self.rsum = self.r[self.I] + self.r[self.J]
        self.x_ref = self.x.copy()

    def forces(self):
        """Contact and wall forces/torques for the current state; updates tangential springs."""
        x, r = self.x, self.r
        dx = x[self.J] - x[self.I]
        dist = np.sqrt(np.einsum("ij,ij->i", dx, dx))
        ov = self.rsum - dist
        c = ov > 0
        nrm = dx / dist[:, None]  # from I to J
        fn = np.where(c, ov, 0.0)  # kn = 1
        # relative velocity of J's contact point w.r.t. I's: vj - vi - (ri wi + rj wj) × n
        wr = self.w[self.I] * r[self.I, None] + self.w[self.J] * r[self.J, None]
        vrel = self.v[self.J] - self.v[self.I] - _cross(wr, nrm)
        vt = vrel - np.einsum("ij,ij->i", vrel, nrm)[:, None] * nrm
        # keep the old tangential force in the new tangent plane, same magnitude
        ft = self.ft
        mag0 = np.sqrt(np.einsum("ij,ij->i", ft, ft))
        ft = ft - np.einsum("ij,ij->i", ft, nrm)[:, None] * nrm
        mag1 = np.sqrt(np.einsum("ij,ij->i", ft, ft))
        ft *= np.where(mag1 > 0, mag0 / np.where(mag1 > 0, mag1, 1.0), 0.0)[:, None]
        # ft is the tangential force on I: I is dragged along by J's relative motion
        ft = ft + (self.kt * _DT) * vt
        cap = self.mu * fn
        mag = np.sqrt(np.einsum("ij,ij->i", ft, ft))
        ft *= np.where(mag > cap, cap / np.where(mag > 0, mag, 1.0), 1.0)[:, None]
        ft[~c] = 0.0
        self.ft = ft
        f_on_i = ft - fn[:, None] * nrm
        F = self.A @ f_on_i
        T = self.B @ _cross(nrm, ft)  # (ri n) × ft on I;  (-rj n) × (-ft) on J
        # frictionless walls at ±h on every axis
        lo = np.maximum(r[:, None] - (x + self.h), 0.0)
        hi = np.maximum(r[:, None] - (self.h - x), 0.0)
        F += lo - hi
        wall_force = lo.sum() + hi.sum()
        p_wall = wall_force / (6.0 * (2.0 * self.h) ** 2)
        return F, T, fn, c, p_wall, wall_force

    def run(self, p_target, strain_scale, max_steps=_MAX_STEPS, tol=_UNBALANCED_TOL, min_steps=200):
        """Servo the cell to wall pressure ``p_target`` and relax until static.

        Per step the cell strain is gain * overlap scale * ln(p_target/p), capped: the
        log makes compression and deflation symmetric, and the overlap scale
        (strain_scale * max(1, p/p_target), proportional to the current mean overlap)
        makes the correction a fixed fraction of the overlaps whatever their size.
        """
        history = []
        for k in range(max_steps):
            if np.max(np.abs(self.x - self.x_ref)) > 0.5 * self.skin:
                self._rebuild()
            F, T, fn, c, p, wall_force = self.forces()
            if k % 50 == 0 or k == max_steps - 1:
                nc = c.sum()
                mean_f = (fn.sum() + wall_force) / max(nc + 1, 1)
                unbal = np.mean(np.linalg.norm(F, axis=1)) / mean_f if nc else math.inf
                history.append((self.steps, p, unbal))
                if k >= min_steps and abs(math.log(max(p, 1e-300) / p_target)) < 2 * _DEADBAND and unbal < tol:
                    return history
            # Cundall local damping: oppose each velocity component with a share of |F|
            F = F - _DAMPING * np.abs(F) * np.sign(self.v)
            T = T - _DAMPING * np.abs(T) * np.sign(self.w)
            self.v += F * _DT
            self.w += T / self.inertia * _DT
            self.x += self.v * _DT
            # servo on the cell: homogeneous (affine) strain of centres and walls
            scale = strain_scale * max(1.0, p / p_target)
            lnr = math.log(p_target / p) if p > 0 else math.inf
            if lnr > 1.0:  # far below the target (a gas): compress at the full rate
                d_eps = _MAX_STRAIN_STEP
            elif abs(lnr) < _DEADBAND:  # close enough: let the assembly settle, no chatter
                d_eps = 0.0
            else:
                d_eps = min(_SERVO_GAIN * scale * max(lnr, -1.0), _MAX_STRAIN_STEP)
            self.x *= 1.0 - d_eps
            self.h *= 1.0 - d_eps
            self.steps += 1
        return history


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


def generate(seed: int = 1, n: int = 141, n_internal: int = 33, d_min: float = 0.4, d_max: float = 0.8,
             generation_friction: float = 0.3, overlap_target: float = 1e-5) -> dict:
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
    vs = 4.0 / 3.0 * math.pi * np.sum(radius ** 3)
    half = 0.5 * (vs / _PHI_START) ** (1.0 / 3.0)
    pos = _rsa(rng, radius, half)

    dbar = 2.0 * radius.mean()
    dem = _Dem(pos, radius, half, generation_friction)
    # jam: wall pressure ~ (kn/d)*(mean overlap/d) for Z*phi/pi ~ 1 (see Love–Weber)
    p_gen = _GEN_STRAIN / dbar
    dem.run(p_gen, _GEN_STRAIN)
    # deflate in two passes: the second corrects the overlap/pressure ratio measured after
    # the first (contacts that open make it slightly nonlinear)
    target = overlap_target * radius.mean()
    p = p_gen
    for _ in range(2):
        _, _, fn, c, p_now, _ = dem.forces()
        mean_ov = fn[c].mean()
        p = p_now * target / mean_ov
        dem.run(p, _GEN_STRAIN * p / p_gen, tol=_UNBALANCED_TOL)

    pos = dem.x - dem.x.mean(axis=0)
    boundary = shell_core_split(pos, n_internal)
    stats = packing_stats(pos, radius, boundary)
    stats.update({
        "seed": int(seed),
        "generation_friction": float(generation_friction),
        "overlap_target": float(overlap_target),
        "dem_steps": int(dem.steps),
        "cell_half_width": float(dem.h),
        "solid_fraction_cell": float(vs / (2.0 * dem.h) ** 3),
    })
    return {"pos": pos, "radius": radius, "boundary": boundary, "stats": stats}
