# -*- coding: utf-8 -*-
# =============================================================================
#  gem-workbench: standalone YADE script (quasi-static stage protocol)
# =============================================================================
# scene:      fcc14  (/work/main/reference_runs/scenes/fcc14.toml)
# overrides:  loading.mu_sigma=-0.5
# packing:    /work/main/reference_runs/packings/fcc14.csv  (copied beside this script as packing.csv)
# contact:    kn = 142.2, kt = 99.54, friction = 25.0 deg
# loading:    {"p0": 5.0, "iso_increment": 0.06, "path": "constant_p", "mu_sigma": -0.5, "increment": 0.06, "max_stages": 2000, "control": "stress", "strain_increment": 0.0}
# settings:   [yade] {"damping": 0.8, "timestep_factor": 0.2, "unbalanced_tol": 0.0001, "stress_tol": 0.0001, "servo_gain": 1.0, "check_interval": 50, "max_steps_per_stage": 200000, "max_strain": 0.2, "density": 2.65, "density_scaling": false, "timeout_s": 3600.0, "slip_eps": 0.001, "servo_modulus": 0.0, "progress_every": 50}
# written by: gem-workbench 0.1.0 (gemwb export --engine yade), 2026-12-24T01:58:46+00:00
#  Run:     yade -n -x yade_script.py        (working directory = this folder)
#  Reads:   the packing CSV beside it (columns id,x,y,z,radius,role)
#  Writes:  raw/stages.csv, raw/contacts.csv, raw/positions.csv, raw/end.json
#  Exit:    0 when the load path ended for a recorded reason (end.json:
#           end_reason), 1 on a Python error, 3 on the script's own time limit.
#
#  Model (docs/model.md section 3, docs/engines.md "The stage protocol"):
#   * spheres, FrictMat / Ig2_Sphere_Sphere_ScGeom / Ip2_FrictMat_FrictMat_FrictPhys /
#     Law2_ScGeom_FrictPhys_CundallStrack: linear springs, incremental shear
#     force rotated with the contact frame, Coulomb cap, no tension, no rolling
#     resistance.
#   * constant kn, kt for every pair of radii: YADE sets
#       kn = 2 Ea Ra Eb Rb / (Ea Ra + Eb Rb),  ks = kn * nu
#     so each sphere gets its own material with young = KN / R_i and
#     poisson = KT / KN; then kn = KN and ks = KT exactly, whatever the radii.
#   * no gravity: O.engines holds no gravity engine at all.
#   * boundary spheres: blockedDOFs 'xyzXYZ' (or 'xyz' if their rotation is
#     free); they never feel forces but are moved by their velocity, which is set
#     at every check so that they arrive exactly (drift-free: v = (x_target - x)
#     / (check_interval * dt), recomputed from the actual position every time) at
#         x_b = c + (I - E) (X_b - c),   E = diag(ex, ey, ez), compression > 0.
#   * internal spheres free in 6 DOF, Cundall local damping (NewtonIntegrator).
#   * contact detection: Bo1_Sphere_Aabb and Ig2 with factor 1 (a contact exists
#     iff overlap > 0, docs/model.md section 3) and the collider's Verlet distance
#     (default: half the smallest radius), so a pair that starts exactly
#     touching is already a collider candidate and becomes a contact in the
#     very step its overlap turns positive, with zero force at that moment.
#   * timestep DT = timestep_factor * DT_CRIT (numbers in the CONFIG block,
#     computed by the workbench once for every DEM engine), with the critical
#     step of the stiffest single contact between the two lightest free spheres:
#         dt_crit = 2 / omega_max,  omega_max^2 = 2 * k_max / m_min,
#         k_max = max(KN, 3.5 * KT)
#     (3.5 KT: a tangential spring acting on a free sphere moves its contact
#     point through translation AND rotation, 1/m + r^2/I = 3.5/m for a solid
#     sphere; the factor 2 is the reduced mass of two free spheres).
#   * density scaling (optional): every sphere gets the mass SPHERE_MASS of the
#     mean sphere volume (density_i = SPHERE_MASS / (4/3 pi R_i^3), inertia
#     0.4 m R_i^2). Mass does not enter the quasi-static answer; equal masses
#     give every sphere the same critical step. The densities used are written
#     into raw/end.json.
#   * stress (compression positive), contact (Love-Weber) form, docs/model.md section 6
#         sigma_ij = (1/V) sum_c f_i l_j,   V = V0 (1-ex)(1-ey)(1-ez)
#     = -getStress(V) (YADE's is tension positive; it sums over all real
#     interactions, f = normalForce + shearForce, l = x2 - x1). It equals the
#     boundary-force form sum_b F_b,i (x_b - c)_i / V up to the internal
#     spheres' unbalanced forces, and costs ~5 us instead of a Python loop.
#   * servo, after every chunk of check_interval steps:
#         E_i += servo_gain * (T_i - sigma_i) / M
#     (a compressive stress below target compresses more). M = SERVO_MODULUS
#     (CONFIG block): the largest eigenvalue of the affine (Voigt) stiffness
#     of the initially touching pairs, an upper bound of the tangent stiffness,
#     so servo_gain <= 1 does not overshoot a stage quasi-statically.
#   * mixed control (targets.csv control = "mixed"): the servo holds only
#     sigma_x, sigma_y; E_z = E_z(end of the last stress-controlled stage) +
#     target_ez is prescribed and sigma_z is an output (not checked).
#   * a stage is recorded when max_i |sigma_i - T_i| <= stress_tol * P0 AND
#     unbalancedForce() <= unbalanced_tol at a check; then the next stage
#     starts. A stage not reached within max_steps_per_stage ends the path
#     (stage_not_reached); |E_i| > max_strain ends it (strain_runaway).
#   * sliding flag is left to the harness (|Fs| >= (1 - eps) tan(phi) |Fn|);
#     fn, ft and the full force vector are written at full precision.
# =============================================================================

import csv
import json
import math
import os
import sys
import time
import traceback

import yade.config

YADE_VERSION = str(yade.config.version)

# ==== BEGIN CONFIG (written by `gemwb export`; you may edit by hand) =========
SCENE_NAME = 'fcc14'
WORKBENCH_VERSION = '0.1.0'
PACKING_FILE = 'packing.csv'   # id,x,y,z,radius,role
TARGETS_FILE = 'targets.csv'   # stage,phase,target_s* (stress) / target_e* (strain)
DRIVE = 'stress'               # stress | strain
RAMP_CHECKS = 20              # strain drive: checks over which a stage's strain is ramped
KN = 142.2
KT = 99.54
FRICTION_DEG = 25.0
BOUNDARY_ROTATION = 'fixed'
P0 = 5.0
CENTRE = (0.0, 0.0, 0.0)   # reference centre c (centroid of boundary reference positions)
V0 = 2.2627416997969516e-05   # convex hull volume of the boundary reference centres
END_OF_TABLE = 'path_complete'   # end_reason when every stage was reached
# numbers computed once for every DEM engine (gem.engines.dem.derived_settings)
DT = 5.048698018969931e-05   # timestep = timestep_factor * DT_CRIT
DT_CRIT = 0.00025243490094849653   # sqrt(2 m_min / max(KN, 3.5 KT))
M_MIN = 1.1100294042683936e-05   # lightest free sphere
SERVO_MODULUS = 30165.175285418118   # servo M
SERVO_MODULUS_SOURCE = 'largest eigenvalue of the affine stiffness of 36 touching pairs'
SPHERE_MASS = None   # density scaling: every sphere's mass (None: off)
SETTINGS = {
    'damping': 0.8,
    'timestep_factor': 0.2,
    'unbalanced_tol': 0.0001,
    'stress_tol': 0.0001,
    'servo_gain': 1.0,
    'check_interval': 50,
    'max_steps_per_stage': 200000,
    'max_strain': 0.2,
    'density': 2.65,
    'density_scaling': False,
    'timeout_s': 3600.0,
    'slip_eps': 0.001,
    'servo_modulus': 0.0,
    'progress_every': 50,
}
# ==== END CONFIG ==============================================================

HERE = os.path.dirname(os.path.abspath(sys.argv[0])) if sys.argv and sys.argv[0] else os.getcwd()
RAW = os.path.join(HERE, "raw")
T_START = time.time()


def fmt(x):
    """Full precision float text (round-trips exactly)."""
    return "%.17g" % x


def fail(msg):
    raise RuntimeError(msg)


# ---------------------------------------------------------------- packing ----
def read_packing(path):
    rows = []
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        need = {"id", "x", "y", "z", "radius", "role"}
        if rd.fieldnames is None or not need.issubset(rd.fieldnames):
            fail("%s: columns must include %s, got %s" % (path, sorted(need), rd.fieldnames))
        for r in rd:
            rid = int(r["id"])
            x, y, z, rad = (float(r[k]) for k in ("x", "y", "z", "radius"))
            if not all(math.isfinite(v) for v in (x, y, z, rad)):
                fail("%s: sphere %d has a non-finite coordinate or radius" % (path, rid))
            if rad <= 0.0:
                fail("%s: sphere %d has radius %r (must be > 0)" % (path, rid, rad))
            if r["role"] not in ("boundary", "internal"):
                fail("%s: sphere %d has role %r" % (path, rid, r["role"]))
            rows.append((rid, (x, y, z), rad, r["role"] == "boundary"))
    if not rows:
        fail("%s: no spheres" % path)
    return rows


PACK = read_packing(os.path.join(HERE, PACKING_FILE))
N = len(PACK)
BOUNDARY = [p for p in PACK if p[3]]
INTERNAL = [p for p in PACK if not p[3]]
if not BOUNDARY:
    fail("packing has no boundary spheres")

if CENTRE is None:
    CENTRE = tuple(sum(p[1][k] for p in BOUNDARY) / len(BOUNDARY) for k in range(3))
if V0 is None:
    V0 = 1.0
    for k in range(3):
        V0 *= max(p[1][k] for p in BOUNDARY) - min(p[1][k] for p in BOUNDARY)
S = dict(SETTINGS)


def read_targets(path):
    cols = (["target_sx", "target_sy", "target_sz"] if DRIVE == "stress"
            else ["target_ex", "target_ey", "target_ez"])
    out = []
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        if rd.fieldnames is None or not set(["stage", "phase"] + cols).issubset(rd.fieldnames):
            fail("%s: columns must include stage,phase,%s" % (path, ",".join(cols)))
        for r in rd:
            mixed = DRIVE == "stress" and r.get("control", "stress") == "mixed"
            out.append((int(r["stage"]), r["phase"]) + tuple(float(r[c]) for c in cols)
                       + (mixed, float(r.get("target_ez") or 0.0)))
    if not out:
        fail("%s: no stages" % path)
    return out


STAGES = read_targets(os.path.join(HERE, TARGETS_FILE))


def process_age():
    """Seconds since this process started (YADE's start-up included; Linux /proc)."""
    try:
        with open("/proc/self/stat") as fh:
            start_ticks = float(fh.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as fh:
            up = float(fh.read().split()[0])
        return up - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


# stop a little before an outside time limit of timeout_s (counted from the process
# start) so that end.json is still written
TIME_LIMIT = S["timeout_s"] - min(10.0, 0.1 * S["timeout_s"]) - process_age()

# -------------------------------------------------------------- materials ----
RHO = {}
ID_OF_BODY = {}          # YADE body id -> packing id
BODY_OF_ID = {}
# YADE computes ks = 2 (Ea Ra nua)(Eb Rb nub) / (Ea Ra nua + Eb Rb nub): 0/0 for
# poisson = 0, so kt = 0 uses poisson = 1e-300, whose product underflows to ks = 0.
POISSON = KT / KN if KT > 0.0 else 1e-300
for pid, pos, rad, is_b in PACK:
    rho = S["density"] if SPHERE_MASS is None else SPHERE_MASS / (4.0 / 3.0 * math.pi * rad ** 3)
    mat = O.materials.append(FrictMat(young=KN / rad, poisson=POISSON,
                                      frictionAngle=math.radians(FRICTION_DEG),
                                      density=rho, label="m%d" % pid))
    b = sphere(pos, rad, material=mat)
    if is_b:
        b.state.blockedDOFs = "xyzXYZ" if BOUNDARY_ROTATION == "fixed" else "xyz"
    bid = O.bodies.append(b)
    ID_OF_BODY[bid] = pid
    BODY_OF_ID[pid] = bid
    RHO[pid] = rho

B_IDS = [BODY_OF_ID[p[0]] for p in BOUNDARY]
B_REF = [p[1] for p in BOUNDARY]
I_IDS = [BODY_OF_ID[p[0]] for p in INTERNAL]

# ---------------------------------------------------------------- engines ----
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb()]),
    InteractionLoop(
        [Ig2_Sphere_Sphere_ScGeom()],
        [Ip2_FrictMat_FrictMat_FrictPhys()],
        [Law2_ScGeom_FrictPhys_CundallStrack()],
    ),
    # between the contact forces and the integrator: positions and forces seen
    # by check() belong to the same state
    PyRunner(iterPeriod=int(S["check_interval"]), initRun=True, command="check()", label="checker"),
    NewtonIntegrator(damping=S["damping"]),
]

# --------------------------------------------------------------- timestep ----
O.dt = DT
M_SERVO, M_SOURCE = SERVO_MODULUS, SERVO_MODULUS_SOURCE

# ------------------------------------------------------------ output files ----
os.makedirs(RAW, exist_ok=True)
F_ST = open(os.path.join(RAW, "stages.csv"), "w")
F_CO = open(os.path.join(RAW, "contacts.csv"), "w")
F_PO = open(os.path.join(RAW, "positions.csv"), "w")
F_ST.write("stage,phase,target_sx,target_sy,target_sz,ex,ey,ez,sx,sy,sz,steps,unbalanced,converged,wall_s\n")
F_CO.write("stage,id1,id2,fx,fy,fz,nx,ny,nz,fn,ft,overlap\n")
F_PO.write("stage,id,x,y,z\n")

# ------------------------------------------------------------------ state ----
E = [0.0, 0.0, 0.0]            # nominal boundary strain, compression positive
E_START = [0.0, 0.0, 0.0]      # strain at the start of the stage (strain drive)
STAGE_IX = 0                   # index into STAGES
STAGE_ITER0 = 0                # O.iter at which the current stage started
STAGE_CHECKS = 0
SIGN_CHANGES = 0               # of the servo's stress error in this stage (end detail)
PREV_ERR = [0.0, 0.0, 0.0]
EZ_BASE = 0.0                  # E_z at the end of the last stress-controlled stage
N_RECORDED = 0
END = {"end_reason": None, "end_detail": None}
ERROR = []


def measure():
    """(sigma_x, sigma_y, sigma_z) compression positive, and unbalancedForce()."""
    vol = V0 * (1.0 - E[0]) * (1.0 - E[1]) * (1.0 - E[2])
    sig = getStress(vol)          # YADE: (1/V) sum_c f (x) l, tension positive
    s = [-sig[0, 0], -sig[1, 1], -sig[2, 2]]
    if not I_IDS:
        return s, 0.0
    # unbalancedForce() = mean |F| over bodies not blocked in all 6 DOF / mean
    # |contact force|; boundary spheres free to rotate count in it, so take them out
    unb = unbalancedForce()
    if B_COUNTED and math.isfinite(unb) and unb > 0.0:
        f_all = [O.forces.f(i).norm() for i in B_IDS + I_IDS]
        mean_contact = (sum(f_all) / len(f_all)) / unb
        unb = (sum(f_all[len(B_IDS):]) / len(I_IDS)) / mean_contact
    if not math.isfinite(unb):        # no contact force yet (0/0)
        unb = float("inf")
    return s, unb


B_COUNTED = BOUNDARY_ROTATION != "fixed"   # unbalancedForce() includes them
B_STATES = [O.bodies[bid].state for bid in B_IDS]
B_ARM = [tuple(X[j] - CENTRE[j] for j in range(3)) for X in B_REF]   # X_b - c


def set_boundary_velocities():
    """v_b = (x_b(E) - x_b) / (check_interval * dt): the boundary arrives at
    x_b(E) = c + (I - E)(X_b - c) exactly at the next check, whatever drift."""
    h = int(S["check_interval"]) * O.dt
    a0, a1, a2 = 1.0 - E[0], 1.0 - E[1], 1.0 - E[2]
    c0, c1, c2 = CENTRE
    for st, d in zip(B_STATES, B_ARM):
        x = st.pos
        st.vel = Vector3((c0 + a0 * d[0] - x[0]) / h, (c1 + a1 * d[1] - x[1]) / h, (c2 + a2 * d[2] - x[2]) / h)


def write_stage_row(row, s, unb, steps, converged):
    st, phase, tx, ty, tz = row[:5]
    unb_txt = fmt(unb) if math.isfinite(unb) else "1e300"
    F_ST.write(",".join([str(st), phase, fmt(tx), fmt(ty), fmt(tz),
                         fmt(E[0]), fmt(E[1]), fmt(E[2]), fmt(s[0]), fmt(s[1]), fmt(s[2]),
                         str(steps), unb_txt, "1" if converged else "0",
                         fmt(time.time() - T_START)]) + "\n")
    F_ST.flush()


def write_state(stage):
    for i in O.interactions:
        if not i.isReal:
            continue
        b1, b2 = O.bodies[i.id1], O.bodies[i.id2]
        x1, x2 = b1.state.pos, b2.state.pos
        l = x2 - x1
        dist = l.norm()
        overlap = b1.shape.radius + b2.shape.radius - dist
        f = i.phys.normalForce + i.phys.shearForce      # by id1 on id2
        n = i.geom.normal                                # from id1 to id2
        fn = f.dot(n)
        if not (fn > 0.0 or overlap > 0.0):
            continue
        ft = (f - fn * n).norm()
        vals = (f[0], f[1], f[2], n[0], n[1], n[2], fn, ft, overlap)
        if not all(math.isfinite(v) for v in vals):
            fail("stage %d: non-finite contact %d-%d" % (stage, i.id1, i.id2))
        F_CO.write("%d,%d,%d,%s\n" % (stage, ID_OF_BODY[i.id1], ID_OF_BODY[i.id2],
                                      ",".join(fmt(v) for v in vals)))
    for bid in sorted(ID_OF_BODY):
        x = O.bodies[bid].state.pos
        if not all(math.isfinite(v) for v in x):
            fail("stage %d: non-finite position of sphere %d" % (stage, ID_OF_BODY[bid]))
        F_PO.write("%d,%d,%s,%s,%s\n" % (stage, ID_OF_BODY[bid], fmt(x[0]), fmt(x[1]), fmt(x[2])))
    F_CO.flush()
    F_PO.flush()


def end_path(reason, detail):
    END["end_reason"] = reason
    END["end_detail"] = detail
    O.pause()


def check():
    try:
        _check()
    except Exception:
        ERROR.append(traceback.format_exc())
        O.pause()


def _check():
    global STAGE_IX, STAGE_ITER0, STAGE_CHECKS, N_RECORDED, E_START, EZ_BASE
    global SIGN_CHANGES, PREV_ERR
    if END["end_reason"] is not None or ERROR:
        O.pause()
        return
    row = STAGES[STAGE_IX]
    s, unb = measure()
    if not all(math.isfinite(v) for v in s):
        fail("stage %d: non-finite stress %r" % (row[0], s))
    steps = O.iter - STAGE_ITER0
    axes = (0, 1) if row[5] else (0, 1, 2)   # mixed: sigma_z is an output
    if DRIVE == "stress":
        T = row[2:5]
        err = max(abs(s[j] - T[j]) for j in axes)
        ok = err <= S["stress_tol"] * P0 and unb <= S["unbalanced_tol"]
    else:
        T = None
        ok = STAGE_CHECKS > RAMP_CHECKS and unb <= S["unbalanced_tol"]
    if ok and steps > 0:
        write_stage_row(row, s, unb, steps, True)
        write_state(row[0])
        N_RECORDED += 1
        if S["progress_every"] and N_RECORDED % int(S["progress_every"]) == 0:
            print("stage %d (%s) recorded: s=(%.5g, %.5g, %.5g) E=(%.4g, %.4g, %.4g) steps=%d wall=%.1fs"
                  % (row[0], row[1], s[0], s[1], s[2], E[0], E[1], E[2], steps, time.time() - T_START))
            sys.stdout.flush()
        if not row[5]:
            EZ_BASE = E[2]
        STAGE_IX += 1
        STAGE_ITER0 = O.iter
        STAGE_CHECKS = 0
        SIGN_CHANGES, PREV_ERR = 0, [0.0, 0.0, 0.0]
        E_START = list(E)
        if STAGE_IX >= len(STAGES):
            end_path(END_OF_TABLE, "all %d stages reached" % len(STAGES))
            return
        row = STAGES[STAGE_IX]
        steps = 0
    elif steps >= S["max_steps_per_stage"]:
        write_stage_row(row, s, unb, steps, False)
        terr = ("max |sigma - T| = %.3g" % max(abs(s[j] - row[2 + j]) for j in axes)) if DRIVE == "stress" else ""
        unb_txt = ("%.3g" % unb) if math.isfinite(unb) else "undefined (no contact carries force)"
        end_path("stage_not_reached", "stage %d: unbalanced %s, %s after %d steps; "
                 "servo error sign changes %d in %d checks"
                 % (row[0], unb_txt, terr, steps, SIGN_CHANGES, STAGE_CHECKS))
        return
    if time.time() - T_START > TIME_LIMIT:
        write_stage_row(row, s, unb, steps, False)
        end_path("timeout", "stage %d: wall time above %g s (timeout_s = %g s)" % (row[0], TIME_LIMIT, S["timeout_s"]))
        return
    # ---- servo / strain drive
    STAGE_CHECKS += 1
    if DRIVE == "stress":
        T = row[2:5]
        axes = (0, 1) if row[5] else (0, 1, 2)
        for j in axes:
            if (T[j] - s[j]) * PREV_ERR[j] < 0:
                SIGN_CHANGES += 1
            PREV_ERR[j] = T[j] - s[j]
            E[j] += S["servo_gain"] * (T[j] - s[j]) / M_SERVO
        if row[5]:
            E[2] = EZ_BASE + row[6]
    else:
        frac = min(1.0, STAGE_CHECKS / float(RAMP_CHECKS))
        for j in range(3):
            E[j] = E_START[j] + frac * (row[2 + j] - E_START[j])
    if max(abs(v) for v in E) > S["max_strain"]:
        write_stage_row(row, s, unb, steps, False)
        end_path("strain_runaway", "stage %d: |E| = %.3g above max_strain %g after %d steps"
                 % (row[0], max(abs(v) for v in E), S["max_strain"], steps))
        return
    set_boundary_velocities()


# -------------------------------------------------------------------- run ----
print("gem-workbench %s / YADE %s: scene %s, %d spheres (%d boundary), dt = %.4g (dt_crit %.4g), M = %.5g, %d stages"
      % (WORKBENCH_VERSION, YADE_VERSION, SCENE_NAME, N, len(BOUNDARY), O.dt, DT_CRIT, M_SERVO, len(STAGES)))
sys.stdout.flush()
O.run()
O.wait()
for fh in (F_ST, F_CO, F_PO):
    fh.close()

end = {
    "end_reason": END["end_reason"] if not ERROR else "error",
    "end_detail": END["end_detail"] if not ERROR else ERROR[0].strip().splitlines()[-1],
    "scene": SCENE_NAME,
    "workbench_version": WORKBENCH_VERSION,
    "yade_version": YADE_VERSION,
    "drive": DRIVE,
    "settings": S,
    "stages_planned": len(STAGES),
    "stages_recorded": N_RECORDED,
    "steps_total": O.iter,
    "wall_s": time.time() - T_START,
    "dt": O.dt,
    "dt_crit": DT_CRIT,
    "dt_formula": "dt = timestep_factor * sqrt(2 m_min / max(kn, 3.5 kt))",
    "m_min": M_MIN,
    "servo_modulus": M_SERVO,
    "servo_modulus_source": M_SOURCE,
    "centre": list(CENTRE),
    "v0": V0,
    "density_by_id": {str(k): v for k, v in sorted(RHO.items())},
    "contact_detection": "aabbEnlargeFactor=1, interactionDetectionFactor=1, collider verletDist=%g"
                         % O.engines[1].verletDist,
}
if ERROR:
    end["traceback"] = ERROR[0]
with open(os.path.join(RAW, "end.json"), "w") as fh:
    json.dump(end, fh, indent=1)
print("end: %s -- %s (%d stages, %d steps, %.2f s)" % (end["end_reason"], end["end_detail"], N_RECORDED, O.iter, end["wall_s"]))
sys.stdout.flush()
if ERROR:
    sys.stderr.write(ERROR[0])
    sys.exit(1)
if END["end_reason"] == "timeout":
    sys.exit(3)
sys.exit(0)
