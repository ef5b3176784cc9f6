"""Sweeps on Dask: every (scene, overrides, engine) point is one task.

verify, tradeoff, extremes and ``gemwb sweep`` describe their work as :class:`Point` s and
hand them to :func:`run_points`. Each point becomes one ``dask.distributed`` task
(:func:`run_point`) that loads the scene, runs the engine through ``gem.engines.run``
(the engine's own time limit, ``gem.timeout_s`` / ``yade.timeout_s`` /
``liggghts.timeout_s``, applies inside the task), writes the point's run directory and
returns a summary dict (status, end of path, effort, wall time, the stage columns in
:data:`KEEP`). A point that fails — bad input, an engine error, a crash — comes back as a
summary with ``status = "exit N: …"`` naming its scene, overrides and engine; the other
points still complete.

Where it runs
-------------
By default a ``LocalCluster`` of worker *processes* (one thread each: the engines are
single-threaded and the nanny sets ``OMP_NUM_THREADS=1``), ``workers`` of them (default:
the number of cores). ``scheduler="tcp://host:8786"`` or the environment variable
``GEMWB_SCHEDULER`` submits to an existing Dask cluster instead (``dask scheduler`` on
one machine, ``dask worker tcp://host:8786 --nthreads 1`` on each of the others).

What a shared filesystem must hold (when the workers are on other machines): the
workers open every path a point names, at the same absolute path as the submitting
machine, so these must be on a filesystem mounted at the same place everywhere —
the scene TOML files and the packing CSV files they reference, the output directory
(``-o DIR``: run directories, ``cache/``, summaries), and for ``make verify`` /
extremes their work directory (``--rundir``; the default temporary directory is local
to the submitting machine, so pass a shared one). Every worker needs the same
gem-workbench source installed (GEM's engine version, part of the cache key, carries a
digest of it) and the engines it is asked to run (``yade``, ``liggghts`` on its
``PATH``). Nothing else is shared: tasks exchange only small summaries with the
scheduler, never run data.

Failure and retry
-----------------
A worker that dies mid-task (killed, out of memory, machine lost) makes the scheduler
run the task again on another worker (up to ``distributed.scheduler.allowed-failures``
times, default 3; after that the point is reported as failed). The run directory is
written by :func:`gem.core.rundir.write_run` into a hidden temporary sibling and renamed
into place, so a killed attempt never leaves a half-written run directory; the retry
first removes the hidden siblings (``.NAME.*``) a killed attempt of *this* point left
beside its run directory. Exceptions inside a task are results, not retries: a point
that fails deterministically is reported once.

Cache
-----
With ``cache_dir`` a point whose key — a hash of the resolved scene (time limits
excluded), the packing file's bytes, the engine, the engine version (GEM's: the release
and a digest of the source) and how wall time is measured (:data:`TIMING`) — has an entry
``cache_dir/KEY.json`` is not run again (only successful runs are cached; a point that
asks for a run directory is re-run when that directory is gone).

Progress: one tick per completed task on stderr when attached to a terminal, nothing
when ``CI`` is set or stderr is not a tty.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import hashlib
import itertools
import json
import logging
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path

SCHEDULER_ENV = "GEMWB_SCHEDULER"
PRE_SPAWN = "distributed.nanny.pre-spawn-environ"  # what a worker process starts with
# How client_for's workers differ from dask's defaults, so that a task runs as from a shell
# (decisions §22, §23):
# - no MALLOC_TRIM_THRESHOLD_ (dask sets it for worker memory limits, which these workers do
#   not have): it freezes glibc's mmap threshold at 128 kB, so every array that large is a
#   fresh mmap, and GEM's random141 ran 1.5–2x slower in a worker than from a shell. The
#   engines' processes inherit the workers' environment;
# - no statistical profiler (for the dashboard: it walks the task thread's stack every
#   10 ms, holding the GIL) and the event loop's ticks and monitors at 1–5 s instead of
#   20–500 ms. A Python-heavy task pays for both: GEM's shipped random141 path, median of 9,
#   671 ms in a default worker, 554 ms without the profiler, 500 ms with both, 482 ms in
#   one process.
WORKER_CONFIG = {
    f"{PRE_SPAWN}.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "5s",
}
# How wall_s is measured, part of the cache key so cached and fresh wall times in one table
# are measured alike: "task" = gem.engines.run inside a warm worker (before this layer it
# was a `gemwb run` subprocess, interpreter start-up included: those entries do not hit),
# in a worker started without dask's malloc trim threshold and profiler (client_for), each
# point after a garbage collection (run_point)
TIMING = "task, no malloc trim, collected, no worker profiler"
# stage columns a summary carries (enough for errors at equal σz, first slip and peak)
KEEP = [
    "stage",
    "phase",
    "target_sx",
    "target_sy",
    "target_sz",
    "ex",
    "ey",
    "ez",
    "gamma_oct",
    "eps_v",
    "stress_ratio",
    "n_sliding",
    "n_slip_onsets",
    "wall_s",
]


@dataclass(frozen=True)
class Point:
    """One task: ``scene`` (a TOML path the workers can read) with ``overrides`` on
    ``engine``, writing ``run_dir`` (``None``: a temporary directory removed after the
    summary is taken). ``repeats`` > 1 runs it that many times and reports the median
    wall time (the run directory holds the last)."""

    scene: str
    overrides: tuple[str, ...] = ()
    engine: str = "gem"
    run_dir: str | None = None
    repeats: int = 1

    def describe(self) -> str:
        over = " ".join(f"--set {o}" for o in self.overrides) or "(no overrides)"
        return f"{self.scene} {over} on {self.engine}"


def add_cluster_arguments(ap) -> None:
    """``--workers N`` (alias ``--jobs``) and ``--scheduler ADDRESS``: where a study's points
    run (a LocalCluster of N processes, or an existing Dask cluster)."""
    ap.add_argument(
        "--workers",
        "--jobs",
        type=int,
        default=None,
        help="local worker processes (default: cores)",
    )
    ap.add_argument("--scheduler", default=None, help="Dask scheduler address ($GEMWB_SCHEDULER)")


def parse_engines(text: str) -> list[str]:
    """``--engines a,b``: the engines named, each one of gem.engines.ENGINES (BadInput
    naming the first that is not; none at all is BadInput too)."""
    from gem.core.errors import BadInput
    from gem.engines import ENGINES

    engines = [e for e in text.split(",") if e]
    for e in engines:
        if e not in ENGINES:
            raise BadInput(
                f"unknown engine (choose {', '.join(ENGINES)})", key="--engines", value=e
            )
    if not engines:
        raise BadInput("name at least one engine", key="--engines", value=text)
    return engines


def check_workers(workers: int | None) -> None:
    """``--workers N``: None (one per core) or N >= 1 (0 used to mean the default)."""
    from gem.core.errors import BadInput

    if workers is not None and workers < 1:
        raise BadInput(
            "must be >= 1 (leave it out for one per core)", key="--workers", value=workers
        )


def engines_or_exit(ap, args) -> list[str]:
    """A study's ``--engines`` (and ``--workers``, where it has them) checked as
    :func:`parse_engines` and :func:`check_workers` do; bad input ends the command through
    ``ap.error`` (usage, one error line, exit 2) before any run or report is written."""
    from gem.core.errors import BadInput

    try:
        check_workers(getattr(args, "workers", None))
        return parse_engines(args.engines)
    except BadInput as exc:
        ap.error(str(exc))


def show_progress(progress: bool | None = None) -> bool:
    if progress is not None:
        return progress
    return sys.stderr.isatty() and not os.environ.get("CI")


@functools.lru_cache(maxsize=None)
def engine_version(engine: str) -> str:
    """The engine's version string (once per process: ``yade --version`` takes a while)."""
    from gem.engines import adapter

    mod = adapter(engine)
    return mod.version() if engine == "gem" or mod.available() else "missing"


def cache_key(scene, engine: str, version: str) -> str:
    """Hash of the resolved scene (time limits and the packing's path excluded; the
    packing's bytes included), the engine, its version and :data:`TIMING`."""
    s = scene.resolved()
    s["packing"].pop("resolved_path", None)
    for e in ("gem", "yade", "liggghts"):
        s.get(e, {}).pop("timeout_s", None)
    blob = json.dumps(
        {
            "scene": s,
            "engine": engine,
            "version": version,
            "packing": hashlib.sha256(scene.packing_path.read_bytes()).hexdigest(),
            "timing": TIMING,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def summarise(run) -> dict:
    """The summary of a finished run (JSON-friendly; the stage columns in :data:`KEEP`)."""
    st = run.stages
    effort = "iterations" if "iterations" in st else "steps"
    return {
        "status": "ok",
        "exit": 0,
        "end_reason": run.meta.get("end_reason"),
        "end_detail": run.meta.get("end_detail", ""),
        "n_stages": int(len(st)),
        "effort": int(st[effort].sum()) if len(st) else 0,
        "effort_name": effort,
        "engine_wall_s": run.meta.get("wall_s"),
        "stages": st[[c for c in KEEP if c in st]].to_dict("list"),
    }


def remove_stale_siblings(run_dir: Path) -> None:
    """Remove the hidden ``.NAME.*`` temporaries a killed attempt left beside ``run_dir``
    (write_run's ``.NAME.xxxx`` / ``.NAME.old.xxxx``, run_dem's ``.NAME.work.xxxx``)."""
    parent = run_dir.parent
    if not parent.is_dir():
        return
    for p in parent.glob(f".{run_dir.name}.*"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                p.unlink()


def _failed(code: int, kind: str, message: str, log: str = "") -> dict:
    return {
        "status": f"exit {code}: {message.splitlines()[0][:300] if message else kind}",
        "exit": code,
        "error_type": kind,
        "message": message,
        "log": log,
    }


def _task_key():
    """The Dask key of the running task (None outside a worker)."""
    try:
        from distributed import get_worker

        return str(get_worker().get_current_task())
    except (ImportError, ValueError):
        return None


def _holds_run_of(path: Path, scene, engine: str, version: str) -> bool:
    """Whether ``path`` is a complete run directory of exactly this scene on this engine
    version (a cache hit must not hand back a directory another sweep overwrote)."""
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    same_scene = json.loads(json.dumps(meta.get("scene"))) == json.loads(
        json.dumps(scene.resolved())
    )
    return (
        same_scene
        and meta.get("engine") == engine
        and meta.get("engine_version") == version
        and (path / "stages.csv").is_file()
    )


def run_point(point: Point, cache_dir: str | None = None, inspect=None) -> dict:
    """The task: run one point, write its run directory, return its summary.

    Never raises for a failing point: bad input is ``exit 2``, an engine error or any
    other exception ``exit 1``, with the message (and the engine's log tail). ``inspect``
    (a picklable function of the :class:`gem.core.rundir.Run`) adds study-specific
    fields to a successful summary."""
    from gem import engines
    from gem.core.errors import BadInput, EngineError
    from gem.core.rundir import read_run
    from gem.core.scene import load_scene

    base = {
        "scene": point.scene,
        "overrides": list(point.overrides),
        "engine": point.engine,
        "run_dir": point.run_dir,
        "cached": False,
        "worker_pid": os.getpid(),
        "task_key": _task_key(),
    }
    walls: list[float] = []
    entry = None
    t_task = time.perf_counter()
    try:
        scene = load_scene(point.scene, list(point.overrides))
        version = engine_version(point.engine)
        key = cache_key(scene, point.engine, version)
        base.update(key=key, version=version)
        entry = Path(cache_dir) / f"{key}.json" if cache_dir else None
        run_dir = Path(point.run_dir).resolve() if point.run_dir else None
        hit = entry is not None and entry.is_file()
        if hit and (run_dir is None or _holds_run_of(run_dir, scene, point.engine, version)):
            rec = json.loads(entry.read_text())
            rec.setdefault("exit", 0)
            rec.update(base, cached=True)
            return rec
        if run_dir is not None:
            remove_stale_siblings(run_dir)
        rec = None
        # the garbage of the tasks before this one is collected before its clock starts, so
        # that a point pays for its own memory only: a LIGGGHTS cell's left-over cycles
        # doubled the next GEM cells' times (random141: 35-47 ms, 16-20 ms after a
        # collection; decisions §22). Once per point: a full collection is ~0.1 s here
        gc.collect()
        for _ in range(max(1, point.repeats)):
            with tempfile.TemporaryDirectory(prefix="gem-point-") as tmp:
                target = run_dir if run_dir is not None else Path(tmp) / "run"
                t0 = time.perf_counter()
                path = engines.run(scene, point.engine, target, progress=False)
                walls.append(time.perf_counter() - t0)
                run = read_run(path)
                rec = summarise(run)
                if inspect is not None:
                    rec.update(inspect(run))
    except BadInput as exc:
        rec = _failed(2, "BadInput", str(exc))
    except EngineError as exc:
        rec = _failed(1, "EngineError", str(exc), exc.log_tail)
    except Exception as exc:  # a crash is a result of this point, not of the sweep
        msg = f"{type(exc).__name__}: {exc}"
        rec = _failed(1, type(exc).__name__, msg, traceback.format_exc()[-3000:])
    rec.update(base)
    rec.update(
        wall_s=statistics.median(walls) if walls else 0.0,
        repeats=len(walls),
        task_s=time.perf_counter() - t_task,
    )
    if entry is not None and rec["status"] == "ok":  # a crash is not a result: never cached
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp_entry = entry.with_suffix(f".{os.getpid()}.tmp")
        tmp_entry.write_text(json.dumps(rec))
        os.replace(tmp_entry, entry)  # atomic: a killed worker leaves no torn entry
    return rec


CONNECT_TIMEOUT = "30s"  # a scheduler given by address that does not answer in this time


@contextlib.contextmanager
def client_for(workers: int | None = None, scheduler: str | None = None):
    """A ``distributed.Client``: on ``scheduler`` (or ``$GEMWB_SCHEDULER``) when given,
    else on a fresh LocalCluster of ``workers`` processes (default: the number of cores)."""
    from distributed import Client, LocalCluster

    address = scheduler or os.environ.get(SCHEDULER_ENV) or None
    if address:
        client = Client(address, timeout=CONNECT_TIMEOUT)
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    check_workers(workers)
    n = workers or os.cpu_count() or 1
    # (A cluster given by ``scheduler`` is the user's: its workers keep their own settings.)
    with dask.config.set(WORKER_CONFIG):
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # a free port: never collides with another cluster's 8787
            memory_limit=0,  # engines size their own memory; no worker is paused or killed
            silence_logs=logging.ERROR,
        )
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def run_points(
    points,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    client=None,
    cache_dir=None,
    inspect=None,
    progress: bool | None = None,
    on_done=None,
    alone: bool = False,
) -> list[dict]:
    """Run every point as a Dask task; returns the summaries in the order of ``points``.

    Points are started in the order given (put the longest first). ``on_done(point,
    summary)`` is called on the submitting side as each task completes. A point whose
    task could not complete (its workers kept dying) gets a failed summary. ``alone``:
    one point at a time, on one worker (one thread), so that a wall time is not taken
    while another task shares the machine (the cluster's other workers stay idle)."""
    points = list(points)
    if not points:
        return []
    if client is None:
        with client_for(workers, scheduler) as c:
            return run_points(
                points,
                client=c,
                cache_dir=cache_dir,
                inspect=inspect,
                progress=progress,
                on_done=on_done,
                alone=alone,
            )
    from distributed import as_completed

    cache = str(Path(cache_dir).resolve()) if cache_dir else None
    pin = {}
    if alone:  # one thread on one worker: its tasks run one after another
        workers = client.scheduler_info()["workers"]
        address = min(workers, key=lambda a: (workers[a].get("nthreads", 1), a))
        pin = {"workers": [address], "allow_other_workers": False}
    futures = [
        client.submit(
            run_point, _absolute(p), cache, inspect, pure=False, priority=len(points) - i, **pin
        )
        for i, p in enumerate(points)
    ]
    index = {f.key: i for i, f in enumerate(futures)}
    results: list[dict | None] = [None] * len(points)
    bar = None
    if show_progress(progress):
        from tqdm import tqdm

        bar = tqdm(total=len(points), desc="sweep", unit="run", file=sys.stderr)
    try:
        for fut in as_completed(futures):
            i = index[fut.key]
            try:
                rec = fut.result()
            except Exception as exc:  # KilledWorker, lost scheduler …: this point failed
                p = points[i]
                rec = _failed(1, type(exc).__name__, f"task failed: {type(exc).__name__}: {exc}")
                rec.update(
                    scene=p.scene,
                    overrides=list(p.overrides),
                    engine=p.engine,
                    run_dir=p.run_dir,
                    cached=False,
                    wall_s=0.0,
                    repeats=0,
                )
            results[i] = rec
            if bar is not None:
                bar.update(1)
            if on_done is not None:
                on_done(points[i], rec)
    finally:
        if bar is not None:
            bar.close()
    return results  # type: ignore[return-value]


def _absolute(p: Point) -> Point:
    """The point with absolute paths (a worker's working directory is not ours)."""
    run_dir = str(Path(p.run_dir).resolve()) if p.run_dir else None
    return replace(p, scene=str(Path(p.scene).resolve()), run_dir=run_dir)


def failures(points, results) -> list[str]:
    """One line per failed point: its scene, overrides, engine and message."""
    return [f"{p.describe()}: {r['status']}" for p, r in zip(points, results) if r["exit"] != 0]


# --------------------------------------------------------------------------- grids


def parse_grid(items, scene_file) -> list[tuple[str, list[str]]]:
    """``["loading.mu_sigma=-1,-0.5,0", …]`` → ``[("loading.mu_sigma", ["-1", "-0.5", "0"])]``.

    Unknown keys, keys given twice, empty value lists and values that are not of the
    key's type are :class:`BadInput` naming the key and the value."""
    from gem.core.errors import BadInput
    from gem.core.scene import apply_override

    grid: list[tuple[str, list[str]]] = []
    for item in items:
        if "=" not in item:
            raise BadInput("--grid needs KEY=V1,V2,…", file=scene_file, key="--grid", value=item)
        key, text = (s.strip() for s in item.split("=", 1))
        values = [v.strip() for v in text.split(",")]
        if not key or not text or any(v == "" for v in values):
            raise BadInput(
                "--grid needs KEY=V1,V2,… (no empty value)",
                file=scene_file,
                key="--grid",
                value=item,
            )
        if key in [k for k, _ in grid]:
            raise BadInput("grid key given twice", file=scene_file, key=key, value=text)
        for v in values:
            try:
                apply_override({}, f"{key}={v}", scene_file)
            except BadInput as exc:
                if exc.value is None:  # unknown key / a table: name the value as given
                    reason = str(exc).rsplit(": ", 1)[-1]
                    raise BadInput(reason, file=scene_file, key=key, value=v) from None
                raise
        grid.append((key, values))
    return grid


def point_name(index: int, combo) -> str:
    """Run-directory name of a grid point: ``003_loading.mu_sigma=-0.5_contact.friction_deg=25``."""
    parts = [f"{k}={v}" for k, v in combo]
    return f"{index:03d}_" + "_".join(parts).replace("/", "-")


def grid_points(scene_file, grid, engines, out_dir, base_overrides=()):
    """The Cartesian product of ``grid`` × ``engines`` as points writing
    ``out_dir/runs/NAME/ENGINE``; each combination's scene is validated here (bad values
    are :class:`BadInput` before anything runs or is written). Returns (points, rows)
    where rows hold the grid values of each point."""
    from gem.core.scene import load_scene

    scene_file = str(Path(scene_file).resolve())
    keys = [k for k, _ in grid]
    points, rows = [], []
    combos = list(itertools.product(*[vals for _, vals in grid]))
    for i, values in enumerate(combos):
        combo = list(zip(keys, values))
        overrides = tuple(base_overrides) + tuple(f"{k}={v}" for k, v in combo)
        scene = load_scene(scene_file, list(overrides))  # BadInput names key and value
        name = point_name(i, combo)
        for engine in engines:
            run_dir = Path(out_dir).resolve() / "runs" / name / engine
            points.append(Point(scene_file, overrides, engine, str(run_dir)))
            row = {"point": name, "engine": engine}
            for k, _ in combo:
                row[k] = _typed(scene.data, k)
            rows.append(row)
    return points, rows


def _typed(data: dict, dotted: str):
    node = data
    for part in dotted.split("."):
        node = node[part]
    return node


def point_row(rec: dict) -> dict:
    """First slip τoct/p, peak τoct/p, end reason, end stage, wall of one point's summary
    (shear phase; empty — not NaN — where a quantity does not exist)."""
    row = {
        "status": rec["status"],
        "first_slip_stage": None,
        "first_slip_stress_ratio": None,
        "peak_stage": None,
        "peak_stress_ratio": None,
        "end_reason": rec.get("end_reason") or "",
        "end_stage": None,
        "n_stages": rec.get("n_stages", 0),
        "wall_s": rec.get("wall_s", 0.0),
        "cached": rec.get("cached", False),
    }
    st = rec.get("stages") or {}
    stages = st.get("stage", [])
    if stages:
        row["end_stage"] = int(stages[-1])
        shear = [i for i, ph in enumerate(st["phase"]) if ph == "shear"]
        ratio = st["stress_ratio"]
        slip = [i for i in shear if st["n_sliding"][i] > 0]
        if slip:
            row["first_slip_stage"] = int(stages[slip[0]])
            row["first_slip_stress_ratio"] = float(ratio[slip[0]])
        finite = [i for i in shear if math.isfinite(ratio[i])]
        if finite:
            peak = max(finite, key=lambda i: ratio[i])
            row["peak_stage"] = int(stages[peak])
            row["peak_stress_ratio"] = float(ratio[peak])
    return row


def summary_table(rows, results):
    import pandas as pd

    out = []
    for base, rec in zip(rows, results):
        out.append({**base, **point_row(rec), "run_dir": rec.get("run_dir") or ""})
    return pd.DataFrame(out)


def plot_summary(df, grid, path: Path) -> Path:
    """First slip and peak τoct/p against the first grid key; one line per engine and
    combination of the other keys."""
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend alone

    x_key = grid[0][0]
    others = [k for k, _ in grid[1:]]
    fig = Figure(figsize=(10, 4.2), layout="tight")
    axes = fig.subplots(1, 2, sharex=True)
    markers = {"gem": "o-", "yade": "s--", "liggghts": "^:"}
    for col, ax, title in (
        ("first_slip_stress_ratio", axes[0], "first slip τoct/p"),
        ("peak_stress_ratio", axes[1], "peak τoct/p"),
    ):
        for keys, g in df.groupby(["engine"] + others, sort=False):
            keys = keys if isinstance(keys, tuple) else (keys,)
            g = g.dropna(subset=[col]).sort_values(x_key)
            if not len(g):
                continue
            label = ", ".join(
                [str(keys[0])] + [f"{k.rsplit('.', 1)[-1]}={v}" for k, v in zip(others, keys[1:])]
            )
            ax.plot(g[x_key], g[col], markers.get(keys[0], "x-"), label=label)
        ax.set_xlabel(x_key)
        ax.set_ylabel(title)
        ax.set_title(title)
    axes[1].legend(fontsize=7)
    fig.savefig(path, dpi=110)
    return path


def sweep_grid(
    scene_file,
    grid: dict | list,
    engines=("gem",),
    out_dir="sweep",
    *,
    overrides=(),
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool | None = None,
):
    """Run the Cartesian ``grid`` (``{"loading.mu_sigma": [-1, 0], …}`` or the parsed
    ``--grid`` list) of ``scene_file`` on ``engines``: one run directory per point under
    ``out_dir/runs/``, ``out_dir/summary.csv`` (one row per point) and
    ``out_dir/summary.png``. Returns (summary DataFrame, failure lines)."""
    if isinstance(grid, dict):
        grid = parse_grid(
            [f"{k}={','.join(_fmt(v) for v in vs)}" for k, vs in grid.items()], scene_file
        )
    from gem.core.rundir import made_directory, probe_writable

    out = Path(out_dir)
    points, rows = grid_points(scene_file, grid, list(engines), out, overrides)
    probe_writable(out)
    # (removed again if no point finished: an unreachable scheduler leaves nothing)
    with made_directory(out, keep_files=True):
        results = run_points(
            points, workers=workers, scheduler=scheduler, cache_dir=out / "cache", progress=progress
        )
    df = summary_table(rows, results)
    df.to_csv(out / "summary.csv", index=False, na_rep="", float_format="%.10g")
    plot_summary(df, grid, out / "summary.png")
    return df, failures(points, results)


def _fmt(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    return repr(v) if isinstance(v, float) else str(v)


def main(args) -> int:
    """``gemwb sweep`` (the CLI wires its arguments here)."""
    from gem.core.errors import BadInput

    engines = parse_engines(args.engines)
    check_workers(args.workers)
    if not args.grid:
        raise BadInput("give at least one --grid KEY=V1,V2,…", file=args.scene, key="--grid")
    grid = parse_grid(args.grid, args.scene)
    t0 = time.perf_counter()
    df, bad = sweep_grid(
        args.scene,
        grid,
        engines,
        args.output,
        overrides=tuple(args.set or ()),
        workers=args.workers,
        scheduler=args.scheduler,
    )
    print(
        f"sweep: {len(df)} points ({len(df) - len(bad)} ok, {len(bad)} failed) in "
        f"{time.perf_counter() - t0:.1f} s -> {Path(args.output) / 'summary.csv'}"
    )
    for line in bad:
        print(f"gemwb sweep: failed: {line}", file=sys.stderr)
    return 1 if bad else 0


__all__ = [
    "Point",
    "run_point",
    "run_points",
    "client_for",
    "failures",
    "parse_grid",
    "grid_points",
    "sweep_grid",
    "summary_table",
]
