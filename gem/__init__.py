"""gem-workbench: a reference quasi-static granular element method and its cross-checks."""

__version__ = "0.1.0"
