"""Tolerance files: schema, loading, and the lookup of one metric's bound.

Layout of a tolerance file (the committed one is ``gem/compare/tolerances.toml``):
``[<kind>.<part>]`` tables, where kind is ``<engine>_vs_<reference engine>`` (e.g.
``gem_vs_gem``, ``yade_vs_gem``) or the generic ``dem_vs_gem`` for any DEM engine, and part
is one of :data:`PARTS`. Keys are metric names or fnmatch patterns (``"*_rel_max"``);
values are ``{max = x | min = x, justification = "…"}``. The most specific kind wins;
within a table an exact key wins over patterns, patterns are tried in file order.
"""

from __future__ import annotations

import fnmatch
import math
from pathlib import Path

import numpy as np
import pandas as pd

from gem.core.constants import DEM_ENGINES
from gem.core.errors import BadInput

PARTS = ("pre_slip", "whole", "slip", "end", "effort")


def default_tolerances_path() -> Path:
    """The committed tolerances: package data beside this module (shipped in the wheel)."""
    return Path(__file__).with_name("tolerances.toml")


# --------------------------------------------------------------------------- tolerances


def load_tolerances(path=None) -> dict:
    """Read and check a tolerance file (default: the committed ``gem/compare/tolerances.toml``).

    Layout: ``[<kind>.<part>]`` tables (kind e.g. ``gem_vs_gem``, ``dem_vs_gem``,
    ``yade_vs_gem``; part one of :data:`PARTS`) whose keys are metric names or fnmatch
    patterns (``"*_rel_max"``) and whose values are ``{max = x | min = x, justification = "…"}``.
    Returns the parsed dict with ``"_source"`` set to the file path.
    """
    from gem.core.scene import read_toml

    path = Path(path) if path is not None else default_tolerances_path()
    data = read_toml(path, "tolerance file")
    check_tolerances(data, path)
    data["_source"] = str(path)
    return data


def check_tolerances(data: dict, file=None) -> None:
    for kind, table in data.items():
        if kind.startswith("_"):
            continue
        if not isinstance(table, dict):
            raise BadInput(
                "top-level entries must be tables [<kind>]", file=file, key=kind, value=table
            )
        for part, entries in table.items():
            if part in ("description", "provisional"):
                continue
            if part not in PARTS:
                raise BadInput(
                    f"unknown part (choose {', '.join(PARTS)})",
                    file=file,
                    key=f"{kind}.{part}",
                    value=entries,
                )
            if not isinstance(entries, dict):
                raise BadInput(
                    "must be a table of metrics", file=file, key=f"{kind}.{part}", value=entries
                )
            for name, e in entries.items():
                key = f"{kind}.{part}.{name}"
                if not isinstance(e, dict) or not ({"max", "min"} & set(e)):
                    raise BadInput(
                        "must be {max = x} or {min = x} with a justification",
                        file=file,
                        key=key,
                        value=e,
                    )
                if not str(e.get("justification", "")).strip():
                    raise BadInput(
                        "every tolerance needs a justification string", file=file, key=key, value=e
                    )
                for b in ("max", "min"):
                    if b in e and not (
                        isinstance(e[b], (int, float))
                        and not isinstance(e[b], bool)
                        and math.isfinite(e[b])
                    ):
                        raise BadInput(
                            "bound must be a finite number", file=file, key=f"{key}.{b}", value=e[b]
                        )
                unknown = set(e) - {"max", "min", "justification", "provisional"}
                if unknown:
                    raise BadInput(
                        f"unknown field(s) {sorted(unknown)}", file=file, key=key, value=e
                    )


def tolerance_kinds(engine: str, ref_engine: str) -> list[str]:
    """Tables consulted for a run of ``engine`` against ``ref_engine``, most specific last."""
    kinds = []
    group = lambda e: "dem" if e in DEM_ENGINES else e  # noqa: E731
    generic = f"{group(engine)}_vs_{group(ref_engine)}"
    specific = f"{engine}_vs_{ref_engine}"
    if generic != specific:
        kinds.append(generic)
    kinds.append(specific)
    return kinds


def find_tolerance(tolerances: dict, engine: str, ref_engine: str, part: str, metric: str):
    """(entry, key) for a metric: the most specific kind wins; within a table an exact key
    wins over patterns, patterns are tried in file order."""
    found = (None, "")
    for kind in tolerance_kinds(engine, ref_engine):
        table = (tolerances.get(kind) or {}).get(part) or {}
        if metric in table:
            found = (table[metric], f"{kind}.{part}.{metric}")
            continue
        for pat, e in table.items():
            if fnmatch.fnmatchcase(metric, pat):
                found = (e, f"{kind}.{part}.{pat}")
                break
    return found


def apply_tolerances(df: pd.DataFrame, tolerances: dict, ref_engine: str) -> list[str]:
    failures = []
    tol, bound, passed, keys = [], [], [], []
    for _, r in df.iterrows():
        e, key = find_tolerance(tolerances, r["engine"], ref_engine, r["part"], r["metric"])
        if e is None:
            tol.append(np.nan)
            bound.append("")
            passed.append("")
            keys.append("")  # noqa: E702
            continue
        v = r["value"]
        ok = True
        txt = []
        if "max" in e:
            ok &= bool(np.isfinite(v) and abs(v) <= e["max"])
            txt.append(f"|value| <= {e['max']:g}")
        if "min" in e:
            ok &= bool(np.isfinite(v) and v >= e["min"])
            txt.append(f"value >= {e['min']:g}")
        tol.append(float(e["max"] if "max" in e else e["min"]))
        bound.append(" and ".join(txt))
        passed.append("PASS" if ok else "FAIL")
        keys.append(key)
        if not ok:
            failures.append(
                f"{r['run']} [{r['engine']}]: {r['part']} {r['metric']} = {v:.6g} violates "
                f"{' and '.join(txt)} ({key})"
            )
    df["tolerance"], df["bound"], df["passed"], df["tolerance_key"] = tol, bound, passed, keys
    return failures
