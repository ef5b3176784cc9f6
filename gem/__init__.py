"""gem-workbench: a reference quasi-static granular element method and its cross-checks.

Public API (see :mod:`gem.api`): ``Packing``, ``fcc14``, ``Scene`` (``Scene.from_dict``),
``load_scene``, ``run``, ``run_to``, ``Run``, ``read_run``, ``compare_runs``, ``stage_targets``,
``write_report``, and the report figures ``plot_fig3``, ``plot_fig4``, ``plot_fig5``,
``plot_differences``, and ``sweep_grid`` (a parameter grid on Dask, docs/sweeps.md).
Imported lazily so that ``gemwb`` starts fast.
"""

__version__ = "0.1.0"

_API = {
    "load_scene": "gem.api",
    "run": "gem.api",
    "run_to": "gem.api",
    "read_run": "gem.api",
    "compare_runs": "gem.api",
    "stage_targets": "gem.api",
    "Scene": "gem.api",
    "Run": "gem.api",
    "Packing": "gem.api",
    "fcc14": "gem.api",
    "write_report": "gem.report.markdown",
    "plot_fig3": "gem.report.figures",
    "plot_fig4": "gem.report.figures",
    "plot_fig5": "gem.report.figures",
    "plot_differences": "gem.report.figures",
    "sweep_grid": "gem.studies.sweep",
}

__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'gem' has no attribute {name!r}")
