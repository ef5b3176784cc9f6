"""LIGGGHTS adapter (docs/engines.md): export a standalone deck, read its raw output.

Translation only. The model and the stage protocol live in the deck template
``templates/liggghts_deck.in`` (docs/model.md §3: ``hooke/stiffness`` + ``tangential history``
with constant kn/kt from ``fix property/global``, boundary spheres by ``fix move
variable``, internal spheres ``nve/sphere``, dashpots + ``fix viscous``, the stress servo
and stage loop in LIGGGHTS' own input language). This module fills the template's
``@@KEY@@`` fields from a :class:`gem.core.scene.Scene`, writes the data the deck reads beside
it (``packing.data``, ``targets_s{x,y,z}.txt``; ``stage_table.csv`` and ``export.json``
for :func:`parse`) and turns the deck's raw outputs (``raw/``) into the neutral
:class:`gem.engines.dem.RawRun` tables.

Conventions translated here (and tested in tests/test_liggghts.py):

* LIGGGHTS atom id = packing id + 1 (atom ids start at 1); type 1 = boundary, 2 = internal.
* ``compute pair/gran/local pos id force force_normal force_tangential history delta``
  always yields the 22 columns ``x1 y1 z1 x2 y2 z2 id1 id2 periodic fx fy fz fnx fny fnz
  ftx fty ftz shx shy shz delta`` (fixed order whatever the keyword order; LIGGGHTS picks
  which atom is id1), and the force is the force ON id1. The contract wants the force BY
  id1 ON id2: its negative. Rows are re-ordered so that id1 < id2.
* Numbers: every float the deck writes uses ``%.17g`` (dumps) or ``$(...)`` immediate
  evaluation (20 significant digits); ``${name}`` would round to 15 digits.
* Damping (settings ``damping``, ``tangential_damping``, ``viscous_damping``): the normal
  dashpot is part of LIGGGHTS' Coulomb cap, so it is off by default; the tangential
  dashpot (not in the cap; damps spins) and ``fix viscous`` (translations) do the work.
  A stage is recorded when stress error, unbalanced-force ratio and dashpot-force ratio
  (fastest sphere; not the spin of a sphere with fewer than two contacts, which carries
  no load and whose spin nothing damps) are within tolerance; the state is then quenched
  (velocities and spins set to zero, forces re-evaluated) so the recorded contact forces
  are the springs alone, sliding contacts exactly at the cap.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import math
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

import gem
from gem.engines import dem

NAME = "liggghts"
BINARY = os.environ.get("GEMWB_LIGGGHTS", "liggghts")
DECK_NAME = "in.gem"
DATA_NAME = "packing.data"
TABLE_NAME = "stage_table.csv"
TARGET_FILES = (
    "targets_sx.txt",
    "targets_sy.txt",
    "targets_sz.txt",
    "targets_mixed.txt",
    "targets_ez.txt",
)
RAW_DIR = "raw"
LOG_NAME = "log.liggghts"  # only when run by hand; the harness keeps the screen output
# the screen line the deck prints when a stage is recorded (templates/liggghts_deck.in): the
# harness stamps it with its own clock (LIGGGHTS has none a deck can read)
STAGE_MARKER = b"GEMSTAGE_DONE "
TEMPLATE = Path(__file__).with_name("templates") / "liggghts_deck.in"

# compute pair/gran/local "pos id force force_normal force_tangential history delta":
# fixed column order (count from the manual and compute_pair_gran_local.cpp; tested).
LOCAL_COLUMNS = [
    "x1",
    "y1",
    "z1",
    "x2",
    "y2",
    "z2",
    "id1",
    "id2",
    "periodic",
    "fx",
    "fy",
    "fz",
    "fnx",
    "fny",
    "fnz",
    "ftx",
    "fty",
    "ftz",
    "shx",
    "shy",
    "shz",
    "delta",
]

POSITION_COLUMNS = ["stage", "id", "x", "y", "z"]
RAW_STAGE_COLUMNS = [
    "stage",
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
    "dashpot_ratio",
    "converged",
    "step",
    "unbalanced_at_rest",
]


def available() -> bool:
    return shutil.which(BINARY) is not None


@functools.lru_cache(maxsize=1)
def version() -> str:
    """LIGGGHTS' version from its banner, e.g. ``3.8.0`` (run in a temp dir: no stray log)."""
    from gem.core.errors import EngineError

    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run(
            [BINARY, "-log", "none", "-h"],
            capture_output=True,
            text=True,
            timeout=60,
            stdin=subprocess.DEVNULL,
            cwd=tmp,
        )
    text = out.stdout + out.stderr
    m = re.search(r"Version\s+LIGGGHTS-\w+\s+([0-9][\w.]*)", text)
    if not m:
        raise EngineError(f"could not read the version from `{BINARY} -h`", text[-2000:])
    return m.group(1)


def command(script: Path) -> list[str]:
    """argv to run the deck (cwd = script.parent).

    The screen output goes to stdout, so that the harness' log (dem.LOG_NAME) holds
    everything LIGGGHTS says; ``-log none`` avoids writing it twice. stdout is made
    line-buffered (coreutils ``stdbuf``): LIGGGHTS reports many errors through
    MPI_Abort, which kills the process before a block-buffered stdout (or its own log
    file) is flushed, and the ``ERROR ...`` line would be lost. By hand:
    ``liggghts -in in.gem -echo none -nocite -log log.liggghts -screen none``.
    """
    argv = [BINARY, "-in", Path(script).name, "-echo", "none", "-nocite", "-log", "none"]
    stdbuf = shutil.which("stdbuf")
    return [stdbuf, "-oL", "-eL"] + argv if stdbuf else argv


def manual_command(script: Path) -> list[str]:
    return [
        BINARY,
        "-in",
        Path(script).name,
        "-echo",
        "none",
        "-nocite",
        "-log",
        LOG_NAME,
        "-screen",
        "none",
    ]


# --------------------------------------------------------------------------- export


def settings_of(scene) -> dict:
    """The scene's [liggghts] table (gem/scene.py declares every key and its default)."""
    return dict(scene.data[NAME])


def _g(v) -> str:
    """A float the deck reads back bit-exactly."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"non-finite number {v!r} in the deck")
    return repr(v)


def derived_numbers(
    packing, contact: dict, settings: dict, p0: float, rotation: str = "fixed"
) -> dict:
    """Everything the deck needs that follows from scene + settings (documented in its header)."""
    from gem.core.measures import hull_volume
    from gem.core.loadpath import boundary_centre
    from gem.core.packing import contact_pairs

    from gem.engines.dem import derived_settings

    pos, rad, bnd = packing.pos, packing.radius, packing.boundary
    kn, kt = float(contact["kn"]), float(contact["kt"])
    # masses, dt and the servo modulus mean the same in every DEM engine (gem.engines.dem)
    shared = derived_settings(packing, contact, settings, rotation)
    mass = shared["mass"]
    density = mass / (4.0 / 3.0 * math.pi * rad**3)
    m_min = shared["mass_min"]
    meff_ref = 0.5 * m_min  # effective mass of the lightest pair
    dt_crit, dt = shared["dt_crit"], shared["dt"]
    zeta_n = float(settings["damping"])
    zeta_t = float(settings["tangential_damping"])
    gamman = 2.0 * zeta_n * math.sqrt(kn / meff_ref)  # 1/s, LIGGGHTS multiplies by meff
    gammat = 2.0 * zeta_t * math.sqrt(kt / meff_ref) if kt > 0 else 0.0
    m_mean = float(mass.mean())
    gamma_visc = float(settings["viscous_damping"]) * 2.0 * math.sqrt(kn * m_mean)  # force/velocity
    # largest dashpot coefficient a sphere sees: normal dashpot at a relative speed of
    # twice the sphere speed (heaviest pair), plus the viscous drag
    meff_max = 0.5 * float(mass.max())
    dashpot_coef = 2.0 * max(gamman, gammat) * meff_max + gamma_visc
    centre = boundary_centre(packing)
    v0 = hull_volume(pos[bnd])
    pairs, _ = contact_pairs(pos, rad, 1e-9)
    modulus, modulus_source = shared["servo_modulus"], shared["servo_modulus_source"]
    d_mean = 2.0 * float(rad.mean())
    return {
        "centre": [float(v) for v in centre],
        "v0": float(v0),
        "density": density,
        "mass_min": m_min,
        "mass_max": float(mass.max()),
        "dt_crit": dt_crit,
        "dt": dt,
        "dt_formula": shared["dt_formula"],
        "omega_max": shared["omega_max"],
        "dt_capped": shared["dt_capped"],
        "gamman": gamman,
        "gammat": gammat,
        "gamma_viscous": gamma_visc,
        "dashpot_coef": dashpot_coef,
        "servo_modulus": modulus,
        "servo_modulus_source": modulus_source,
        "skin": float(settings["skin"]) * float(rad.min()),
        "force_floor": 1e-9 * p0 * d_mean**2,
        "n_touching": int(len(pairs)),
    }


def _data_file(packing, density) -> str:
    pos, rad, bnd = packing.pos, packing.radius, packing.boundary
    lo = pos.min(axis=0) - rad.max()
    hi = pos.max(axis=0) + rad.max()
    pad = 0.5 * (hi - lo)
    lo, hi = lo - pad, hi + pad  # boundary m m m grows the box anyway
    lines = [
        "LIGGGHTS data file written by gem-workbench: atom id = packing id + 1, "
        "type 1 boundary, 2 internal",
        "",
        f"{packing.n} atoms",
        "2 atom types",
        "",
        f"{_g(lo[0])} {_g(hi[0])} xlo xhi",
        f"{_g(lo[1])} {_g(hi[1])} ylo yhi",
        f"{_g(lo[2])} {_g(hi[2])} zlo zhi",
        "",
        "Atoms",
        "",
    ]
    # atom_style granular: atom-ID atom-type diameter density x y z
    for i in range(packing.n):
        t = 1 if bnd[i] else 2
        lines.append(
            f"{i + 1} {t} {_g(2 * rad[i])} {_g(density[i])} "
            f"{_g(pos[i, 0])} {_g(pos[i, 1])} {_g(pos[i, 2])}"
        )
    return "\n".join(lines) + "\n"


def _fill(text: str, values: dict) -> str:
    for k, v in values.items():
        text = text.replace(f"@@{k}@@", str(v))
    left = re.findall(r"@@[A-Z0-9_]+@@", text)
    if left:
        raise ValueError(f"template fields not filled: {sorted(set(left))}")
    return text


def export(scene, out_dir: Path, *, strain_stages=None, strain_step: float = 2e-6) -> Path:
    """Write ``in.gem`` and the data it reads into ``out_dir``; returns the deck path.

    ``strain_stages`` (tests, sanity checks): rows ``(ex, ey, ez)`` of boundary strain to
    drive to, in steps of at most ``strain_step`` per check, instead of the scene's
    stress stages.
    """
    from gem.core.loadpath import stage_targets
    from gem.core.packing import read_packing

    out_dir = Path(out_dir)
    packing = read_packing(scene.packing_path)  # bad input before anything is written
    settings = settings_of(scene)
    if not settings["max_strain"] < 1.0:
        from gem.core.errors import BadInput

        raise BadInput(
            "must be < 1 (a boundary strain of 1 collapses the cell; "
            "the deck's volume would vanish)",
            file=scene.source,
            key=f"{NAME}.max_strain",
            value=settings["max_strain"],
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / RAW_DIR).mkdir(exist_ok=True)
    for old in (out_dir / RAW_DIR).iterdir():  # the deck appends: start clean
        if old.is_file():
            old.unlink()
    contact = scene.data["contact"]
    load = scene.data["loading"]
    p0 = float(load["p0"])
    d = derived_numbers(packing, contact, settings, p0, scene.data["boundary"]["rotation"])

    if strain_stages is None:
        targets = stage_targets(scene)
        control, control_flag = "stress", 0
        n_shear = int((targets["phase"] == "shear").sum())
        complete = (
            "max_stages"
            if load["path"] != "isotropic" and n_shear >= load["max_stages"]
            else "path_complete"
        )
        stol_abs = float(settings["stress_tol"]) * p0
    else:
        rows = [tuple(float(v) for v in r) for r in strain_stages]
        targets = pd.DataFrame(rows, columns=["target_sx", "target_sy", "target_sz"])
        targets.insert(0, "phase", "strain")
        targets.insert(0, "stage", np.arange(1, len(rows) + 1))
        control, control_flag = "strain", 1
        complete = "path_complete"
        stol_abs = 1e-14
    if len(targets) == 0:
        raise ValueError("no stages to run")

    # the stage table: the three target columns the deck reads line by line, plus the
    # full table (with phases) that parse() joins back
    if "control" not in targets:
        targets["control"] = "stress"
        targets["target_ez"] = 0.0
    columns = pd.DataFrame(
        {
            "target_sx": targets["target_sx"],
            "target_sy": targets["target_sy"],
            "target_sz": targets["target_sz"],
            "mixed": (targets["control"] == "mixed").astype(int),
            "target_ez": targets["target_ez"],
        }
    )
    for col, fname in zip(columns.columns, TARGET_FILES):
        with open(out_dir / fname, "w") as fh:
            fh.write(f"# {col} per stage ({control} control), one value per line, stage 1 first\n")
            for row, value in zip(targets.itertuples(index=False), columns[col]):
                text = str(int(value)) if col == "mixed" else _g(value)
                fh.write(f"{text}  # stage {int(row.stage)} {row.phase}\n")
    targets.to_csv(out_dir / TABLE_NAME, index=False, float_format="%.17g")
    (out_dir / DATA_NAME).write_text(_data_file(packing, d["density"]))

    mu = math.tan(math.radians(float(contact["friction_deg"])))
    free_rot = scene.data["boundary"]["rotation"] == "free"
    settings_block = "\n".join(f"#   {k} = {json.dumps(v)}" for k, v in settings.items())
    density_note = (
        "density scaled: every sphere has the mean sphere mass"
        if settings["density_scaling"]
        else "uniform density"
    )
    derived_block = "\n".join(
        [
            f"#   centre c = {d['centre']} (centroid of the boundary reference positions)",
            f"#   V0 = {d['v0']!r} (convex hull of the boundary reference centres; "
            "V = V0 (1-ex)(1-ey)(1-ez))",
            f"#   masses {d['mass_min']!r} .. {d['mass_max']!r} ({density_note})",
            f"#   dt_crit = sqrt(2 m_min / max(kn, 3.5 kt)) = {d['dt_crit']!r};"
            f"  dt = min(timestep_factor * dt_crit, 0.4 * 2 / omega_max) = {d['dt']!r}"
            f"  (omega_max = {d['omega_max']!r} of the contact network)",
            f"#   gamman = 2 damping sqrt(kn / meff) = {d['gamman']!r} 1/s, "
            f"gammat = 2 tangential_damping sqrt(kt / meff) = {d['gammat']!r} 1/s"
            f"  (meff = m_min / 2)",
            f"#   fix viscous gamma = viscous_damping * 2 sqrt(kn m_mean) = {d['gamma_viscous']!r}",
            f"#   dashpot coefficient for the settling test = {d['dashpot_coef']!r}",
            f"#   servo modulus M = {d['servo_modulus']!r} ({d['servo_modulus_source']}:"
            " (1/V0) sum |l|^2 ((kn - kt) n_i^2 n_j^2 + kt delta_ij n_i^2));",
            "#     servo per check: e_i += servo_gain (T_i - sigma_i) / M",
            f"#   stress tolerance = stress_tol * p0 = {stol_abs!r}",
            f"#   neighbour skin = skin * r_min = {d['skin']!r}",
            f"#   friction coefficient tan({float(contact['friction_deg'])!r} deg) = {mu!r}",
        ]
    )
    header_scene = f"{scene.name}" + (
        f"  (overrides: {' '.join(scene.overrides)})" if scene.overrides else ""
    )
    values = {
        "VERSION": gem.__version__,
        "SCENE": header_scene,
        "SCENE_FILE": str(scene.source),
        "PACKING": str(scene.packing_path),
        "N_TOTAL": packing.n,
        "N_BOUNDARY": int(packing.boundary.sum()),
        "N_INTERNAL": int((~packing.boundary).sum()),
        "CONTROL": control + (" servo" if control == "stress" else " ramp"),
        "N_STAGES": len(targets),
        "DECK_NAME": DECK_NAME,
        "SETTINGS_BLOCK": settings_block
        + f"\n#   written {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}",
        "DERIVED_BLOCK": derived_block,
        "SKIN": _g(d["skin"]),
        "KN": _g(contact["kn"]),
        "KT": _g(contact["kt"]),
        "GAMMAN": _g(d["gamman"]),
        "GAMMAT": _g(d["gammat"]),
        "COF": _g(mu),
        "DT": _g(d["dt"]),
        "CX": _g(d["centre"][0]),
        "CY": _g(d["centre"][1]),
        "CZ": _g(d["centre"][2]),
        "V0": _g(d["v0"]),
        "P0": _g(p0),
        "STRESS_TOL_ABS": _g(stol_abs),
        "UNBALANCED_TOL": _g(settings["unbalanced_tol"]),
        "SERVO_GAIN": _g(settings["servo_gain"]),
        "MODULUS": _g(d["servo_modulus"]),
        "CHECK_INTERVAL": int(settings["check_interval"]),
        "MAX_STEPS_PER_STAGE": int(settings["max_steps_per_stage"]),
        "MAX_STRAIN": _g(settings["max_strain"]),
        "CONTROL_FLAG": control_flag,
        "STRAIN_STEP": _g(strain_step),
        "DASHPOT_COEF": _g(d["dashpot_coef"]),
        "FORCE_FLOOR": _g(d["force_floor"]),
        "LOCAL_FORMAT": " ".join(["%.17g"] * len(LOCAL_COLUMNS)),
        "COMPLETE_REASON": complete,
        "VISCOUS_FIX": (
            f"fix             visc internal viscous {_g(d['gamma_viscous'])}"
            if d["gamma_viscous"] > 0
            else "# (no fix viscous: viscous_damping = 0)"
        ),
        "BOUNDARY_ROTATION_FIXES": (
            "fix             brot boundary nve/sphere   # boundary.rotation = free: "
            "spins integrated, positions overridden by fix move"
            if free_rot
            else (
                "# boundary.rotation = fixed: boundary spheres are not integrated, "
                "their spin stays 0"
            )
        ),
        "BOUNDARY_SETFORCE_FIX": (
            "fix             bzero boundary setforce 0.0 0.0 0.0   # keeps nve/sphere from adding "
            "to the prescribed boundary velocity (torques are kept)"
            if free_rot
            else "# (no setforce: boundary.rotation = fixed)"
        ),
    }
    text = _fill(TEMPLATE.read_text(), values)
    deck = out_dir / DECK_NAME
    deck.write_text(text)
    (out_dir / "export.json").write_text(
        json.dumps(
            {
                "engine": NAME,
                "workbench_version": gem.__version__,
                "scene": scene.name,
                "control": control,
                "settings": settings,
                "derived": {k: v for k, v in d.items() if k != "density"},
                "density_min_max": [float(np.min(d["density"])), float(np.max(d["density"]))],
                "friction_coefficient": mu,
                "kn": float(contact["kn"]),
            },
            indent=2,
        )
        + "\n"
    )
    return deck


# --------------------------------------------------------------------------- parse


_BLOCK_HEAD = re.compile(
    rb"ITEM: TIMESTEP\n(\d+)\nITEM: NUMBER OF \w+\n(\d+)\n(?:(?!ITEM: (?:ATOMS|ENTRIES))[^\n]*\n)*"
    rb"ITEM: (?:ATOMS|ENTRIES) ([^\n]*)\n"
)


def _blocks(path: Path):
    """LAMMPS dump blocks: yields (timestep, header columns, ndarray rows).

    The data lines of every block are parsed in one go by pyarrow's CSV reader (correctly
    rounded, so exact for the ``%.17g`` numbers the decks write), then split into blocks.
    The blocks are found on the bytes: a shipped random141 path dumps 68 MB of contacts,
    whose line-by-line splitting and pandas' reader took 1.2 s (decisions §21).
    """
    if not path.is_file():
        return
    data = path.read_bytes()
    heads, pieces = [], []
    at = data.find(b"ITEM: TIMESTEP")
    while at >= 0:
        m = _BLOCK_HEAD.match(data, at)
        if m is None:
            raise ValueError(f"{path.name}: unreadable block header at byte {at}")
        heads.append((int(m[1]), m[3].decode().split(), int(m[2])))
        at = data.find(b"ITEM: TIMESTEP", m.end())
        pieces.append(data[m.end() : at if at >= 0 else len(data)])
    if not heads:
        return
    ncol = len(heads[0][1])
    if any(len(h[1]) != ncol for h in heads):
        raise ValueError(f"{path.name}: inconsistent number of columns")
    lines = sum(h[2] for h in heads)
    arr = _numbers(b"".join(pieces), ncol) if lines else np.zeros((0, ncol))
    if len(arr) != lines:
        raise ValueError(f"{path.name}: {len(arr)} data lines where its headers count {lines}")
    start = 0
    for step, cols, count in heads:
        yield step, cols, arr[start : start + count]
        start += count


def _numbers(body: bytes, ncol: int) -> np.ndarray:
    """Space-separated lines of ``ncol`` numbers (LAMMPS ends each with a space) -> array."""
    import pyarrow as pa
    from pyarrow import csv

    names = [f"c{i}" for i in range(ncol + 1)]  # the last: empty, after the trailing space
    trailing = body[: body.find(b"\n")].endswith(b" ")
    table = csv.read_csv(
        pa.py_buffer(body),
        # one thread: a sweep runs one task per core, and a second thread would be timed
        # against whichever run shares the core
        read_options=csv.ReadOptions(column_names=names[: ncol + trailing], use_threads=False),
        parse_options=csv.ParseOptions(delimiter=" "),
        convert_options=csv.ConvertOptions(
            column_types={c: pa.float64() for c in names[:ncol]},
            include_columns=names[:ncol],
            null_values=[],  # 'nan' is a number here (a blown-up run), an empty field an error
        ),
    )
    # column-major, as pandas' reader gave it: np.einsum rounds a row's dot product by the
    # layout (the last bit of fn and ft), so the run's contacts keep their bytes
    out = np.empty((table.num_rows, ncol), order="F")
    for i, c in enumerate(names[:ncol]):
        out[:, i] = table[c].to_numpy()
    return out


def contacts_from_local(arr: np.ndarray, stage=None) -> pd.DataFrame:
    """pair/gran/local rows (LOCAL_COLUMNS) -> contract contacts (``stage`` column if given).

    Force BY id1 ON id2 = -(force on id1); normal id1 -> id2; rows with id1 < id2.
    """
    a = np.asarray(arr, float).reshape(-1, len(LOCAL_COLUMNS))
    x1, x2 = a[:, 0:3], a[:, 3:6]
    id1 = np.rint(a[:, 6]).astype(int) - 1
    id2 = np.rint(a[:, 7]).astype(int) - 1
    f_on_1 = a[:, 9:12]
    f = -f_on_1  # by id1 on id2
    swap = id1 > id2
    id1s = np.where(swap, id2, id1)
    id2s = np.where(swap, id1, id2)
    f = np.where(swap[:, None], -f, f)
    xa = np.where(swap[:, None], x2, x1)
    xb = np.where(swap[:, None], x1, x2)
    l = xb - xa
    dist = np.linalg.norm(l, axis=1)
    n = l / np.where(dist > 0, dist, 1.0)[:, None]
    fn = np.einsum("ci,ci->c", f, n)
    ft = np.linalg.norm(f - fn[:, None] * n, axis=1)
    cols = {
        "id1": id1s,
        "id2": id2s,
        "fx": f[:, 0],
        "fy": f[:, 1],
        "fz": f[:, 2],
        "nx": n[:, 0],
        "ny": n[:, 1],
        "nz": n[:, 2],
        "fn": fn,
        "ft": ft,
        "overlap": a[:, 21],
    }
    keys = ["id1", "id2"]
    if stage is not None:
        cols = {"stage": np.asarray(stage, int), **cols}
        keys = ["stage"] + keys
    out = pd.DataFrame(cols)
    return out.sort_values(keys, kind="stable").reset_index(drop=True)


_STAMP = re.compile(r"(?:Setting up run at|finish time) (\w{3} \w{3} +\d+ \d\d:\d\d:\d\d \d{4})")


def _stage_clock(text: str) -> dict:
    """Wall time at each 'GEMSTAGE_DONE k' marker from the harness' clock file
    (gem.engines.dem.run_subprocess), and at the end of the output ("end")."""
    out = {}
    for line in text.splitlines():
        t, _, rest = line.partition(" ")
        words = rest.split()
        if words[:1] == ["EOF"]:
            out["end"] = float(t)
        elif len(words) >= 2 and words[0] == STAGE_MARKER.decode().strip():
            out[int(words[1])] = float(t)
    out.setdefault("end", max(out.values(), default=0.0))
    return out


def _stage_wall_times(log_text: str) -> tuple[dict, dict]:
    """Cumulative wall time at each 'GEMSTAGE_DONE k' marker, from the deck's log.

    LIGGGHTS has no wall clock a deck can read. Its log has the time spent inside each
    ``run`` ("Loop time of ...", microseconds) and wall-clock stamps with 1 s resolution
    ("Setting up run at ...", "finish time ..."). The cumulative loop time is scaled by
    (wall-clock span / total loop time) when the span is longer, which attributes the
    deck's per-check overhead in proportion to the stepping.
    """
    marks, loop = {}, 0.0
    stamps = []
    for line in log_text.splitlines():
        if line.startswith("Loop time of "):
            try:
                loop += float(line.split()[3])
            except (IndexError, ValueError):
                pass
        elif line.startswith("GEMSTAGE_DONE "):
            marks[int(line.split()[1])] = loop
        m = (
            _STAMP.search(line)
            if ("finish time" in line or line.startswith("Setting up run"))
            else None
        )
        if m:
            stamps.append(m.group(1))
    span = 0.0
    if len(stamps) >= 2:
        fmt = "%a %b %d %H:%M:%S %Y"
        try:
            t0 = _dt.datetime.strptime(" ".join(stamps[0].split()), fmt)
            t1 = _dt.datetime.strptime(" ".join(stamps[-1].split()), fmt)
            span = (t1 - t0).total_seconds()
        except ValueError:
            span = 0.0
    scale = span / loop if loop > 0 and span > loop else 1.0
    out = {k: v * scale for k, v in marks.items()}
    out["end"] = loop * scale
    return out, {"loop_time_s": loop, "log_wall_span_s": span, "wall_scale": scale}


def parse(work_dir: Path):
    """``raw/`` + ``end_reason.txt`` + the log -> :class:`gem.engines.dem.RawRun`."""
    from gem.engines.dem import RawRun, LOG_NAME as HARNESS_LOG
    from gem.core.errors import EngineError

    work = Path(work_dir)
    raw = work / RAW_DIR
    log_text = ""
    for name in (HARNESS_LOG, LOG_NAME):
        if (work / name).is_file():
            log_text = (work / name).read_text(errors="replace")
            break
    if "ERROR" in log_text and re.search(r"^ERROR", log_text, re.M):
        line = re.search(r"^ERROR.*$", log_text, re.M).group(0)
        raise EngineError(f"LIGGGHTS reported: {line}", "\n".join(log_text.splitlines()[-30:]))
    end_path = raw / "end_reason.txt"
    if not end_path.is_file():
        raise EngineError(
            f"LIGGGHTS wrote no {RAW_DIR}/end_reason.txt (the deck did not start its stage loop)"
        )
    end_text = end_path.read_text().strip()
    reason, _, detail = end_text.partition(" ")
    if reason == "running":
        raise EngineError(
            "the LIGGGHTS deck stopped inside its stage loop (end_reason.txt still says 'running')",
            "\n".join(log_text.splitlines()[-30:]),
        )
    table = pd.read_csv(work / TABLE_NAME)
    rs = pd.read_csv(raw / "stages_raw.txt", sep=r"\s+")
    missing = [c for c in RAW_STAGE_COLUMNS if c not in rs.columns]
    if missing:
        raise EngineError(f"stages_raw.txt: missing columns {missing}")
    for c in ("stage", "steps", "converged", "step"):
        rs[c] = np.rint(rs[c].astype(float)).astype(int)
    phase = dict(zip(table["stage"].astype(int), table["phase"].astype(str)))
    clock = work / dem.CLOCK_NAME
    if clock.is_file():
        loop, timing = _stage_clock(clock.read_text()), {}
        note = "the harness' clock (since the process started) at each stage's marker line"
    else:  # a work directory run without the harness' clock
        loop, timing = _stage_wall_times(log_text)
        note = "cumulative LIGGGHTS loop time scaled to the wall-clock span of its log (1 s stamps)"
    stages = rs.copy()
    stages["phase"] = [phase.get(int(k), "?") for k in stages["stage"]]
    stages["wall_s"] = [
        loop.get(int(k), loop["end"]) if c == 1 else loop["end"]
        for k, c in zip(stages["stage"], stages["converged"])
    ]
    if len(stages) and (stages["converged"].iloc[:-1] == 0).any():
        raise EngineError("LIGGGHTS output: a non-converged stage before the last row")

    step_to_stage = {
        int(s): int(k) for s, k, c in zip(rs["step"], rs["stage"], rs["converged"]) if c == 1
    }
    carr, cst, parr, pst = [], [], [], []
    for step, cols, arr in _blocks(raw / "contacts.dump"):
        if len(cols) != len(LOCAL_COLUMNS):
            raise EngineError(f"contacts.dump: {len(cols)} columns, expected {len(LOCAL_COLUMNS)}")
        if step in step_to_stage:
            carr.append(arr)
            cst.append(np.full(len(arr), step_to_stage[step], dtype=int))
    for step, cols, arr in _blocks(raw / "positions.dump"):
        if cols != ["id", "x", "y", "z"]:
            raise EngineError(f"positions.dump: columns {cols}, expected id x y z")
        if step in step_to_stage:
            parr.append(arr)
            pst.append(np.full(len(arr), step_to_stage[step], dtype=int))
    if carr:
        contacts = contacts_from_local(np.concatenate(carr), stage=np.concatenate(cst))
    else:
        contacts = pd.DataFrame(columns=dem.RAW_CONTACT_TABLE)
    if parr:
        p = np.concatenate(parr)
        positions = pd.DataFrame(
            {
                "stage": np.concatenate(pst),
                "id": np.rint(p[:, 0]).astype(int) - 1,
                "x": p[:, 1],
                "y": p[:, 2],
                "z": p[:, 3],
            }
        )
        positions = positions.sort_values(["stage", "id"], kind="stable").reset_index(drop=True)
    else:
        positions = pd.DataFrame(columns=POSITION_COLUMNS)
    recorded = set(step_to_stage.values())
    if set(contacts["stage"].unique()) - recorded or len(set(positions["stage"].unique())) != len(
        recorded
    ):
        raise EngineError("LIGGGHTS output: dumps and stage table disagree")

    for name, df in (
        ("stages", stages[dem.RAW_STAGE_TABLE[5:]]),
        ("contacts", contacts[dem.RAW_CONTACT_TABLE[3:]]),
        ("positions", positions[POSITION_COLUMNS[2:]]),
    ):
        vals = df.to_numpy(dtype=float) if len(df) else np.zeros((0, 1))
        if not np.isfinite(vals).all():
            raise EngineError(
                f"LIGGGHTS wrote non-finite numbers into its {name} output "
                "(the dynamics blew up: reduce timestep_factor or the damping)",
                "\n".join(log_text.splitlines()[-30:]),
            )
    extra = {"liggghts": _diagnostics(work, stages, contacts, rs)}
    extra["liggghts"].update(timing)
    extra["liggghts"]["wall_s_note"] = "stages wall_s: " + note
    return RawRun(
        stages=stages[dem.RAW_STAGE_TABLE].reset_index(drop=True),
        contacts=contacts[dem.RAW_CONTACT_TABLE],
        positions=positions[POSITION_COLUMNS].reset_index(drop=True),
        end_reason=reason,
        end_detail=detail,
        extra_meta=extra,
    )


def _diagnostics(work: Path, stages, contacts, rs) -> dict:
    """Numbers for meta.json: derived deck numbers, effort, and the dashpot share."""
    info = {}
    exp = work / "export.json"
    if exp.is_file():
        e = json.loads(exp.read_text())
        info.update(e.get("derived", {}))
        info["density_min_max"] = e.get("density_min_max")
        kn = e.get("kn")
        mu = e.get("friction_coefficient")
    else:
        kn = mu = None
    info["steps_total"] = int(rs["steps"].sum())
    conv = rs[rs["converged"] == 1]
    # at acceptance (before the quench): fastest sphere x largest dashpot coefficient / mean force
    info["dashpot_ratio_max"] = float(conv["dashpot_ratio"].max()) if len(conv) else 0.0
    # after the quench: unbalanced-force ratio of the springs alone
    info["unbalanced_at_rest_max"] = float(conv["unbalanced_at_rest"].max()) if len(conv) else 0.0
    info["contact_detection"] = (
        "pairs within r1 + r2 + skin are neighbours; a pair is a contact while"
        " r1 + r2 - |x2 - x1| > 0 (exactly touching start pairs engage at the first"
        " overlap)"
    )
    info["units"] = (
        "LIGGGHTS 'si' units are used as a consistent unit system; numbers are the scene's"
    )
    if kn and len(contacts):
        spring = kn * contacts["overlap"].to_numpy()
        fn = contacts["fn"].to_numpy()
        ok = spring > 0
        share = np.abs(fn[ok] - spring[ok]) / spring[ok]
        # recorded (quenched) states: fn - kn*overlap must be round-off only (no dashpot
        # part left); reported as a check
        info["dashpot_share_of_fn_max"] = float(share.max()) if len(share) else 0.0
        info["dashpot_share_of_fn_median"] = float(np.median(share)) if len(share) else 0.0
        if mu:
            ratio = contacts["ft"].to_numpy()[ok] / (mu * fn[ok])
            near = ratio[ratio > 1 - 1e-3]
            info["sliding_ratio_min_of_near_cap"] = float(near.min()) if len(near) else None
    return info
