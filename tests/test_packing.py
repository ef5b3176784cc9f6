"""Packings: the fcc14 cell exactly, the CSV round trip, validation and rattlers.

- fcc14 (docs/decisions.md §1): 8 corner + 6 face spheres of diameter d in a cube of edge d√2;
  exactly 36 touching pairs — 24 corner–face and 12 face–face — at distance d (to 1e-15·d);
- write/read is repr-exact; ``gemwb pack`` reproduces the committed packings (byte for byte
  with the BLAS kernels they were made with, else to 1e-12 d: conftest.assert_regenerates);
- bad packings are refused naming file and value: coincident centres, zero radius, gross
  overlap, wrong roles; an internal sphere with fewer than 4 contacts is a rattler.
"""

import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose

from conftest import ROOT, assert_regenerates
from gem.core.errors import BadInput
from gem.core.packing import (
    Packing,
    contact_pairs,
    find_rattlers,
    read_packing,
    to_csv_text,
    validate,
    write_packing,
)
from gem.packings.lattice import fcc14, fcc_block

PACKINGS = ROOT / "reference_runs" / "packings"


def test_fcc14_has_36_touching_pairs():
    p = fcc14(0.02)
    pairs, overlap = contact_pairs(p.pos, p.radius, 1e-9)
    assert len(pairs) == 36
    kinds = p.boundary[pairs].sum(axis=1)
    assert (kinds == 1).sum() == 24 and (kinds == 0).sum() == 12 and (kinds == 2).sum() == 0
    assert_allclose(
        np.linalg.norm(p.pos[pairs[:, 1]] - p.pos[pairs[:, 0]], axis=1), 0.02, rtol=1e-15
    )
    assert np.abs(overlap).max() < 1e-15 * 0.02
    edge = p.pos[p.boundary].max(axis=0) - p.pos[p.boundary].min(axis=0)
    assert_allclose(edge, 0.02 * np.sqrt(2), rtol=1e-15)
    validate(p)
    assert len(p.rattlers) == 0


def test_csv_round_trip_is_exact(tmp_path):
    p = fcc14(0.0123)
    write_packing(p, tmp_path / "p.csv")
    q = read_packing(tmp_path / "p.csv")
    assert (
        np.array_equal(p.pos, q.pos)
        and np.array_equal(p.radius, q.radius)
        and np.array_equal(p.boundary, q.boundary)
    )


@pytest.mark.parametrize(
    "kind,args",
    [("fcc14", []), ("random141", ["--seed", "1"]), ("fcc_block", ["--cells", "3"])],
)
def test_generator_reproduces_committed_packing(tmp_path, kind, args):
    committed = PACKINGS / f"{kind}.csv"
    if not committed.exists():
        pytest.skip(f"{committed} not generated yet")
    out = tmp_path / f"{kind}.csv"
    r = subprocess.run(
        [sys.executable, "-m", "gem", "pack", kind, *args, "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert_regenerates(out, committed)


def test_fcc14_diameter_option(tmp_path):
    out = tmp_path / "f.csv"
    r = subprocess.run(
        [sys.executable, "-m", "gem", "pack", "fcc14", "--diameter", "2", "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0
    assert_allclose(read_packing(out).radius, 1.0)


def bad(tmp_path, rows):
    f = tmp_path / "bad.csv"
    f.write_text("id,x,y,z,radius,role\n" + "\n".join(rows) + "\n")
    return f


def good_rows():
    return to_csv_text(fcc14(1.0)).splitlines()[1:]


def test_coincident_centres_refused(tmp_path):
    rows = good_rows()
    rows[13] = "13," + ",".join(rows[12].split(",")[1:])
    with pytest.raises(BadInput, match="coincident centres"):
        read_packing(bad(tmp_path, rows))


def test_zero_radius_refused(tmp_path):
    rows = good_rows()
    cells = rows[3].split(",")
    cells[4] = "0"
    rows[3] = ",".join(cells)
    with pytest.raises(BadInput, match=r"radius of id 3 = 0.0: radius must be > 0"):
        read_packing(bad(tmp_path, rows))


@pytest.mark.parametrize(
    "column, value", [(1, "1e300"), (4, "1e-9")], ids=["far-centre", "tiny-radius"]
)
def test_span_beyond_float_precision_refused(tmp_path, column, value):
    """fcc14 (d = 1, span 2.4) with one centre at x = 1e300 (scipy's KD-tree overflowed: a
    ValueError traceback) or one radius of 1e-9 (span/r = 2.4e9): float64 coordinate
    differences across more than 10⁶ smallest radii are coarser than a 10⁻⁹ r overlap, so
    the packing is refused naming the ratio; a sphere 10³ radii out is still read."""
    rows = good_rows()
    cells = rows[13].split(",")
    cells[column] = value
    rows[13] = ",".join(cells)
    with pytest.raises(BadInput, match=r"span / smallest radius = .*id 13"):
        read_packing(bad(tmp_path, rows))
    cells[1:5] = ["500", "0", "0", "0.5"]
    rows[13] = ",".join(cells)
    assert read_packing(bad(tmp_path, rows)).n == 14


def test_gross_overlap_refused(tmp_path):
    rows = good_rows()
    cells = rows[13].split(",")
    cells[4] = "0.6"  # face sphere 13 now overlaps its neighbours by 0.1 = 20 % of r
    rows[13] = ",".join(cells)
    with pytest.raises(BadInput, match="overlap"):
        read_packing(bad(tmp_path, rows))


def test_bad_role_and_ids(tmp_path):
    rows = good_rows()
    rows[0] = rows[0].replace("boundary", "wall")
    with pytest.raises(BadInput, match="role of id 0 = 'wall'"):
        read_packing(bad(tmp_path, rows))
    rows = good_rows()
    rows[0] = "5" + rows[0][1:]
    with pytest.raises(BadInput, match="ids must be 0..N-1"):
        read_packing(bad(tmp_path, rows))


@pytest.mark.parametrize("name", ["fcc14", "random141", "random1k", "fcc_block"])
def test_parse_fast_path_equals_row_by_row(name):
    """The packing reader's one-pass parse of the committed CSVs gives exactly the values
    of the row-by-row loop that reports bad rows (same int/float conversions)."""
    from gem.core.packing import _parse_rows, _parse_rows_checked

    path = ROOT / "reference_runs" / "packings" / f"{name}.csv"
    rows = [ln for ln in path.read_text().splitlines() if ln.strip()][1:]
    fast, slow = _parse_rows(rows), _parse_rows_checked(path, rows)
    assert fast[0] == slow[0] and fast[3] == slow[3]
    assert np.array_equal(fast[1], np.array(slow[1])) and np.array_equal(fast[2], slow[2])
    spaced = [" , ".join(c.strip() for c in row.split(",")) for row in rows]
    again = _parse_rows(spaced)
    assert np.array_equal(again[1], fast[1]) and again[3] == fast[3]


def test_rattlers_detected():
    """fcc14 plus an internal sphere floating in a corner of the cell: a rattler (0 contacts);
    the same cell's face spheres (8 contacts each, not in one hemisphere) are not."""
    p = fcc14(1.0)
    pos = np.vstack([p.pos, [[0.0, 0.0, 0.0]]])
    pos[-1] = [0.0, 0.0, 0.0]
    q = Packing(pos=pos, radius=np.r_[p.radius, 0.1], boundary=np.r_[p.boundary, False])
    assert find_rattlers(q.pos, q.radius, q.boundary).tolist() == [14]
    # a sphere touched from one side only (3 contacts within a hemisphere) is a rattler too
    lone = Packing(
        pos=np.array(
            [
                [0, 0, 0],
                [1, 0, 0],
                [0, 1, 0],
                [0, 0, 1],
                [0.45, 0.45, 0.45],
                [5, 5, 5],
                [5, 6, 5],
                [6, 5, 5.0],
            ]
        ),
        radius=np.array([0.5, 0.5, 0.5, 0.5, 0.1, 0.5, 0.5, 0.5]),
        boundary=np.array([True, False, True, True, True, True, True, True]),
    )
    assert 1 in find_rattlers(lone.pos, lone.radius, lone.boundary).tolist()


@pytest.mark.parametrize("cells", [2, 3, 4])
def test_fcc_block_counts_and_distances(cells):
    """n×n×n FCC block (docs/model.md, FCC blocks): sites (p, q, r) ∈ {0…2n}³ with even sum.

    Exactly 4n³+6n²+3n+1 spheres, (n−1)³+3n²(n−1) internal, 12n²(2n+1) touching pairs all at
    distance d (to 1e-15·d), every internal sphere with 12 neighbours, the boundary spheres
    exactly those on a face, the hull a cube of edge n·d·√2 centred on the origin.
    """
    d = 0.02
    p = fcc_block(cells, d)
    n = cells
    assert p.n == 4 * n**3 + 6 * n**2 + 3 * n + 1
    assert p.internal.sum() == (n - 1) ** 3 + 3 * n**2 * (n - 1)
    pairs, overlap = contact_pairs(p.pos, p.radius, 1e-9)
    assert len(pairs) == 12 * n**2 * (2 * n + 1)
    assert_allclose(np.linalg.norm(p.pos[pairs[:, 1]] - p.pos[pairs[:, 0]], axis=1), d, rtol=1e-15)
    assert np.abs(overlap).max() < 1e-15 * d
    degree = np.bincount(pairs.ravel(), minlength=p.n)
    assert (degree[p.internal] == 12).all()
    # a boundary sphere is exactly one on a face of the cube
    half = n * d / np.sqrt(2)
    on_face = np.isclose(np.abs(p.pos), half, rtol=0, atol=1e-15 * d).any(axis=1)
    assert (on_face == p.boundary).all()
    assert_allclose(p.pos.max(axis=0), half, rtol=1e-15)
    assert_allclose(p.pos.min(axis=0), -half, rtol=1e-15)
    validate(p)
    assert len(p.rattlers) == 0


def test_fcc_block_refuses_fewer_than_two_cells():
    """n = 1 has every sphere on a face (no internal sphere): refused, naming the key."""
    for bad_cells in (0, 1, 2.5, True):
        with pytest.raises(BadInput, match="cells"):
            fcc_block(bad_cells)


def test_pack_fcc_block_cli(tmp_path):
    """``gemwb pack fcc_block --cells 3`` writes the 172-sphere block; no --cells is exit 2."""
    out = tmp_path / "b.csv"
    r = subprocess.run(
        [sys.executable, "-m", "gem", "pack", "fcc_block", "--cells", "3", "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    back = read_packing(out)
    assert back.n == 172 and back.internal.sum() == 62
    assert out.read_text() == to_csv_text(fcc_block(3))
    missing = tmp_path / "m.csv"
    r = subprocess.run(
        [sys.executable, "-m", "gem", "pack", "fcc_block", "-o", str(missing)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "--cells" in r.stderr and "Traceback" not in r.stderr
    assert not missing.exists()


def test_regeneration_difference_separates_round_off_from_change(tmp_path):
    """Problem: the committed random141 against itself, against a copy whose first centre
    moved by 1e-15 d (a BLAS kernel's last bits), by 1e-6 d, and with one role swapped.
    Answer: the same packing twice, then "moved by ..." and "roles differ"."""
    from gem.core.packing import regeneration_difference

    committed = PACKINGS / "random141.csv"
    p = read_packing(committed)
    d = 2.0 * p.radius.min()

    def variant(name, shift=0.0, swap_role=False):
        pos, boundary = p.pos.copy(), p.boundary.copy()
        pos[0, 0] += shift * d
        if swap_role:
            boundary[np.flatnonzero(~boundary)[0]] = True
        out = tmp_path / name
        write_packing(Packing(pos, p.radius.copy(), boundary), out)
        return out

    assert regeneration_difference(committed, committed) is None
    assert regeneration_difference(variant("ulp.csv", 1e-15), committed) is None
    assert "moved by" in regeneration_difference(variant("far.csv", 1e-6), committed)
    assert "roles differ" in regeneration_difference(variant("role.csv", 0, True), committed)
