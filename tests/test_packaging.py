"""The package outside the repository: what a non-editable install (`pip install .`) gets.

Problem: build the wheel, unpack it into an empty directory away from the checkout and
import gem from there only. Answer: the data the package needs ships inside it — the
committed tolerances (``gem/compare/tolerances.toml``) and the engine templates — so
``gemwb compare`` of a run against itself checks metrics (not "nothing checked", as it
did when the tolerances lived only in the checkout: issue 11 defect 4).
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile

import pytest

from conftest import ROOT, rotated_octahedron, write_scene

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps"] + ["-w", str(out), str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    (whl,) = out.glob("gem_workbench-*.whl")
    return whl


def test_wheel_ships_the_package_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "gem/compare/tolerances.toml" in names
    assert "gem/engines/templates/yade_script.py" in names
    assert any(n.startswith("gem/engines/templates/") and "liggghts" in n for n in names)


def test_installed_copy_compares_with_the_shipped_tolerances(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "work"
    work.mkdir()
    scene = write_scene(work, rotated_octahedron(1.0), name="tiny", max_stages=3)
    env = dict(os.environ, PYTHONPATH=str(site), MPLBACKEND="Agg")

    def gemwb(*args):
        code = "import sys, gem, gem.cli; assert gem.__file__.startswith(sys.argv[1])"
        code += "; sys.exit(gem.cli.main(sys.argv[2:]))"
        return subprocess.run(
            [sys.executable, "-c", code, str(site), *map(str, args)],
            cwd=work,
            env=env,
            capture_output=True,
            text=True,
        )

    r = gemwb("run", scene, "-o", work / "run")
    assert r.returncode == 0, r.stderr
    r = gemwb("compare", work / "run", work / "run")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "metric(s) within tolerance" in r.stdout, r.stdout
    assert str(site) in r.stdout or "nothing checked" not in r.stdout
