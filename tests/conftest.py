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


def assert_regenerates(out: Path, committed: Path) -> None:
    """``out`` is ``committed`` byte for byte, or the same packing to round-off
    (gem.core.packing.regeneration_difference: BLAS kernels differ between CPUs)."""
    from gem.core.packing import regeneration_difference

    assert regeneration_difference(out, committed) is None
