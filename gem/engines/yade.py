"""YADE adapter (docs/engines.md): export a standalone script, read its raw output.

Physics-free translation only. The model and the stage protocol live in the script
template ``templates/yade_script.py`` (docs/model.md §3: constant kn/kt via one material per
sphere, CundallStrack, blocked boundary spheres driven drift-free, damped dynamics,
stress servo); this module fills its CONFIG block from a :class:`gem.core.scene.Scene`,
writes the packing and the stage targets beside it, and turns ``raw/*.csv`` +
``raw/end.json`` into the neutral :class:`gem.engines.dem.RawRun` tables.

``yade -n -x`` always starts a TCP python prompt (first free port from 9000) and an
XML-RPC server (first free port from 21000); both pick the next port when one is taken
(bind-and-retry), so parallel runs do not collide (see tests/test_yade.py).
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd

import gem
from gem.engines import dem

NAME = "yade"
BINARY = os.environ.get("GEMWB_YADE", "yade")
SCRIPT_NAME = "yade_script.py"
PACKING_NAME = "packing.csv"
TARGETS_NAME = "targets.csv"
RAW_DIR = "raw"
TEMPLATE = Path(__file__).with_name("templates") / "yade_script.py"

POSITION_COLUMNS = ["stage", "id", "x", "y", "z"]


def available() -> bool:
    return shutil.which(BINARY) is not None


@functools.lru_cache(maxsize=1)
def version() -> str:
    """YADE's own version string, from ``yade --version`` (e.g. ``2023.02a``)."""
    out = subprocess.run(
        [BINARY, "--version"], capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL
    )
    m = re.search(r"Yade version:\s*(\S+)", out.stdout + out.stderr)
    if not m:
        from gem.core.errors import EngineError

        raise EngineError(
            f"could not read the version from `{BINARY} --version`",
            (out.stdout + out.stderr)[-2000:],
        )
    return m.group(1)


def command(script: Path) -> list[str]:
    """argv to run the exported script (cwd = script.parent): headless, exit at the end,
    1 thread."""
    return [BINARY, "-j1", "-n", "-x", str(Path(script).resolve())]


def _settings(scene) -> dict:
    return dict(scene.data["yade"])


def _literal(value) -> str:
    """A Python literal that round-trips (floats via repr)."""
    if isinstance(value, dict):
        inner = "".join(f"    {k!r}: {_literal(v)},\n" for k, v in value.items())
        return "{\n" + inner + "}"
    if isinstance(value, (list, tuple)):
        return "(" + ", ".join(_literal(v) for v in value) + ("," if len(value) == 1 else "") + ")"
    return repr(value)


def _config_block(scene, *, settings, centre, v0, drive, end_of_table, ramp_checks, derived) -> str:
    c = scene.data["contact"]
    scaled = settings["density_scaling"]
    lines = [
        "# ==== BEGIN CONFIG (written by `gemwb export`; you may edit by hand) =========",
        f"SCENE_NAME = {scene.name!r}",
        f"WORKBENCH_VERSION = {gem.__version__!r}",
        f"PACKING_FILE = {PACKING_NAME!r}   # id,x,y,z,radius,role",
        f"TARGETS_FILE = {TARGETS_NAME!r}   # stage,phase,target_s* (stress) / target_e* (strain)",
        f"DRIVE = {drive!r}               # stress | strain",
        f"RAMP_CHECKS = {int(ramp_checks)!r}              "
        "# strain drive: checks over which a stage's strain is ramped",
        f"KN = {float(c['kn'])!r}",
        f"KT = {float(c['kt'])!r}",
        f"FRICTION_DEG = {float(c['friction_deg'])!r}",
        f"BOUNDARY_ROTATION = {scene.data['boundary']['rotation']!r}",
        f"P0 = {float(scene.data['loading']['p0'])!r}",
        f"CENTRE = {_literal(tuple(float(v) for v in centre))}   "
        "# reference centre c (centroid of boundary reference positions)",
        f"V0 = {float(v0)!r}   # convex hull volume of the boundary reference centres",
        f"END_OF_TABLE = {end_of_table!r}   # end_reason when every stage was reached",
        "# numbers computed once for every DEM engine (gem.engines.dem.derived_settings)",
        f"DT = {derived['dt']!r}   # timestep = timestep_factor * DT_CRIT",
        f"DT_CRIT = {derived['dt_crit']!r}   # sqrt(2 m_min / max(KN, 3.5 KT))",
        f"M_MIN = {derived['mass_min']!r}   # lightest free sphere",
        f"SERVO_MODULUS = {derived['servo_modulus']!r}   # servo M",
        f"SERVO_MODULUS_SOURCE = {derived['servo_modulus_source']!r}",
        f"SPHERE_MASS = {float(derived['mass_max']) if scaled else None!r}"
        "   # density scaling: every sphere's mass (None: off)",
        f"SETTINGS = {_literal(settings)}",
        "",
    ]
    return "\n".join(lines)


def _header(scene, settings) -> str:
    rows = [
        f" scene:      {scene.name}  ({scene.source})",
        f" overrides:  {' '.join(scene.overrides) if scene.overrides else '(none)'}",
        f" packing:    {scene.packing_path}  (copied beside this script as {PACKING_NAME})",
        f" contact:    kn = {scene.data['contact']['kn']!r}, kt = {scene.data['contact']['kt']!r}, "
        f"friction = {scene.data['contact']['friction_deg']!r} deg",
        f" loading:    {json.dumps(scene.data['loading'])}",
        f" settings:   [yade] {json.dumps(settings)}",
        f" written by: gem-workbench {gem.__version__} (gemwb export --engine yade), "
        f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}",
    ]
    return "\n".join("#" + r for r in rows)


def export(scene, out_dir: Path, *, strain_stages=None, ramp_checks: int = 20) -> Path:
    """Write ``yade_script.py``, ``packing.csv`` and ``targets.csv`` into ``out_dir``.

    ``strain_stages`` (tests, sanity checks): rows ``(ex, ey, ez)`` of boundary strain to
    drive to instead of the scene's stress stages.
    """
    from gem.core.loadpath import boundary_centre, stage_targets
    from gem.core.measures import hull_volume
    from gem.core.packing import read_packing
    from gem.engines.dem import derived_settings

    out_dir = Path(out_dir)
    packing = read_packing(scene.packing_path)  # bad input before anything is written
    out_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(scene.packing_path, out_dir / PACKING_NAME)
    centre = boundary_centre(packing)
    v0 = hull_volume(packing.pos[packing.boundary])
    settings = _settings(scene)
    derived = derived_settings(
        packing, scene.data["contact"], settings, scene.data["boundary"]["rotation"]
    )

    if strain_stages is None:
        targets = stage_targets(scene)
        drive = "stress"
        cols = ["target_sx", "target_sy", "target_sz"]
        n_shear = int((targets["phase"] == "shear").sum())
        load = scene.data["loading"]
        end_of_table = (
            "max_stages"
            if load["path"] != "isotropic" and n_shear >= load["max_stages"]
            else "path_complete"
        )
    else:
        e = pd.DataFrame(
            [tuple(float(v) for v in r) for r in strain_stages],
            columns=["target_ex", "target_ey", "target_ez"],
        )
        targets = pd.concat(
            [pd.DataFrame({"stage": range(1, len(e) + 1), "phase": "strain"}), e], axis=1
        )
        drive = "strain"
        cols = list(e.columns)
        end_of_table = "path_complete"
    extra = ["control", "target_ez"] if drive == "stress" else []
    with open(out_dir / TARGETS_NAME, "w") as fh:
        fh.write(",".join(["stage", "phase"] + cols + extra) + "\n")
        for row in targets.itertuples(index=False):
            d = row._asdict()
            fh.write(
                f"{int(d['stage'])},{d['phase']},"
                + ",".join("%.17g" % float(d[c]) for c in cols)
                + ("," + d["control"] + "," + "%.17g" % float(d["target_ez"]) if extra else "")
                + "\n"
            )

    text = TEMPLATE.read_text()
    begin = text.index("# ==== BEGIN CONFIG")
    end = text.index("# ==== END CONFIG")
    text = (
        text[:begin]
        + _config_block(
            scene,
            settings=settings,
            centre=centre,
            v0=v0,
            drive=drive,
            end_of_table=end_of_table,
            ramp_checks=ramp_checks,
            derived=derived,
        )
        + text[end:]
    )
    text = text.replace("# @@HEADER@@", _header(scene, settings), 1)
    script = out_dir / SCRIPT_NAME
    script.write_text(text)
    return script


# pandas >= 3 parses floats exactly by default (and deprecates the option); pandas 2's
# default parser may be off by an ulp, so ask it for round-trip parsing explicitly
_EXACT = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}


def _read_csv(path: Path, columns: list[str]) -> pd.DataFrame:
    df = pd.read_csv(path, **_EXACT)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"{path.name}: missing columns {missing}")
    return df[columns]


def parse(work_dir: Path):
    """``raw/*.csv`` + ``raw/end.json`` -> :class:`gem.engines.dem.RawRun`."""
    from gem.engines.dem import RawRun
    from gem.core.errors import EngineError

    raw = Path(work_dir) / RAW_DIR
    end_path = raw / "end.json"
    if not end_path.is_file():
        raise EngineError(f"YADE wrote no {RAW_DIR}/end.json (the script did not finish)")
    end = json.loads(end_path.read_text())
    if end.get("end_reason") in ("error", "timeout", None):
        raise EngineError(
            f"YADE script ended with {end.get('end_reason')!r}: {end.get('end_detail')}",
            end.get("traceback", ""),
        )
    stages = _read_csv(raw / "stages.csv", dem.RAW_STAGE_TABLE)
    stages["phase"] = stages["phase"].astype(str)
    for c in ("stage", "steps", "converged"):
        stages[c] = stages[c].astype(int)
    contacts = _read_csv(raw / "contacts.csv", dem.RAW_CONTACT_TABLE)
    for c in ("stage", "id1", "id2"):
        contacts[c] = contacts[c].astype(int)
    positions = _read_csv(raw / "positions.csv", POSITION_COLUMNS)
    for c in ("stage", "id"):
        positions[c] = positions[c].astype(int)
    if len(stages) and (stages["converged"].iloc[:-1] == 0).any():
        raise EngineError("YADE output: a non-converged stage before the last row")
    extra = {
        "yade": {
            k: end[k]
            for k in (
                "dt",
                "dt_crit",
                "dt_formula",
                "m_min",
                "servo_modulus",
                "servo_modulus_source",
                "steps_total",
                "wall_s",
                "contact_detection",
                "stages_recorded",
                "yade_version",
            )
            if k in end
        },
        "density_scaling": bool(end.get("settings", {}).get("density_scaling", False)),
    }
    dens = end.get("density_by_id", {})
    if dens:
        vals = list(dens.values())
        extra["yade"]["density_min_max"] = [min(vals), max(vals)]
        if extra["density_scaling"]:
            extra["yade"]["density_by_id"] = dens
    return RawRun(
        stages=stages,
        contacts=contacts,
        positions=positions,
        end_reason=end["end_reason"],
        end_detail=end.get("end_detail", ""),
        extra_meta=extra,
    )
