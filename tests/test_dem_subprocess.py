"""An engine process never outlives the process that started it.

Problem: a sweep worker running a DEM engine is SIGKILLed (the sweep layer retries the task
elsewhere). Expected: the engine process dies with it instead of running on, unwatched by
its time limit.
"""

import os
import subprocess
import sys
import textwrap
import time

import pytest


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purpose
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_engine_dies_with_a_killed_worker(tmp_path):
    pidfile = tmp_path / "engine.pid"
    script = textwrap.dedent(f"""
        from pathlib import Path
        from gem.engines.dem import run_subprocess
        run_subprocess(["sh", "-c", "echo $$ > {pidfile}; exec sleep 60"],
                       Path({str(tmp_path)!r}), Path({str(tmp_path / "log")!r}), 120.0)
    """)
    worker = subprocess.Popen([sys.executable, "-c", script])
    try:
        for _ in range(200):
            if pidfile.exists() and pidfile.read_text().strip():
                break
            time.sleep(0.05)
        engine = int(pidfile.read_text())
        assert _alive(engine)
        worker.kill()
        worker.wait()
        for _ in range(100):
            if not _alive(engine):
                break
            time.sleep(0.05)
        assert not _alive(engine), "the engine outlived its killed worker"
    finally:
        worker.kill()


def test_stage_markers_stamped_by_the_harness_clock(tmp_path):
    """Problem: an engine prints "GEMSTAGE_DONE 1", waits 0.5 s, prints "GEMSTAGE_DONE 2"
    and a line that is not a marker. Expected: the log holds all three lines in order; the
    clock file holds the two markers stamped more than 0.25 s apart (each when the harness
    read it, not when the process ended: the first read may lag its write by the shell's
    start-up, measured 0.03 s), and the end of the output after both."""
    from pathlib import Path

    from gem.engines.dem import run_subprocess

    script = "echo GEMSTAGE_DONE 1 steps 5; sleep 0.5; echo GEMSTAGE_DONE 2 steps 7; echo done"
    log, clock = tmp_path / "log", tmp_path / "clock"
    wall = run_subprocess(
        ["sh", "-c", script], Path(tmp_path), log, 60.0, clock=clock, marker=b"GEMSTAGE_DONE "
    )
    assert log.read_text().splitlines() == [
        "GEMSTAGE_DONE 1 steps 5",
        "GEMSTAGE_DONE 2 steps 7",
        "done",
    ]
    lines = [ln.split(" ", 1) for ln in clock.read_text().splitlines()]
    assert [rest for _, rest in lines] == [
        "GEMSTAGE_DONE 1 steps 5",
        "GEMSTAGE_DONE 2 steps 7",
        "EOF",
    ]
    t1, t2, end = (float(t) for t, _ in lines)
    assert t2 - t1 > 0.25
    assert t1 <= t2 <= end <= wall


def test_a_hung_engine_is_killed_at_its_time_limit_with_its_log(tmp_path):
    """Problem: an "engine" prints a line, then hangs (its child too, in the same process
    group). Expected: EngineError naming the engine and the limit after ~0.5 s, not 60 s;
    the log's tail in the error; every process of the group gone."""
    from pathlib import Path

    from gem.core.errors import EngineError
    from gem.engines.dem import run_subprocess

    pidfile = tmp_path / "child.pid"
    script = f"echo started; sleep 60 & echo $! > {pidfile}; wait"
    t0 = time.perf_counter()
    with pytest.raises(EngineError) as err:
        run_subprocess(["sh", "-c", script], Path(tmp_path), tmp_path / "log", 0.5, name="toy")
    assert time.perf_counter() - t0 < 10.0
    assert str(err.value) == "toy timed out after 0.5 s" and "started" in err.value.log_tail
    child = int(pidfile.read_text())
    for _ in range(100):
        if not _alive(child):
            break
        time.sleep(0.05)
    assert not _alive(child), "the hung engine's child survived the time limit"


def test_a_crashed_engine_is_an_engine_error_with_its_log(tmp_path):
    """Problem: an "engine" writes an error message and exits with status 3. Expected:
    EngineError "<name> exited with status 3" carrying the message in its log tail."""
    from pathlib import Path

    from gem.core.errors import EngineError
    from gem.engines.dem import run_subprocess

    with pytest.raises(EngineError) as err:
        run_subprocess(
            ["sh", "-c", "echo 'ERROR: lost atoms'; exit 3"],
            Path(tmp_path),
            tmp_path / "log",
            30.0,
            name="toy",
        )
    assert str(err.value) == "toy exited with status 3"
    assert "ERROR: lost atoms" in err.value.log_tail


@pytest.mark.parametrize(
    "changes, checks, says",
    [
        (1497, 500, "the servo hunts"),  # random1k at gain 1 (measured)
        (0, 10000, "kept its sign"),  # fcc14 μσ = −1 past its peak (measured)
        (0, 15, None),  # a stage cut short after 300 steps: too few checks to tell
        (40, 500, None),  # an occasional overshoot
    ],
)
def test_servo_diagnosis_of_a_stage_not_reached(changes, checks, says):
    """Both DEM scripts count the sign changes of their servo's stress error in a stage
    they do not reach; the harness names a hunting servo (and its remedy) or an error of
    one sign (the target is beyond the packing), and adds nothing when the count says
    neither."""
    from gem.engines.dem import servo_diagnosis

    detail = "stage 1: stress error 0.8 after 10 steps; "
    detail += f"servo error sign changes {changes} in {checks} checks"
    out = servo_diagnosis(detail, "liggghts")
    assert out.startswith(detail)
    if says is None:
        assert out == detail
    else:
        assert says in out and ("servo_gain" in out) == (says == "the servo hunts")


def test_servo_diagnosis_when_the_stress_is_already_at_its_target():
    """LIGGGHTS on random141 with kn = 3000 (measured): stage 1 is not reached although its
    stress error is 1.3e-14 against a tolerance of 2e-4; the 23 997 sign changes in 10 000
    checks are the round-off of that error, not a hunting servo, and a lower gain does not
    settle it (gain 0.2 measured). The diagnosis says the stress is met and the motion is
    not, and names no servo remedy; above its tolerance the same count is hunting."""
    from gem.engines.dem import servo_diagnosis

    tail = ", unbalanced 1.2e-11, dashpot ratio 0.0831 after 200000 steps; "
    tail += "servo error sign changes 23997 in 10000 checks"
    met = servo_diagnosis("stage 1: stress error 1.3e-14 (tolerance 0.0002)" + tail, "liggghts")
    assert "the stress is at its target" in met and "servo_gain" not in met
    off = servo_diagnosis("stage 1: stress error 0.003 (tolerance 0.0002)" + tail, "liggghts")
    assert "the servo hunts" in off and "servo_gain" in off
