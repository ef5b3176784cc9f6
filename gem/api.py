"""The public Python API: one obvious way to build, run, read, compare and plot.

    import gem
    scene = gem.load_scene("reference_runs/scenes/fcc14.toml", ["loading.mu_sigma=0.5"])
    run = gem.run(scene, engine="gem")            # -> gem.Run (stages, contacts, meta)
    yade = gem.run(scene, engine="yade")
    cmp = gem.compare_runs([run, yade])           # -> Comparison (.metrics DataFrame, .failures)
    gem.plot_fig3([run, yade])

Scenes without files: ``gem.Scene.from_dict(data, packing=gem.fcc14())`` with ``data`` the
structure of a scene TOML minus ``[packing]``, and ``gem.Packing(pos=…, radius=…,
boundary=…)`` for a packing of your own. ``gem.run`` keeps everything in memory and leaves
no file behind unless ``out_dir`` is given; ``gem.run_to(scene, engine, out_dir)`` writes the
run directory and returns its path without reading it back. The CLI (``gemwb``) is a thin
layer over these functions.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from gem.core.errors import BadInput
from gem.core.packing import Packing
from gem.core.rundir import Run, is_run_dir, probe_writable, read_run
from gem.core.scene import Scene, load_scene

__all__ = [
    "Packing",
    "Scene",
    "Run",
    "load_scene",
    "run",
    "run_to",
    "read_run",
    "compare_runs",
    "stage_targets",
    "fcc14",
]


def _scene(scene, overrides=()) -> Scene:
    if isinstance(overrides, str):  # one KEY=VALUE, not its characters
        overrides = (overrides,)
    if isinstance(scene, Scene):
        return scene.with_overrides(overrides) if overrides else scene
    return load_scene(scene, list(overrides))


def fcc14(diameter: float = 0.02) -> Packing:
    """The paper's test 1 as we read it: one FCC unit cell, 8 corner spheres as boundary
    and 6 face centres internal, diameter 0.02 cm (docs/decisions.md)."""
    from gem.packings.lattice import fcc14 as _fcc14

    return _fcc14(diameter)


def check_out_dir(out_dir, overwrite: bool) -> Path:
    """Refuse an existing ``out_dir`` unless ``overwrite``; never one that is not a run
    directory. Raises :class:`BadInput` before anything runs or is touched."""
    out = Path(out_dir)
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise BadInput("already exists; choose another -o or pass --overwrite", file=out)
        if not is_run_dir(out):
            raise BadInput("exists and is not a run directory: not replaced", file=out)
    probe_writable(out)
    return out


def run(
    scene,
    engine: str = "gem",
    out_dir=None,
    overrides=(),
    progress: bool | None = None,
    overwrite: bool = False,
) -> Run:
    """Run a scene (a :class:`Scene` or a TOML path, plus ``KEY=VALUE`` overrides) on
    ``engine`` ("gem", "yade" or "liggghts") and return the :class:`Run`.

    With ``out_dir`` the run directory is written there (an existing one only with
    ``overwrite=True``, and only if it is a run directory). Without it nothing is left
    on disk: the engine works in a temporary directory that is removed before returning,
    and the returned run lives in memory (``run.path`` is None)."""
    from gem import engines

    sc = _scene(scene, overrides)
    if out_dir is not None:
        path = run_to(sc, engine, out_dir, progress=progress, overwrite=overwrite)
        return _with_packing(read_run(path), sc)
    work = Path(tempfile.mkdtemp(prefix=f"gem-{sc.name}-{engine}-"))
    try:
        with sc.materialised(work / "scene") as file_scene:
            r = read_run(engines.run(file_scene, engine, work / "run", progress=progress))
        r.contacts  # read now: the directory is removed below
        r.path = None
        return _with_packing(r, sc)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run_to(
    scene,
    engine: str,
    out_dir,
    overrides=(),
    progress: bool | None = None,
    overwrite: bool = False,
) -> Path:
    """:func:`run` with ``out_dir``, returning the run directory's path without reading the
    run back (``gemwb run``: reading it as DataFrames imports pandas, which a GEM run does
    not otherwise need)."""
    from gem import engines

    sc = _scene(scene, overrides)
    out = check_out_dir(out_dir, overwrite)
    with sc.materialised() as file_scene:
        return engines.run(file_scene, engine, out, progress=progress)


def _with_packing(r: Run, scene: Scene) -> Run:
    if scene.packing is not None:
        r.packing_data = scene.packing
    return r


def compare_runs(runs, reference=None, tolerances=None):
    """Compare runs stage by stage (docs/model.md §8); ``runs`` are :class:`Run` objects or
    paths. Returns a :class:`gem.compare.metrics.Comparison` (``.metrics``, ``.failures``,
    ``.passed``)."""
    from gem.compare import metrics as _compare

    runs = [r if isinstance(r, Run) else read_run(r) for r in runs]
    if reference is not None and not isinstance(reference, Run):
        reference = read_run(reference)
    return _compare.compare_runs(runs, reference=reference, tolerances=tolerances)


def stage_targets(scene, overrides=()):
    """The stage targets every engine loads through (a DataFrame)."""
    from gem.core.loadpath import stage_targets as _targets

    return _targets(_scene(scene, overrides))
