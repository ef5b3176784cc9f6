"""The committed reference runs hold the scripts the exporters still write.

Problem: for every case of the full verify profile and each DEM engine, export the scene
now and compare with the script committed in ``reference_runs/runs/<case>/<engine>/``.
Answer: identical, except comment lines of the header (paths of the machine that wrote
them, the workbench version, the date) — any change to the model or protocol in the
script body fails. Also every committed run directory reads back and carries the packing
hash of the committed packing.
"""

import hashlib

import pytest

from conftest import ROOT
from gem.engines import adapter
from gem.core.rundir import read_run
from gem.core.scene import load_scene
from gem.studies.verify import PROFILES, REFERENCE_RUNS, SCENES

CASES = PROFILES["full"]["cases"]
SCRIPT = {"yade": "yade_script.py", "liggghts": "in.gem"}


def header_free_diff(new: str, old: str) -> list[str]:
    a, b = new.splitlines(), old.splitlines()
    if len(a) != len(b):
        return [f"line count {len(a)} != {len(b)}"]
    out = []
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y and not (i < 40 and x.lstrip().startswith("#") and y.lstrip().startswith("#")):
            out.append(f"line {i + 1}: {x!r} != {y!r}")
    return out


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
