"""Contacts at scale: Parquet run files and the ``output.contacts`` recording rule.

- contacts.parquet round-trips every float bit for bit (float64, zstd) and keeps the int
  columns int64; run directories written before it (contacts.csv.gz) read back the same;
- ``records_contacts`` decides per stage: all / none / every:K / slip / auto (all below
  1000 spheres, slip stages otherwise), and the one writer applies it to any engine's
  table, recording what it did in meta.json;
- a bad ``output.contacts`` value is one line naming file, key and value, exit 2.
"""

from __future__ import annotations

import gzip
import json

import numpy as np
import pandas as pd
import pytest

from conftest import FCC14
from gem.cli import main as gemwb
from gem.core.records import CONTACT_COLUMNS, STAGE_COLUMNS, records_contacts
from gem.core.rundir import read_run, write_run


def _stages(n_stages, onsets):
    rows = []
    for s in range(1, n_stages + 1):
        row = {c: 0.5 for c in STAGE_COLUMNS if c not in ("phase", "effort")}
        row.update(stage=s, phase="shear", iterations=2, n_slip_onsets=onsets.get(s, 0))
        rows.append(row)
    return pd.DataFrame(rows)


def _contacts(n_stages, per_stage=5, seed=0):
    """Random floats over the whole float64 range of magnitudes (bit patterns matter)."""
    rng = np.random.default_rng(seed)
    m = n_stages * per_stage
    df = pd.DataFrame(
        {c: rng.standard_normal(m) * 10.0 ** rng.integers(-300, 300, m) for c in CONTACT_COLUMNS}
    )
    df["stage"] = np.repeat(np.arange(1, n_stages + 1), per_stage)
    df["id1"] = rng.integers(0, 10**6, m)
    df["id2"] = df["id1"] + 1 + rng.integers(0, 10**6, m)
    df["sliding"] = rng.integers(0, 2, m)
    return df


def _meta(rule, n_spheres):
    return {"engine": "test", "n_spheres": n_spheres, "scene": {"output": {"contacts": rule}}}


def test_parquet_round_trip_is_bit_exact(tmp_path):
    """Every float column reads back with the same bits (float64) and every int column as
    int64 with the same values; the file is contacts.parquet and no CSV is written."""
    st, c = _stages(4, {}), _contacts(4)
    write_run(tmp_path / "r", st, c, {"engine": "test"})
    assert (tmp_path / "r" / "contacts.parquet").is_file()
    assert not (tmp_path / "r" / "contacts.csv.gz").exists()
    back = read_run(tmp_path / "r").contacts
    assert list(back.columns) == CONTACT_COLUMNS
    for col in CONTACT_COLUMNS:
        want = c[col].to_numpy()
        got = back[col].to_numpy()
        assert got.dtype == (np.int64 if col in ("stage", "id1", "id2", "sliding") else np.float64)
        assert np.array_equal(
            got.view(np.uint64) if got.dtype == np.float64 else got,
            want.view(np.uint64) if want.dtype == np.float64 else want,
        ), col


def test_legacy_csv_gz_run_is_read(tmp_path):
    """A run directory from before Parquet (contacts.csv.gz, %.17g floats) reads back
    with the same values as the Parquet one written from the same table."""
    st, c = _stages(3, {}), _contacts(3)
    write_run(tmp_path / "new", st, c, {"engine": "test"})
    old = tmp_path / "old"
    old.mkdir()
    for name in ("stages.csv", "meta.json"):
        (old / name).write_bytes((tmp_path / "new" / name).read_bytes())
    with gzip.open(old / "contacts.csv.gz", "wt") as fh:
        c.to_csv(fh, index=False, float_format="%.17g")
    a, b = read_run(tmp_path / "new").contacts, read_run(old).contacts
    pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_missing_contacts_file_is_bad_input(tmp_path):
    from gem.core.errors import BadInput

    write_run(tmp_path / "r", _stages(1, {}), _contacts(1), {"engine": "test"})
    (tmp_path / "r" / "contacts.parquet").unlink()
    with pytest.raises(BadInput, match="contacts.parquet"):
        read_run(tmp_path / "r")


@pytest.mark.parametrize(
    "rule, n_spheres, expected",
    [
        ("all", 10**5, [1, 2, 3, 4, 5, 6]),
        ("none", 10, []),
        ("every:2", 10, [2, 4, 6]),
        ("every:1", 10**5, [1, 2, 3, 4, 5, 6]),
        ("slip", 10, [2, 5]),
        ("auto", 999, [1, 2, 3, 4, 5, 6]),  # below 1000 spheres: all
        ("auto", 1000, [2, 5]),  # from 1000 spheres: slip stages
    ],
)
def test_selection_rules(rule, n_spheres, expected):
    """Stages 1..6 with slip events at stages 2 (3 onsets) and 5 (1 onset)."""
    onsets = {2: 3, 5: 1}
    got = [s for s in range(1, 7) if records_contacts(rule, s, onsets.get(s, 0), n_spheres)]
    assert got == expected


def test_writer_applies_the_rule(tmp_path):
    """The writer keeps exactly the contacts of the recorded stages, keeps every stage
    row, and says in meta.json what it recorded."""
    st, c = _stages(6, {2: 3, 5: 1}), _contacts(6)
    write_run(tmp_path / "r", st, c, _meta("auto", 5000))
    run = read_run(tmp_path / "r")
    assert sorted(set(run.contacts["stage"])) == [2, 5]
    assert len(run.contacts) == 2 * 5
    assert len(run.stages) == 6
    rec = json.loads((tmp_path / "r" / "meta.json").read_text())["contacts_recorded"]
    assert rec == {"rule": "auto", "resolved": "slip", "n_stages": 2, "all_stages": False}
    write_run(tmp_path / "n", st, c, _meta("none", 10))
    assert len(read_run(tmp_path / "n").contacts) == 0


def test_gem_run_records_by_rule(tmp_path):
    """A real GEM run of fcc14 (isotropic to p0, 5 shear stages) with every:3 records
    contacts exactly at stages 3, 6, ... and its stage rows are those of the full run."""
    from gem.core.scene import load_scene
    from gem.engines import run

    sets = ["loading.max_stages=5", "loading.iso_increment=1.0"]
    full = read_run(run(load_scene(FCC14, sets), "gem", tmp_path / "full", progress=False))
    every = read_run(
        run(
            load_scene(FCC14, sets + ["output.contacts=every:3"]),
            "gem",
            tmp_path / "e",
            progress=False,
        )
    )
    stages = full.stages["stage"].tolist()
    assert sorted(set(every.contacts["stage"])) == [s for s in stages if s % 3 == 0]
    assert sorted(set(full.contacts["stage"])) == stages  # fcc14: 14 spheres, auto = all
    cols = ["stage", "sx", "sy", "sz", "ex", "ey", "ez", "n_sliding", "n_slip_onsets"]
    pd.testing.assert_frame_equal(full.stages[cols], every.stages[cols])
    kept = full.contacts[full.contacts["stage"] % 3 == 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(kept, every.contacts.reset_index(drop=True))


@pytest.mark.parametrize("value", ["every:0", "every:x", "some", "every:", "ALL"])
def test_bad_rule_exits_2_naming_the_key(value, capsys):
    rc = gemwb(["check", str(FCC14), "--set", f"output.contacts={value}"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "output.contacts" in err and value in err and "fcc14.toml" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_slip_rule_keeps_onsets_exact(tmp_path):
    """fcc14 μσ = −1 to shear stage 30 (first slip at stage 108 = shear stage 24):
    recorded with output.contacts = slip, the run keeps contacts only at stages with a
    slip event, yet every contact's onset stage and the first slip read from it equal
    those of the fully recorded run, and comparing the two runs passes at gem_vs_gem
    tolerances (the strains are the same numbers)."""
    from gem.compare.metrics import slip_data
    from gem.core.scene import load_scene
    from gem.engines import run
    from gem.api import compare_runs

    sets = ["loading.max_stages=30"]
    full = read_run(run(load_scene(FCC14, sets), "gem", tmp_path / "full", progress=False))
    slip = read_run(
        run(
            load_scene(FCC14, sets + ["output.contacts=slip"]),
            "gem",
            tmp_path / "s",
            progress=False,
        )
    )
    with_events = full.stages.loc[full.stages["n_slip_onsets"] > 0, "stage"].tolist()
    assert with_events and sorted(set(slip.contacts["stage"])) == with_events
    a, b = slip_data(full), slip_data(slip)
    assert a.onset == b.onset and len(a.onset) > 0
    assert a.first_slip() == b.first_slip() == 108
    assert compare_runs([slip], reference=full).passed
