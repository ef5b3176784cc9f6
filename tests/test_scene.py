"""Scene files: every bad value is one clear line naming file, key and value; exit code 2.

Problem: the shipped fcc14 scene with one key broken at a time (by ``--set`` or by
editing the TOML). Answer: ``gemwb check`` exits 2, prints no traceback, and the message
names the key and the offending value; nothing is written.
"""

import subprocess
import sys

import pytest

from conftest import FCC14, RANDOM141, ROOT
from gem.core.errors import BadInput
from gem.core.scene import load_scene


def gemwb(*args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "gem", *args], capture_output=True, text=True, cwd=cwd
    )


@pytest.mark.parametrize(
    "override,key",
    [
        ("contact.kn=-1", "contact.kn"),
        ("contact.kn=0", "contact.kn"),
        ("contact.kt=-0.5", "contact.kt"),
        ("contact.friction_deg=90", "contact.friction_deg"),
        ("contact.friction_deg=-1", "contact.friction_deg"),
        ("loading.p0=0", "loading.p0"),
        ("loading.mu_sigma=1.5", "loading.mu_sigma"),
        ("loading.increment=0", "loading.increment"),
        ("loading.iso_increment=-0.1", "loading.iso_increment"),
        ("loading.path=shear", "loading.path"),
        ("boundary.rotation=spinning", "boundary.rotation"),
        ("contact.kn=abc", "contact.kn"),
        ("loading.max_stages=1.5", "loading.max_stages"),
        ("contact.knn=1", "contact.knn"),
        ("gem.tolerance=0", "gem.tolerance"),
        ("yade.damping=1.0", "yade.damping"),
    ],
)
def test_bad_values_exit_2_naming_the_key(override, key):
    r = gemwb("check", str(FCC14), "--set", override)
    assert r.returncode == 2
    assert key in r.stderr and "fcc14.toml" in r.stderr
    assert "Traceback" not in r.stderr
    value = override.split("=", 1)[1]
    assert value in r.stderr or key.endswith("knn")


def test_kn_minus_one_message():
    r = gemwb("check", str(FCC14), "--set", "contact.kn=-1")
    assert r.returncode == 2
    assert r.stderr.strip() == f"gemwb: error: {FCC14}: contact.kn = -1.0: must be > 0"


def write(tmp_path, text, name="s.toml"):
    (tmp_path / "p.csv").write_text((ROOT / "reference_runs/packings/fcc14.csv").read_text())
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = """name = "t"
[packing]
file = "p.csv"
[contact]
kn = 1.0
kt = 0.5
friction_deg = 20.0
[loading]
p0 = 1.0
iso_increment = 0.1
path = "triaxial"
increment = 0.1
"""


def test_missing_key(tmp_path):
    with pytest.raises(BadInput, match=r"contact\.kn = None: missing required key"):
        load_scene(write(tmp_path, GOOD.replace("kn = 1.0\n", "")))


def test_wrong_type_in_file(tmp_path):
    with pytest.raises(BadInput, match=r"contact\.kn = 'stiff': must be a number"):
        load_scene(write(tmp_path, GOOD.replace("kn = 1.0", 'kn = "stiff"')))


def test_unknown_table_key(tmp_path):
    with pytest.raises(BadInput, match=r"loading\.speed"):
        load_scene(write(tmp_path, GOOD + "speed = 3\n"))


def test_missing_packing_file(tmp_path):
    with pytest.raises(BadInput, match=r"packing\.file = 'nope\.csv': packing file does not exist"):
        load_scene(write(tmp_path, GOOD.replace('"p.csv"', '"nope.csv"')))
    (tmp_path / "adir").mkdir()  # a directory where the file should be: said so
    with pytest.raises(BadInput, match=r"packing\.file = 'adir': packing file is a directory"):
        load_scene(write(tmp_path, GOOD.replace('"p.csv"', '"adir"')))


def test_invalid_toml(tmp_path):
    with pytest.raises(BadInput, match="not valid TOML"):
        load_scene(write(tmp_path, "name = \n"))


def test_bad_packing_is_reported_by_check(tmp_path):
    scene = write(tmp_path, GOOD)
    (tmp_path / "p.csv").write_text("id,x,y,z,radius,role\n0,0,0,0,0,boundary\n")
    r = gemwb("check", str(scene))
    assert r.returncode == 2 and "radius must be > 0" in r.stderr and "p.csv" in r.stderr


def test_defaults_are_explicit_and_overrides_typed(tmp_path):
    s = load_scene(
        write(tmp_path, GOOD),
        ["loading.max_stages=7", "yade.density_scaling=true", "gem.geometry=small"],
    )
    assert s.data["loading"]["max_stages"] == 7
    assert s.data["yade"]["density_scaling"] is True
    assert s.data["gem"]["geometry"] == "small"
    assert s.data["boundary"]["rotation"] == "fixed"
    assert s.data["loading"]["mu_sigma"] == -1.0


def test_shipped_scenes_validate():
    for path in (FCC14, RANDOM141):
        if path == RANDOM141 and not (ROOT / "reference_runs/packings/random141.csv").exists():
            pytest.skip("random141 packing not generated yet")
        r = gemwb("check", str(path))
        assert r.returncode == 0, r.stderr
        assert "[gem]" in r.stdout and "[yade]" in r.stdout and "[liggghts]" in r.stdout


def test_run_with_bad_scene_writes_nothing(tmp_path):
    out = tmp_path / "run"
    r = gemwb("run", str(FCC14), "--set", "contact.kt=-1", "-o", str(out))
    assert r.returncode == 2 and not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_mixed_control_needs_triaxial_and_a_strain_increment(tmp_path):
    """loading.control = mixed: path must be triaxial and strain_increment > 0 (exit-2 class)."""
    from gem.core.errors import BadInput
    from gem.core.scene import load_scene

    src = ROOT / "reference_runs" / "scenes" / "fcc14.toml"
    with pytest.raises(BadInput, match="loading.control"):
        load_scene(src, ["loading.control=mixed", "loading.strain_increment=1e-4"])
    with pytest.raises(BadInput, match="loading.strain_increment"):
        load_scene(src, ["loading.control=mixed", "loading.path=triaxial"])
    ok = load_scene(
        src, ["loading.control=mixed", "loading.path=triaxial", "loading.strain_increment=1e-4"]
    )
    assert ok.data["loading"]["control"] == "mixed"
