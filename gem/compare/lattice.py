"""Closed-form answers of an n×n×n FCC block (docs/model.md, FCC blocks), and the metrics
that hold a run against them.

Every internal sphere of the block has all 12 neighbours and every contact pair ±l is
symmetric, so under normal boundary strains E = diag(εx, εy, εz) the affine field (each
sphere at (I − E)X, no rotation) is an exact equilibrium before and after slip, in small
and in updated geometry. Every contact of one direction class then carries the same force,
and the block's stress is the bulk lattice's, times the hull-volume factor of the finite
block: σ = (N_c / (6 V)) Σ_classes f_c ⊗ l_c, N_c = 12 n²(2n + 1), V = hull volume.

- small geometry: C11 = (kn + kt)/(√2 R), C12 = (kn − kt)/(2√2 R) (bulk lattice), the
  block's stress is (1 + 1/(2n)) C ε, and a triaxial path has dεx/dεz = −(kn − kt)/(3kn + kt)
  for any n;
- strength: inclined contacts slide and in-plane ones open at σz/σx = 2 tanθ tan(θ + φ),
  θ the inclination of the (1,0,1) contacts: 2(1 + μ)/(1 − μ) at θ = 45° (Thornton 1979),
  tanθ = (1 − εz)/(1 − εx) in updated geometry.

:func:`affine_block_path` integrates the affine field stage by stage in either geometry
with the contact law of docs/model.md (normal spring on the overlap, incremental tangential
spring turned with the contact, Coulomb cap, no tension): an oracle for the updated-geometry
shift that has no solver code in it (6 contact classes, 2 unknowns per stage).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

# the six direction classes of FCC nearest neighbours, one of each ± pair (unit vectors)
CLASSES = np.array(
    [[1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1], [0, 1, 1], [0, 1, -1]], dtype=float
) / math.sqrt(2.0)


def strain_ratio(kn: float, kt: float) -> float:
    """Pre-slip dεx/dεz of a triaxial path (σx = σy held): −C12/(C11 + C12)."""
    return -(kn - kt) / (3.0 * kn + kt)


def bulk_moduli(kn: float, kt: float, radius: float) -> tuple[float, float]:
    """(C11, C12) of the bulk FCC lattice of touching spheres (small displacement)."""
    return (kn + kt) / (math.sqrt(2.0) * radius), (kn - kt) / (2.0 * math.sqrt(2.0) * radius)


def stress_factor(cells: int) -> float:
    """Block stress over bulk stress at the same strain: contacts per hull volume,
    12 n²(2n+1) / (n a)³ against 24 / a³ in the bulk, = 1 + 1/(2n)."""
    return 1.0 + 1.0 / (2.0 * cells)


def axial_modulus(kn: float, kt: float, radius: float, cells: int) -> float:
    """dσz/dεz of the block on a triaxial path before slip: (C11 − 2 C12²/(C11 + C12))·factor."""
    c11, c12 = bulk_moduli(kn, kt, radius)
    return (c11 - 2.0 * c12**2 / (c11 + c12)) * stress_factor(cells)


def bulk_modulus_3k(kn: float, kt: float, radius: float, cells: int) -> float:
    """dσ/dε of isotropic compression (each axis): (C11 + 2 C12)·factor = √2 kn/R·factor."""
    c11, c12 = bulk_moduli(kn, kt, radius)
    return (c11 + 2.0 * c12) * stress_factor(cells)


def thornton_ratio(friction_deg: float) -> float:
    """Rigid-sphere FCC failure ratio σz/σx = 2(1 + μ)/(1 − μ), μ = tan φ (Thornton 1979)."""
    mu = math.tan(math.radians(friction_deg))
    return 2.0 * (1.0 + mu) / (1.0 - mu)


def peak_ratio_updated(friction_deg: float, ex, ez):
    """Sliding-and-opening ratio of the deformed lattice: 2 tanθ tan(θ + φ) with
    tanθ = (1 − εz)/(1 − εx) (compression positive). θ = 45° gives thornton_ratio."""
    theta = np.arctan2(1.0 - np.asarray(ez, float), 1.0 - np.asarray(ex, float))
    return 2.0 * np.tan(theta) * np.tan(theta + math.radians(friction_deg))


def _class_forces(strain, prev_strain, prev_ft, kn, kt, mu, d, small):
    """Forces f_c (by i on j, branch l = x_j − x_i) of the six classes at boundary strain
    ``strain`` from the converged state (prev_strain, prev_ft); returns (f, l, ft, sliding, fn)."""
    l0 = d * CLASSES
    if small:
        n = CLASSES
        branch = l0
        du = -(np.asarray(strain) - np.asarray(prev_strain)) * l0
        fn = kn * np.einsum("ci,ci->c", np.asarray(strain) * l0, n)
    else:
        e = np.asarray(strain)
        branch = (1.0 - e) * l0
        length = np.linalg.norm(branch, axis=1)
        n = branch / length[:, None]
        du = -(e - np.asarray(prev_strain)) * l0
        # d − |l| without cancellation: (|l0|² − |l|²)/(|l0| + |l|)
        fn = kn * np.einsum("ci,i->c", l0**2, e * (2.0 - e)) / (d + length)
    # the old shear force turned into the new tangent plane (magnitude kept), then the
    # tangential spring increment, then the Coulomb cap
    ft_old = prev_ft - np.einsum("ci,ci->c", prev_ft, n)[:, None] * n
    old_mag = np.linalg.norm(prev_ft, axis=1)
    new_mag = np.linalg.norm(ft_old, axis=1)
    scale = np.divide(old_mag, new_mag, out=np.ones_like(old_mag), where=new_mag > 0)
    du_t = du - np.einsum("ci,ci->c", du, n)[:, None] * n
    ft = ft_old * scale[:, None] - kt * du_t
    cap = mu * np.maximum(fn, 0.0)
    mag = np.linalg.norm(ft, axis=1)
    sliding = mag > cap
    ft = np.where(
        sliding[:, None],
        ft * np.divide(cap, mag, out=np.zeros_like(mag), where=mag > 0)[:, None],
        ft,
    )
    f = fn[:, None] * n + ft
    return f, branch, ft, sliding, fn


def affine_block_path(
    cells: int,
    kn: float,
    kt: float,
    friction_deg: float,
    targets: pd.DataFrame,
    *,
    diameter: float = 0.02,
    geometry: str = "updated",
    tol: float = 1e-13,
) -> pd.DataFrame:
    """The block's response along ``targets`` (stage table, σx = σy stress paths) under the
    affine field: per stage εx = εy, εz solving σxx = target_sx, σzz = target_sz by Newton
    from the previous converged state (one increment per stage, as the solvers do).

    Returns stage, ex, ey, ez, sx, sz, n_sliding_classes, in_plane_fn; stops at the first
    stage whose in-plane contacts would carry tension (they open: the peak) or that has no
    solution. The stress is the Love–Weber sum over N_c = 12 n²(2n+1) contacts (N_c/6 per
    class) over the hull volume V0 (small) or V0 Π(1 − ε_i) (updated).
    """
    small = geometry == "small"
    mu = math.tan(math.radians(friction_deg))
    d = diameter
    n_c = 12 * cells**2 * (2 * cells + 1)
    v0 = (cells * d * math.sqrt(2.0)) ** 3
    strain = np.zeros(3)
    ft = np.zeros((6, 3))
    rows = []

    def stress(e2, prev_strain, prev_ft):
        e = np.array([e2[0], e2[0], e2[1]])
        f, branch, ft_new, sliding, fn = _class_forces(
            e, prev_strain, prev_ft, kn, kt, mu, d, small
        )
        vol = v0 if small else v0 * float(np.prod(1.0 - e))
        sig = n_c / 6.0 / vol * np.einsum("ci,cj->ij", f, branch)
        return np.array([sig[0, 0], sig[2, 2]]), ft_new, sliding, fn

    for row in targets.itertuples(index=False):
        if not np.isclose(row.target_sx, row.target_sy):
            raise ValueError("affine_block_path: σx = σy paths only")
        goal = np.array([row.target_sx, row.target_sz])
        x = np.array([strain[0], strain[2]])
        scale = max(abs(goal).max(), 1e-300)
        ok = False
        for _ in range(60):
            s, *_ = stress(x, strain, ft)
            r = s - goal
            if np.abs(r).max() <= tol * scale:
                ok = True
                break
            h = 1e-7 * max(np.abs(x).max(), 1e-6)
            jac = np.empty((2, 2))
            for k in range(2):
                xp, xm = x.copy(), x.copy()
                xp[k] += h
                xm[k] -= h
                jac[:, k] = (stress(xp, strain, ft)[0] - stress(xm, strain, ft)[0]) / (2 * h)
            try:
                x = x - np.linalg.solve(jac, r)
            except np.linalg.LinAlgError:
                break
        if not ok:
            break
        s, ft_new, sliding, fn = stress(x, strain, ft)
        if fn[:2].min() < 0.0:  # the in-plane contacts would pull: they open, the peak
            break
        strain = np.array([x[0], x[0], x[1]])
        ft = ft_new
        rows.append(
            (int(row.stage), x[0], x[0], x[1], s[0], s[1], int(sliding.sum()), float(fn[0]))
        )
    return pd.DataFrame(
        rows, columns=["stage", "ex", "ey", "ez", "sx", "sz", "n_sliding_classes", "in_plane_fn"]
    )


def pre_slip_strain_ratio(stages: pd.DataFrame) -> float:
    """Secant dεx/dεz of a run from the end of consolidation to the last shear stage before
    the first sliding contact (NaN-free: raises when there is no such stage)."""
    iso = stages[stages["phase"] == "isotropic"]
    shear = stages[stages["phase"] == "shear"]
    sliding = shear[shear["n_sliding"] > 0]
    first = int(sliding["stage"].iloc[0]) if len(sliding) else int(shear["stage"].max()) + 1
    pre = shear[shear["stage"] < first]
    if len(iso) == 0 or len(pre) == 0:
        raise ValueError("no consolidation stage or no pre-slip shear stage")
    a, b = iso.iloc[-1], pre.iloc[-1]
    if not abs(b["ez"] - a["ez"]) > 0:
        raise ValueError("εz did not change between consolidation and first slip")
    return float((b["ex"] - a["ex"]) / (b["ez"] - a["ez"]))


def block_metrics(stages: pd.DataFrame, scene) -> dict:
    """The block's report metrics against the formulas: measured pre-slip strain ratio and
    the peak σz/σx (last converged stress-controlled stage) with their formula values
    (small-geometry exact ratio; Thornton's 45° ratio and the deformed-lattice ratio
    2 tanθ tan(θ + φ) at the measured peak strains)."""
    c = scene.data["contact"]
    shear = stages[stages["phase"] == "shear"]
    ratios = (shear["sz"] / shear["sx"]).to_numpy()
    # the peak: the largest ratio (the last stage of a stress-controlled path)
    last = shear.iloc[int(np.argmax(ratios))] if len(shear) else stages.iloc[-1]
    ratio = pre_slip_strain_ratio(stages)
    exact = strain_ratio(c["kn"], c["kt"])
    peak = float(last["sz"] / last["sx"])
    thornton = thornton_ratio(c["friction_deg"])
    deformed = float(peak_ratio_updated(c["friction_deg"], last["ex"], last["ez"]))
    past = shear[shear["stage"] > last["stage"]]
    plateau = (past["sz"] / past["sx"]).to_numpy()
    along = peak_ratio_updated(c["friction_deg"], past["ex"], past["ez"])
    return {
        "stages_past_peak": int(len(past)),
        "plateau_vs_deformed_max": float(np.abs(plateau / along - 1.0).max()) if len(past) else 0.0,
        "strain_ratio": ratio,
        "strain_ratio_formula": exact,
        "strain_ratio_rel": ratio / exact - 1.0,
        "peak_ratio": peak,
        "peak_stage": int(last["stage"]),
        "thornton_ratio": thornton,
        "peak_ratio_rel": peak / thornton - 1.0,
        "peak_ratio_deformed": deformed,
        "peak_ratio_deformed_rel": peak / deformed - 1.0,
    }


def isotropic_prestrain(kn: float, p0: float, cells: int, diameter: float = 0.02) -> float:
    """Updated geometry: the axial strain ε0 of the block at isotropic stress p0.

    Every contact has overlap ε0 d and normal force N0 = kn ε0 d; the stress is
    p0 = 2 (N_c/6) N0 (1 − ε0) d / (V0 (1 − ε0)³) = K ε0 / (1 − ε0)², K = (N_c/3) kn d²/V0.
    """
    n_c = 12 * cells**2 * (2 * cells + 1)
    v0 = (cells * diameter * math.sqrt(2.0)) ** 3
    k = n_c / 3.0 * kn * diameter**2 / v0
    e = p0 / k
    for _ in range(50):  # fixed point e = (p0/K)(1 − e)², contraction for e << 1
        e = p0 / k * (1.0 - e) ** 2
    return e


def strain_ratio_prestressed(
    kn: float, kt: float, p0: float, cells: int, diameter: float = 0.02
) -> float:
    """Updated geometry: the tangent dεx/dεz of a triaxial path leaving the isotropic state p0.

    First order in the prestrain ε0 (docs/model.md, FCC blocks): the normal forces N0
    turn with the contacts (a geometric softening N0/|l| of the tangential spring,
    kt' = kt − N0/|l|) and the prestress p0 acts on the changing branch vectors and volume
    (it adds p0/(1 − ε0) to C12 and nothing to C11):
        C11' = Q (kn + kt'),  C12' = Q (kn − kt')/2 + p0/(1 − ε0),  Q = (N_c/6) d²/(V0 (1 − ε0)²),
    and dεx/dεz = −C12'/(C11' + C12'). ε0 → 0 gives strain_ratio(kn, kt).
    """
    e0 = isotropic_prestrain(kn, p0, cells, diameter)
    n_c = 12 * cells**2 * (2 * cells + 1)
    v0 = (cells * diameter * math.sqrt(2.0)) ** 3
    q = n_c / 6.0 * diameter**2 / (v0 * (1.0 - e0) ** 2)
    kt_eff = kt - kn * e0 / (1.0 - e0)
    c11 = q * (kn + kt_eff)
    c12 = q * (kn - kt_eff) / 2.0 + p0 / (1.0 - e0)
    return -c12 / (c11 + c12)


# --------------------------------------------------------------------------- report
BLOCK_METRICS = {
    # metric: (part, what it is)
    "strain_ratio_vs_lattice_rel": (
        "pre_slip",
        "secant dεx/dεz to first slip over the six-class lattice model's in the same geometry, − 1",
    ),
    "plateau_vs_deformed_max": (
        "end",
        "largest |σz/σx / (2 tanθ tan(θ+φ)) − 1| over the stages past the peak (mixed control)",
    ),
    "peak_below_deformed": (
        "end",
        "2 tanθ tan(θ+φ) at the last stage's strains minus its σz/σx (one stage = Δσz/σx)",
    ),
}


def lattice_rows(run, scene) -> list[dict]:
    """Metrics of one run of an FCC block scene against the formulas (see block_metrics),
    plus the lattice-model comparison in the run's own geometry (DEM: updated)."""
    from gem.core.loadpath import stage_targets

    c = scene.data["contact"]
    cells = _cells_of(scene)
    geometry = scene.data["gem"]["geometry"] if run.meta.get("engine") == "gem" else "updated"
    st = run.stages
    m = block_metrics(st, scene)
    mixed = scene.data["loading"].get("control", "stress") == "mixed"
    values = {
        "strain_ratio": m["strain_ratio"],
        "strain_ratio_formula": m["strain_ratio_formula"],
        "strain_ratio_vs_formula_rel": m["strain_ratio_rel"],
    }
    if not mixed:  # the lattice model is stress-driven: its secant matches stress paths only
        targets = stage_targets(scene)
        model = affine_block_path(
            cells,
            c["kn"],
            c["kt"],
            c["friction_deg"],
            targets,
            geometry=geometry,
            diameter=_diameter_of(scene),
        )
        model["phase"] = targets.set_index("stage").loc[model["stage"], "phase"].values
        model["n_sliding"] = model["n_sliding_classes"]
        lattice_ratio = pre_slip_strain_ratio(model)
        values.update(
            strain_ratio_lattice_model=lattice_ratio,
            strain_ratio_vs_lattice_rel=m["strain_ratio"] / lattice_ratio - 1.0,
            lattice_model_last_stage=int(model["stage"].iloc[-1]),
        )
    values.update(
        peak_stage=m["peak_stage"],
        peak_ratio=m["peak_ratio"],
        thornton_ratio=m["thornton_ratio"],
        peak_vs_thornton_rel=m["peak_ratio_rel"],
        peak_ratio_deformed=m["peak_ratio_deformed"],
        peak_below_deformed=m["peak_ratio_deformed"] - m["peak_ratio"],
        one_stage=scene.data["loading"]["increment"] / scene.data["loading"]["p0"],
    )
    if mixed:
        values.update(
            stages_past_peak=m["stages_past_peak"],
            plateau_vs_deformed_max=m["plateau_vs_deformed_max"],
        )
    return [
        {"engine": run.meta.get("engine", "?"), "geometry": geometry, "metric": k, "value": v}
        for k, v in values.items()
    ]


def _cells_of(scene) -> int:
    from gem.core.packing import read_packing

    p = read_packing(scene.packing_path)
    n = round((p.n / 4.0) ** (1.0 / 3.0))
    for cells in (n - 1, n, n + 1):
        if 4 * cells**3 + 6 * cells**2 + 3 * cells + 1 == p.n:
            return cells
    raise ValueError(f"{scene.packing_path.name}: {p.n} spheres is not an FCC block")


def _diameter_of(scene) -> float:
    from gem.core.packing import read_packing

    return float(2.0 * read_packing(scene.packing_path).radius[0])


def check_lattice(rows: list[dict], tolerances: dict) -> list[str]:
    """Bounds of ``[lattice_gem.*]`` / ``[lattice_dem.*]`` in the tolerance file; returns
    failure sentences (an absent entry is reported, not checked)."""
    failures = []
    for r in rows:
        if r["metric"] not in BLOCK_METRICS:
            continue
        part = BLOCK_METRICS[r["metric"]][0]
        kind = "lattice_gem" if r["engine"] == "gem" else "lattice_dem"
        entry = tolerances.get(kind, {}).get(part, {}).get(r["metric"])
        if entry is None:
            continue
        r["bound"] = entry
        lo, hi = entry.get("min", -math.inf), entry.get("max", math.inf)
        if not (lo <= r["value"] <= hi):
            failures.append(
                f"{r['engine']}: {r['metric']} = {r['value']:.6g} outside [{lo:g}, {hi:g}]"
            )
    return failures
