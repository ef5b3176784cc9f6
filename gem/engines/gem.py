"""The GEM reference engine: run a scene in-process and write its run directory."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from gem import __version__ as WORKBENCH_VERSION
from gem import records
from gem.engines import base_meta, now_iso
from gem.errors import EngineError
from gem.loadpath import stage_targets
from gem.measures import spring_energy
from gem.packing import read_packing
from gem.rundir import write_run
from gem.solver.path import models_rotations, run_path

NAME = "gem"


def version() -> str:
    return f"gem-workbench {WORKBENCH_VERSION}"


def show_progress(progress: bool | None) -> bool:
    if progress is not None:
        return progress
    return sys.stderr.isatty() and not os.environ.get("CI")


def end_of_path(scene, targets, last_ok: int) -> tuple[str, str]:
    load = scene.data["loading"]
    n_shear = int((targets["phase"] == "shear").sum())
    if load["path"] != "isotropic" and n_shear == load["max_stages"]:
        return "max_stages", f"stage limit loading.max_stages = {load['max_stages']} reached"
    if load["path"] != "isotropic":
        return "path_complete", "all targets reached; the next would need a tensile stress"
    return "path_complete", "isotropic consolidation complete"


def simulate(scene, *, progress: bool | None = None):
    """Run the scene; returns (stages DataFrame, contacts DataFrame, meta dict)."""
    packing = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    targets = stage_targets(scene)
    c = scene.data["contact"]
    t0 = time.perf_counter()
    rows, tables = [], []
    previous: set = set()
    end_reason, end_detail, prob = None, "", None
    bar = None
    if show_progress(progress):
        from tqdm import tqdm

        bar = tqdm(total=len(targets), desc=f"gem {scene.name}", unit="stage", leave=False)
    total_iterations = 0
    from gem.packing import contact_pairs

    touching, _ = contact_pairs(packing.pos, packing.radius, scene.data["gem"]["touch_tol"])
    for out, prob in run_path(scene, packing, targets, timeout_s=scene.data["gem"]["timeout_s"]):
        total_iterations += out.iterations
        if not out.converged and len(touching) == 0:
            end_reason = "loss_of_stability"
            end_detail = ("no contact in the initial packing (no pair within gem.touch_tol of touching): "
                          "nothing carries load, a quasi-static method cannot start")
            break
        if not out.converged:
            if out.reason == "wall-clock limit":
                raise EngineError(f"gem: wall-clock limit gem.timeout_s = {scene.data['gem']['timeout_s']:g} s reached at stage {out.stage}")
            end_reason = "loss_of_stability"
            ratio = rows[-1]["stress_ratio"] if rows else 0.0
            end_detail = (f"stage {out.stage} ({out.phase}) has no equilibrium after {out.substeps} sub-steps: "
                          f"{out.reason}; last converged stage {rows[-1]['stage'] if rows else 0} at tau_oct/p = {ratio:.6g}")
            break
        eq = out.equilibrium
        st = eq.contacts
        keep = st.fn > 0
        table = records.contact_table(out.stage, eq.pairs[keep, 0], eq.pairs[keep, 1], st.force[keep],
                                      st.normal[keep], st.branch[keep], st.overlap[keep], c["friction_deg"])
        volume = prob.volume0 if prob.small else prob.volume0 * float(np.prod(1.0 - eq.strain))
        row, previous = records.stage_row(stage=out.stage, phase=out.phase, targets=out.target, contacts=table,
                                          strain=eq.strain, volume=volume, previous_sliding=previous, converged=True,
                                          effort_name="iterations", effort=out.iterations, residual=out.residual,
                                          wall_s=time.perf_counter() - t0)
        row.update(substeps=out.substeps, jump_ratio=out.jump_ratio, work=eq.work,
                   stored_energy=spring_energy(st.fn[keep], np.linalg.norm(st.ft[keep], axis=1), c["kn"], c["kt"]),
                   dissipation=eq.dissipation)
        rows.append(row)
        tables.append(table)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if end_reason is None:
        end_reason, end_detail = end_of_path(scene, targets, rows[-1]["stage"] if rows else 0)
    stages = pd.DataFrame(rows)
    contacts = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=records.CONTACT_COLUMNS)
    meta = base_meta(scene, NAME, version(), scene.data["gem"])
    meta.update(
        end_reason=end_reason, end_detail=end_detail, exit_status=0, end_time=now_iso(),
        wall_s=time.perf_counter() - t0, total_iterations=total_iterations,
        last_converged_stage=int(rows[-1]["stage"]) if rows else 0,
        n_targets=len(targets),
        model={
            "rotational_dofs": models_rotations(scene),
            "rotational_dofs_note": "dropped when friction or kt is zero: rotations carry no stiffness then",
            "geometry": scene.data["gem"]["geometry"],
            "rattlers": [int(i) for i in packing.rattlers],
            "rattler_treatment": "held fixed, excluded from the unknowns (they cannot be in equilibrium)",
            "regularised_linear_solves": prob.regularised_solves if prob else 0,
        },
        slip_eps=1e-9,
    )
    return stages, contacts, meta


def run_to_dir(scene, out_dir: Path, *, progress: bool | None = None) -> Path:
    stages, contacts, meta = simulate(scene, progress=progress)
    return write_run(out_dir, stages, contacts, meta)
