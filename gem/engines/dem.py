"""The shared DEM stage protocol: run an exported script, read it back, write the run dir.

Engine adapters (:mod:`gem.engines.yade`, :mod:`gem.engines.liggghts`) export a
standalone script and parse its outputs into the neutral :class:`RawRun` tables
(docs/engines.md). Everything else — the subprocess under a time limit, the log,
recomputing the stress from contacts with the shared Love–Weber implementation,
checking it against the engine's own, slip flags, invariants and the atomic run-dir
write — is done here, once, for both engines.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from gem.core import records
from gem.core.errors import EngineError
from gem.engines import base_meta, now_iso
from gem.core.rundir import write_run

END_REASONS = ("path_complete", "stage_not_reached", "strain_runaway", "max_stages")
LOG_NAME = "engine.log"
# the harness' clock at the stage markers of an engine that has none (run_subprocess)
CLOCK_NAME = "stage_clock.txt"


# the neutral raw tables every DEM adapter parses its engine's output into (RawRun)
RAW_STAGE_TABLE = [
    "stage",
    "phase",
    "target_sx",
    "target_sy",
    "target_sz",
    "ex",
    "ey",
    "ez",
    "sx",
    "sy",
    "sz",
    "steps",
    "unbalanced",
    "converged",
    "wall_s",
]
RAW_CONTACT_TABLE = [
    "stage",
    "id1",
    "id2",
    "fx",
    "fy",
    "fz",
    "nx",
    "ny",
    "nz",
    "fn",
    "ft",
    "overlap",
]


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


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the thread that started it dies (Linux
    PR_SET_PDEATHSIG), so an engine never outlives a killed sweep worker and its time
    limit. The starting thread waits on the engine, so the signal cannot come early."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux/glibc: the time limit still applies
        pass


def run_subprocess(
    argv,
    cwd: Path,
    log: Path,
    timeout_s: float,
    clock: Path | None = None,
    marker=b"",
    name: str | None = None,
) -> float:
    """Run argv in its own process group; kill the whole group on timeout. Returns wall time.
    ``name``: the engine the errors name (default: the program, which may be a wrapper —
    LIGGGHTS runs under ``stdbuf``).

    With ``clock``, the output is read through a pipe and every line that starts with
    ``marker`` is written there as "<seconds since the start> <line>", stamped when the
    harness read it, and "<seconds> EOF" when the output ends: an engine without a wall
    clock of its own (LIGGGHTS) gets one per stage, start-up, checks and dumps included."""
    t0 = time.perf_counter()
    name = name or Path(argv[0]).name
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            argv,
            cwd=cwd,
            stdout=fh if clock is None else subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
            preexec_fn=_die_with_parent,
        )
        reader = None
        if clock is not None:
            reader = threading.Thread(
                target=_copy_stamped, args=(proc.stdout, fh, clock, marker, t0), daemon=True
            )
            reader.start()
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            _join(reader)
            raise EngineError(f"{name} timed out after {timeout_s:g} s", log_tail(log)) from None
        except BaseException:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            _join(reader)
            raise
        _join(reader)
    if rc != 0:
        raise EngineError(f"{name} exited with status {rc}", log_tail(log))
    return time.perf_counter() - t0


def _copy_stamped(pipe, log, clock: Path, marker: bytes, t0: float) -> None:
    with open(clock, "w") as out:
        for line in iter(pipe.readline, b""):
            log.write(line)
            if marker and line.startswith(marker):
                out.write(f"{time.perf_counter() - t0:.6f} {line.decode(errors='replace')}")
        out.write(f"{time.perf_counter() - t0:.6f} EOF\n")
    pipe.close()


def _join(reader) -> None:
    # the pipe closes when the engine's process group has exited (or been killed)
    if reader is not None:
        reader.join(timeout=30)


def assemble(scene, raw: RawRun, packing, slip_eps: float) -> tuple[dict, dict, dict]:
    """Neutral raw tables -> stages/contacts columns (docs/formats.md §3), stress recomputed
    from the contacts (docs/model.md §6, records.path_records, as GEM's records are made);
    slip flags with the engine's ``slip_eps`` (recorded in meta.json). The raw tables are
    read into arrays once; per stage only its branch vectors and its volume (the hull of
    the boundary centres) are computed. Selecting each stage's rows from DataFrames was
    most of the time a DEM cell of the trade-off study spent outside the engine
    (docs/decisions.md §20)."""
    from gem.core.loadpath import target_columns
    from gem.core.measures import hull_volume

    friction = scene.data["contact"]["friction_deg"]
    p0 = scene.data["loading"]["p0"]
    boundary_ids = np.flatnonzero(packing.boundary)
    conv = raw.stages[raw.stages["converged"] == 1].sort_values("stage", kind="stable")
    stage = conv["stage"].to_numpy(int)
    # the converged stages' contact rows, stage by stage in the order the engine wrote them
    # (a failed stage's rows left out), and each stage's positions by sphere id
    c = raw.contacts
    c_stage = c["stage"].to_numpy(int)
    c_order = np.argsort(c_stage, kind="stable")
    c_order = c_order[np.isin(c_stage[c_order], stage)]
    c_sorted = c_stage[c_order]
    c_lo = np.searchsorted(c_sorted, stage, "left")
    c_hi = np.searchsorted(c_sorted, stage, "right")
    ids = c[["id1", "id2"]].to_numpy(int)[c_order]
    force = c[["fx", "fy", "fz"]].to_numpy(float)[c_order]
    normal = c[["nx", "ny", "nz"]].to_numpy(float)[c_order]
    overlap = c["overlap"].to_numpy(float)[c_order]
    ps = raw.positions
    p_stage = ps["stage"].to_numpy(int)
    p_order = np.lexsort((ps["id"].to_numpy(int), p_stage))
    p_sorted = p_stage[p_order]
    p_lo = np.searchsorted(p_sorted, stage, "left")
    p_hi = np.searchsorted(p_sorted, stage, "right")
    xyz_all = ps[["x", "y", "z"]].to_numpy(float)[p_order]
    branch, volumes = [], []
    for s_, a, b, pa, pb in zip(stage, c_lo, c_hi, p_lo, p_hi):
        if pa == pb:
            raise EngineError(f"no sphere positions recorded for stage {s_}")
        xyz = xyz_all[pa:pb]
        branch.append(xyz[ids[a:b, 1]] - xyz[ids[a:b, 0]])
        volumes.append(hull_volume(xyz[boundary_ids]))
    table, per_stage = records.path_records(
        stage,
        c_hi - c_lo,
        ids[:, 0],
        ids[:, 1],
        force,
        normal,
        np.concatenate(branch) if branch else np.zeros((0, 3)),
        overlap,
        volumes,
        friction,
        eps=slip_eps,
    )
    number = lambda col, kind=float: conv[col].to_numpy(kind)  # noqa: E731
    stages = records.stage_columns(
        stage=stage,
        phase=conv["phase"].to_numpy(object),
        targets=np.column_stack([number(f"target_s{a}") for a in "xyz"]),
        strain=np.column_stack([number(f"e{a}") for a in "xyz"]),
        volume=volumes,
        converged=True,
        effort_name="steps",
        effort=number("steps", int),
        residual=number("unbalanced"),
        wall_s=number("wall_s"),
        **per_stage,
    )
    for a in "xyz":
        stages[f"engine_s{a}"] = number(f"s{a}")
    worst_check = 0.0
    if len(stage):
        gap = np.column_stack([np.abs(stages[f"s{a}"] - number(f"s{a}")) for a in "xyz"])
        worst_check = float(gap.max()) / p0
    # mixed control: stages are matched by target_ez (as in GEM's runs)
    targets = target_columns(scene)
    at = np.minimum(np.searchsorted(targets["stage"], stage), len(targets["stage"]) - 1)
    known = targets["stage"][at] == stage  # a stage of the load path (every one the
    # scripts run): the others get no control (NaN, which the run writer refuses)
    stages["control"] = np.where(known, targets["control"][at], None).astype(object)
    stages["target_ez"] = np.where(known, targets["target_ez"][at], np.nan).astype(float)
    if not len(stage):
        stages = {}  # no converged stage: stages.csv is its header
    failed = raw.stages[raw.stages["converged"] == 0]
    info = {
        "stress_check_max_rel": worst_check,
        "stress_check_note": (
            "max over stages of |sigma(Love-Weber from contacts) - sigma(engine)| / p0"
        ),
        "last_converged_stage": int(conv["stage"].max()) if len(conv) else 0,
        "failed_stage": int(failed["stage"].iloc[0]) if len(failed) else None,
        "failed_stage_steps": int(failed["steps"].iloc[0]) if len(failed) else None,
        "total_steps": int(raw.stages["steps"].sum()),
    }
    return stages, table, info


SERVO_SIGN_CHANGES = re.compile(r"servo error sign changes (\d+) in ([\d.]+) checks")
HUNTING_CHECKS = 20  # checks a stage must have run before its sign changes say anything
# the LIGGGHTS deck's detail: the stress error and its tolerance at the last check
STRESS_MET = re.compile(r"stress error ([-+\d.eE]+) \(tolerance ([-+\d.eE]+)\)")


def servo_diagnosis(detail: str, engine: str) -> str:
    """A DEM script's stage_not_reached detail, with what its servo did (both scripts count
    the sign changes of the servo's stress error over the axes it holds): about once a
    check or more is a servo that hunts — LIGGGHTS on random1k at gain 1: 1497 sign
    changes in 500 checks — and the remedy is a lower gain (docs/decisions.md §13). At a
    peak the error keeps its sign (fcc14 μσ = −1 and −0.5: none in 10 000 checks): the
    packing does not carry the target."""
    m = SERVO_SIGN_CHANGES.search(detail)
    if not m:
        return detail
    met = STRESS_MET.search(detail)
    if met and float(met.group(1)) <= float(met.group(2)):
        # the error's sign is round-off once it is inside its tolerance (random141 with
        # kn = 3000: 23 997 sign changes of a 1e-14 error in 10 000 checks)
        return detail + (
            " -- the stress is at its target, so the servo is not what keeps the stage "
            "open: the balance or the motion has not settled (the unbalanced or the dashpot "
            "ratio is above its tolerance)"
        )
    changes, checks = int(m.group(1)), float(m.group(2))
    if checks >= HUNTING_CHECKS and changes >= checks:
        return detail + (
            " -- the servo hunts (its error changes sign at most checks): a lower "
            f"{engine}.servo_gain settles it (docs/decisions.md section 13)"
        )
    if checks >= HUNTING_CHECKS and changes == 0:
        return detail + " -- the error kept its sign: the packing does not carry the target"
    return detail


def run_dem(scene, adapter, out_dir: Path, *, progress: bool | None = None) -> Path:
    """Export, run under the time limit, parse, recompute, write the run dir atomically."""
    from gem.core.packing import read_packing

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
        marker = getattr(adapter, "STAGE_MARKER", b"")
        wall = run_subprocess(
            adapter.command(script),
            work,
            log,
            settings["timeout_s"],
            clock=work / CLOCK_NAME if marker else None,
            marker=marker,
            name=adapter.NAME,
        )
        try:
            raw = adapter.parse(work)
        except EngineError:
            raise
        except Exception as exc:  # unreadable output is an engine failure, not a result
            raise EngineError(
                f"could not read {adapter.NAME} output: {exc}", log_tail(log)
            ) from exc
        if raw.end_reason not in END_REASONS:
            raise EngineError(
                f"{adapter.NAME} reported an unknown end reason {raw.end_reason!r}", log_tail(log)
            )
        stages, contacts, info = assemble(scene, raw, packing, settings["slip_eps"])
        info["slip_eps"] = settings["slip_eps"]
        meta.update(info)
        meta.update(raw.extra_meta)
        meta.update(
            end_reason=raw.end_reason,
            end_detail=(
                servo_diagnosis(raw.end_detail, adapter.NAME)
                if raw.end_reason == "stage_not_reached"
                else raw.end_detail
            ),
            exit_status=0,
            end_time=now_iso(),
            wall_s=wall,
            script=script.name,
            log=LOG_NAME,
        )
        # the script, the data it reads and the log; raw per-stage tables are superseded
        # by stages.csv / contacts.parquet and stay out of the run dir (size). Long logs
        # (LIGGGHTS prints a few lines per `run`: ~6 MB for random141) are kept gzipped.
        files = {p.name: p for p in work.iterdir() if p.is_file() and p.name != CLOCK_NAME}
        if log.stat().st_size > 1_000_000:
            import gzip

            files.pop(LOG_NAME)
            files[LOG_NAME + ".gz"] = gzip.compress(log.read_bytes(), mtime=0)
            meta["log"] = LOG_NAME + ".gz"
        return write_run(out_dir, stages, contacts, meta, files)


# --------------------------------------------------------------------------- settings
# What the DEM settings mean, once for both engines (docs/model.md, DEM settings). The
# exporters write these numbers into their standalone scripts; no script recomputes them.


def sphere_masses(radius, density: float, density_scaling: bool) -> np.ndarray:
    """Mass of every sphere: density × volume, or with ``density_scaling`` the mass of the
    mean sphere volume for every sphere (one critical step for all; mass does not enter a
    quasi-static answer)."""
    vol = 4.0 / 3.0 * np.pi * np.asarray(radius, float) ** 3
    if density_scaling:
        return np.full(len(vol), float(density) * float(vol.mean()))
    return float(density) * vol


def critical_timestep(m_min: float, kn: float, kt: float) -> float:
    """dt_crit = 2/ω_max of the stiffest contact between the two lightest free spheres:
    ω_max² = 2 k_max / m_min (reduced mass m/2), k_max = max(kn, 3.5 kt) (a tangential
    spring moves the contact point by translation and rotation: 1/m + r²/I = 3.5/m for a
    solid sphere). ``timestep_factor`` multiplies this in every engine."""
    return math.sqrt(2.0 * m_min / max(kn, 3.5 * kt))


def affine_stiffness(pos, radius, kn: float, kt: float, volume: float) -> tuple[np.ndarray, int]:
    """dσ_i/dε_k (compression positive) if every sphere followed the boundary strain:
    D_ik = (1/V) Σ_c |l|² [(kn − kt) n_i² n_k² + kt δ_ik n_i²] over the touching pairs
    (gap ≤ 1e-6 (r1 + r2)) of the start state. Returns (D, number of pairs)."""
    from gem.core.packing import contact_pairs

    pos = np.asarray(pos, float)
    pairs, _ = contact_pairs(pos, radius, 1e-6)
    if len(pairs) == 0:
        return np.zeros((3, 3)), 0
    l = pos[pairs[:, 1]] - pos[pairs[:, 0]]  # noqa: E741
    ll = np.einsum("ci,ci->c", l, l)
    n2 = l**2 / ll[:, None]
    d = (kn - kt) * np.einsum("c,ci,ck->ik", ll, n2, n2) + kt * np.diag(ll @ n2)
    return d / volume, len(pairs)


def servo_modulus(pos, radius, kn: float, kt: float, volume: float, setting: float = 0.0):
    """The stress servo's M in ε_i += servo_gain (T_i − σ_i)/M, one formula for both engines:
    the largest eigenvalue of the affine (Voigt) stiffness, an upper bound of the packing's
    tangent stiffness, so servo_gain ≤ 1 does not overshoot quasi-statically; a setting > 0
    replaces it; never below kn / (2 r_max) / 10 (a packing without initial contacts still
    moves). Returns (M, a sentence saying where it came from)."""
    if setting > 0:
        return float(setting), "setting"
    d, n_pairs = affine_stiffness(pos, radius, kn, kt, volume)
    floor = kn / (2.0 * float(np.max(radius))) / 10.0
    est = float(np.linalg.eigvalsh(d).max()) if n_pairs else 0.0
    if est < floor:
        return floor, f"floor kn / (2 r_max) / 10 ({n_pairs} touching pairs)"
    return est, f"largest eigenvalue of the affine stiffness of {n_pairs} touching pairs"


# Explicit integration of the damped contact network is stable only below 2/ω_max of its
# highest mode; the tangential dashpots lower that limit further. Measured on the n = 3 FCC
# block (LIGGGHTS, tangential damping 0.2): settles at dt = 0.45·2/ω_max, not at 0.47 or
# 0.50 (docs/model.md, DEM settings). dt is capped at this fraction of 2/ω_max; on fcc14
# (0.37) and random141 (0.27 unscaled, 0.375 scaled) the cap is inactive.
STABLE_FRACTION = 0.4


def highest_frequency(packing, kn: float, kt: float, mass, free_boundary_rotation: bool):
    """ω_max of the contact network of the start state (touching pairs, constant kn and kt,
    translations and rotations of every sphere that is integrated; I = 0.4 m r²), from the
    largest eigenvalue of M^-1/2 K M^-1/2 by Lanczos on a matrix-free product (O(contacts)).
    0.0 when nothing is free or nothing touches."""
    from scipy.sparse.linalg import LinearOperator, eigsh

    from gem.core.packing import contact_pairs

    pos, rad = np.asarray(packing.pos, float), np.asarray(packing.radius, float)
    pairs, _ = contact_pairs(pos, rad, 1e-6)
    n_s = len(rad)
    free = np.zeros((n_s, 6), bool)
    free[~packing.boundary] = True
    if free_boundary_rotation:
        free[packing.boundary, 3:] = True
    dofs = np.flatnonzero(free.ravel())
    if len(pairs) == 0 or len(dofs) == 0:
        return 0.0
    i, j = pairs[:, 0], pairs[:, 1]
    normal = pos[j] - pos[i]
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    m = np.asarray(mass, float)
    inv_sqrt = np.repeat(1.0 / np.sqrt(np.stack([m, 0.4 * m * rad**2], axis=1)), 3, axis=1)
    inv_sqrt = inv_sqrt.ravel()[dofs]

    def matvec(x):
        full = np.zeros(6 * n_s)
        full[dofs] = np.ravel(x) * inv_sqrt
        u, th = full.reshape(n_s, 6)[:, :3], full.reshape(n_s, 6)[:, 3:]
        # contact-point displacement of j relative to i (rotations turn the contact points)
        delta = u[j] - u[i] + np.cross(normal, rad[i, None] * th[i] + rad[j, None] * th[j])
        dn = np.einsum("ci,ci->c", delta, normal)[:, None] * normal
        f = kn * dn + kt * (delta - dn)
        torque = -np.cross(normal, f)
        out = np.empty((n_s, 6))
        for k in range(3):  # scatter-add by bincount (np.add.at is ~10x slower)
            out[:, k] = np.bincount(j, f[:, k], n_s) - np.bincount(i, f[:, k], n_s)
            out[:, 3 + k] = np.bincount(i, rad[i] * torque[:, k], n_s) + np.bincount(
                j, rad[j] * torque[:, k], n_s
            )
        return out.ravel()[dofs] * inv_sqrt

    n = len(dofs)
    if n <= 12:
        lam = np.linalg.eigvalsh(np.column_stack([matvec(e) for e in np.eye(n)])).max()
    else:
        op = LinearOperator((n, n), matvec=matvec, dtype=float)
        lam = eigsh(op, k=1, which="LA", tol=1e-6, return_eigenvectors=False, v0=np.ones(n))[0]
    return math.sqrt(max(float(lam), 0.0))


def derived_settings(packing, contact: dict, settings: dict, rotation: str = "fixed") -> dict:
    """The numbers both DEM scripts use: masses, dt, servo modulus (see the functions above).

    ``settings`` is the engine's table of the scene (timestep_factor, density,
    density_scaling, servo_modulus when the engine has it).
    """
    from gem.core.measures import hull_volume

    kn, kt = float(contact["kn"]), float(contact["kt"])
    mass = sphere_masses(packing.radius, settings["density"], settings["density_scaling"])
    free = ~packing.boundary if (~packing.boundary).any() else packing.boundary
    m_min = float(mass[free].min())
    dt_crit = critical_timestep(m_min, kn, kt)
    omega = highest_frequency(packing, kn, kt, mass, rotation == "free")
    dt = float(settings["timestep_factor"]) * dt_crit
    dt_stable = STABLE_FRACTION * 2.0 / omega if omega > 0 else math.inf
    v0 = float(hull_volume(packing.pos[packing.boundary]))
    modulus, source = servo_modulus(
        packing.pos, packing.radius, kn, kt, v0, float(settings.get("servo_modulus", 0.0))
    )
    return {
        "mass": mass,
        "mass_min": m_min,
        "mass_max": float(mass.max()),
        "dt_crit": dt_crit,
        "dt": min(dt, dt_stable),
        "dt_formula": "dt = min(timestep_factor * sqrt(2 m_min / max(kn, 3.5 kt)), "
        f"{STABLE_FRACTION} * 2 / omega_max)",
        "omega_max": omega,
        "dt_capped": bool(dt_stable < dt),
        "servo_modulus": modulus,
        "servo_modulus_source": source,
        "v0": v0,
    }
