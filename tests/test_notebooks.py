"""The notebooks in ``reports/notebooks/`` run top to bottom (issue 8).

Each notebook is executed with nbclient in a ``python3`` kernel that must be this
interpreter (the venv's), with the notebook's folder as working directory (as Jupyter
does), a per-cell time limit and a per-notebook wall-time budget; any cell error fails
the test. The notebooks read the committed reference runs; the DEM runs they start
themselves are small (seconds). Temporary run directories go to pytest's ``tmp_path``
(``TMPDIR`` of the kernel).

Environment knobs: ``GEM_NOTEBOOK_BUDGET_S`` (default 60) — the per-notebook budget.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="nbformat missing: pip install -e '.[test]'")
nbclient = pytest.importorskip("nbclient", reason="nbclient missing: pip install -e '.[test]'")
pytest.importorskip("ipykernel", reason="ipykernel missing: pip install -e '.[test]'")

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "reports" / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
EXPECTED = {"compare_methods.ipynb", "speed_vs_accuracy.ipynb", "your_own_scene.ipynb"}
KERNEL = "python3"
CELL_TIMEOUT_S = 60
NOTEBOOK_BUDGET_S = float(os.environ.get("GEM_NOTEBOOK_BUDGET_S", "60"))
NEEDS_BINARY = {"your_own_scene.ipynb": "yade"}  # runs a (small) DEM scene itself
TRADEOFF_RUNS = ROOT / "reports" / "tradeoff" / "runs.csv"
PROBE = "import json, sys\nprint(json.dumps({'executable': sys.executable, 'prefix': sys.prefix}))"

pytestmark = [pytest.mark.slow]


def _kernel_name() -> str:
    """The ``python3`` kernel spec; installed into this venv's prefix if no spec resolves."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec(KERNEL)
    except NoSuchKernel:
        r = subprocess.run(
            [sys.executable, "-m", "ipykernel", "install", "--sys-prefix"],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            pytest.skip(
                f"no '{KERNEL}' kernel spec and `python -m ipykernel install --sys-prefix` failed: "
                f"{r.stderr.strip()[-300:]}"
            )
    return KERNEL


def _execute(path: Path, tmp_path: Path, monkeypatch) -> tuple[float, dict]:
    """Run ``path`` top to bottom (a probe cell first); return (wall s, the kernel's
    executable/prefix)."""
    monkeypatch.setenv(
        "TMPDIR", str(tmp_path)
    )  # run directories of gem.run(out_dir=None) land here
    nb = nbformat.read(str(path), as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(PROBE))
    client = nbclient.NotebookClient(
        nb,
        kernel_name=_kernel_name(),
        timeout=CELL_TIMEOUT_S,
        startup_timeout=60,
        allow_errors=False,
        resources={"metadata": {"path": str(path.parent)}},
    )
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError (with the traceback) on any error
    wall = time.perf_counter() - t0
    text = "".join(
        o.get("text", "") for o in nb.cells[0].outputs if o.get("output_type") == "stream"
    )
    return wall, json.loads(text.strip().splitlines()[-1])


def _check_kernel_and_budget(path: Path, wall: float, kernel: dict) -> None:
    assert os.path.realpath(kernel["prefix"]) == os.path.realpath(sys.prefix), (
        f"{path.name} ran in {kernel['executable']} (prefix {kernel['prefix']}), not in this "
        "interpreter's "
        f"environment {sys.prefix}: the '{KERNEL}' kernel spec points elsewhere (see `jupyter "
        "kernelspec list`)"
    )
    assert wall < NOTEBOOK_BUDGET_S, (
        f"{path.name} took {wall:.1f} s, budget {NOTEBOOK_BUDGET_S:g} s"
    )


def test_the_three_notebooks_are_there():
    """reports/notebooks/ holds compare_methods, speed_vs_accuracy and your_own_scene."""
    assert EXPECTED <= {p.name for p in NOTEBOOKS}, (
        f"missing: {sorted(EXPECTED - {p.name for p in NOTEBOOKS})}"
    )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_committed_without_outputs(path):
    """Valid nbformat 4; every code cell without outputs or execution count (readable diffs);
    the kernel is ``python3``; no absolute path of this checkout in the sources (they read
    the committed runs relative to their own folder)."""
    nb = nbformat.read(str(path), as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.get("kernelspec", {}).get("name") == KERNEL
    dirty = [
        i
        for i, c in enumerate(nb.cells)
        if c.cell_type == "code" and (c.outputs or c.execution_count)
    ]
    assert not dirty, f"{path.name}: cells {dirty} carry outputs; clear them before committing"
    src = "\n".join(c.source for c in nb.cells)
    assert str(ROOT) not in src, f"{path.name} hard-codes {ROOT}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    """The notebook executes top to bottom without an error, in the venv's kernel (its
    sys.prefix is this interpreter's), each cell within CELL_TIMEOUT_S and the whole within
    NOTEBOOK_BUDGET_S. The speed-vs-accuracy
    notebook uses reports/tradeoff/runs.csv when present, else runs its own small sweep."""
    binary = NEEDS_BINARY.get(path.name)
    if binary and shutil.which(binary) is None:
        pytest.skip(f"{path.name} runs a small scene on {binary}, which is not installed")
    monkeypatch.delenv("GEM_TRADEOFF_DIR", raising=False)
    wall, kernel = _execute(path, tmp_path, monkeypatch)
    _check_kernel_and_budget(path, wall, kernel)


def test_speed_vs_accuracy_other_source(tmp_path, monkeypatch):
    """The speed-vs-accuracy notebook also works from the source test_notebook_runs did not
    use: with reports/tradeoff/runs.csv present, its own small sweep (forced by pointing
    GEM_TRADEOFF_DIR at an empty
    directory) runs without an error within the budget."""
    path = NB_DIR / "speed_vs_accuracy.ipynb"
    if not TRADEOFF_RUNS.is_file():
        pytest.skip(
            f"{TRADEOFF_RUNS.relative_to(ROOT)} not written yet (make tradeoff): "
            "test_notebook_runs "
            "already ran the notebook's own sweep"
        )
    empty = tmp_path / "no-tradeoff"
    empty.mkdir()
    monkeypatch.setenv("GEM_TRADEOFF_DIR", str(empty))
    wall, kernel = _execute(path, tmp_path, monkeypatch)
    _check_kernel_and_budget(path, wall, kernel)
