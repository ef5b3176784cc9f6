"""Shared fixtures: small scenes written to a temporary directory."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from gem.core.packing import Packing, write_packing
from gem.core.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "reference_runs" / "scenes"
FCC14 = SCENES / "fcc14.toml"
RANDOM141 = SCENES / "random141.toml"


def write_scene(
    tmp_path: Path,
    packing: Packing,
    *,
    name="test",
    kn=100.0,
    kt=70.0,
    friction_deg=25.0,
    p0=1.0,
    iso_increment=0.25,
    path="triaxial",
    increment=0.05,
    max_stages=50,
    mu_sigma=-1.0,
    extra: str = "",
) -> Path:
    """A scene TOML + packing CSV in tmp_path; returns the scene path."""
    write_packing(packing, tmp_path / f"{name}.csv")
    text = f"""name = "{name}"
[packing]
file = "{name}.csv"
[contact]
kn = {kn!r}
kt = {kt!r}
friction_deg = {friction_deg!r}
[loading]
p0 = {p0!r}
iso_increment = {iso_increment!r}
path = "{path}"
mu_sigma = {mu_sigma!r}
increment = {increment!r}
max_stages = {max_stages}
{extra}
"""
    scene = tmp_path / f"{name}.toml"
    scene.write_text(text)
    return scene


def rotated_octahedron(d: float = 1.0) -> Packing:
    """One internal sphere (id 6) caged by 6 boundary spheres at distance d along
    ±a1, ±a2, ±a3 with a1 = (1,0,1)/√2, a2 = y, a3 = (−1,0,1)/√2 (the axes rotated 45° about y)."""
    s = 1.0 / np.sqrt(2.0)
    a1, a2, a3 = np.array([s, 0, s]), np.array([0.0, 1, 0]), np.array([-s, 0, s])
    pos = np.array([d * a1, -d * a1, d * a2, -d * a2, d * a3, -d * a3, [0.0, 0.0, 0.0]])
    return Packing(pos=pos, radius=np.full(7, d / 2), boundary=np.array([True] * 6 + [False]))


@pytest.fixture
def fcc14_scene():
    def make(*overrides):
        return load_scene(FCC14, list(overrides))

    return make


def have(binary: str) -> bool:
    return shutil.which(binary) is not None


# A regenerated packing against the committed one. Byte for byte where the BLAS kernels
# are the ones the committed files were made with. OpenBLAS picks its dot and gemm kernels
# by CPU (AVX-512 or AVX2), their summation order changes last bits, and the random
# generators' small solves and LSQR deflation carry those to their output: on an AMD EPYC
# (AVX2) random141 and random1k came out within 5.5e-16 and 3.3e-15 of d of the committed
# files, with the same contacts. A change of the generator itself moves spheres by a
# fraction of d, so 1e-12 d separates the two by three orders of magnitude either way.
REGENERATED_TOL = 1e-12  # of the smallest diameter


def assert_regenerates(out: Path, committed: Path) -> None:
    """``out`` is ``committed`` byte for byte, or the same packing to round-off: same ids,
    roles, contacts and rattlers, centres and radii within REGENERATED_TOL of d."""
    from gem.core.packing import contact_pairs, read_packing

    if out.read_bytes() == committed.read_bytes():
        return
    p, q = read_packing(committed), read_packing(out)
    assert p.n == q.n and np.array_equal(p.boundary, q.boundary)
    bound = REGENERATED_TOL * 2.0 * p.radius.min()
    assert np.abs(p.radius - q.radius).max() <= bound
    assert np.abs(p.pos - q.pos).max() <= bound
    touching = lambda k: contact_pairs(k.pos, k.radius, 1e-9)[0]  # noqa: E731
    assert np.array_equal(touching(p), touching(q))
    assert np.array_equal(p.rattlers, q.rattlers)
