"""Engines: ``gem`` (the reference, in-process) and the DEM adapters ``yade``, ``liggghts``.

``run(scene, engine, out_dir)`` is the one entry point: it validates nothing itself (the
scene is already validated), runs the engine and writes the run directory through
:func:`gem.core.rundir.write_run`.
"""

from __future__ import annotations

import datetime as _dt
import functools
import importlib
import platform
import sys
from pathlib import Path

from gem import __version__ as WORKBENCH_VERSION
from gem.core.blas import libraries
from gem.core.constants import ENGINES  # noqa: F401  (re-exported: gem.engines.ENGINES)


def adapter(name: str):
    if name not in ENGINES:
        from gem.core.errors import BadInput

        raise BadInput(f"unknown engine (choose {', '.join(ENGINES)})", key="--engine", value=name)
    return importlib.import_module(f"gem.engines.{name}")


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def platform_info() -> dict:
    """The machine and numerical libraries a run's last bits depend on: OpenBLAS picks its
    kernels by CPU (``architecture``), and on an AVX2 CPU the generators and GEM's runs
    differ from ones made with AVX-512 in the last bits (docs/decisions.md §11)."""
    try:
        blas = libraries()
    except Exception as exc:  # a diagnostic: its failure must not stop a run
        blas = [{"error": f"{type(exc).__name__}: {exc}"}]
    cached = _machine_and_versions()  # copied: a meta dict may be changed by its caller
    return {**cached, "libraries": dict(cached["libraries"]), "blas": blas}


@functools.lru_cache(maxsize=1)
def _machine_and_versions() -> dict:
    """CPU model and library versions, read once per process (importlib.metadata: 5.6 ms,
    a seventh of a coarse fcc14 run, if read at every run)."""
    from importlib import metadata

    cpu = ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(
                (ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), ""
            )
    except OSError:
        pass
    versions = {}
    for name in ("numpy", "scipy", "numba", "pandas", "pyarrow", "pypardiso"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return {"machine": platform.machine(), "cpu": cpu, "libraries": versions}


def base_meta(scene, engine: str, engine_version: str, settings: dict) -> dict:
    """The part of meta.json every engine writes (docs/formats.md §3)."""
    import hashlib

    packing_bytes = scene.packing_path.read_bytes()
    return {
        "packing_file": scene.packing_path.name,
        "packing_sha256": hashlib.sha256(packing_bytes).hexdigest(),
        # sphere count (data rows of the packing CSV): the output.contacts rule needs it
        "n_spheres": sum(1 for ln in packing_bytes.splitlines()[1:] if ln.strip()),
        "engine": engine,
        "engine_version": engine_version,
        "workbench_version": WORKBENCH_VERSION,
        "python": platform.python_version(),
        "platform": platform_info(),
        "scene_name": scene.name,
        "scene_file": str(scene.source),
        "overrides": list(scene.overrides),
        "scene": scene.resolved(),
        "settings": settings,
        "command_line": list(sys.argv),
        "start_time": now_iso(),
    }


def run(scene, engine: str, out_dir, *, progress: bool | None = None) -> Path:
    """Run ``scene`` on ``engine`` and write the run directory ``out_dir``; returns its path."""
    mod = adapter(engine)
    if engine == "gem":
        return mod.run_to_dir(scene, Path(out_dir), progress=progress)
    from gem.engines.dem import run_dem

    return run_dem(scene, mod, Path(out_dir), progress=progress)
