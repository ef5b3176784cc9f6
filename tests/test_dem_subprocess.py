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
