"""gem-workbench: a reference quasi-static granular element method and its cross-checks.

Public API (see :mod:`gem.api`): ``load_scene``, ``run``, ``read_run``, ``compare_runs``,
``stage_targets``, ``write_report``, and the report figures ``plot_fig3``, ``plot_fig4``,
``plot_fig5``, ``plot_differences``. Imported lazily so that ``gemwb`` starts fast.
"""

__version__ = "0.1.0"

_API = {
    "load_scene": "gem.api", "run": "gem.api", "read_run": "gem.api", "compare_runs": "gem.api",
    "stage_targets": "gem.api", "Scene": "gem.api", "Run": "gem.api",
    "write_report": "gem.compare",
    "plot_fig3": "gem.report", "plot_fig4": "gem.report", "plot_fig5": "gem.report",
    "plot_differences": "gem.report",
}

__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'gem' has no attribute {name!r}")
