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


def _edit_stages(run_dir, edit):
    df = edit(pd.read_csv(run_dir / "stages.csv"))
    df.to_csv(run_dir / "stages.csv", index=False)


CORRUPTIONS = {
    # what was done to a good run directory -> (the file named, a phrase of the message)
    "meta not JSON": (
        lambda d: (d / "meta.json").write_text("{bad json"),
        "meta.json",
        "not valid JSON",
    ),
    "meta a list": (lambda d: (d / "meta.json").write_text("[1, 2]"), "meta.json", "object"),
    "stages empty": (lambda d: (d / "stages.csv").write_text(""), "stages.csv", "stages table"),
    "column missing": (
        lambda d: _edit_stages(d, lambda df: df.drop(columns=["sz"])),
        "stages.csv",
        "sz = None: missing column",
    ),
    "NaN strain": (
        lambda d: _edit_stages(d, lambda df: df.assign(ez=np.nan)),
        "stages.csv",
        "ez at row 0 = nan: not finite",
    ),
    "text in a number column": (
        lambda d: _edit_stages(d, lambda df: df.assign(ez="abc")),
        "stages.csv",
        "ez at row 0 = 'abc': not a number",
    ),
    "contacts not Parquet": (
        lambda d: (d / "contacts.parquet").write_bytes(b"garbage"),
        "contacts.parquet",
        "not a contacts table",
    ),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_a_corrupt_run_directory_is_bad_input_naming_the_file(tmp_path, name):
    """A run directory written by write_run, then damaged by hand: reading it (stages and
    meta at once, contacts when first used) raises BadInput naming the file and, in a table,
    the column and row — never a pandas/pyarrow/json traceback, and never a NaN strain that a
    comparison would silently skip (`gemwb compare` passed a run whose ez had a NaN)."""
    from gem.core.errors import BadInput

    stages, contacts = tables()
    run_dir = write_run(tmp_path / "r", stages, contacts, {"engine": "gem"})
    damage, file, phrase = CORRUPTIONS[name]
    damage(run_dir)
    with pytest.raises(BadInput) as err:
        read_run(run_dir).contacts
    assert file in str(err.value) and phrase in str(err.value), str(err.value)


def test_a_run_without_stages_still_reads(tmp_path):
    """A run that ended before its first stage writes the header only: it reads (0 rows)."""
    stages, contacts = tables()
    run_dir = write_run(tmp_path / "r", stages.iloc[:0], contacts.iloc[:0], {"engine": "gem"})
    assert len(read_run(run_dir).stages) == 0


def committed_stage_files():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    return sorted(root.glob("reference_runs/runs/**/stages.csv")) + sorted(
        root.glob("reports/verify/**/stages.csv")
    )


def test_stages_csv_is_pandas_to_csv_byte_for_byte():
    """The writer's own CSV text equals ``DataFrame.to_csv(index=False, float_format="%.17g",
    na_rep="")`` on every committed stages table (GEM, YADE, LIGGGHTS) and on tables with
    -0.0, NaN, subnormals, booleans, float32, text that pandas must quote and no rows."""
    from gem.core.rundir import FLOAT_FORMAT, stages_csv_text, table_columns

    def pandas_text(df):
        return df.to_csv(index=False, float_format=FLOAT_FORMAT, na_rep="")

    files = committed_stage_files()
    assert len(files) > 20
    for f in files:
        df = pd.read_csv(f)
        assert stages_csv_text(table_columns(df)) == pandas_text(df), f
    odd = pd.DataFrame(
        {
            "a": [1.0, -0.0, np.nan, 1e-300, 5e-324, 1e300, 0.1],
            "b": np.arange(7),
            "c": [True, False] * 3 + [True],
            "d": list("xyzwvut"),
            "e": np.full(7, np.nan),
            "f": np.array([0.1] * 7, np.float32),
        }
    )
    quoted = odd.assign(d=["x,y", "", 'q"', None, "v", "line\nbreak", "t"])
    for df in (odd, quoted, odd.iloc[:0], pd.DataFrame(columns=["a", "b"])):
        assert stages_csv_text(table_columns(df)) == pandas_text(df)
