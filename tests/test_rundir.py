"""The one run-directory writer: complete or absent, repr-exact, never NaN.

- a written run reads back with identical floats (``%.17g``);
- a write that fails half-way (a NaN in a column) leaves no directory and no temp files;
- rewriting an existing run replaces it whole;
- ``contacts.parquet`` is byte-identical for identical data (no timestamps in it).
"""

import json

import numpy as np
import pandas as pd
import pytest

from gem.core.records import CONTACT_COLUMNS, STAGE_COLUMNS
from gem.core.rundir import read_run, write_run


def tables(x=0.1):
    stages = pd.DataFrame(
        [
            {
                c: (x if c not in ("phase", "effort") else ("shear" if c == "phase" else 3))
                for c in STAGE_COLUMNS
            }
        ]
    )
    stages = stages.rename(columns={"effort": "iterations"})
    stages["mu_sigma"] = np.nan  # undefined (isotropic) is allowed, written empty
    contacts = pd.DataFrame([{c: 1.0 / 3.0 for c in CONTACT_COLUMNS}])
    contacts["stage"] = 1
    return stages, contacts


def test_round_trip_exact(tmp_path):
    stages, contacts = tables(0.1 + 0.2)
    write_run(tmp_path / "r", stages, contacts, {"engine": "gem", "x": 0.1 + 0.2})
    run = read_run(tmp_path / "r")
    assert run.stages["sx"].iloc[0] == 0.1 + 0.2
    assert run.contacts["fn"].iloc[0] == 1.0 / 3.0
    assert run.meta["x"] == 0.1 + 0.2
    assert np.isnan(run.stages["mu_sigma"].iloc[0])
    assert "nan" not in (tmp_path / "r" / "stages.csv").read_text().lower()


def test_failed_write_leaves_nothing(tmp_path):
    stages, contacts = tables()
    stages["sx"] = np.nan
    with pytest.raises(ValueError, match="non-finite stages.sx"):
        write_run(tmp_path / "r", stages, contacts, {})
    assert list(tmp_path.iterdir()) == []
    stages, contacts = tables()
    with pytest.raises(ValueError, match="meta.json"):
        write_run(tmp_path / "r", stages, contacts, {"bad": float("inf")})
    assert list(tmp_path.iterdir()) == []


def test_rewrite_replaces_whole_run(tmp_path):
    stages, contacts = tables()
    write_run(tmp_path / "r", stages, contacts, {"v": 1}, files={"extra.txt": "old"})
    write_run(tmp_path / "r", stages, contacts, {"v": 2})
    assert json.loads((tmp_path / "r" / "meta.json").read_text())["v"] == 2
    assert not (tmp_path / "r" / "extra.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_contacts_file_deterministic(tmp_path):
    stages, contacts = tables()
    write_run(tmp_path / "a", stages, contacts, {})
    write_run(tmp_path / "b", stages, contacts, {})
    assert (tmp_path / "a" / "contacts.parquet").read_bytes() == (
        tmp_path / "b" / "contacts.parquet"
    ).read_bytes()
