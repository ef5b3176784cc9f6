"""The committed reference runs hold the scripts the exporters still write.

Problem: for every case of the full verify profile and each DEM engine, export the scene
now and compare with the script committed in ``reference_runs/runs/<case>/<engine>/``.
Answer: identical, except comment lines of the header (paths of the machine that wrote
them, the workbench version, the date) and the last bits of derived numbers (a few units
in the last place: numpy and OpenBLAS round differently on AVX-512 and AVX2 CPUs) — any
change to the model or protocol in the script body fails. Also every committed run
directory reads back and carries the packing hash of the committed packing.
"""

import hashlib
import re

import numpy as np
import pytest

from conftest import ROOT
from gem.engines import adapter
from gem.core.rundir import read_run
from gem.core.scene import load_scene
from gem.studies.verify import PROFILES, REFERENCE_RUNS, SCENES

CASES = PROFILES["full"]["cases"]
SCRIPT = {"yade": "yade_script.py", "liggghts": "in.gem"}


NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
# A derived number may differ in its last bits between CPUs: numpy's power and OpenBLAS
# pick AVX-512 or AVX2 code by CPU (fcc14's lightest sphere mass, r**3: 1.1100294042683935e-05
# with AVX-512, ...936e-05 on an AMD EPYC with AVX2, one unit in the last place).
SAME_NUMBER_ULPS = 4


def same_but_last_bits(x: str, y: str) -> bool:
    """The lines are equal but for numbers that agree to SAME_NUMBER_ULPS units in the last
    place (text and number count the same)."""
    if NUMBER.split(x) != NUMBER.split(y):
        return False
    a, b = NUMBER.findall(x), NUMBER.findall(y)
    if len(a) != len(b):
        return False
    for u, v in zip(a, b):
        fu, fv = float(u), float(v)
        if abs(fu - fv) > SAME_NUMBER_ULPS * np.spacing(max(abs(fu), abs(fv))):
            return False
    return True


def header_free_diff(new: str, old: str) -> list[str]:
    a, b = new.splitlines(), old.splitlines()
    if len(a) != len(b):
        return [f"line count {len(a)} != {len(b)}"]
    out = []
    for i, (x, y) in enumerate(zip(a, b)):
        if x == y or same_but_last_bits(x, y):
            continue
        if not (i < 40 and x.lstrip().startswith("#") and y.lstrip().startswith("#")):
            out.append(f"line {i + 1}: {x!r} != {y!r}")
    return out


def test_script_comparison_allows_last_bits_only():
    """Problem: lines that differ in one digit of a derived number's last place, in the
    number's magnitude, or in text. Answer: only the first is the same line."""
    m = "M_MIN = 1.1100294042683935e-05   # lightest free sphere"
    assert same_but_last_bits(m, m.replace("935e-05", "936e-05"))
    assert not same_but_last_bits(m, m.replace("e-05", "e-06"))
    assert not same_but_last_bits(m, m.replace("1.1100294042683935e-05", "1.11002940426839e-05"))
    assert not same_but_last_bits(m, m.replace("lightest", "heaviest"))
    assert header_free_diff("x = 1\ny = 2", "x = 1\ny = 3") == ["line 2: 'y = 2' != 'y = 3'"]


@pytest.mark.parametrize("engine", ["yade", "liggghts"])
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_exporter_reproduces_committed_script(tmp_path, case, engine):
    committed = REFERENCE_RUNS / case.name / engine / SCRIPT[engine]
    if not committed.exists():
        pytest.skip(f"{committed} not committed")
    scene = load_scene(SCENES / case.scene, list(case.overrides))
    script = adapter(engine).export(scene, tmp_path)
    assert script.name == SCRIPT[engine]
    assert header_free_diff(script.read_text(), committed.read_text()) == []


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_committed_runs_read_back(case):
    for engine in ("gem", "yade", "liggghts"):
        path = REFERENCE_RUNS / case.name / engine
        if not path.exists():
            pytest.skip(f"{path} not committed")
        run = read_run(path)
        packing = ROOT / "reference_runs" / "packings" / f"{case.scene.split('.')[0]}.csv"
        assert run.meta["packing_sha256"] == hashlib.sha256(packing.read_bytes()).hexdigest()
        assert run.meta["engine"] == engine and len(run.stages) > 100
