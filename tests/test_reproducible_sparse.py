"""Sparse stage solves are reproducible run to run.

Problem: random1k (3039 unknowns, so PARDISO with GMRES refinement) through its
consolidation and five shear stages, run twice by ``gemwb run`` in two processes. Two
things could make them differ: GMRES budgets set by timings (they are iteration counts
now), and a threaded PARDISO factorisation summing in another order (MKL's conditional
numerical reproducibility is on: gem.solver.linear sets ``MKL_CBWR=AUTO`` unless the
environment says otherwise; without it, two runs on a loaded machine once differed by
2e-15 in the stresses). Answer: the two runs' stages are bit for bit the same
(wall-clock columns aside).
"""

import json
import subprocess
import sys

import pandas as pd

from tests.conftest import ROOT


def run_twice(tmp_path):
    scene = ROOT / "reference_runs" / "scenes" / "random1k.toml"
    out = []
    for k in (1, 2):
        d = tmp_path / f"run{k}"
        cmd = [sys.executable, "-m", "gem", "run", str(scene), "--engine", "gem", "-o", str(d)]
        sets = [
            "loading.iso_increment=1.0",
            "loading.max_stages=5",
            "output.contacts=none",
            "gem.path_tolerance=0",
        ]
        for s in sets:
            cmd += ["--set", s]
        subprocess.run(cmd, check=True, capture_output=True)
        meta = json.loads((d / "meta.json").read_text())
        out.append((pd.read_csv(d / "stages.csv"), meta))
    return out


def test_random1k_twice_bit_for_bit(tmp_path):
    (a, meta), (b, _) = run_twice(tmp_path)
    assert meta["settings"]["linear_solver"] == "pardiso" and len(a) == 7
    clock = [c for c in a.columns if "wall" in c]
    assert a.drop(columns=clock).equals(b.drop(columns=clock))
