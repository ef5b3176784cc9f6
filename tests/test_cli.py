"""Every ``gemwb`` subcommand on a tiny scene, and the defects of issue 11 found there.

The tiny scene is the rotated octahedron of conftest (one internal sphere caged by six
boundary spheres, kn = 100, kt = 70, 25°), p0 = 1 reached in 4 isotropic stages of 0.25,
then 3 triaxial stages of Δσz = 0.05: 7 stages, well under a second on GEM.

Each subcommand must exit 0 on valid input and 2 (one line on stderr naming the file,
key or value; no traceback) on bad input. ``cli.main`` is called in-process: an exception
other than the two the CLI maps to exit codes escapes it and fails the test, so "no
traceback" is checked by the call itself.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from conftest import FCC14, have, rotated_octahedron, write_scene
from gem import cli


@pytest.fixture
def tiny(tmp_path) -> Path:
    return write_scene(tmp_path, rotated_octahedron(1.0), name="tiny", max_stages=3)


def run_cli(*argv) -> int:
    return cli.main([str(a) for a in argv])


def assert_bad_input(rc: int, capsys, *needles) -> str:
    """Exit 2 with one 'gemwb: error:' line naming every needle, and no traceback."""
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("gemwb: error:"), err
    for needle in needles:
        assert str(needle) in lines[0], (needle, err)
    return lines[0]


# ----------------------------------------------------------------------------- pack


def test_pack_fcc14(tmp_path, capsys):
    """Problem: `gemwb pack fcc14 -o F`. Answer: exit 0, a 14-sphere CSV with 8 boundary."""
    out = tmp_path / "fcc14.csv"
    assert run_cli("pack", "fcc14", "-o", out) == 0
    df = pd.read_csv(out)
    assert len(df) == 14 and (df["role"] == "boundary").sum() == 8


def test_pack_bad_diameter_is_exit_2(tmp_path, capsys):
    """A diameter for random141 (which draws its own) is refused naming --diameter."""
    rc = run_cli("pack", "random141", "--diameter", "0.1", "-o", tmp_path / "r.csv")
    assert_bad_input(rc, capsys, "--diameter")
    assert not (tmp_path / "r.csv").exists()


def test_pack_into_a_directory_is_exit_2_before_generating(tmp_path, capsys, monkeypatch):
    """Defect: `gemwb pack random --n 50 -o DIR` generated the packing (minutes at 10^5),
    then failed naming DIR.tmp, and left DIR.tmp written beside it. Answer: exit 2 naming
    DIR before any generation; nothing written."""
    from gem.packings import random as random_packing

    def never(*args, **kwargs):
        raise AssertionError("generated before the output was checked")

    monkeypatch.setattr(random_packing, "generate_large", never)
    out = tmp_path / "packings"
    out.mkdir()
    rc = run_cli("pack", "random", "--n", "50", "--seed", "1", "-o", out)
    assert_bad_input(rc, capsys, out, "is a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["packings"]
    assert not any(out.iterdir())


def test_a_failed_packing_write_leaves_no_temporary_file(tmp_path):
    """write_packing writes a temporary file and renames it; when the rename fails (the
    target is a directory) the error reaches the caller and no temporary file is left."""
    from gem.core.packing import write_packing
    from gem.packings.lattice import fcc14

    target = tmp_path / "taken"
    target.mkdir()
    with pytest.raises(OSError):
        write_packing(fcc14(0.02), target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


# ----------------------------------------------------------------------------- check


def test_check_prints_the_resolved_scene(tiny, capsys):
    assert run_cli("check", tiny) == 0
    out = capsys.readouterr().out
    assert "valid" in out and "[gem]" in out and "max_stages = 3" in out


@pytest.mark.parametrize(
    "item, needles",
    [
        ("nosuch.key=17", ("nosuch.key", "'17'", "unknown key")),
        ("contact=17", ("contact", "'17'", "is a table")),
        ("=17", ("=17", "--set needs KEY=VALUE")),
    ],
)
def test_check_bad_set_names_key_and_value(tiny, capsys, item, needles):
    """A --set of an unknown key or of a table names the value given (it said None), and an
    empty key asks for KEY=VALUE (it said 'unknown key' of an empty name)."""
    rc = run_cli("check", tiny, "--set", item)
    assert_bad_input(rc, capsys, tiny.name, *needles)


def test_check_bad_value_is_exit_2(tiny, capsys):
    rc = run_cli("check", tiny, "--set", "contact.kn=-1")
    assert_bad_input(rc, capsys, "contact.kn")


def test_non_utf8_packing_is_exit_2_naming_the_file(tiny, capsys):
    """Defect 2: a packing file of binary bytes gave a UnicodeDecodeError traceback and
    exit 1. Answer: exit 2, one line naming the packing file."""
    packing = tiny.with_name("tiny.csv")
    packing.write_bytes(b"id,x,y,z,radius,role\n0,\xff\xfe\x00\x81,0,0,1,boundary\n")
    rc = run_cli("check", tiny)
    assert_bad_input(rc, capsys, packing.name, "UTF-8")


# ----------------------------------------------------------------------------- run


def test_run_gem_writes_a_run_directory(tiny, tmp_path, capsys):
    """Problem: the tiny scene on GEM. Answer: exit 0; 7 converged stages (4 isotropic +
    3 shear) in stages.csv and a meta.json naming the engine."""
    out = tmp_path / "run"
    assert run_cli("run", tiny, "-o", out) == 0
    st = pd.read_csv(out / "stages.csv")
    assert len(st) == 7 and (st["converged"] == 1).all()
    assert json.loads((out / "meta.json").read_text())["engine"] == "gem"


def test_run_gem_imports_no_pandas(tiny, tmp_path):
    """Problem: `gemwb run` of the tiny scene on GEM in a fresh interpreter. Answer: its
    summary line, and pandas never imported (a GEM run writes its directory from arrays;
    pandas was 0.25 s of the command's start-up: docs/decisions.md §20)."""
    import subprocess
    import sys

    code = (
        "import sys; from gem import cli; rc = cli.main(sys.argv[1:]); "
        "print('pandas imported' if 'pandas' in sys.modules else 'no pandas'); sys.exit(rc)"
    )
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-c", code, "run", str(tiny), "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "tiny [gem]: 7 stages" in r.stdout and r.stdout.split()[-2:] == ["no", "pandas"]
    assert len(pd.read_csv(out / "stages.csv")) == 7


def test_run_refuses_an_existing_directory(tiny, tmp_path, capsys):
    """Defect 5: `gemwb run … -o DIR` silently replaced DIR. Answer: an existing DIR is
    refused (exit 2 naming it, --overwrite suggested) and left untouched."""
    out = tmp_path / "old"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc = run_cli("run", tiny, "-o", out)
    assert_bad_input(rc, capsys, out, "--overwrite")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "mine"


def test_overwrite_replaces_a_run_directory_only(tiny, tmp_path, capsys):
    """Defect 5: --overwrite replaces an existing run directory, but a directory that is
    not a run directory (no meta.json and stages.csv) is never removed, even then."""
    out = tmp_path / "run"
    assert run_cli("run", tiny, "-o", out) == 0
    (out / "stale.txt").write_text("from the old run")
    assert run_cli("run", tiny, "--set", "loading.max_stages=1", "-o", out, "--overwrite") == 0
    assert len(pd.read_csv(out / "stages.csv")) == 5 and not (out / "stale.txt").exists()
    other = tmp_path / "data"
    other.mkdir()
    (other / "keep.csv").write_text("1,2,3\n")
    capsys.readouterr()
    rc = run_cli("run", tiny, "-o", other, "--overwrite")
    assert_bad_input(rc, capsys, other, "not a run directory")
    assert (other / "keep.csv").read_text() == "1,2,3\n"


def test_run_bad_engine_setting_is_exit_2(tiny, tmp_path, capsys):
    rc = run_cli("run", tiny, "--set", "gem.nonsense=1", "-o", tmp_path / "r")
    assert_bad_input(rc, capsys, "gem.nonsense")
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------- export


@pytest.mark.parametrize("engine", ["yade", "liggghts"])
def test_export_writes_a_standalone_script(engine, tiny, tmp_path, capsys):
    out = tmp_path / engine
    assert run_cli("export", tiny, "--engine", engine, "-o", out) == 0
    assert [p for p in out.iterdir() if p.is_file()], "no script written"


@pytest.mark.parametrize("engine", ["yade", "liggghts"])
def test_export_of_a_bad_packing_is_exit_2_and_makes_no_directory(engine, tiny, tmp_path, capsys):
    """Defect: `gemwb export` made its output directory (LIGGGHTS: and raw/ in it) before it
    read the packing, so a bad packing left empty directories behind. Answer: exit 2 naming
    the packing, and no directory made, nor any parent of it."""
    packing = tiny.with_name("tiny.csv")
    packing.write_text("id,x,y,z,radius,role\n0,0,0,0,-1,boundary\n")
    out = tmp_path / "new" / "deck"
    rc = run_cli("export", tiny, "--engine", engine, "-o", out)
    assert_bad_input(rc, capsys, packing.name, "radius")
    assert not (tmp_path / "new").exists()


def test_export_gem_is_exit_2(tiny, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse refuses the choice: exit 2, usage line
        run_cli("export", tiny, "--engine", "gem", "-o", tmp_path / "x")
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- compare


@pytest.fixture
def tiny_run(tiny, tmp_path) -> Path:
    out = tmp_path / "ref"
    assert run_cli("run", tiny, "-o", out) == 0
    return out


def test_compare_self_passes_and_writes_the_report(tiny_run, tmp_path, capsys):
    out = tmp_path / "report"
    assert run_cli("compare", tiny_run, tiny_run, "-o", out) == 0
    assert (out / "report.md").is_file() and (out / "metrics.csv").is_file()


def test_compare_a_missing_run_is_exit_2(tiny_run, tmp_path, capsys):
    rc = run_cli("compare", tiny_run, tmp_path / "nothing")
    assert_bad_input(rc, capsys, "nothing")


def test_missing_tolerance_file_is_exit_2_not_an_empty_check(
    tiny_run, tmp_path, capsys, monkeypatch
):
    """Defect 4: without the committed tolerance file (as after a non-editable install
    that did not ship it) compare_runs fell back to no tolerances and passed. Answer: the
    default file missing is exit 2 naming it; an explicit --tolerances file likewise."""
    from gem.compare import tolerances

    gone = tmp_path / "no" / "tolerances.toml"
    monkeypatch.setattr(tolerances, "default_tolerances_path", lambda: gone)
    rc = run_cli("compare", tiny_run, tiny_run)
    assert_bad_input(rc, capsys, gone)
    rc = run_cli("compare", tiny_run, tiny_run, "--tolerances", tmp_path / "t.toml")
    assert_bad_input(rc, capsys, "t.toml")


# ----------------------------------------------------------------------------- tradeoff


@pytest.mark.slow
def test_tradeoff_gem_on_the_tiny_scene(tiny, tmp_path, capsys):
    """`gemwb tradeoff SCENE --engines gem -o DIR` ends with exit 0 and its report."""
    out = tmp_path / "tradeoff"
    assert run_cli("tradeoff", tiny, "--engines", "gem", "-o", out) == 0
    assert any(out.glob("*.md"))


def test_tradeoff_bad_scene_is_exit_2(tmp_path, capsys):
    rc = run_cli("tradeoff", tmp_path / "missing.toml", "--engines", "gem", "-o", tmp_path / "t")
    assert_bad_input(rc, capsys, "missing.toml")


# ----------------------------------------------------------------------------- sweep


def test_sweep_gem_on_the_tiny_scene(tiny, tmp_path, capsys):
    """`gemwb sweep SCENE --grid K=V1,V2 --engines gem -o DIR` ends with exit 0, a summary
    row per point and no NaN in it."""
    out = tmp_path / "sweep"
    rc = run_cli(
        "sweep",
        tiny,
        "--grid",
        "contact.friction_deg=20,30",
        "--engines",
        "gem",
        "--workers",
        "1",
        "-o",
        out,
    )
    assert rc == 0
    text = (out / "summary.csv").read_text()
    assert len(text.strip().splitlines()) == 3 and "nan" not in text.lower()


def test_sweep_bad_grid_key_is_exit_2(tiny, tmp_path, capsys):
    rc = run_cli(
        "sweep", tiny, "--grid", "contact.nope=1,2", "--engines", "gem", "-o", tmp_path / "s"
    )
    assert_bad_input(rc, capsys, "contact.nope")


# ----------------------------------------------------------------------------- output


WRITERS = {
    "pack": lambda tiny, out: ("pack", "fcc14", "-o", out),
    "run": lambda tiny, out: ("run", tiny, "-o", out),
    "export": lambda tiny, out: ("export", tiny, "--engine", "yade", "-o", out),
    "compare": None,  # needs runs, not a scene: test_compare_unwritable_report_is_exit_2_…
    "tradeoff": lambda tiny, out: ("tradeoff", tiny, "--engines", "gem", "-o", out),
    "sweep": lambda tiny, out: (
        "sweep",
        tiny,
        "--grid",
        "contact.friction_deg=20",
        "--engines",
        "gem",
        "-o",
        out,
    ),
}


@pytest.mark.parametrize("command", [c for c, f in WRITERS.items() if f is not None])
def test_an_output_that_cannot_be_written_is_exit_2_before_any_work(
    command, tiny, tmp_path, capsys, monkeypatch
):
    """`-o` under a regular file (no directory can be made there, even by root): exit 2
    with one line naming the path, nothing created, and no work done first (the engines are
    not called: `gemwb run … -o /proc/x` used to run the whole scene and then end in a
    FileNotFoundError traceback)."""
    from gem import engines
    from gem.studies import sweep

    def no_work(*args, **kwargs):
        raise AssertionError("an engine ran before the output was checked")

    monkeypatch.setattr(engines, "run", no_work)
    monkeypatch.setattr(sweep, "run_points", no_work)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    out = blocker / "sub" / "out"
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = run_cli(*WRITERS[command](tiny, out))
    assert_bad_input(rc, capsys, out, "not a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert blocker.read_text() == "not a directory"


@pytest.mark.parametrize("where", ["under", "onto"])
def test_compare_unwritable_report_is_exit_2_before_comparing(where, tiny_run, tmp_path, capsys):
    """A report directory that cannot be made (under a regular file, or a regular file
    itself): one line naming it, exit 2, before the comparison is computed or printed (it
    used to print the whole comparison first and then fail on 'File exists')."""
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    out = blocker / "report" if where == "under" else blocker
    rc = run_cli("compare", tiny_run, tiny_run, "-o", out)
    captured = capsys.readouterr()
    assert rc == 2 and captured.out == "", captured.out
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("gemwb: error:") and "a_file" in lines[0]
    assert blocker.read_text() == "x"


@pytest.mark.parametrize("command", ["export", "tradeoff", "sweep"])
def test_a_directory_output_onto_a_file_is_exit_2(command, tiny, tmp_path, capsys):
    """`-o FILE` where the command writes a directory: exit 2, 'exists and is not a
    directory' naming it, the file untouched (it was the OSError 'File exists' after the
    checks, or for compare after the work)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    rc = run_cli(*WRITERS[command](tiny, blocker))
    assert_bad_input(rc, capsys, blocker, "exists and is not a directory")
    assert blocker.read_text() == "x"


def test_tradeoff_bad_scene_writes_nothing(tiny, tmp_path, capsys):
    """Every scene is read before the output directory is made: a missing second scene
    leaves no empty output directory behind."""
    out = tmp_path / "t"
    rc = run_cli("tradeoff", tiny, tmp_path / "missing.toml", "--engines", "gem", "-o", out)
    assert_bad_input(rc, capsys, "missing.toml")
    assert not out.exists()


@pytest.mark.parametrize("command", ["tradeoff", "sweep"])
@pytest.mark.parametrize(
    "option, needles",
    [
        (("--engines", "gem,nosuch"), ("--engines", "'nosuch'", "unknown engine")),
        (("--engines", ","), ("--engines", "at least one engine")),
        (("--workers", "0"), ("--workers = 0", ">= 1")),
        (("--workers", "-2"), ("--workers = -2", ">= 1")),
    ],
)
def test_study_options_are_checked_before_anything_is_written(
    command, option, needles, tiny, tmp_path, capsys
):
    """Defects: `gemwb tradeoff --engines nosuch` ended in a KeyError traceback after making
    its output directory, and `--workers 0` ran on one worker per core as if it had not
    been given. Answer, for tradeoff and sweep alike: exit 2 naming the option and value,
    no output directory."""
    out = tmp_path / "out"
    grid = ("--grid", "loading.max_stages=1,2") if command == "sweep" else ()
    args = ("--engines", "gem") + grid + option if option[0] != "--engines" else grid + option
    rc = run_cli(command, tiny, *args, "-o", out)
    assert_bad_input(rc, capsys, *needles)
    assert not out.exists()


@pytest.mark.parametrize("kind", ["random", "random141"])
def test_pack_negative_seed_is_exit_2(kind, tmp_path, capsys):
    """Defect: a negative --seed reached numpy's generator and ended in a ValueError
    traceback. Answer: exit 2 naming --seed, nothing written."""
    size = ("--n", "25") if kind == "random" else ()
    rc = run_cli("pack", kind, *size, "--seed", "-1", "-o", tmp_path / "p.csv")
    assert_bad_input(rc, capsys, "--seed = -1")
    assert not any(tmp_path.iterdir())


# ----------------------------------------------------------------------------- all


def test_every_subcommand_has_a_smoke_test():
    """The subcommands of the parser are exactly the ones this file exercises."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == {"pack", "check", "run", "export", "compare", "tradeoff", "sweep"}


@pytest.mark.skipif(not have("gemwb"), reason="gemwb not on PATH")
def test_gemwb_entry_point_exit_codes(tmp_path):
    """The installed entry point maps BadInput to exit 2 without a traceback."""
    import subprocess

    r = subprocess.run(
        ["gemwb", "check", str(FCC14), "--set", "contact.kn=-1"], capture_output=True, text=True
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
