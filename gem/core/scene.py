"""Scene files (TOML): load, apply ``--set`` overrides, validate, fill defaults.

A scene is the complete description of one test: packing, contact law, boundary rule,
load path and per-engine settings. Every key has a declared type, a check and either a
default or the mark REQUIRED; unknown keys are errors, so a typo never silently falls
back to a default. ``Scene.resolved()`` is what every run writes into ``meta.json``.
"""

from __future__ import annotations

import contextlib
import copy
import math
import shutil
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from gem.core.errors import BadInput, not_a_file
from gem.core.records import contact_rule_error

REQUIRED = object()


@dataclass(frozen=True)
class Key:
    default: Any
    type: type
    check: Callable[[Any], str | None] | None = None
    doc: str = ""


def positive(v):
    return None if v > 0 else "must be > 0"


def nonnegative(v):
    return None if v >= 0 else "must be >= 0"


def in_range(lo, hi, *, lo_open=False, hi_open=False):
    def check(v):
        ok_lo = v > lo if lo_open else v >= lo
        ok_hi = v < hi if hi_open else v <= hi
        if ok_lo and ok_hi:
            return None
        return f"must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"

    return check


def one_of(*choices):
    def check(v):
        return None if v in choices else f"must be one of {', '.join(choices)}"

    return check


# DEM settings shared by both engines' stage protocol (docs/engines.md); each
# engine's table starts from these and adds its own.
def _dem_common(damping_default: float) -> dict:
    return {
        "damping": Key(
            damping_default,
            float,
            in_range(0.0, 1.0, hi_open=True),
            "numerical damping (engine-specific meaning)",
        ),
        "timestep_factor": Key(
            0.2,
            float,
            in_range(0.0, 1.0, lo_open=True),
            "dt as a fraction of the critical step of the stiffest contact",
        ),
        "unbalanced_tol": Key(
            1e-4,
            float,
            positive,
            "unbalanced-force ratio below which a stage counts as in equilibrium",
        ),
        "stress_tol": Key(
            1e-4, float, positive, "max |sigma_i - target_i| / p0 for a stage to count as reached"
        ),
        "servo_gain": Key(
            0.5,
            float,
            in_range(0.0, 2.0, lo_open=True),
            "fraction of the estimated strain correction applied per check",
        ),
        "check_interval": Key(100, int, positive, "steps between servo updates / checks"),
        "max_steps_per_stage": Key(
            200000, int, positive, "step budget of one stage before the path ends"
        ),
        "max_strain": Key(
            0.2, float, positive, "|eps_i| beyond which the path ends as a strain runaway"
        ),
        "density": Key(
            2.65, float, positive, "particle density (mass does not enter a quasi-static answer)"
        ),
        "density_scaling": Key(
            False, bool, None, "scale masses so every sphere has the same critical step"
        ),
        "timeout_s": Key(3600.0, float, positive, "wall-clock limit of the engine subprocess"),
        "slip_eps": Key(
            1e-3,
            float,
            in_range(0.0, 0.1),
            "slip test |ft| >= (1 - eps) tan(phi) fn for this engine's output: "
            "damped contacts settle just below the Coulomb cap while a stage relaxes "
            "(docs/decisions.md §4; GEM uses 1e-9)",
        ),
    }


SCHEMA: dict[str, Any] = {
    "name": Key(REQUIRED, str),
    "description": Key("", str),
    "packing": {
        "file": Key(REQUIRED, str, None, "packing CSV, relative to the scene file"),
        "diameter_note": Key("", str, None, "how the diameter was read from the paper"),
    },
    "contact": {
        "kn": Key(REQUIRED, float, positive, "normal spring (force/length)"),
        "kt": Key(REQUIRED, float, nonnegative, "tangential spring (force/length)"),
        "friction_deg": Key(
            REQUIRED, float, in_range(0.0, 90.0, hi_open=True), "interparticle friction angle"
        ),
    },
    "boundary": {
        "rotation": Key("fixed", str, one_of("fixed", "free"), "boundary particles' rotations"),
    },
    "loading": {
        "p0": Key(REQUIRED, float, positive, "isotropic consolidation target"),
        "iso_increment": Key(REQUIRED, float, positive, "stage size while consolidating"),
        "path": Key(REQUIRED, str, one_of("isotropic", "constant_p", "triaxial")),
        "mu_sigma": Key(-1.0, float, in_range(-1.0, 1.0), "constant_p only"),
        "increment": Key(REQUIRED, float, positive, "delta sigma_z per shear stage"),
        "max_stages": Key(2000, int, positive, "limit on the number of shear stages"),
        "control": Key(
            "stress",
            str,
            one_of("stress", "mixed"),
            "shear stages stress-controlled, or mixed: εz raised by strain_increment per "
            "stage while σx, σy are held (triaxial path only)",
        ),
        "strain_increment": Key(
            0.0, float, nonnegative, "Δεz per shear stage when control = mixed (> 0 there)"
        ),
    },
    "output": {
        "contacts": Key(
            "auto",
            str,
            lambda v: contact_rule_error(v),
            "stages whose contacts go into contacts.parquet: all | every:K | slip | none | "
            "auto (all below 1000 spheres, slip stages otherwise)",
        ),
    },
    "gem": {
        "tolerance": Key(
            1e-10,
            float,
            in_range(0.0, 1e-2, lo_open=True),
            "Newton: relative residual (force/mean contact force, stress/p0)",
        ),
        "max_iterations": Key(40, int, positive, "Newton iterations per (sub)stage"),
        "max_halvings": Key(
            6, int, nonnegative, "sub-stepping: how often a failing stage is halved"
        ),
        "geometry": Key(
            "updated",
            str,
            one_of("updated", "small"),
            "updated geometry or small-displacement analysis",
        ),
        "touch_tol": Key(
            1e-9, float, nonnegative, "pairs closer than (1 + touch_tol)(r1 + r2) count as touching"
        ),
        "max_strain_increment": Key(
            0.01, float, positive, "a stage whose strain jump exceeds this is a loss of stability"
        ),
        "jump_factor": Key(
            10.0,
            float,
            positive,
            "a (sub)stage whose converged strain increment is off the tangent prediction by "
            "more than this factor is a snap-through, not a quasi-static step",
        ),
        "snap_through": Key(
            "relax",
            str,
            one_of("relax", "end"),
            "a stage with no quasi-static equilibrium even in its smallest sub-step: relax "
            "through the snap-through to the equilibrium damped motion comes to rest at (as "
            "damped DEM does; stages.csv relaxed = 1), or end the path there",
        ),
        "unstable": Key(
            "keep",
            str,
            one_of("keep", "leave"),
            "a converged stage at an equilibrium that damped motion would not stay at (an "
            "eigenvalue of the damped tangent with a negative real part; up to 600 unknowns): "
            "keep it (Newton's answer), or leave it by relaxation along its fastest-growing "
            "mode to where the motion comes to rest (stages.csv relaxed = 1)",
        ),
        "linear_solver": Key(
            "auto",
            str,
            one_of("auto", "lapack-lu", "pardiso", "superlu", "amg-krylov"),
            "stage system solver; auto: dense LU up to 1500 unknowns, PARDISO below 2e5, "
            "AMG-preconditioned Krylov above",
        ),
        "rotations": Key(
            "auto",
            str,
            one_of("auto", "always"),
            "auto: rotational DOFs only where tangential springs can carry them (friction > 0 "
            "and kt > 0); always: keep them (to measure what modelling more costs)",
        ),
        "rattlers": Key(
            "exclude",
            str,
            one_of("exclude"),
            "internal spheres that cannot be held are taken out of the solve",
        ),
        "timeout_s": Key(1800.0, float, positive, "wall-clock limit of a run"),
        # 0.002: fcc14 mu_sigma = -1 / +1 within 1.0e-4 / 1.3e-4 (gamma_oct, relative max)
        # of the x1/16 run at 0.0005; whole stages (0) are off by 4.4e-4 / 1.6e-3. The error
        # falls with the tolerance (docs/model.md, "The stage solve")
        "path_tolerance": Key(
            0.002,
            float,
            nonnegative,
            "largest turn (radians, weighted by the contact's |ft| over the mean contact "
            "force, capped at 1) of a sliding contact's force per sub-step: a stage is split "
            "into ceil(turn / path_tolerance) pieces, down to 2^-max_halvings of it; "
            "0: whole stages",
        ),
        "events": Key(
            "off",
            str,
            one_of("off", "locate"),
            "locate: a converged step is advanced from contact-status change to change "
            "(a pair starting or stopping to slide, opening, closing), each located on the "
            "equilibria of the step's fractions to 1e-3 of the step; off: each step in one "
            "backward-Euler update of the contact law (exact through a slip onset in a fixed "
            "direction; meta.json contact_events counts them)",
        ),
    },
    "yade": {
        **_dem_common(0.8),
        # YADE relaxes a stage in a few hundred steps: checking every 50 steps halves the
        # steps per stage against 100 at the same accuracy (fcc14 and random141 measured)
        "check_interval": Key(50, int, positive, "steps between servo updates / checks"),
        # the script's servo modulus is the affine (Voigt) upper bound, so a full
        # correction per check does not overshoot (fcc14, random141 measured)
        "servo_gain": Key(
            1.0,
            float,
            in_range(0.0, 2.0, lo_open=True),
            "fraction of the estimated strain correction applied per check",
        ),
        "servo_modulus": Key(
            0.0,
            float,
            nonnegative,
            "servo modulus M (stress/strain); 0 = affine estimate from the packing's touching "
            "pairs",
        ),
        "progress_every": Key(
            50, int, nonnegative, "the script prints a line every N recorded stages (0: never)"
        ),
    },
    # LIGGGHTS (gem/engines/liggghts.py): "damping" is the damping ratio of the NORMAL
    # contact dashpot (gamman of hooke/stiffness; it enters LIGGGHTS' Coulomb cap, hence
    # 0 by default), "tangential_damping" that of the tangential one (gammat; damps spins).
    # LIGGGHTS has no Cundall local damping: fix viscous on the internal spheres damps the
    # slow translational modes.
    "liggghts": {
        **_dem_common(0.0),
        # measured (fcc14, random141): gain 1 and 20-step checks settle a stage in the
        # fewest steps (1.5 still converges); one check is one `run` command. Equal masses
        # (density_scaling) let the polydisperse random141 settle 1.5-2.5x faster.
        "servo_gain": Key(
            1.0,
            float,
            in_range(0.0, 2.0, lo_open=True),
            "fraction of the estimated strain correction applied per check",
        ),
        "check_interval": Key(20, int, positive, "steps between servo updates / checks"),
        "density_scaling": Key(
            True, bool, None, "scale masses so every sphere has the same critical step"
        ),
        "tangential_damping": Key(
            0.2,
            float,
            in_range(0.0, 1.0, hi_open=True),
            "damping ratio of the tangential contact dashpot (gammat); 'damping' is the normal "
            "one (gamman)",
        ),
        "viscous_damping": Key(
            0.5,
            float,
            nonnegative,
            "fix viscous on internal spheres: gamma = viscous_damping * 2 sqrt(kn m_mean)",
        ),
        "skin": Key(
            0.5,
            float,
            positive,
            "neighbour skin as a fraction of the smallest radius (finds exactly touching pairs)",
        ),
    },
}

_SECTIONS = [k for k, v in SCHEMA.items() if isinstance(v, dict)]


@dataclass
class Scene:
    """A validated scene: ``data`` holds every key, defaults filled in.

    A scene read from a file has ``source`` (the TOML) and finds its packing CSV relative
    to it; a scene built in memory (:meth:`from_dict` with ``packing=``) holds the
    :class:`gem.core.packing.Packing` itself and has no files until an engine needs them
    (:meth:`materialised`)."""

    name: str
    source: Path
    data: dict
    overrides: list[str] = field(default_factory=list)
    packing: Any = None  # a Packing for scenes built in memory, else None

    @classmethod
    def from_dict(cls, data: dict, packing=None, overrides=()) -> "Scene":
        """A scene from the structure of a scene TOML. With ``packing`` (a Packing) the
        ``[packing]`` table must be absent; without it ``packing.file`` is read relative
        to the working directory."""
        return scene_from_dict(data, Path.cwd() / "<in memory>.toml", overrides, packing=packing)

    @property
    def packing_path(self) -> Path | None:
        if self.packing is not None:
            return None
        return (self.source.parent / self.data["packing"]["file"]).resolve()

    def section(self, name: str) -> dict:
        return self.data[name]

    def resolved(self) -> dict:
        out = copy.deepcopy(self.data)
        out["packing"]["resolved_path"] = str(self.packing_path or "")
        return out

    def with_overrides(self, overrides) -> "Scene":
        """A new scene with more ``KEY=VALUE`` overrides applied (validated again)."""
        data = copy.deepcopy(self.data)
        if self.packing is not None:
            data.pop("packing", None)
        return scene_from_dict(
            data, self.source, list(self.overrides) + list(overrides), packing=self.packing
        )

    @contextlib.contextmanager
    def materialised(self, directory=None):
        """This scene backed by files, for the engines: itself if it was read from a file,
        else a copy whose packing CSV is written into ``directory`` (a temporary directory
        when None, removed on exit)."""
        if self.packing is None:
            yield self
            return
        from gem.core.packing import write_packing

        tmp = directory is None
        where = Path(tempfile.mkdtemp(prefix=f"gem-scene-{self.name}-") if tmp else directory)
        try:
            where.mkdir(parents=True, exist_ok=True)
            write_packing(self.packing, where / f"{self.name}.csv")
            data = copy.deepcopy(self.data)
            data["packing"] = {"file": f"{self.name}.csv"}
            yield Scene(self.name, where / f"{self.name}.toml", data, list(self.overrides))
        finally:
            if tmp:
                shutil.rmtree(where, ignore_errors=True)


def _type_name(t) -> str:
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}[t]


def _coerce(value, key: Key, file, dotted):
    t = key.type
    if t is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        value = float(value)
        if not math.isfinite(value):
            raise BadInput("must be finite", file=file, key=dotted, value=value)
    elif not (isinstance(value, t) and not (t is int and isinstance(value, bool))):
        raise BadInput(f"must be {_type_name(t)}", file=file, key=dotted, value=value)
    if key.check is not None:
        msg = key.check(value)
        if msg:
            raise BadInput(msg, file=file, key=dotted, value=value)
    return value


def _parse_override_value(text: str, key: Key, file, dotted):
    t = key.type
    try:
        if t is bool:
            if text.lower() not in ("true", "false"):
                raise ValueError
            return text.lower() == "true"
        if t is int:
            return int(text)
        if t is float:
            return float(text)
        return text
    except ValueError:
        raise BadInput(
            f"--set value must be {_type_name(t)}", file=file, key=dotted, value=text
        ) from None


def _lookup(dotted: str, file, text: str | None = None):
    """The schema's Key at ``dotted``; BadInput naming the value given (``text``) if none."""
    parts = dotted.split(".")
    node = SCHEMA
    for part in parts:
        if not isinstance(node, dict) or part not in node:
            raise BadInput("unknown key", file=file, key=dotted, value=text)
        node = node[part]
    if not isinstance(node, Key):
        raise BadInput("is a table, not a key", file=file, key=dotted, value=text)
    return node


def apply_override(data: dict, item: str, file) -> None:
    if "=" not in item:
        raise BadInput("--set needs KEY=VALUE", file=file, key=item, value=None)
    dotted, text = item.split("=", 1)
    dotted, text = dotted.strip(), text.strip()
    if not dotted:
        raise BadInput("--set needs KEY=VALUE", file=file, key=item, value=None)
    key = _lookup(dotted, file, text)
    value = _parse_override_value(text, key, file, dotted)
    node = data
    *heads, last = dotted.split(".")
    for h in heads:
        node = node.setdefault(h, {})
        if not isinstance(node, dict):
            raise BadInput("is not a table", file=file, key=h, value=node)
    node[last] = value


def _validate(data: dict, schema: dict, file, prefix="") -> dict:
    for k in data:
        if k not in schema:
            raise BadInput("unknown key", file=file, key=prefix + k, value=data[k])
    out = {}
    for k, spec in schema.items():
        dotted = prefix + k
        if isinstance(spec, dict):
            sub = data.get(k, {})
            if not isinstance(sub, dict):
                raise BadInput("must be a table", file=file, key=dotted, value=sub)
            out[k] = _validate(sub, spec, file, dotted + ".")
        elif k in data:
            out[k] = _coerce(data[k], spec, file, dotted)
        elif spec.default is REQUIRED:
            raise BadInput("missing required key", file=file, key=dotted, value=None)
        else:
            out[k] = spec.default
    return out


def _cross_checks(d: dict, file) -> None:
    load = d["loading"]
    if load["p0"] / load["iso_increment"] > 100000:
        raise BadInput(
            "more than 100000 consolidation stages: increase loading.iso_increment",
            file=file,
            key="loading.p0",
            value=load["p0"],
        )
    if load["control"] == "mixed" and load["path"] != "triaxial":
        raise BadInput(
            "mixed control holds σx = σy = p0 while εz rises: it needs path = triaxial",
            file=file,
            key="loading.control",
            value=load["control"],
        )
    if load["control"] == "mixed" and not load["strain_increment"] > 0:
        raise BadInput(
            "mixed control needs a strain increment > 0",
            file=file,
            key="loading.strain_increment",
            value=load["strain_increment"],
        )
    if load["path"] == "constant_p" and load["increment"] >= 3 * load["p0"]:
        raise BadInput(
            "the first shear stage would already need a tensile stress",
            file=file,
            key="loading.increment",
            value=load["increment"],
        )


def scene_from_dict(raw: dict, source: Path, overrides=(), packing=None) -> Scene:
    data = copy.deepcopy(raw)
    if packing is not None:
        from gem.core.packing import Packing, validate

        if "packing" in data:
            raise BadInput(
                "give the packing either as [packing] or as packing=, not both",
                file=source,
                key="packing",
                value=data["packing"],
            )
        if not isinstance(packing, Packing):
            raise BadInput("must be a gem.Packing", key="packing", value=type(packing).__name__)
        validate(packing, "<in-memory packing>")
        data["packing"] = {"file": "<in memory>"}
    for item in overrides:
        apply_override(data, item, source)
    resolved = _validate(data, SCHEMA, source)
    _cross_checks(resolved, source)
    scene = Scene(
        name=resolved["name"],
        source=Path(source).resolve(),
        data=resolved,
        overrides=list(overrides),
        packing=packing,
    )
    problem = None if packing is not None else not_a_file(scene.packing_path)
    if problem:
        raise BadInput(
            f"packing file {problem}",
            file=source,
            key="packing.file",
            value=resolved["packing"]["file"],
        )
    return scene


def read_toml(path, what: str = "file") -> dict:
    """Parse a TOML file; a missing or malformed file is :class:`BadInput` naming it."""
    path = Path(path)
    problem = not_a_file(path)
    if problem:
        raise BadInput(f"{what} {problem}", file=path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"not valid TOML ({exc})", file=path) from None


def load_scene(path, overrides=()) -> Scene:
    """Read, override, validate. Raises :class:`BadInput` naming file, key and value."""
    return scene_from_dict(read_toml(path, "scene file"), Path(path), overrides)


def to_toml(data: dict) -> str:
    """Serialise a resolved scene back to TOML (flat tables, our value types only)."""

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, int):
            return str(v)
        return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'

    lines = [f"{k} = {fmt(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines += [f"{kk} = {fmt(vv)}" for kk, vv in v.items() if not isinstance(vv, dict)]
    return "\n".join(lines) + "\n"
