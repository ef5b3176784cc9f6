"""The public Python API: one obvious way to load, run, read, compare and plot.

    import gem
    scene = gem.load_scene("reference_runs/scenes/fcc14.toml", ["loading.mu_sigma=0.5"])
    run = gem.run(scene, engine="gem")            # -> gem.Run (stages, contacts, meta)
    yade = gem.run(scene, engine="yade")
    cmp = gem.compare_runs([run, yade])           # -> Comparison (.metrics DataFrame, .failures)
    gem.plot_fig3([run, yade])

The CLI (``gemwb``) is a thin layer over these functions.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from gem.rundir import Run, read_run
from gem.scene import Scene, load_scene

__all__ = ["Scene", "Run", "load_scene", "run", "read_run", "compare_runs", "stage_targets"]


def _scene(scene, overrides=()) -> Scene:
    if isinstance(scene, Scene):
        return scene.with_overrides(overrides) if overrides else scene
    return load_scene(scene, list(overrides))


def run(scene, engine: str = "gem", out_dir=None, overrides=(), progress: bool | None = None) -> Run:
    """Run a scene (a :class:`Scene` or a TOML path, plus ``KEY=VALUE`` overrides) on
    ``engine`` ("gem", "yade" or "liggghts") and return the run read back from its run
    directory (``out_dir``; a fresh temporary directory when omitted)."""
    from gem import engines

    sc = _scene(scene, overrides)
    if out_dir is None:
        out_dir = Path(tempfile.mkdtemp(prefix=f"gem-{sc.name}-{engine}-")) / "run"
    path = engines.run(sc, engine, Path(out_dir), progress=progress)
    return read_run(path)


def compare_runs(runs, reference=None, tolerances=None):
    """Compare runs stage by stage (SPEC §5); ``runs`` are :class:`Run` objects or paths.
    Returns a :class:`gem.compare.Comparison` (``.metrics``, ``.failures``, ``.passed``)."""
    from gem import compare as _compare

    runs = [r if isinstance(r, Run) else read_run(r) for r in runs]
    if reference is not None and not isinstance(reference, Run):
        reference = read_run(reference)
    return _compare.compare_runs(runs, reference=reference, tolerances=tolerances)


def stage_targets(scene, overrides=()):
    """The stage targets every engine loads through (a DataFrame)."""
    from gem.loadpath import stage_targets as _targets

    return _targets(_scene(scene, overrides))
