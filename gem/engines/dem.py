"""The shared DEM stage protocol: run an exported script, read it back, write the run dir.

Engine adapters (:mod:`gem.engines.yade`, :mod:`gem.engines.liggghts`) export a
standalone script and parse its outputs into the neutral :class:`RawRun` tables
(docs/engine-contract.md). Everything else — the subprocess under a time limit, the log,
recomputing the stress from contacts with the shared Love–Weber implementation,
checking it against the engine's own, slip flags, invariants and the atomic run-dir
write — is done here, once, for both engines.
"""
from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from gem import records
from gem.errors import EngineError
from gem.engines import base_meta, now_iso
from gem.rundir import write_run

END_REASONS = ("path_complete", "stage_not_reached", "strain_runaway", "max_stages")
LOG_NAME = "engine.log"


@dataclass
class RawRun:
    stages: pd.DataFrame
    contacts: pd.DataFrame
    positions: pd.DataFrame
    end_reason: str
    end_detail: str = ""
    extra_meta: dict = field(default_factory=dict)


def log_tail(path: Path, n: int = 30) -> str:
    try:
        lines = Path(path).read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join(lines[-n:])


def run_subprocess(argv, cwd: Path, log: Path, timeout_s: float) -> float:
    """Run argv in its own process group; kill the whole group on timeout. Returns wall time."""
    t0 = time.perf_counter()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with open(log, "wb") as fh:
        proc = subprocess.Popen(argv, cwd=cwd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env)
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise EngineError(f"{argv[0]} timed out after {timeout_s:g} s", log_tail(log)) from None
        except BaseException:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise
    if rc != 0:
        raise EngineError(f"{argv[0]} exited with status {rc}", log_tail(log))
    return time.perf_counter() - t0


def assemble(scene, raw: RawRun, packing, slip_eps: float) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """Neutral raw tables -> SPEC stages/contacts, stress recomputed from the contacts;
    slip flags with the engine's ``slip_eps`` (recorded in meta.json)."""
    from gem.measures import hull_volume

    friction = scene.data["contact"]["friction_deg"]
    p0 = scene.data["loading"]["p0"]
    boundary_ids = np.flatnonzero(packing.boundary)
    stage_rows, contact_tables = [], []
    previous: set = set()
    worst_check = 0.0
    conv = raw.stages[raw.stages["converged"] == 1]
    # one pass over the tables, not one filter per stage (random141: 2000 stages)
    contacts_by_stage = dict(tuple(raw.contacts.groupby("stage", sort=False)))
    positions_by_stage = dict(tuple(raw.positions.groupby("stage", sort=False)))
    empty = raw.contacts.iloc[:0]
    for row in conv.itertuples(index=False):
        c = contacts_by_stage.get(row.stage, empty)
        pos = positions_by_stage[row.stage].sort_values("id")
        xyz = pos[["x", "y", "z"]].to_numpy()
        i1, i2 = c["id1"].to_numpy(int), c["id2"].to_numpy(int)
        table = records.contact_table(row.stage, i1, i2, c[["fx", "fy", "fz"]].to_numpy(),
                                      c[["nx", "ny", "nz"]].to_numpy(), xyz[i2] - xyz[i1],
                                      c["overlap"].to_numpy(), friction, eps=slip_eps)
        volume = hull_volume(xyz[boundary_ids])
        rec, previous = records.stage_row(
            stage=int(row.stage), phase=row.phase, targets=(row.target_sx, row.target_sy, row.target_sz),
            contacts=table, strain=(row.ex, row.ey, row.ez), volume=volume, previous_sliding=previous,
            converged=True, effort_name="steps", effort=int(row.steps), residual=float(row.unbalanced),
            wall_s=float(row.wall_s))
        check = max(abs(rec[k] - getattr(row, k)) for k in ("sx", "sy", "sz")) / p0
        worst_check = max(worst_check, check)
        rec.update(engine_sx=float(row.sx), engine_sy=float(row.sy), engine_sz=float(row.sz))
        stage_rows.append(rec)
        contact_tables.append(table)
    stages = pd.DataFrame(stage_rows)
    contacts = pd.concat(contact_tables, ignore_index=True) if contact_tables else pd.DataFrame(columns=records.CONTACT_COLUMNS)
    failed = raw.stages[raw.stages["converged"] == 0]
    info = {
        "stress_check_max_rel": worst_check,
        "stress_check_note": "max over stages of |sigma(Love-Weber from contacts) - sigma(engine)| / p0",
        "last_converged_stage": int(conv["stage"].max()) if len(conv) else 0,
        "failed_stage": int(failed["stage"].iloc[0]) if len(failed) else None,
        "failed_stage_steps": int(failed["steps"].iloc[0]) if len(failed) else None,
        "total_steps": int(raw.stages["steps"].sum()),
    }
    return stages, contacts, info


def run_dem(scene, adapter, out_dir: Path, *, progress: bool | None = None) -> Path:
    """Export, run under the time limit, parse, recompute, write the run dir atomically."""
    from gem.packing import read_packing

    if not adapter.available():
        raise EngineError(f"{adapter.NAME} is not installed (run `make setup` as root)")
    settings = scene.data[adapter.NAME]
    packing = read_packing(scene.packing_path)
    out_dir = Path(out_dir).resolve()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    meta = base_meta(scene, adapter.NAME, adapter.version(), settings)
    with tempfile.TemporaryDirectory(prefix=f".{out_dir.name}.work.", dir=out_dir.parent) as work:
        work = Path(work)
        script = adapter.export(scene, work)
        log = work / LOG_NAME
        wall = run_subprocess(adapter.command(script), work, log, settings["timeout_s"])
        try:
            raw = adapter.parse(work)
        except EngineError:
            raise
        except Exception as exc:  # unreadable output is an engine failure, not a result
            raise EngineError(f"could not read {adapter.NAME} output: {exc}", log_tail(log)) from exc
        if raw.end_reason not in END_REASONS:
            raise EngineError(f"{adapter.NAME} reported an unknown end reason {raw.end_reason!r}", log_tail(log))
        stages, contacts, info = assemble(scene, raw, packing, settings["slip_eps"])
        info["slip_eps"] = settings["slip_eps"]
        meta.update(info)
        meta.update(raw.extra_meta)
        meta.update(end_reason=raw.end_reason, end_detail=raw.end_detail, exit_status=0,
                    end_time=now_iso(), wall_s=wall, script=script.name, log=LOG_NAME)
        # the script, the data it reads and the log; raw per-stage tables are superseded
        # by stages.csv / contacts.csv.gz and stay out of the run dir (size). Long logs
        # (LIGGGHTS prints a few lines per `run`: ~6 MB for random141) are kept gzipped.
        files = {p.name: p for p in work.iterdir() if p.is_file()}
        if log.stat().st_size > 1_000_000:
            import gzip

            files.pop(LOG_NAME)
            files[LOG_NAME + ".gz"] = gzip.compress(log.read_bytes(), mtime=0)
            meta["log"] = LOG_NAME + ".gz"
        return write_run(out_dir, stages, contacts, meta, files)
