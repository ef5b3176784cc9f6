"""The in-memory API: scenes without files, runs that leave nothing behind.

Problem: fcc14 (gem.fcc14(), d = 0.02) with the shipped scene's contact law and load
path (μσ = −1, cut at 5 shear stages: 84 + 5 stages), built with Scene.from_dict, run on
GEM without out_dir. Answer: the same stages, to the last bit, as the shipped scene file
run through a run directory (the packing floats are the same, so the arithmetic is);
no file is left in the temporary directory or the working directory; the Run carries
its packing.
"""

from __future__ import annotations

import tempfile

import numpy as np
import pandas as pd
import pytest

import gem
from conftest import FCC14, have, rotated_octahedron
from gem.core.errors import BadInput
from gem.core.scene import read_toml

SHORT = ["loading.mu_sigma=-1", "loading.max_stages=5"]


def fcc14_data() -> dict:
    data = read_toml(FCC14)
    data.pop("packing")
    return data


@pytest.fixture
def private_tmp(tmp_path, monkeypatch):
    """Temporary files of the code under test go here, so that leftovers are visible."""
    d = tmp_path / "tmp"
    d.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    return d


def test_packing_from_arrays_and_lists():
    p = gem.Packing(pos=[[0, 0, 0], [1, 0, 0]], radius=[0.5, 0.5], boundary=[True, False])
    assert p.pos.shape == (2, 3) and p.radius.dtype == float and p.boundary.dtype == bool
    with pytest.raises(BadInput, match="same spheres"):
        gem.Packing(pos=np.zeros((3, 3)), radius=np.ones(2), boundary=np.ones(3, bool))
    # centres as 3 rows of (x, y): refused as given, not reshaped into 2 spheres
    with pytest.raises(BadInput, match="pos must be N×3 \\(centres\\), got 3×2"):
        gem.Packing(pos=np.zeros((3, 2)), radius=np.ones(3), boundary=np.ones(3, bool))


def test_one_override_may_be_a_string():
    """gem.run(scene, overrides="KEY=VALUE") is that one override, not its characters."""
    ok = gem.api._scene(str(FCC14), "loading.mu_sigma=0.5")
    assert ok.data["loading"]["mu_sigma"] == 0.5


def test_fcc14_is_the_paper_cell():
    p = gem.fcc14()
    assert p.n == 14 and p.boundary.sum() == 8 and np.allclose(p.radius, 0.01)


def test_in_memory_run_equals_the_file_run_and_leaves_nothing(tmp_path, private_tmp, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = gem.Scene.from_dict(fcc14_data(), packing=gem.fcc14(), overrides=SHORT)
    run = gem.run(scene, engine="gem", progress=False)
    assert run.path is None
    assert list(private_tmp.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == [
        "tmp"
    ]
    assert len(run.stages) == 89 and (run.stages["converged"] == 1).all()
    assert len(run.contacts) and run.meta["engine"] == "gem"
    assert run.packing() is scene.packing
    ref = gem.run(FCC14, out_dir=tmp_path / "file-run", overrides=SHORT, progress=False)
    cols = ["ex", "ey", "ez", "sx", "sy", "sz", "n_sliding"]
    pd.testing.assert_frame_equal(run.stages[cols], ref.stages[cols], check_exact=True)
    assert run.packing().n == ref.packing().n == 14
    c = gem.compare_runs([run, ref], reference=ref)
    assert c.passed, c.failures


def test_out_dir_writes_a_run_directory_and_refuses_to_overwrite(tmp_path):
    scene = gem.Scene.from_dict(fcc14_data(), packing=gem.fcc14(), overrides=SHORT)
    out = tmp_path / "run"
    run = gem.run(scene, out_dir=out, progress=False)
    assert run.path == out and (out / "meta.json").is_file()
    with pytest.raises(BadInput, match="already exists"):
        gem.run(scene, out_dir=out, progress=False)
    again = gem.run(scene, out_dir=out, overwrite=True, progress=False)
    assert len(again.stages) == len(run.stages)


def test_meta_records_the_platform(tmp_path):
    """A GEM run's meta.json names what its last bits depend on: numpy's and scipy's
    versions and the BLAS kernels OpenBLAS chose for this CPU (docs/decisions.md §11)."""
    scene = gem.Scene.from_dict(fcc14_data(), packing=gem.fcc14(), overrides=SHORT)
    meta = gem.run(scene, out_dir=tmp_path / "run", progress=False).meta
    info = meta["platform"]
    assert info["libraries"]["numpy"] == np.__version__
    assert {"numpy", "scipy", "numba"} <= set(info["libraries"])
    # numpy's and scipy's OpenBLAS at least (MKL, once pypardiso is loaded, names none)
    openblas = [lib for lib in info["blas"] if lib.get("internal_api") == "openblas"]
    assert openblas and all(lib["architecture"] for lib in openblas)


def test_a_run_directory_carries_its_packing(tmp_path):
    """A GEM run of an in-memory packing, written with out_dir and read back: Run.packing()
    is that packing (the run directory carries packing.csv; the scene's temporary file is
    gone)."""
    packing = gem.fcc14()
    scene = gem.Scene.from_dict(fcc14_data(), packing=packing, overrides=SHORT)
    gem.run(scene, out_dir=tmp_path / "run", progress=False)
    back = gem.read_run(tmp_path / "run").packing()
    np.testing.assert_array_equal(back.pos, packing.pos)
    np.testing.assert_array_equal(back.radius, packing.radius)
    np.testing.assert_array_equal(back.boundary, packing.boundary)


def test_from_dict_refuses_two_packings_and_bad_values():
    data = read_toml(FCC14)
    with pytest.raises(BadInput, match="either"):
        gem.Scene.from_dict(data, packing=gem.fcc14())
    with pytest.raises(BadInput, match="contact.kn"):
        gem.Scene.from_dict(fcc14_data(), packing=gem.fcc14(), overrides=["contact.kn=-1"])
    bad = gem.fcc14()
    bad.radius[0] = 0.0
    with pytest.raises(BadInput, match="radius"):
        gem.Scene.from_dict(fcc14_data(), packing=bad)


def test_overrides_keep_the_in_memory_packing():
    scene = gem.Scene.from_dict(fcc14_data(), packing=gem.fcc14())
    other = scene.with_overrides(["loading.max_stages=3"])
    assert other.packing is scene.packing and other.data["loading"]["max_stages"] == 3


@pytest.mark.engine
@pytest.mark.skipif(not have("yade"), reason="yade not installed")
def test_dem_run_in_memory_removes_its_work_directory(tmp_path, private_tmp, monkeypatch):
    """The rotated octahedron (conftest), 4 isotropic + 2 triaxial stages, on YADE with
    no out_dir: the run comes back in memory and its temporary directory is gone."""
    monkeypatch.chdir(tmp_path)
    data = {
        "name": "octa",
        "contact": {"kn": 100.0, "kt": 70.0, "friction_deg": 25.0},
        "loading": {"p0": 1.0, "iso_increment": 0.25, "path": "triaxial"}
        | {"increment": 0.05, "max_stages": 2},
    }
    scene = gem.Scene.from_dict(data, packing=rotated_octahedron(1.0))
    run = gem.run(scene, engine="yade", progress=False)
    assert run.path is None and run.meta["engine"] == "yade" and len(run.stages) == 6
    assert list(private_tmp.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tmp"]


def test_notebooks_use_the_api_without_path_boilerplate():
    """The notebooks import the installed gem: no sys.path edits, no repository-root search."""
    import json

    from conftest import ROOT

    for nb in sorted((ROOT / "reports" / "notebooks").glob("*.ipynb")):
        code = "\n".join(
            "".join(c["source"])
            for c in json.loads(nb.read_text())["cells"]
            if c["cell_type"] == "code"
        )
        assert "import gem" in code, nb.name
        for bad in ("sys.path", "find_repo_root", "pyproject.toml"):
            assert bad not in code, f"{nb.name}: {bad}"
