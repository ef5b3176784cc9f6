"""The compiled line search (gem.solver.line_search) changes how fast a failing solve is
searched, never where it goes.

Exact statement checked: a path solved with the compiled halvings and with the Python
loop of ``newton.backtrack`` alone (the problem without ``line_search``; Newton's own loop
in Python in both runs, not gem.solver.dense_newton, which calls the halvings itself) is
the same path bit for bit — every stage's stresses, strains, residual, Newton iterations
and slip counts, and the end of the path with its residual history and tangent ratios —
on fcc14 μσ = −1 at 16× its increments (its last stage fails after hundreds of halved
trial points) and on random141's first 40 stages (full steps taken almost always).
"""

import pytest

from gem import api
from gem.solver import dense_newton
from gem.solver.stage import StageProblem
from tests.conftest import ROOT

SCENES = ROOT / "reference_runs" / "scenes"
FCC14_COARSE = [
    "loading.mu_sigma=-1.0",
    "loading.increment=0.96",
    "loading.iso_increment=0.96",
    "loading.max_stages=125",
    "gem.path_tolerance=0.02",
]


def _run(scene, overrides):
    run = api.run(SCENES / scene, overrides=overrides)
    return run.stages.drop(columns=["wall_s"]), run.meta


@pytest.mark.parametrize(
    "scene, overrides",
    [("fcc14.toml", FCC14_COARSE), ("random141.toml", ["loading.max_stages=40"])],
)
def test_same_path_with_and_without_the_compiled_halvings(scene, overrides, monkeypatch):
    searches = []
    compiled_search = StageProblem.line_search

    def counted(self, *args):
        searches.append(args[3])  # the first halving tried
        return compiled_search(self, *args)

    monkeypatch.setattr(StageProblem, "line_search", counted)
    monkeypatch.setattr(dense_newton, "ENABLED", False)
    compiled, meta = _run(scene, overrides)
    if scene == "fcc14.toml":
        assert meta["end_reason"] == "peak" and len(searches) > 100
    monkeypatch.delattr(StageProblem, "line_search")
    python, meta_python = _run(scene, overrides)
    assert compiled.equals(python)
    for key in ("end_reason", "end_detail", "end_of_path", "total_iterations"):
        assert meta[key] == meta_python[key], key
