"""Sweeps on Dask (issue 15): the grid, the cluster, a killed worker, a failing point.

The problem of every grid here: the 7-sphere cage of ``conftest.rotated_octahedron``
(kn = 100, kt = 70, d = 1, triaxial path σx = σy = p0 = 1, σz raised by Δσz). Its four
inclined contacts slide together when (σz − σx)/(σz + σx) = tanφ, so no stage beyond
σz = p0(1 + tanφ)/(1 − tanφ) is in equilibrium (tests/test_gem_analytic.py): each point
must end in a loss of stability with its last converged target within one increment
below that limit, its peak τoct/p = (√2/3)(σz − σx)/((σz + 2σx)/3) at that last stage,
and no contact sliding before (an empty first-slip cell, never "nan"). A task run on a
Dask worker is the same computation as in this process: the stage tables agree exactly
(the per-stage wall time aside).
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from conftest import FCC14, rotated_octahedron, write_scene
from gem.cli import main
from gem.studies import sweep

pytestmark = [pytest.mark.slow]

GRID = ["contact.friction_deg=20,30", "loading.increment=0.05,0.1"]
P0 = 1.0


@pytest.fixture(scope="module")
def cage(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cage")
    return write_scene(
        tmp, rotated_octahedron(), max_stages=200, extra='[gem]\ngeometry = "small"\n'
    )


@pytest.fixture(scope="module")
def local_sweep(cage, tmp_path_factory):
    """The 2 × 2 grid on GEM, on a LocalCluster of 2 worker processes (via the CLI)."""
    out = tmp_path_factory.mktemp("local") / "sweep"
    args = ["sweep", str(cage), "-o", str(out), "--engines", "gem", "--workers", "2"]
    for g in GRID:
        args += ["--grid", g]
    assert main(args) == 0
    return out


def stage_table(run_dir: Path) -> pd.DataFrame:
    return pd.read_csv(run_dir / "stages.csv").drop(columns=["wall_s"])


def test_grid_summary_matches_the_coulomb_limit(local_sweep):
    """4 points, one run directory and one summary row each; every row ends at the cage's
    Coulomb limit (see the module docstring) with its peak τoct/p at the last stage."""
    df = pd.read_csv(local_sweep / "summary.csv", keep_default_na=False)
    assert len(df) == 4 and (df["status"] == "ok").all()
    assert (local_sweep / "summary.png").stat().st_size > 0
    assert "nan" not in (local_sweep / "summary.csv").read_text().lower()
    for _, row in df.iterrows():
        run_dir = Path(row["run_dir"])
        assert run_dir.parent.parent == (local_sweep / "runs").resolve()
        st = pd.read_csv(run_dir / "stages.csv")
        mu = math.tan(math.radians(float(row["contact.friction_deg"])))
        limit = P0 * (1 + mu) / (1 - mu)
        last = st.iloc[-1]
        assert row["end_reason"] == "peak"
        assert (
            last["target_sz"] <= limit + 1e-9 < last["target_sz"] + float(row["loading.increment"])
        )
        assert int(row["end_stage"]) == int(last["stage"])
        sz, sx = last["target_sz"], last["target_sx"]
        ratio = (math.sqrt(2) / 3) * (sz - sx) / ((sz + 2 * sx) / 3)
        assert float(row["peak_stress_ratio"]) == pytest.approx(ratio, rel=1e-6)
        assert row["first_slip_stress_ratio"] == ""  # nothing slides before the limit


def test_task_equals_in_process_run(local_sweep, cage, tmp_path):
    """The point run by a worker and the same point run here give identical stage tables."""
    df = pd.read_csv(local_sweep / "summary.csv")
    row = df.iloc[3]
    overrides = (f"contact.friction_deg={row['contact.friction_deg']}",
                 f"loading.increment={row['loading.increment']}")  # fmt: skip
    here = sweep.run_point(sweep.Point(str(cage), overrides, "gem", str(tmp_path / "gem")))
    assert here["status"] == "ok"
    pd.testing.assert_frame_equal(stage_table(tmp_path / "gem"), stage_table(Path(row["run_dir"])))


def test_rerun_hits_the_cache(local_sweep, cage):
    """A second identical sweep into the same directory runs nothing (cache by scene hash)."""
    args = ["sweep", str(cage), "-o", str(local_sweep), "--workers", "1"]
    for g in GRID:
        args += ["--grid", g]
    assert main(args) == 0
    df = pd.read_csv(local_sweep / "summary.csv")
    assert df["cached"].all()


@pytest.mark.parametrize(
    "grid, named",
    [
        ("contact.frictiondeg=20,30", "contact.frictiondeg = '20'"),
        ("contact.friction_deg=20,abc", "contact.friction_deg = 'abc'"),
        ("contact.friction_deg=20,95", "contact.friction_deg = 95.0"),
        ("contact.friction_deg", "--grid = 'contact.friction_deg'"),
    ],
)
def test_bad_grid_is_exit_2_naming_key_and_value(cage, tmp_path, capsys, grid, named):
    out = tmp_path / "never"
    assert main(["sweep", str(cage), "--grid", grid, "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert named in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_failing_point_is_reported_and_the_others_complete(cage, tmp_path):
    """A point over its engine time limit (gem.timeout_s = 1e-4 s on the 2000-stage fcc14
    path) fails inside its task with the engine's message, named by scene, overrides and
    engine; the cage points around it complete."""
    bad = sweep.Point(str(FCC14), ("gem.timeout_s=0.0001",), "gem", str(tmp_path / "bad"))
    good = [sweep.Point(str(cage), (f"contact.friction_deg={f}",), "gem", str(tmp_path / f"g{f}"))
            for f in (20.0, 30.0)]  # fmt: skip
    points = [good[0], bad, good[1]]
    recs = sweep.run_points(points, workers=2)
    assert [r["exit"] for r in recs] == [0, 1, 0]
    assert "wall-clock limit" in recs[1]["status"]
    lines = sweep.failures(points, recs)
    assert len(lines) == 1
    assert str(FCC14) in lines[0] and "gem.timeout_s=0.0001" in lines[0] and "on gem" in lines[0]
    assert not (tmp_path / "bad").exists()
    assert all((tmp_path / f"g{f}" / "meta.json").is_file() for f in (20.0, 30.0))


def test_retry_removes_what_a_killed_attempt_left(cage, tmp_path):
    """A killed attempt leaves only hidden ``.NAME.*`` siblings (write_run renames a
    complete temporary directory into place); the next attempt removes them."""
    run_dir = tmp_path / "p" / "gem"
    run_dir.parent.mkdir()
    torn = run_dir.parent / ".gem.k1ll3d"
    torn.mkdir()
    (torn / "stages.csv").write_text("stage\n1\n")
    (run_dir.parent / ".gem.work.x").mkdir()
    rec = sweep.run_point(sweep.Point(str(cage), (), "gem", str(run_dir)))
    assert rec["status"] == "ok"
    assert sorted(p.name for p in run_dir.parent.iterdir()) == ["gem"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_same_sweep_on_a_real_scheduler_by_address(local_sweep, cage, tmp_path):
    """`dask scheduler` and `dask worker` started as processes on 127.0.0.1; the same grid
    submitted by address (GEMWB_SCHEDULER) gives the same summary and stage tables."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    common = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    procs = [
        subprocess.Popen(
            dask + ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            **common,
        )  # fmt: skip
    ]
    try:
        procs.append(
            subprocess.Popen(
                dask
                + [
                    "worker",
                    address,
                    "--nthreads",
                    "1",
                    "--nworkers",
                    "2",
                    "--no-dashboard",
                    "--host",
                    "127.0.0.1",
                ],
                **common,
            )  # fmt: skip
        )
        from distributed import Client

        with Client(address, timeout="60s") as c:
            c.wait_for_workers(2, timeout=60)
        out = tmp_path / "remote"
        args = ["sweep", str(cage), "-o", str(out)]
        for g in GRID:
            args += ["--grid", g]
        os.environ[sweep.SCHEDULER_ENV] = address
        try:
            assert main(args) == 0
        finally:
            del os.environ[sweep.SCHEDULER_ENV]
    finally:
        for p in reversed(procs):
            stop(p)
    cols = ["point", "engine", "status", "end_reason", "end_stage", "peak_stress_ratio",
            "first_slip_stress_ratio"]  # fmt: skip
    a = pd.read_csv(local_sweep / "summary.csv")
    b = pd.read_csv(out / "summary.csv")
    assert not b["cached"].any()
    pd.testing.assert_frame_equal(a[cols], b[cols])
    for ra, rb in zip(a["run_dir"], b["run_dir"]):
        pd.testing.assert_frame_equal(stage_table(Path(ra)), stage_table(Path(rb)))


def test_worker_killed_mid_task_is_retried(tmp_path):
    """Four fcc14 GEM points (μσ = −1 full path, ~2–5 s each) on 2 workers; once a task
    has run for 0.5 s its worker process is SIGKILLed. The task runs again on another
    worker process and all four points complete, with complete run directories, nothing
    hidden left beside them, and the killed point's stages equal to an unkilled twin's."""
    points = [
        sweep.Point(str(FCC14), ("loading.mu_sigma=-1.0",), "gem", str(tmp_path / f"p{i}" / "gem"))
        for i in range(4)
    ]
    killed = {}
    with sweep.client_for(workers=2) as client:
        result = {}
        t = threading.Thread(
            target=lambda: result.update(recs=sweep.run_points(points, client=client)),
            daemon=True,
        )
        t.start()
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            busy = {w: keys for w, keys in client.processing().items() if keys}
            if busy:
                time.sleep(0.5)
                pids = client.run(os.getpid)
                worker, keys = next(iter(busy.items()))
                if worker in pids and client.processing().get(worker):
                    killed = {"pid": pids[worker], "keys": list(client.processing()[worker])}
                    os.kill(pids[worker], signal.SIGKILL)
            time.sleep(0.1)
        t.join(timeout=300)
    assert killed, "no task was seen running"
    assert not t.is_alive(), "the sweep did not finish"
    recs = result["recs"]
    assert [r["status"] for r in recs] == ["ok"] * 4
    # the killed tasks were run again, by another worker process
    again = [r for r in recs if r["task_key"] in map(str, killed["keys"])]
    assert again and all(r["worker_pid"] != killed["pid"] for r in again)
    tables = [stage_table(Path(p.run_dir)) for p in points]
    for tab in tables[1:]:
        pd.testing.assert_frame_equal(tables[0], tab)
    for p in points:
        assert sorted(x.name for x in Path(p.run_dir).parent.iterdir()) == ["gem"]


def _sweep_in_pty(cage, out: Path, env: dict) -> str:
    """`gemwb sweep` with stdout and stderr on a pseudo-terminal; returns what it printed."""
    import fcntl
    import pty
    import struct
    import termios

    master, slave = pty.openpty()
    # a real terminal has a size; tqdm draws nothing on a 0-column one
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    args = [sys.executable, "-m", "gem", "sweep", str(cage), "-o", str(out), "--workers", "1"]
    proc = subprocess.Popen(args + ["--grid", GRID[0]], stdout=slave, stderr=slave, env=env)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=120) == 0
    return b"".join(chunks).decode(errors="replace")


def test_progress_on_a_terminal_quiet_in_ci(cage, tmp_path):
    """On a terminal the sweep shows a progress bar ticking per task ("2/2"); with
    CI=true on the same terminal it prints only its one-line result."""
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    shown = _sweep_in_pty(cage, tmp_path / "tty", env)
    assert "2/2" in shown and "sweep:" in shown
    quiet = _sweep_in_pty(cage, tmp_path / "ci", dict(env, CI="true"))
    assert "2/2" not in quiet
    assert [ln for ln in quiet.splitlines() if ln.strip()] == [
        ln for ln in quiet.splitlines() if ln.startswith("sweep: 2 points")
    ]


def test_point_with_bad_scene_is_exit_2(tmp_path):
    """A point whose scene file does not exist fails inside its task as bad input (exit 2,
    the message names the file), not as a crash of the task."""
    missing = tmp_path / "nope.toml"
    rec = sweep.run_point(sweep.Point(str(missing), (), "gem", str(tmp_path / "r")), tmp_path)
    assert rec["exit"] == 2 and str(missing) in rec["status"]


def test_cache_hit_needs_the_points_own_run_directory(cage, tmp_path):
    """A cached point is not run again while its run directory holds its run; when another
    scene's run has replaced that directory, the point runs again (and is right again)."""
    run_dir, cache = str(tmp_path / "r" / "gem"), tmp_path / "cache"
    a = sweep.Point(str(cage), ("contact.friction_deg=20.0",), "gem", run_dir)
    b = sweep.Point(str(cage), ("contact.friction_deg=30.0",), "gem", run_dir)
    first = sweep.run_point(a, cache)
    assert not first["cached"] and sweep.run_point(a, cache)["cached"]
    assert not sweep.run_point(b, cache)["cached"]
    again = sweep.run_point(a, cache)
    assert not again["cached"]
    same = [k for k in first["stages"] if k != "wall_s"]
    assert {k: again["stages"][k] for k in same} == {k: first["stages"][k] for k in same}


def test_gem_cache_key_follows_the_source(tmp_path, cage):
    """GEM's engine version carries a digest of the source (names and bytes), so a sweep's
    cache misses after any code change: one changed byte or a renamed file changes it,
    an identical copy does not, and the scene's cache key changes with the version."""
    from gem.core.scene import load_scene
    from gem.engines.gem import source_digest
    from gem.studies.sweep import cache_key

    a, b = tmp_path / "a", tmp_path / "b"
    for root in (a, b):
        (root / "sub").mkdir(parents=True)
        (root / "x.py").write_text("x = 1\n")
        (root / "sub" / "y.py").write_text("y = 2\n")
    assert source_digest(a) == source_digest(b)
    (b / "x.py").write_text("x = 2\n")
    assert source_digest(a) != source_digest(b)
    (b / "x.py").write_text("x = 1\n")
    (b / "sub" / "y.py").rename(b / "sub" / "z.py")
    assert source_digest(a) != source_digest(b)
    scene = load_scene(cage)
    assert cache_key(scene, "gem", "v (source aaa)") != cache_key(scene, "gem", "v (source bbb)")


def test_alone_runs_the_points_one_at_a_time_on_one_worker(cage):
    """``alone=True`` (the tradeoff's timed GEM points) on a LocalCluster of 2 one-thread
    workers: every point completes, and all on the same worker process, so no two ran at
    the same time."""
    points = [
        sweep.Point(str(cage), (f"loading.increment={inc}",), "gem", None)
        for inc in (0.05, 0.1, 0.2, 0.4)
    ]
    with sweep.client_for(2, None) as client:
        assert len(client.scheduler_info()["workers"]) == 2
        recs = sweep.run_points(points, client=client, alone=True)
    assert all(r["status"] == "ok" for r in recs)
    assert len({r["worker_pid"] for r in recs}) == 1


def _worker_environment() -> dict:
    return {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS")}


def test_workers_and_their_engines_start_without_the_malloc_trim_threshold(monkeypatch):
    """dask starts its worker processes with MALLOC_TRIM_THRESHOLD_=65536, under which every
    array of 128 kB or more is a fresh mmap (GEM on random141 ran 1.5–2× slower in such a
    worker than from a shell). client_for's workers start with the environment of a shell
    but for dask's one BLAS/OpenMP thread, the engines they start inherit it, and starting
    them leaves the submitting process's environment as it was."""
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    with sweep.client_for(1, None) as client:
        seen = client.run(_worker_environment)
        child = client.run(
            lambda: subprocess.run(
                [
                    sys.executable,
                    "-c",
                    "import os; print(os.environ.get('MALLOC_TRIM_THRESHOLD_'))",
                ],
                capture_output=True,
                text=True,
            ).stdout.strip()
        )
    assert list(seen.values()) == [{"MALLOC_TRIM_THRESHOLD_": None, "OMP_NUM_THREADS": "1"}]
    assert list(child.values()) == ["None"]
    assert "MALLOC_TRIM_THRESHOLD_" not in os.environ


def _worker_settings():
    import dask

    keys = ("worker.profile.enabled", "admin.tick.interval", "admin.system-monitor.interval")
    return [dask.config.get(f"distributed.{k}") for k in keys]


def test_workers_run_without_the_profiler_and_with_a_quiet_event_loop():
    """A dask worker samples its task thread's stack every 10 ms for the dashboard (holding
    the GIL) and wakes its event loop every 20 ms; a Python-heavy GEM cell paid for it
    (random141's shipped path: 671 ms against 482 ms in one process). client_for's workers
    have no profiler and tick every second; the submitting process keeps dask's defaults."""
    before = _worker_settings()
    with sweep.client_for(1, None) as client:
        seen = client.run(_worker_settings)
    assert list(seen.values()) == [[False, "1s", "5s"]]
    assert _worker_settings() == before


class _Node:
    pass


def _garbage_cycle():
    """Two objects that refer to each other and nothing else: freed only by the collector.
    Returns a weak reference to one of them."""
    import weakref

    a, b = _Node(), _Node()
    a.other, b.other = b, a
    return weakref.ref(a)


def test_a_point_is_timed_after_earlier_garbage_is_collected(cage, monkeypatch):
    """Garbage left by earlier work (a reference cycle, with the collector switched off) is
    gone when a point's first timed run starts: a point pays for its own memory, not for
    the task before it (a LIGGGHTS cell's left-overs doubled the next GEM cells' times).
    Its repeats follow one another as they did (garbage made between them stays)."""
    import gc

    from gem import engines

    real, seen, ref = engines.run, [], [_garbage_cycle()]

    def timed_run(*args, **kwargs):
        seen.append(ref[0]() is None)
        ref[0] = _garbage_cycle()  # made by this run: not collected before the next repeat
        return real(*args, **kwargs)

    monkeypatch.setattr(engines, "run", timed_run)
    enabled = gc.isenabled()
    gc.disable()
    try:
        rec = sweep.run_point(sweep.Point(str(cage), (), "gem", None, repeats=3))
    finally:
        if enabled:
            gc.enable()
    assert rec["status"] == "ok" and rec["repeats"] == 3
    assert seen == [True, False, False]


@pytest.mark.parametrize("study", ["verify", "extremes", "bench"])
@pytest.mark.parametrize(
    "argv, needle",
    [(["--engines", "yade,ligghts"], "'ligghts'"), (["--engines", ","], "at least one")],
)
def test_a_study_with_a_bad_engine_list_ends_before_any_run(study, argv, needle, capsys):
    """Defect: `python -m gem.studies.verify --engines yade,ligghts` (a typo) ran every case,
    failed each with 'unknown engine' and wrote a FAIL report over the committed one.
    Answer, for the three studies that take --engines: argparse's exit 2 with one error
    line naming the value, before anything runs (a report written would need a run)."""
    import importlib

    module = importlib.import_module(f"gem.studies.{study}")
    with pytest.raises(SystemExit) as stop:
        module.main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and needle in err.splitlines()[-1], err


def test_bench_with_an_unknown_case_ends_before_any_run(capsys):
    """Defect: `python -m gem.studies.bench --cases nosuch` ended in a KeyError traceback.
    Answer: argparse's exit 2 naming the case and the known ones."""
    from gem.studies import bench

    with pytest.raises(SystemExit) as stop:
        bench.main(["--cases", "fcc172,nosuch"])
    assert stop.value.code == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert "'nosuch'" in last and "random141" in last, last


@pytest.mark.parametrize("command", ["sweep", "tradeoff"])
def test_an_unreachable_scheduler_leaves_no_output_directory(
    cage, tmp_path, monkeypatch, capsys, command
):
    """A scheduler address nobody listens on: the command ends with one line and exit 1 once
    the connection times out, and the output directory it was to make (with its missing
    parent) is not left behind, empty."""
    monkeypatch.setattr(sweep, "CONNECT_TIMEOUT", "2s")
    out = tmp_path / "new" / "out"
    args = [command, str(cage), "-o", str(out), "--engines", "gem"]
    args += ["--scheduler", f"tcp://127.0.0.1:{free_port()}"]
    if command == "sweep":
        args += ["--grid", GRID[0]]
    assert main(args) == 1
    assert "Traceback" not in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
