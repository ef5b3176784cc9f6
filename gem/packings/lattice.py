"""Regular lattices of equal spheres: the fcc14 unit cell and n×n×n FCC blocks
(docs/decisions.md §1; docs/model.md, FCC blocks)."""

from __future__ import annotations

import math

import numpy as np

from gem.core.errors import BadInput
from gem.core.packing import Packing


def fcc14(diameter: float = 0.02) -> Packing:
    """docs/decisions.md §1: 8 corner (boundary) spheres of a cube of edge d·√2, 6 face-centre
    (internal) ones.

    Centred on the origin; ids 0-7 corners (x fastest), 8-13 faces -x,+x,-y,+y,-z,+z.
    Every corner–face and adjacent face–face distance is exactly d in real arithmetic.
    """
    if not (diameter > 0 and math.isfinite(diameter)):
        raise BadInput("diameter must be a positive number", key="diameter", value=diameter)
    h = diameter / math.sqrt(2.0)  # half the cube edge
    corners = [(sx * h, sy * h, sz * h) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)]
    faces = [(-h, 0, 0), (h, 0, 0), (0, -h, 0), (0, h, 0), (0, 0, -h), (0, 0, h)]
    pos = np.array(corners + faces, dtype=float)
    radius = np.full(14, diameter / 2.0)
    boundary = np.array([True] * 8 + [False] * 6)
    return Packing(pos=pos, radius=radius, boundary=boundary, source="fcc14")


def fcc_block_sites(cells: int) -> np.ndarray:
    """Integer site coordinates of an n×n×n FCC block in units of half the cube edge.

    The face-centred cubic sites of the block are the points (p, q, r) of {0 … 2n}³ whose
    coordinate sum is even; ordered with x fastest, then y, then z (so the order, and the
    file, is the same on every machine).
    """
    m = np.arange(2 * cells + 1)
    r, q, p = np.meshgrid(m, m, m, indexing="ij")  # z slowest, x fastest
    sites = np.stack([p.ravel(), q.ravel(), r.ravel()], axis=1)
    return sites[sites.sum(axis=1) % 2 == 0]


def fcc_block(cells: int, diameter: float = 0.02) -> Packing:
    """A block of n×n×n face-centred cubic cells of equal touching spheres.

    Cube edge a = d·√2 per cell, centred on the origin; 4n³ + 6n² + 3n + 1 spheres, of which
    the spheres on the block's six faces are boundary (driven by the boundary strain) and
    the (n−1)³ + 3n²(n−1) others internal, each with all 12 neighbours at distance d;
    12n²(2n+1) touching pairs. n = 1 would be fcc14's sites with every sphere on a face
    (nothing internal, nothing to solve), so n >= 2; fcc14 keeps its face centres internal.
    """
    if isinstance(cells, bool) or not isinstance(cells, (int, np.integer)) or cells < 2:
        raise BadInput("cells must be an integer >= 2", key="cells", value=cells)
    if not (diameter > 0 and math.isfinite(diameter)):
        raise BadInput("diameter must be a positive number", key="diameter", value=diameter)
    cells = int(cells)
    h = diameter / math.sqrt(2.0)  # half the cube edge: nearest neighbours at (h, h, 0)
    sites = fcc_block_sites(cells)
    pos = (sites - cells).astype(float) * h
    on_face = ((sites == 0) | (sites == 2 * cells)).any(axis=1)
    radius = np.full(len(sites), diameter / 2.0)
    return Packing(pos=pos, radius=radius, boundary=on_face, source=f"fcc_block_{cells}")
