"""Packings: the regular fcc14 cell, the CSV format (docs/formats.md §1), and its validation.

A packing is positions, radii and roles (boundary particles are driven by the boundary
strain; internal ones are free). Validation rejects what no engine can run (bad ids,
radii, coincident centres, gross overlaps) and *reports* what the solvers must know
about (rattlers: internal spheres too weakly held to be in equilibrium).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from gem.core.errors import BadInput, not_a_file

COLUMNS = ["id", "x", "y", "z", "radius", "role"]
ROLES = ("boundary", "internal")
# Largest overlap a packing may start with, relative to the smaller radius: generated
# packings carry ~1e-5; anything near 1e-2 is a gross overlap, not a touching state.
# float64 keeps ~16 digits: across 10⁶ radii an overlap of 10⁻⁹ r (gem.touch_tol) is near
# the round-off of a coordinate difference (a 10⁵-sphere packing spans ~10² radii)
MAX_SPAN_IN_RADII = 1e6
MAX_INITIAL_OVERLAP = 1e-3


@dataclass
class Packing:
    pos: np.ndarray  # (N, 3)
    radius: np.ndarray  # (N,)
    boundary: np.ndarray  # (N,) bool
    source: str = ""
    rattlers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    def __post_init__(self):
        # accept lists and other array-likes; shapes are checked here, geometry by validate()
        pos = np.asarray(self.pos, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 3:
            shape = "×".join(str(k) for k in pos.shape) or "scalar"
            raise BadInput(f"pos must be N×3 (centres), got {shape}", key="Packing")
        self.pos = pos
        self.radius = np.asarray(self.radius, dtype=float).reshape(-1)
        self.boundary = np.asarray(self.boundary, dtype=bool).reshape(-1)
        n = len(self.radius)
        if len(self.pos) != n or len(self.boundary) != n:
            raise BadInput(
                f"pos ({len(self.pos)}×3), radius ({n}) and boundary ({len(self.boundary)}) "
                "must describe the same spheres",
                key="Packing",
            )

    @property
    def n(self) -> int:
        return len(self.radius)

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.n)

    @property
    def internal(self) -> np.ndarray:
        return ~self.boundary


def contact_pairs(pos, radius, tol: float = 0.0, tree=None):
    """Pairs (i<j) with gap <= tol*(ri+rj), and their overlaps ri+rj-|xj-xi| (sorted pairs).
    ``tree``: a cKDTree of ``pos`` the caller has built already."""
    pos = np.asarray(pos, float)
    radius = np.asarray(radius, float)
    if len(radius) < 2:
        return np.zeros((0, 2), dtype=int), np.zeros(0)
    tree = cKDTree(pos) if tree is None else tree
    pairs = tree.query_pairs(2.0 * radius.max() * (1.0 + tol), output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=int), np.zeros(0)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    rsum = radius[pairs[:, 0]] + radius[pairs[:, 1]]
    dist = np.linalg.norm(pos[pairs[:, 1]] - pos[pairs[:, 0]], axis=1)
    overlap = rsum - dist
    keep = overlap >= -tol * rsum
    return pairs[keep], overlap[keep]


def cage_margin(normals) -> float:
    """How well a set of unit contact normals encloses a sphere.

    The distance from the origin to the boundary of the convex hull of the normals,
    positive when the origin is strictly inside (the normals are in no closed
    hemisphere, so some strictly positive normal forces balance each other and no
    translation can move the sphere away from all its neighbours), <= 0 otherwise.
    Fewer than 4 normals, or coplanar ones, cannot enclose the origin: returns -inf.
    """
    normals = np.ascontiguousarray(np.asarray(normals, float).reshape(-1, 3))
    return float(_hull_margin(normals))


HULL_SIDE_TOL = 1e-12  # unit normals closer than this to a facet's plane lie on it


@njit(cache=True)
def _hull_margin(p):
    """min over the convex hull's facets of the origin's distance inside it (negative:
    outside), by enumerating the planes through three points that have every point on one
    side (the facets; coplanar points on a facet give its plane several times). Contact
    normals are few (≤ 14 here): C(k,3)·k operations, no Qhull call per sphere (at 10⁵
    spheres the per-call overhead took 40 s)."""
    k = p.shape[0]
    if k < 4:
        return -np.inf
    best = np.inf
    for i in range(k):
        for j in range(i + 1, k):
            for m in range(j + 1, k):
                ax, ay, az = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1], p[j, 2] - p[i, 2]
                bx, by, bz = p[m, 0] - p[i, 0], p[m, 1] - p[i, 1], p[m, 2] - p[i, 2]
                nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
                norm = np.sqrt(nx * nx + ny * ny + nz * nz)
                if norm <= 1e-12:
                    continue  # (nearly) collinear: no plane
                nx, ny, nz = nx / norm, ny / norm, nz / norm
                d = nx * p[i, 0] + ny * p[i, 1] + nz * p[i, 2]
                above = below = 0
                for q in range(k):
                    s = nx * p[q, 0] + ny * p[q, 1] + nz * p[q, 2] - d
                    if s > HULL_SIDE_TOL:
                        above += 1
                    elif s < -HULL_SIDE_TOL:
                        below += 1
                    if above and below:
                        break  # not a facet, whatever the other points do
                if above and below:
                    continue  # points on both sides: not a facet
                if not above and not below:
                    return -np.inf  # every point in one plane: no interior
                # facet with the points on the side of −n (below) or +n (above)
                dist = d if not above else -d
                if dist < best:
                    best = dist
    return best if best < np.inf else -np.inf


@njit(cache=True)
def _cage_margins(pos, start, nbr, ids):
    out = np.empty(len(ids))
    for t in range(len(ids)):
        i = ids[t]
        k = start[i + 1] - start[i]
        u = np.empty((k, 3))
        for q in range(k):
            for c in range(3):
                u[q, c] = pos[nbr[start[i] + q], c] - pos[i, c]
            norm = np.sqrt(u[q, 0] ** 2 + u[q, 1] ** 2 + u[q, 2] ** 2)
            for c in range(3):
                u[q, c] /= norm
        out[t] = _hull_margin(u)
    return out


def find_rattlers(
    pos, radius, boundary, overlap_tol: float = 1e-9, min_margin: float = -1e-12, pairs=None
) -> np.ndarray:
    """Ids of internal spheres that their contacts cannot hold (rattlers), ascending.

    An internal sphere is a rattler when it has fewer than 4 contacts, or when
    ``cage_margin`` of its unit contact normals (centre -> neighbour) is <= ``min_margin``.
    The default (just below 0) flags normals in one OPEN hemisphere: then some direction
    moves the sphere off every neighbour and no contact forces can hold it. Normals in a
    closed hemisphere (e.g. the fcc14 face spheres, whose corner contacts lie in the face
    plane) can still be held by friction, so they are not rattlers here; the random
    packing generator asks for a positive margin (strictly caged) instead. Contacts as in
    ``contact_pairs(pos, radius, overlap_tol)``; boundary spheres are never rattlers
    (their motion is prescribed). ``pairs``: those contacts, when the caller has them.
    """
    pos = np.asarray(pos, float).reshape(-1, 3)
    boundary = np.asarray(boundary, bool).ravel()
    if pairs is None:
        pairs, _ = contact_pairs(pos, radius, overlap_tol)
    start, nbr = neighbour_lists(pairs, len(pos))
    deg = np.diff(start)
    cand = np.flatnonzero(~boundary)
    few = cand[deg[cand] < 4]  # fewer than 4 contacts: no hull needed
    rest = cand[deg[cand] >= 4]
    loose = rest[cage_margins(pos, start, nbr, rest) <= min_margin]
    return np.sort(np.concatenate([few, loose])).astype(np.intp)


def neighbour_lists(pairs, n: int):
    """CSR neighbour lists of a pair list: ``(start, nbr)``, the neighbours of sphere i
    being ``nbr[start[i]:start[i+1]]``: first those of higher id, then those of lower id,
    each ascending (the order of ``contact_pairs``' rows)."""
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    upper = np.concatenate([np.zeros(len(pairs), int), np.ones(len(pairs), int)])
    order = np.lexsort((b, upper, a))
    start = np.zeros(n + 1, int)
    np.cumsum(np.bincount(a, minlength=n), out=start[1:])
    return start, b[order]


def cage_margins(pos, start, nbr, ids) -> np.ndarray:
    """:func:`cage_margin` of the unit contact normals of each sphere in ``ids``."""
    pos = np.ascontiguousarray(pos, float)
    return _cage_margins(
        pos, np.asarray(start, np.int64), np.asarray(nbr, np.int64), np.asarray(ids, np.int64)
    )


def to_csv_text(p: Packing) -> str:
    buf = io.StringIO()
    buf.write(",".join(COLUMNS) + "\n")
    for i in range(p.n):
        x, y, z = (float(v) for v in p.pos[i])
        role = "boundary" if p.boundary[i] else "internal"
        buf.write(f"{i},{x!r},{y!r},{z!r},{float(p.radius[i])!r},{role}\n")
    return buf.getvalue()


def write_packing(p: Packing, path) -> None:
    """Write atomically (temp file then rename) in the packing CSV format, repr-exact floats."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(to_csv_text(p))
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # nothing half-written is left beside the target
        raise


def read_packing(path, *, touch_tol: float = 1e-9) -> Packing:
    """Read and validate a packing CSV; raises BadInput naming the file, row and value."""
    path = Path(path)
    problem = not_a_file(path)
    if problem:
        raise BadInput(f"packing file {problem}", file=path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise BadInput(
            f"not a UTF-8 text file (byte {exc.start}: {exc.reason}); a packing is a CSV",
            file=path,
        ) from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or [c.strip() for c in lines[0].split(",")] != COLUMNS:
        raise BadInput(
            f"header must be {','.join(COLUMNS)}",
            file=path,
            key="header",
            value=lines[0] if lines else "",
        )
    parsed = _parse_rows(lines[1:])
    if parsed is not None:
        ids, pos, rad, bnd = parsed
    else:
        ids, pos, rad, bnd = _parse_rows_checked(path, lines[1:])
    if ids != list(range(len(ids))):
        raise BadInput("ids must be 0..N-1 in order", file=path, key="id", value=ids[:5])
    p = Packing(
        pos=np.array(pos, float).reshape(-1, 3),
        radius=np.array(rad, float),
        boundary=np.array(bnd, bool),
        source=str(path),
    )
    validate(p, path, touch_tol=touch_tol)
    return p


def _parse_rows(rows):
    """The data rows of a packing CSV as (ids, positions, radii, boundary flags), or None if
    any row is not six cells of an integer, four finite numbers (radius > 0) and a role:
    then :func:`_parse_rows_checked` finds the first bad one and says why. The same
    ``int``/``float`` conversions as that loop, a row at a time in C (the loop took 0.8 ms
    for random141's 141 rows, a sixtieth of a coarse run)."""
    cells = [row.split(",") for row in rows]
    if any(len(c) != 6 for c in cells):
        return None
    try:
        ids = [int(c[0]) for c in cells]
        values = np.array([(float(c[1]), float(c[2]), float(c[3]), float(c[4])) for c in cells])
    except ValueError:
        return None
    roles = [c[5].strip() for c in cells]
    values = values.reshape(-1, 4)
    if not (np.isfinite(values).all() and (values[:, 3] > 0).all()):
        return None
    if not all(r in ROLES for r in roles):
        return None
    return ids, values[:, :3], values[:, 3], [r == "boundary" for r in roles]


def _parse_rows_checked(path, rows):
    """The data rows of a packing CSV, row by row: the first bad one is :class:`BadInput`
    naming its line and value."""
    ids, pos, rad, bnd = [], [], [], []
    for lineno, line in enumerate(rows, start=2):
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != 6:
            raise BadInput("expected 6 columns", file=path, key=f"line {lineno}", value=line)
        try:
            i = int(cells[0])
            x, y, z, r = (float(c) for c in cells[1:5])
        except ValueError:
            raise BadInput(
                "id must be an integer and x,y,z,radius numbers",
                file=path,
                key=f"line {lineno}",
                value=line,
            ) from None
        if not all(math.isfinite(v) for v in (x, y, z, r)):
            raise BadInput("non-finite value", file=path, key=f"line {lineno}", value=line)
        if not r > 0:
            raise BadInput("radius must be > 0", file=path, key=f"radius of id {i}", value=r)
        if cells[5] not in ROLES:
            raise BadInput(
                "role must be boundary or internal",
                file=path,
                key=f"role of id {i}",
                value=cells[5],
            )
        ids.append(i)
        pos.append((x, y, z))
        rad.append(r)
        bnd.append(cells[5] == "boundary")
    return ids, pos, rad, bnd


# A regenerated packing against a committed one. Byte for byte where the BLAS kernels are
# the ones the committed file was made with. OpenBLAS picks its dot, gemm and LU kernels by
# CPU (AVX-512 or AVX2), their summation orders differ in the last bits, and the random
# generators' small solves and LSQR deflation carry those to their output: on an AMD EPYC
# (AVX2) random141 and random1k came out within 5.5e-16 and 3.3e-15 of d of the committed
# files, with the same contacts (docs/decisions.md §11). A change of the generator moves
# spheres by a fraction of d, so 1e-12 d separates the two by orders of magnitude.
REGENERATED_TOL = 1e-12  # of the smallest diameter


def regeneration_difference(new_file, committed_file) -> str | None:
    """None when ``new_file`` is ``committed_file`` byte for byte, or the same packing to
    round-off (same ids, roles, touching pairs and rattlers; centres and radii within
    REGENERATED_TOL of the smallest diameter); else what differs."""
    new_file, committed_file = Path(new_file), Path(committed_file)
    if new_file.read_bytes() == committed_file.read_bytes():
        return None
    p, q = read_packing(committed_file), read_packing(new_file)
    if p.n != q.n or not np.array_equal(p.boundary, q.boundary):
        return f"sphere count or roles differ ({q.n} spheres against {p.n})"
    bound = REGENERATED_TOL * 2.0 * float(p.radius.min())
    moved = max(float(np.abs(p.pos - q.pos).max()), float(np.abs(p.radius - q.radius).max()))
    if moved > bound:
        return f"centres or radii moved by {moved:.3g} (> {REGENERATED_TOL:g} d)"
    if not np.array_equal(
        contact_pairs(p.pos, p.radius, 1e-9)[0], contact_pairs(q.pos, q.radius, 1e-9)[0]
    ):
        return "the touching pairs differ"
    if not np.array_equal(p.rattlers, q.rattlers):
        return "the rattlers differ"
    return None


def validate(p: Packing, file=None, *, touch_tol: float = 1e-9) -> None:
    """Reject unusable packings; fill ``p.rattlers`` with what the solvers must know."""
    if not (np.isfinite(p.pos).all() and np.isfinite(p.radius).all()):
        raise BadInput("non-finite position or radius", file=file, key="x,y,z,radius")
    if not (p.radius > 0).all():
        i = int(np.flatnonzero(~(p.radius > 0))[0])
        raise BadInput("radius must be > 0", file=file, key=f"radius of id {i}", value=p.radius[i])
    if p.n:
        lo, hi = (p.pos - p.radius[:, None]).min(axis=0), (p.pos + p.radius[:, None]).max(axis=0)
        span = float(np.max(hi - lo))
        r_min = float(p.radius.min())
        if not span <= MAX_SPAN_IN_RADII * r_min:  # also an overflow to inf
            far = np.abs(p.pos - np.median(p.pos, axis=0)).max(axis=1) + p.radius
            i, j = int(np.argmax(far)), int(np.argmin(p.radius))
            raise BadInput(
                f"the packing spans {span:.3g} (id {i} the farthest out) and its smallest "
                f"radius is {r_min:.3g} (id {j}): beyond {MAX_SPAN_IN_RADII:.0e} radii a "
                "coordinate difference loses the precision of a contact overlap",
                file=file,
                key="span / smallest radius",
                value=float(span / r_min),
            )
    if p.boundary.sum() < 4:
        raise BadInput(
            "need at least 4 boundary particles (their hull defines the volume)",
            file=file,
            key="role",
            value=int(p.boundary.sum()),
        )
    if p.internal.sum() < 1:
        raise BadInput("need at least 1 internal particle", file=file, key="role", value=0)
    tree = cKDTree(p.pos)
    close = tree.query_pairs(1e-12 * float(p.radius.max()), output_type="ndarray")
    if len(close):
        i, j = close[0]
        raise BadInput(
            "coincident centres", file=file, key=f"ids {i} and {j}", value=p.pos[i].tolist()
        )
    pairs, overlap = contact_pairs(p.pos, p.radius, touch_tol, tree)
    if len(pairs):
        rel = overlap / np.minimum(p.radius[pairs[:, 0]], p.radius[pairs[:, 1]])
        k = int(np.argmax(rel))
        if rel[k] > MAX_INITIAL_OVERLAP:
            i, j = pairs[k]
            raise BadInput(
                f"overlap {rel[k]:.3g} of the smaller radius exceeds {MAX_INITIAL_OVERLAP:g} "
                "(not a touching state)",
                file=file,
                key=f"ids {i} and {j}",
                value=float(overlap[k]),
            )
    from scipy.spatial import ConvexHull, QhullError

    try:
        ConvexHull(p.pos[p.boundary])
    except QhullError:
        raise BadInput(
            "boundary particles are flat: their convex hull has no volume",
            file=file,
            key="role",
            value="boundary",
        ) from None
    p.rattlers = find_rattlers(p.pos, p.radius, p.boundary, touch_tol, pairs=pairs)


def summary(p: Packing, touch_tol: float = 1e-9) -> dict:
    """Numbers a user wants to see about a packing (also printed by ``gemwb pack``)."""
    from scipy.spatial import ConvexHull

    pairs, overlap = contact_pairs(p.pos, p.radius, touch_tol)
    deg = np.bincount(pairs.ravel(), minlength=p.n) if len(pairs) else np.zeros(p.n, int)
    hull = ConvexHull(p.pos[p.boundary]).volume
    return {
        "n": p.n,
        "n_boundary": int(p.boundary.sum()),
        "n_internal": int(p.internal.sum()),
        "n_contacts": int(len(pairs)),
        "coordination_internal": float(deg[p.internal].mean()),
        "coordination_all": float(2 * len(pairs) / p.n),
        "max_overlap_over_r": float(
            (
                np.maximum(overlap, 0) / np.minimum(p.radius[pairs[:, 0]], p.radius[pairs[:, 1]])
            ).max()
        )
        if len(pairs)
        else 0.0,
        "hull_volume_boundary_centres": float(hull),
        "rattlers": [int(i) for i in p.rattlers],
    }
