"""The GEM reference engine: run a scene in-process and write its run directory."""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from gem import __version__ as WORKBENCH_VERSION
from gem.core import records
from gem.engines import base_meta, now_iso
from gem.core.errors import EngineError
from gem.core.loadpath import boundary_centre, stage_targets, target_columns
from gem.core.measures import friction_coefficient, hull_volume, spring_energies
from gem.core.packing import read_packing
from gem.core.rundir import write_run
from gem.solver import kinematics
from gem.solver.path import StageTarget, run_path
from gem.solver.settings import Settings
from gem.solver.stage import Model

NAME = "gem"


def version() -> str:
    """The release and a digest of the source: GEM's answers and wall times follow the
    code, so a sweep's cache (keyed by this string) must not hand back a run of other code
    under the same release number."""
    return f"gem-workbench {WORKBENCH_VERSION} (source {_package_digest()})"


@functools.lru_cache(maxsize=1)
def _package_digest() -> str:
    return source_digest(Path(__file__).resolve().parents[1])


def source_digest(root: Path) -> str:
    """SHA-256 (first 12 hex digits) of the Python files under ``root``, their relative
    names and bytes."""
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def show_progress(progress: bool | None) -> bool:
    if progress is not None:
        return progress
    return sys.stderr.isatty() and not os.environ.get("CI")


def models_rotations(scene) -> bool:
    """Rotations carry stiffness only through tangential springs: without friction or kt,
    the rotational DOFs are not modelled at all (no regularisation of a null space)."""
    c = scene.data["contact"]
    return scene.data["gem"]["rotations"] == "always" or (c["kt"] > 0 and c["friction_deg"] > 0)


def solver_settings(scene) -> Settings:
    """The scene's [gem] table (and boundary rotation) as the solver's settings record."""
    g = scene.data["gem"]
    return Settings(
        tolerance=g["tolerance"],
        max_iterations=g["max_iterations"],
        max_halvings=g["max_halvings"],
        small=g["geometry"] == "small",
        max_strain_increment=g["max_strain_increment"],
        jump_factor=g["jump_factor"],
        rotations=models_rotations(scene),
        boundary_rotation_free=scene.data["boundary"]["rotation"] == "free",
        path_tolerance=g["path_tolerance"],
        events=g["events"],
        linear_solver=g["linear_solver"],
        snap_through=g["snap_through"],
        unstable=g["unstable"],
        deadline=time.monotonic() + g["timeout_s"] if g.get("timeout_s") else None,
    )


def solver_model(scene, packing) -> Model:
    """The packing and contact law as arrays. Coordinates about the boundary centre: overlaps
    are differences of nearly equal distances, and a scene placed far from the origin would
    otherwise lose digits to the absolute coordinates (residual floor eps·|x|/overlap)."""
    c = scene.data["contact"]
    ref = packing.pos - boundary_centre(packing)
    law = kinematics.ContactLaw(
        kn=c["kn"],
        kt=c["kt"],
        mu=friction_coefficient(c["friction_deg"]),
        touch_tol=scene.data["gem"]["touch_tol"],
    )
    return Model(
        radius=packing.radius,
        boundary=packing.boundary,
        ref_pos=ref,
        volume0=hull_volume(ref[packing.boundary]),
        law=law,
        p_scale=scene.data["loading"]["p0"],
    )


TARGET_STRESS = ("target_sx", "target_sy", "target_sz")


def solver_targets(targets) -> list[StageTarget]:
    """Stage targets as records: a "mixed" stage prescribes ε_z (contracts: target_ez)."""
    # ``targets``: loadpath.target_columns or its DataFrame (stage_targets), column by column
    stress = np.column_stack([np.asarray(targets[k], float) for k in TARGET_STRESS])
    n = len(stress)
    control = list(targets["control"]) if "control" in targets else ["stress"] * n
    mixed = np.array(control) == "mixed"
    ez = np.asarray(targets["target_ez"], float) if "target_ez" in targets else np.zeros(n)
    return [
        StageTarget(
            int(stage),
            str(phase),
            stress[i],
            np.array([False, False, bool(mixed[i])]),
            np.array([0.0, 0.0, ez[i] if mixed[i] else 0.0]),
        )
        for i, (stage, phase) in enumerate(
            zip(np.asarray(targets["stage"]).tolist(), list(targets["phase"]))
        )
    ]


def scene_path(scene, packing, targets, ws=None, model=None, settings=None):
    """Run the solver on a scene: yields (StageOutcome, Model) per stage (used by the tests).
    ``model`` and ``settings``: those of ``ws`` when the caller made it (built once)."""
    model = solver_model(scene, packing) if model is None else model
    frozen = np.zeros(packing.n, bool)
    frozen[packing.rattlers] = True
    settings = solver_settings(scene) if settings is None else settings
    for out in run_path(model, settings, solver_targets(targets), frozen, ws):
        yield out, model


def stability_test(settings, ws) -> str:
    """What gem.unstable = "leave" did about each converged stage (meta model.stability_test)."""
    from gem.solver.stability import STABILITY_UP_TO, covers

    if settings.unstable != "leave":
        return "not run (gem.unstable = keep)"
    if not covers(ws):
        return (
            f"not run: {ws.dofs.size} unknowns, above the {STABILITY_UP_TO} whose eigenvalues "
            "are computed; Newton's equilibria are kept"
        )
    return "every converged stage"


def end_of_path(scene, targets, last_ok: int) -> tuple[str, str]:
    load = scene.data["loading"]
    n_shear = int((np.asarray(targets["phase"]) == "shear").sum())
    if load["path"] != "isotropic" and n_shear == load["max_stages"]:
        return "max_stages", f"stage limit loading.max_stages = {load['max_stages']} reached"
    if load["path"] != "isotropic":
        return "path_complete", "all targets reached; the next would need a tensile stress"
    return "path_complete", "isotropic consolidation complete"


def simulate(scene, *, progress: bool | None = None):
    """Run the scene; returns (stages DataFrame, contacts DataFrame, meta dict)."""
    import pandas as pd  # here, not at import: a GEM run needs none (decisions §20)

    stages, contacts, meta = simulate_tables(scene, progress=progress)
    return pd.DataFrame(stages), pd.DataFrame(contacts, columns=records.CONTACT_COLUMNS), meta


def simulate_tables(scene, *, progress: bool | None = None):
    """:func:`simulate` with the stages and contacts as {column: array} (the run writer
    takes them as they are: no DataFrame between the solver and the files)."""
    from gem.solver.path import make_workspace

    # the clock includes reading and validating the packing, as a DEM engine's includes its
    # start-up and reading its input
    t0 = time.perf_counter()
    packing = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    targets = target_columns(scene)
    n_targets = len(targets["stage"])
    c = scene.data["contact"]
    rows, raws = [], []
    end_reason, end_detail, end_info = None, "", {}
    bar = None
    if show_progress(progress):
        from tqdm import tqdm

        bar = tqdm(total=n_targets, desc=f"gem {scene.name}", unit="stage", leave=False)
    total_iterations = 0
    located_events = {}  # stage: contact events located inside it (gem.events = "locate")
    model = solver_model(scene, packing)
    settings = solver_settings(scene)
    frozen = np.zeros(packing.n, bool)
    frozen[packing.rattlers] = True
    ws = make_workspace(model, settings, frozen)
    detached_spans: list[dict] = []  # runs of stages with the same detached spheres
    for out, model in scene_path(scene, packing, targets, ws, model, settings):
        total_iterations += out.iterations
        if out.events:
            located_events[int(out.stage)] = int(out.events)
        if not out.converged and not rows and ws.closing_strain is not None:
            end_reason = "no_equilibrium"
            end_detail = (
                "no contact in the initial packing (no pair within gem.touch_tol of touching):"
                f" its gaps closed by an isotropic strain of {ws.closing_strain:.6g}, stage 1 "
                f"has no equilibrium: {out.reason}"
            )
            break
        if not out.converged:
            if out.reason == "wall-clock limit":
                raise EngineError(
                    f"gem: wall-clock limit gem.timeout_s = {scene.data['gem']['timeout_s']:g} s"
                    f" reached at stage {out.stage}"
                )
            end_reason, end_info = out.end or ("no_equilibrium", {})
            last = contact_records(raws[-1:], rows[-1:], c)[1]  # its stress ratio only
            ratio = float(stages_of(rows[-1:], last)["stress_ratio"][0]) if rows else 0.0
            tangent = end_info.get("tangent_ratio"), end_info.get("tangent_ratio_next")
            end_detail = (
                f"stage {out.stage} ({out.phase}) has no equilibrium after {out.substeps} "
                f"sub-steps: {out.reason}"
                + (f", nor by relaxation: {out.relax_failure}" if out.relax_failure else "")
                + "; last converged stage "
                f"{rows[-1]['stage'] if rows else 0} at tau_oct/p = {ratio:.6g}"
            )
            if tangent[0] is not None:
                end_detail += (
                    f"; smallest stress-strain tangent eigenvalue / elastic = {tangent[0]:.3g}"
                    f" there, {tangent[1]:.3g} with the statuses one tangent step on"
                )
            break
        eq = out.equilibrium
        st = eq.contacts
        volume = (
            model.volume0 if settings.small else model.volume0 * float(np.prod(1.0 - eq.strain))
        )
        detached_now = [int(i) for i in out.detached]
        if not detached_spans or detached_spans[-1]["spheres"] != detached_now:
            detached_spans.append(
                {"from_stage": out.stage, "to_stage": out.stage, "spheres": detached_now}
            )
        detached_spans[-1]["to_stage"] = out.stage
        # the stage's contacts, as the solver left them: their table, stress, counts and
        # stored energy are derived once for the whole path (contact_records)
        raws.append(StageContacts(eq.pairs, st.normal, st.branch, st.overlap, st.fn, st.ft))
        # the stage's raw record: its stages.csv row is computed with all the others
        rows.append(
            dict(
                stage=out.stage,
                phase=out.phase,
                targets=out.target,
                strain=eq.strain.copy(),
                volume=volume,
                effort=out.iterations,
                residual=out.residual,
                wall_s=time.perf_counter() - t0,
                n_detached=len(detached_now),
                substeps=out.substeps,
                coarse_substeps=out.coarse,
                jump_ratio=out.jump_ratio,
                work=eq.work,
                dissipation=eq.dissipation,
                relaxed=int(out.relaxed),
                departed=out.departed,
            )
        )
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if end_reason is None:
        end_reason, end_detail = end_of_path(scene, targets, rows[-1]["stage"] if rows else 0)
    contacts, per_stage = contact_records(raws, rows, c)
    stages = stages_of(rows, per_stage)
    if rows:  # mixed control: stages are matched by target_ez (as in the DEM runs)
        at = np.searchsorted(targets["stage"], stages["stage"])
        stages["control"] = targets["control"][at]
        stages["target_ez"] = targets["target_ez"][at]
    settings_meta = dict(scene.data["gem"], linear_solver=ws.linear.kind)
    meta = base_meta(scene, NAME, version(), settings_meta)
    meta.update(
        end_reason=end_reason,
        end_detail=end_detail,
        end_of_path=end_info,
        exit_status=0,
        end_time=now_iso(),
        wall_s=time.perf_counter() - t0,
        total_iterations=total_iterations,
        contact_events={
            "located": sum(located_events.values()),
            "per_stage": [[stage, k] for stage, k in located_events.items()],
        },
        last_converged_stage=int(rows[-1]["stage"]) if rows else 0,
        n_targets=n_targets,
        model={
            "rotational_dofs": models_rotations(scene),
            "rotational_dofs_note": "dropped when friction or kt is zero: "
            "rotations carry no stiffness then",
            "geometry": scene.data["gem"]["geometry"],
            "rattlers": [int(i) for i in packing.rattlers],
            "rattler_treatment": "start detached: held where they are outside the unknowns "
            "until a contact of theirs carries load (docs/model.md, detachment)",
            "detached_spheres": [s for s in detached_spans if s["spheres"]],
            # stages reached by relaxation through a snap-through (gem.snap_through)
            "relaxed_stages": [int(r["stage"]) for r in rows if r["relaxed"]],
            # ...of them, stages whose Newton equilibrium was unstable and left (gem.unstable)
            "unstable_left_stages": [int(r["stage"]) for r in rows if r["departed"]],
            "stability_test": stability_test(settings, ws),
            "regularised_linear_solves": ws.linear.regularised,
            # a packing with no contact: the isotropic strain of every sphere that closed its
            # first gap before stage 1 (included in the strains recorded; null: none needed)
            "closing_strain": ws.closing_strain,
        },
        timing={
            "evaluate_s": ws.timing.evaluate_s,
            "assemble_s": ws.timing.assemble_s,
            "solve_s": ws.linear.solve_s,
            "factorizations": ws.linear.factorizations,
            "solves": ws.linear.solves,
            "iterations": ws.timing.iterations,
            # of them, modified-Newton steps taken in the compiled loop (dense systems; its
            # time is in newton_loop_s, its back-substitutions in "solves")
            "modified_steps": ws.timing.modified_steps,
            # dense systems: Newton's loop compiled, its evaluations, assemblies and solves
            # together (not in evaluate_s, assemble_s, solve_s)
            "newton_loop_s": ws.timing.newton_loop_s,
            "stages": len(rows),
            "patterns_built": ws.patterns_built,
            # Newton steps solved by GMRES with the kept sparse factor, its iterations
            # (back-substitutions, also counted in "solves"), and the attempts that stalled
            "krylov_solves": ws.linear.krylov_solves,
            "krylov_iterations": ws.linear.krylov_iterations,
            "krylov_fallbacks": ws.linear.krylov_fallbacks,
            # PARDISO's factors: single precision (refined by GMRES) unless that failed once
            "factor_precision": "single" if ws.linear.single else "double",
            "precision_fallbacks": ws.linear.precision_fallbacks,
        },
        slip_eps=1e-9,
    )
    return stages, contacts, meta


class StageContacts(NamedTuple):
    """A recorded stage's candidate contacts as the solver left them (the solver's arrays,
    not copies: the load-carrying ones, fn > 0, are picked out once for the whole path)."""

    pairs: np.ndarray  # (m, 2) sphere ids
    normal: np.ndarray  # (m, 3)
    branch: np.ndarray  # (m, 3)
    overlap: np.ndarray  # (m,)
    fn: np.ndarray  # (m,)
    ft: np.ndarray  # (m, 3) the tangential force


def contact_records(raws: list[StageContacts], rows: list[dict], contact: dict):
    """The contacts table of the stages' load-carrying contacts (fn > 0) and what each
    stage's row takes from them (records.path_records, as the DEM engines' records are
    made), and the energy their springs store (from the solver's own normal and tangential
    forces). Returns (contacts columns, {name: per-stage values})."""
    if not raws:
        return {}, {}
    cat = lambda field: np.concatenate([getattr(r, field) for r in raws])  # noqa: E731
    fn = cat("fn")
    carrying = fn > 0
    # loaded rows before each stage's end: the stages' lengths in the table
    loaded_before = np.concatenate([[0], np.cumsum(carrying)])
    lengths = np.diff(loaded_before[np.cumsum([0] + [len(r.fn) for r in raws])])
    # rows by index, not by mask: take is 7x faster on (m, 3) arrays here
    keep = np.flatnonzero(carrying)
    loaded = lambda field: cat(field).take(keep, axis=0)  # noqa: E731
    pairs, normal, ft, fn = loaded("pairs"), loaded("normal"), loaded("ft"), fn.take(keep)
    table, per_stage = records.path_records(
        [r["stage"] for r in rows],
        lengths,
        pairs[:, 0],
        pairs[:, 1],
        fn[:, None] * normal + ft,  # the force by the first sphere on the second
        normal,
        loaded("branch"),
        loaded("overlap"),
        [r["volume"] for r in rows],
        contact["friction_deg"],
    )
    ft_norm, ends = np.linalg.norm(ft, axis=1), np.cumsum(lengths)
    energies = spring_energies(fn, ft_norm, ends, float(contact["kn"]), float(contact["kt"]))
    per_stage["stored_energy"] = energies.tolist()
    return table, per_stage


EXTRA_COLUMNS = (
    "n_detached",
    "substeps",
    "coarse_substeps",
    "jump_ratio",
    "work",
    "stored_energy",
    "dissipation",
    "relaxed",
)


def stages_of(rows: list[dict], per_stage: dict) -> dict:
    """stages.csv's columns of the stages' raw records and what :func:`contact_records`
    derived of their contacts (:func:`simulate`), the invariants evaluated once over the
    path (records.stage_columns), then GEM's own columns."""
    if not rows:
        return {}
    names = ("stage", "phase", "targets", "strain", "volume", "effort", "residual", "wall_s")
    cols = records.stage_columns(
        **{k: [r[k] for r in rows] for k in names},
        **{k: per_stage[k] for k in ("sigma", "n_contacts", "n_sliding", "n_slip_onsets")},
        converged=True,
        effort_name="iterations",
    )
    extra = {k: [r[k] for r in rows] for k in EXTRA_COLUMNS if k != "stored_energy"}
    extra["stored_energy"] = per_stage["stored_energy"]
    cols.update({k: np.array(extra[k]) for k in EXTRA_COLUMNS})
    return cols


def run_to_dir(scene, out_dir: Path, *, progress: bool | None = None) -> Path:
    stages, contacts, meta = simulate_tables(scene, progress=progress)
    # the packing travels with the run (as in the DEM run directories): Run.packing() works
    # on the directory read back later, whatever became of the scene's file
    return write_run(out_dir, stages, contacts, meta, files={"packing.csv": scene.packing_path})


def measure_floor(scene) -> dict:
    """The arithmetic floor of one stage of ``scene`` (its first shear stage's target):
    :func:`gem.solver.floor.measure_floor_arrays` on the scene's packing and settings."""
    from gem.solver.floor import measure_floor_arrays

    packing = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    targets = stage_targets(scene)
    shear = targets[targets["phase"] == "shear"]
    row = (shear if len(shear) else targets).iloc[0]
    frozen = np.zeros(packing.n, bool)
    frozen[packing.rattlers] = True
    target = [row["target_sx"], row["target_sy"], row["target_sz"]]
    return measure_floor_arrays(
        solver_model(scene, packing), solver_settings(scene), frozen, target
    )
