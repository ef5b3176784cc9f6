"""The process's BLAS libraries, found by threadpoolctl and kept while no module is imported.

threadpoolctl finds them by scanning every loaded shared library and loading each match
(4 ms here, a tenth of a coarse fcc14 run when done twice a run). A BLAS is loaded by
importing the extension module that links it (numpy, scipy.linalg, pypardiso's MKL), so
the scan is redone only when the number of imported modules has changed since the last.
"""

from __future__ import annotations

import sys

_cached = None  # (len(sys.modules) when scanned, the controller)


def controller():
    """A threadpoolctl ``ThreadpoolController`` of the libraries loaded now."""
    global _cached
    key = len(sys.modules)
    if _cached is None or _cached[0] != key:
        from threadpoolctl import ThreadpoolController

        _cached = (len(sys.modules), ThreadpoolController())  # after its own import
    return _cached[1]


def libraries() -> list[dict]:
    """Each BLAS loaded: its API, version, OpenBLAS's kernel ``architecture``, file."""
    keys = ("internal_api", "version", "architecture", "filepath")
    return [
        {k: lib.get(k) for k in keys}
        for lib in controller().info()
        if lib.get("user_api") == "blas"
    ]
