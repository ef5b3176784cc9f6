"""The GEM column of the extremes matrix (issue 7): every row has a clear outcome.

Problem: each row of ``gem.studies.extremes.ROWS`` on GEM. Answer: no cell is a workbench
failure (no NaN in any output, no traceback); degenerate input exits 2 naming the value;
barely separated spheres close their gaps and complete the path as the touching cell does;
89° friction never slides; every other
row either converges or reports a loss of stability — never a hang (per-cell time limit).
"""

import pytest

from gem.studies import extremes


@pytest.fixture(scope="module")
def column(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("extremes")
    return {row.name: extremes.run_cell(row, "gem", tmp, timeout_s=300.0) for row in extremes.ROWS}


def test_every_cell_has_a_clear_outcome(column):
    kinds = ("converged:", "loss of stability", "peak", "no equilibrium", "exit 2:")
    for name, cell in column.items():
        assert cell.ok, f"{name}: {cell.outcome}"
        assert cell.outcome.startswith(kinds), f"{name}: {cell.outcome}"


def test_degenerate_input_is_exit_2(column):
    assert (
        column["coincident centres"].outcome.startswith("exit 2:")
        and "coincident centres" in column["coincident centres"].outcome
    )
    assert "radius must be > 0" in column["zero radius"].outcome


def test_specific_outcomes(column):
    assert (
        column["barely separated"].outcome.split(" (")[0]
        == (column["exactly touching"].outcome.split(" (")[0])
    )
    assert column["barely separated"].outcome.startswith("converged: path complete")
    assert (
        column["friction 89°"].outcome.startswith("converged:")
        and "0 slip onsets" in column["friction 89°"].outcome
    )
    assert column["past the peak"].outcome.startswith(("peak at", "no equilibrium at"))
    assert column["friction 0°"].outcome.startswith(
        ("peak before stage 1", "no equilibrium before stage 1")
    )
