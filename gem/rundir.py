"""The one run-directory writer and reader (SPEC §4).

A run directory holds ``stages.csv``, ``contacts.csv.gz``, ``meta.json`` and, for DEM
engines, the engine's script and raw log. It is written into a temporary sibling and
renamed into place, so an interrupted or failed run leaves nothing half-written, and it
refuses to write a NaN or infinity anywhere (loss of stability is recorded in
``meta.json``, never as garbage numbers).
"""
from __future__ import annotations

import gzip
import io
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from gem.records import CONTACT_COLUMNS, STAGE_COLUMNS

FLOAT_FORMAT = "%.17g"  # repr-exact: slip tests and stress recomputation from files match memory
# Columns allowed to be empty (undefined, not NaN-as-number): see measures.mu_sigma.
MAY_BE_EMPTY = {"mu_sigma"}


@dataclass
class Run:
    path: Path
    stages: pd.DataFrame
    contacts: pd.DataFrame
    meta: dict

    @property
    def engine(self) -> str:
        return self.meta.get("engine", "?")


def stage_columns(stages: pd.DataFrame) -> list[str]:
    effort = "iterations" if "iterations" in stages.columns else "steps"
    cols = [effort if c == "effort" else c for c in STAGE_COLUMNS]
    return cols + [c for c in stages.columns if c not in cols]


def _check_finite(df: pd.DataFrame, what: str) -> None:
    for col in df.columns:
        if col in MAY_BE_EMPTY or not pd.api.types.is_numeric_dtype(df[col]):
            continue
        vals = df[col].to_numpy(dtype=float)
        bad = ~np.isfinite(vals)
        if bad.any():
            raise ValueError(f"refusing to write non-finite {what}.{col} at row {int(np.flatnonzero(bad)[0])}")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _finite_json(o):
    if isinstance(o, float) and not math.isfinite(o):
        raise ValueError("refusing to write a non-finite number into meta.json")
    if isinstance(o, dict):
        for v in o.values():
            _finite_json(v)
    if isinstance(o, (list, tuple)):
        for v in o:
            _finite_json(v)


def write_run(out_dir, stages: pd.DataFrame, contacts: pd.DataFrame, meta: dict, files: dict | None = None) -> Path:
    """Write a complete run directory atomically; ``files`` maps names to Paths or text/bytes."""
    out_dir = Path(out_dir).resolve()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stages = stages[stage_columns(stages)] if len(stages) else pd.DataFrame(columns=stage_columns(stages))
    contacts = contacts[CONTACT_COLUMNS] if len(contacts) else pd.DataFrame(columns=CONTACT_COLUMNS)
    _check_finite(stages, "stages")
    _check_finite(contacts, "contacts")
    meta_json = json.loads(json.dumps(meta, default=_json_default))
    _finite_json(meta_json)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        stages.to_csv(tmp / "stages.csv", index=False, float_format=FLOAT_FORMAT, na_rep="")
        buf = io.StringIO()
        contacts.to_csv(buf, index=False, float_format=FLOAT_FORMAT)
        # mtime=0 so identical runs give byte-identical files (regression diffs stay quiet)
        with open(tmp / "contacts.csv.gz", "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as gz:
            gz.write(buf.getvalue().encode())
        (tmp / "meta.json").write_text(json.dumps(meta_json, indent=2, sort_keys=True) + "\n")
        for name, content in (files or {}).items():
            target = tmp / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(content, Path):
                if content.is_dir():
                    shutil.copytree(content, target)
                else:
                    shutil.copyfile(content, target)
            elif isinstance(content, bytes):
                target.write_bytes(content)
            else:
                target.write_text(content)
        os.chmod(tmp, 0o755)
        if out_dir.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old.", dir=out_dir.parent))
            os.rename(out_dir, old / "x")
            os.rename(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def read_run(path) -> Run:
    """Read a run directory back as DataFrames (``stages``, ``contacts``) and a dict (``meta``)."""
    from gem.errors import BadInput

    path = Path(path)
    for name in ("stages.csv", "contacts.csv.gz", "meta.json"):
        if not (path / name).is_file():
            raise BadInput(f"not a run directory: {name} missing", file=path)
    stages = pd.read_csv(path / "stages.csv")
    contacts = pd.read_csv(path / "contacts.csv.gz")
    meta = json.loads((path / "meta.json").read_text())
    return Run(path=path, stages=stages, contacts=contacts, meta=meta)
