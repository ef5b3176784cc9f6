"""LIGGGHTS adapter: real LIGGGHTS 3.8 runs (skipped only where ``liggghts`` is missing).

Scenes used here:
- ``cube9``: one internal sphere (r = 0.02) at the origin and eight boundary spheres
  (R = 0.01, half as large) at the corners (±h, ±h, ±h), h = (r + R)/√3, all eight pairs
  exactly touching. Under a diagonal boundary strain E the centre sphere stays at the
  origin without spinning (cube symmetry), so each contact's relative displacement is
  the corner's displacement u = −E·X: overlap δ = −n·u (n = X/|X| points from the centre
  to the corner) and tangential displacement u_t = u − (n·u)n.
- ``fcc14``: the shipped scene (docs/decisions.md §1, d = 0.02 cm).
"""

from __future__ import annotations

import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import gem
from conftest import write_scene
from gem.engines import liggghts as L
from gem.core.packing import Packing

ROOT = Path(__file__).resolve().parents[1]
FCC14 = ROOT / "reference_runs" / "scenes" / "fcc14.toml"

pytestmark = pytest.mark.engine
needs_liggghts = pytest.mark.skipif(
    not L.available(), reason="liggghts is not installed (apt-get install liggghts; CI installs it)"
)

KN, KT, FRICTION = 142.2, 99.54, 25.0
R_IN, R_OUT = 0.02, 0.01


def _run(deck: Path) -> None:
    """Run an exported deck as the harness does; fail with the log tail on any error."""
    out = subprocess.run(
        L.command(deck),
        cwd=deck.parent,
        capture_output=True,
        text=True,
        errors="replace",
        timeout=600,
        stdin=subprocess.DEVNULL,
    )
    (deck.parent / "engine.log").write_text(out.stdout + out.stderr)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]


def _cube9(tmp_path: Path) -> Path:
    """One internal sphere (id 8, radius R_IN) touching eight corner boundary spheres."""
    h = (R_IN + R_OUT) / math.sqrt(3.0)
    pos = [[sx * h, sy * h, sz * h] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)] + [
        [0.0, 0.0, 0.0]
    ]
    packing = Packing(
        pos=np.array(pos),
        radius=np.array([R_OUT] * 8 + [R_IN]),
        boundary=np.array([True] * 8 + [False]),
    )
    return write_scene(
        tmp_path,
        packing,
        name="cube9",
        kn=KN,
        kt=KT,
        friction_deg=FRICTION,
        p0=1.0,
        iso_increment=0.5,
        path="isotropic",
        increment=0.1,
    )


@needs_liggghts
def test_version_from_binary():
    """`liggghts -h` names the version: the Debian 12 package is LIGGGHTS-PUBLIC 3.8.0."""
    assert re.fullmatch(r"\d+\.\d+\.\d+", L.version())
    assert L.version() == "3.8.0"


@needs_liggghts
def test_constant_stiffness_polydisperse_pair(tmp_path):
    """Constant kn, kt for pairs of radii 2x apart (r = 0.02 centre, R = 0.01 corners).

    Problem: ``cube9`` driven by strain to E = (1e-4, 2e-4, 3e-4) and relaxed.
    Answer: every contact has fn / overlap = kn = 142.2 and |ft| / |shear history| =
    kt = 99.54 exactly (to 1e-9: LIGGGHTS' default Hertz-type models would give
    radius-dependent stiffness); and, because the centre sphere stays put, overlap =
    −n·u and |ft| = kt·|u_t| for the corner displacement u = −E·X (to 1e-3, the
    difference being the finite rotation of the contact frame).
    """
    from gem.core.scene import load_scene

    scene = load_scene(_cube9(tmp_path))
    strain = (1e-4, 2e-4, 3e-4)
    deck = L.export(scene, tmp_path / "run", strain_stages=[strain], strain_step=5e-6)
    _run(deck)
    raw = L.parse(deck.parent)
    assert raw.end_reason == "path_complete"
    c = raw.contacts
    assert len(c) == 8 and set(c["id2"]) == {8} and set(c["id1"]) == set(range(8))
    np.testing.assert_allclose(c["fn"] / c["overlap"], KN, rtol=1e-9)
    # raw dump: |ft| against the shear history LIGGGHTS keeps (kt * |shear| when sticking)
    ((_, cols, arr),) = list(L._blocks(deck.parent / L.RAW_DIR / "contacts.dump"))
    ft = np.linalg.norm(arr[:, 15:18], axis=1)
    sh = np.linalg.norm(arr[:, 18:21], axis=1)
    np.testing.assert_allclose(ft / sh, KT, rtol=1e-9)
    # the analytic relative displacement of each corner (centre sphere at rest)
    pk = pd.read_csv(tmp_path / "cube9.csv")
    X = pk[["x", "y", "z"]].to_numpy()[c["id1"].to_numpy()]
    u = -np.asarray(strain) * X
    n = -X / np.linalg.norm(X, axis=1)[:, None]  # normal from id1 (corner) to id2 (centre)
    delta = np.einsum("ci,ci->c", n, u)  # corner moving along n closes the gap
    ut = u - delta[:, None] * n
    np.testing.assert_allclose(c["overlap"], delta, rtol=1e-3)
    np.testing.assert_allclose(c["ft"], KT * np.linalg.norm(ut, axis=1), rtol=1e-3)
    assert (c["ft"] < math.tan(math.radians(FRICTION)) * c["fn"]).all()  # sticking, as assumed


@needs_liggghts
def test_fcc14_strain_sanity_figure(tmp_path):
    """docs/engines.md cross-check: fcc14 driven by strain to E = (1e-3, 1e-3, 3e-3).

    Answer: σx = σy = 27.481, σz = 60.990 (compression positive, V = current cube volume
    a³(1−εx)(1−εy)(1−εz)), to 1e-3 relative — the engine's boundary-force stress and the
    Love–Weber stress recomputed from its contact dump (force by id1 on id2 ⊗ branch).
    """
    from gem.core.scene import load_scene
    from gem.core.measures import hull_volume, love_weber_stress

    scene = load_scene(FCC14)
    deck = L.export(scene, tmp_path / "run", strain_stages=[(1e-3, 1e-3, 3e-3)], strain_step=2e-6)
    _run(deck)
    raw = L.parse(deck.parent)
    assert raw.end_reason == "path_complete"
    st = raw.stages.iloc[-1]
    assert (st.ex, st.ey, st.ez) == (1e-3, 1e-3, 3e-3)
    expected = np.array([27.481, 27.481, 60.990])
    np.testing.assert_allclose([st.sx, st.sy, st.sz], expected, rtol=1e-3)
    pos = raw.positions.sort_values("id")[["x", "y", "z"]].to_numpy()
    c = raw.contacts
    branch = pos[c["id2"].to_numpy()] - pos[c["id1"].to_numpy()]
    vol = hull_volume(pos[:8])
    a = 0.02 * math.sqrt(2.0)
    assert vol == pytest.approx(a**3 * (1 - 1e-3) ** 2 * (1 - 3e-3), rel=1e-12)
    sigma = love_weber_stress(c[["fx", "fy", "fz"]].to_numpy(), branch, vol)
    np.testing.assert_allclose(np.diag(sigma), expected, rtol=1e-3)
    assert len(c) == 36 and (c["fn"] > 0).all()


@needs_liggghts
def test_pair_gran_local_column_order(tmp_path):
    """compute pair/gran/local "pos id force force_normal force_tangential history delta".

    Problem: two spheres, LIGGGHTS ids 1 (r = 0.01 at the origin) and 2 (r = 0.02 at
    d·m, m = (2, −1, 2)/3, d = 0.0295), kn = 142.2, at rest (run 0).
    Answer: 22 columns x1 y1 z1 x2 y2 z2 id1 id2 periodic fx fy fz fnx fny fnz ftx fty ftz
    shx shy shz delta with delta = 0.0005; (x1, x2) are the positions of (id1, id2),
    whichever atom LIGGGHTS lists first; the force is ON id1, −kn·delta·n12 with n12 the
    unit vector from id1 to id2 (pushing id1 away), normal part = force, tangential
    part = 0. The adapter turns it into the contract's force BY packing id 0 ON packing
    id 1 = +kn·delta·m, fn = kn·delta, n = m.
    """
    m = np.array([2.0, -1.0, 2.0]) / 3.0
    d = 0.0295
    x2 = d * m
    compute = next(
        ln for ln in L.TEMPLATE.read_text().splitlines() if ln.startswith("compute         cpl")
    )
    cols = " ".join(f"c_cpl[{i}]" for i in range(1, 23))
    (tmp_path / "two.in").write_text(f"""
units si
atom_style granular
atom_modify map array
boundary m m m
newton off
communicate single vel yes
region box block -0.1 0.1 -0.1 0.1 -0.1 0.1 units box
create_box 2 box
create_atoms 1 single 0 0 0 units box
create_atoms 2 single {x2[0]:.17g} {x2[1]:.17g} {x2[2]:.17g} units box
set atom 1 diameter 0.02 density 2.65
set atom 2 diameter 0.04 density 2.65
neighbor 0.005 bin
pair_style gran model hooke/stiffness tangential history
pair_coeff * *
fix m1 all property/global kn peratomtypepair 2 {KN!r} {KN!r} {KN!r} {KN!r}
fix m2 all property/global kt peratomtypepair 2 {KT!r} {KT!r} {KT!r} {KT!r}
fix m3 all property/global gamman peratomtypepair 2 0 0 0 0
fix m4 all property/global gammat peratomtypepair 2 0 0 0 0
fix m5 all property/global coefficientFriction peratomtypepair 2 0.5 0.5 0.5 0.5
timestep 1e-6
{compute}
run 0
write_dump all local two.dump {cols} modify format "{" ".join(["%.17g"] * 22)}"
""")
    out = subprocess.run(
        [L.BINARY, "-in", "two.in", "-echo", "none", "-nocite", "-log", "none"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        errors="replace",
        timeout=120,
    )
    assert out.returncode == 0, out.stdout[-2000:]
    ((_, header, arr),) = list(L._blocks(tmp_path / "two.dump"))
    assert len(header) == len(L.LOCAL_COLUMNS) == 22
    row = dict(zip(L.LOCAL_COLUMNS, arr[0]))
    delta = 0.03 - d
    assert row["delta"] == pytest.approx(delta, rel=1e-12)
    assert sorted([row["id1"], row["id2"]]) == [1.0, 2.0] and row["periodic"] == 0.0
    # LIGGGHTS chooses which atom is listed first (here, with newton off, atom 2)
    where = {1.0: np.zeros(3), 2.0: x2}
    x_id1, x_id2 = where[row["id1"]], where[row["id2"]]
    np.testing.assert_allclose([row["x1"], row["y1"], row["z1"]], x_id1, rtol=1e-15, atol=1e-18)
    np.testing.assert_allclose([row["x2"], row["y2"], row["z2"]], x_id2, rtol=1e-15, atol=1e-18)
    n12 = (x_id2 - x_id1) / d
    f_on_1 = np.array([row["fx"], row["fy"], row["fz"]])
    np.testing.assert_allclose(f_on_1, -KN * delta * n12, rtol=1e-12)  # on id1, away from id2
    np.testing.assert_allclose([row["fnx"], row["fny"], row["fnz"]], f_on_1, rtol=1e-12)
    np.testing.assert_allclose([row["ftx"], row["fty"], row["ftz"]], 0.0, atol=1e-15)
    c = L.contacts_from_local(arr)
    assert (c.loc[0, "id1"], c.loc[0, "id2"]) == (0, 1)
    np.testing.assert_allclose(
        c.loc[0, ["fx", "fy", "fz"]].to_numpy(float), KN * delta * m, rtol=1e-12
    )
    np.testing.assert_allclose(c.loc[0, ["nx", "ny", "nz"]].to_numpy(float), m, rtol=1e-14)
    assert c.loc[0, "fn"] == pytest.approx(KN * delta, rel=1e-12)
    assert c.loc[0, "ft"] == pytest.approx(0.0, abs=1e-15)


def test_contacts_from_local_orders_ids_and_flips_force():
    """A row listed as (id1, id2) = (5, 3) becomes packing ids (2, 4) with the force BY 2 ON 4.

    Problem: force on LIGGGHTS atom 5 = (1, 2, 3), atom 5 at (1, 0, 0), atom 3 at origin.
    Answer: id1 = 2 (atom 3), id2 = 4 (atom 5); force by 2 on 4 = force on atom 5 = (1, 2, 3);
    n = (1, 0, 0); fn = 1; ft = sqrt(13).
    """
    row = np.zeros(22)
    row[0:3] = (1.0, 0.0, 0.0)  # x1: atom 5
    row[3:6] = (0.0, 0.0, 0.0)  # x2: atom 3
    row[6:8] = (5, 3)
    row[9:12] = (1.0, 2.0, 3.0)  # force on atom 5 (id1)
    row[21] = 1e-3
    c = L.contacts_from_local(row[None, :])
    assert (c.loc[0, "id1"], c.loc[0, "id2"]) == (2, 4)
    np.testing.assert_allclose(c.loc[0, ["fx", "fy", "fz"]].to_numpy(float), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(c.loc[0, ["nx", "ny", "nz"]].to_numpy(float), [1.0, 0.0, 0.0])
    assert c.loc[0, "fn"] == pytest.approx(1.0)
    assert c.loc[0, "ft"] == pytest.approx(math.sqrt(13.0))
    assert c.loc[0, "overlap"] == 1e-3


def _dump_block(step, values, item="ENTRIES", cols=("c_a", "c_b", "c_c")):
    """A LAMMPS dump block as write_dump writes it: %.17g numbers, a space after each."""
    rows = "".join(" ".join(f"{v:.17g}" for v in row) + " \n" for row in values)
    head = "NUMBER OF ENTRIES" if item == "ENTRIES" else "NUMBER OF ATOMS"
    bounds = "ITEM: BOX BOUNDS mm mm mm\n-1 1\n-1 1\n-1 1\n"
    return f"ITEM: TIMESTEP\n{step}\nITEM: {head}\n{len(values)}\n{bounds}" + (
        f"ITEM: {item} {' '.join(cols)} \n{rows}"
    )


def test_dump_blocks_read_back_every_number_exactly(tmp_path):
    """Three dump blocks (2, 0 and 3 rows of 3 numbers, among them 0.1 + 0.2, a subnormal,
    -0.0, 1e308 and nan; the last headed as a positions dump is) read back as (timestep,
    columns, rows) with every float the one written: %.17g round-trips a double, so the
    reader must be correctly rounded. A block with fewer lines than its header counts is
    unreadable, not short."""
    rng = np.random.default_rng(7)
    a = np.array([[0.1 + 0.2, 5e-324, -0.0], [1e308, math.nan, 37.0]])
    c = rng.normal(size=(3, 3)) * 10.0 ** rng.integers(-300, 300, size=(3, 3))
    path = tmp_path / "x.dump"
    path.write_text(_dump_block(100, a) + _dump_block(200, []) + _dump_block(300, c, "ATOMS"))
    blocks = list(L._blocks(path))
    assert [(step, cols, arr.shape) for step, cols, arr in blocks] == [
        (100, ["c_a", "c_b", "c_c"], (2, 3)),
        (200, ["c_a", "c_b", "c_c"], (0, 3)),
        (300, ["c_a", "c_b", "c_c"], (3, 3)),
    ]
    for (_, _, got), want in zip(blocks, (a, np.zeros((0, 3)), c)):
        assert np.array_equal(got.view(np.int64), want.view(np.int64))
    path.write_text(_dump_block(100, a).replace("ENTRIES\n2", "ENTRIES\n3"))
    with pytest.raises(ValueError, match="x.dump: 2 data lines where its headers count 3"):
        list(L._blocks(path))


def test_exported_deck_text(tmp_path):
    """The exported fcc14 deck (no LIGGGHTS needed to write it).

    Answer: a header naming the scene, the workbench version and every [liggghts] setting;
    the docs/model.md §3 model lines (hooke/stiffness + tangential history, the five
    property/global tables, fix move variable with six variables, nve/sphere on the
    internal group); no gravity, no two-argument min()/max(), full-precision dumps; the
    target files hold exactly stage_targets(scene) (bit for bit); atom ids = packing id + 1.
    """
    from gem.core.loadpath import stage_targets
    from gem.core.scene import load_scene

    scene = load_scene(FCC14, ["loading.max_stages=30"])
    deck = L.export(scene, tmp_path)
    text = deck.read_text()
    head = text.split("jump            SELF setup")[0]
    assert "scene      : fcc14" in head
    assert f"gem-workbench {gem.__version__}" in head
    for key, value in scene.data["liggghts"].items():
        assert f"#   {key} = " in head, key
    assert "pair_style      gran model hooke/stiffness tangential history" in text
    for prop in ("kn", "kt", "gamman", "gammat", "coefficientFriction"):
        assert re.search(
            rf"^fix\s+\S+\s+all property/global {prop} peratomtypepair 2 ", text, re.M
        ), prop
    assert re.search(
        r"^fix\s+bmove boundary move variable v_bdx v_bdy v_bdz v_bvx v_bvy v_bvz$", text, re.M
    )
    assert re.search(r"^fix\s+integ internal nve/sphere$", text, re.M)
    assert not re.search(r"^\s*fix\s+\S+\s+\S+\s+gravity", text, re.M)
    commands = "\n".join(ln.split("#")[0] for ln in text.splitlines())
    assert not re.search(r"\b(min|max)\([^()]*,", commands), (
        "two-argument min()/max() do not exist in LIGGGHTS"
    )
    assert "%g" not in text and "%.17g" in text
    assert "@@" not in text
    targets = stage_targets(scene)
    for col, name in zip(("target_sx", "target_sy", "target_sz"), L.TARGET_FILES):
        vals = [
            float(ln.split()[0])
            for ln in (tmp_path / name).read_text().splitlines()
            if ln.strip() and not ln.startswith("#")
        ]
        assert vals == targets[col].tolist()
    assert f"variable        nstages equal {len(targets)}" in text
    atoms = (tmp_path / L.DATA_NAME).read_text().split("Atoms")[1].split()
    ids = [int(v) for v in atoms[0::7]]
    assert ids == list(range(1, 15))
    assert [int(v) for v in atoms[1::7]] == [1] * 8 + [2] * 6


@needs_liggghts
def test_liggghts_error_is_an_engine_error(tmp_path):
    """A deck LIGGGHTS rejects: run_subprocess raises EngineError and its log tail has
    the ERROR line."""
    from gem.engines.dem import run_subprocess
    from gem.core.errors import EngineError
    from gem.core.scene import load_scene

    deck = L.export(load_scene(FCC14, ["loading.max_stages=1"]), tmp_path)
    deck.write_text(
        deck.read_text().replace("read_data       packing.data", "read_data       missing.data")
    )
    with pytest.raises(EngineError) as err:
        run_subprocess(L.command(deck), tmp_path, tmp_path / "engine.log", 120)
    assert "ERROR" in err.value.log_tail


@needs_liggghts
def test_liggghts_over_its_time_limit_is_exit_1_naming_it(tmp_path, capsys):
    """`gemwb run fcc14 --engine liggghts --set liggghts.timeout_s=1` (the path takes ~5 s):
    exit 1, the first line names LIGGGHTS and the limit — not the ``stdbuf`` wrapper it runs
    under, as it did — the log's tail follows, and no run directory is left."""
    from gem import cli

    out = tmp_path / "run"
    rc = cli.main(
        ["run", str(FCC14), "--engine", "liggghts", "--set", "liggghts.timeout_s=1", "-o", str(out)]
    )
    err = capsys.readouterr().err
    assert rc == 1, err
    assert err.splitlines()[0] == "gemwb: engine error: liggghts timed out after 1 s", err
    assert "--- log tail ---" in err and err.split("--- log tail ---", 1)[1].strip()
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == []


def _first_slip(stages: pd.DataFrame):
    s = stages[stages["n_slip_onsets"] > 0]
    return int(s["stage"].iloc[0]) if len(s) else None


@needs_liggghts
@pytest.mark.slow
@pytest.mark.parametrize("mu_sigma", [-1.0, 1.0])
def test_fcc14_against_gem_through_first_slip(tmp_path, mu_sigma):
    """fcc14, constant p = 5 with μσ = ∓1, 84 isotropic + 30 shear stages, LIGGGHTS vs GEM.

    Answer (GEM, tolerance 1e-10): the first slip comes at stage 108 (μσ = −1) / 99
    (μσ = +1). LIGGGHTS must find its first slip within one stage of GEM's, the strains
    εx, εy, εz of every stage before it within 2 % of GEM's, γoct of the shear stages
    before it within 2 %, and its own stress within stress_tol·p0 of every target.
    """
    from gem.engines import run
    from gem.core.rundir import read_run
    from gem.core.scene import load_scene

    scene = load_scene(FCC14, ["loading.max_stages=30", f"loading.mu_sigma={mu_sigma}"])
    lg = read_run(run(scene, "liggghts", tmp_path / "liggghts")).stages.set_index("stage")
    ge = read_run(run(scene, "gem", tmp_path / "gem")).stages.set_index("stage")
    f_lg, f_ge = _first_slip(lg.reset_index()), _first_slip(ge.reset_index())
    assert f_ge == {-1.0: 108, 1.0: 99}[mu_sigma]
    assert f_lg is not None and abs(f_lg - f_ge) <= 1
    pre = [k for k in ge.index if k < min(f_lg, f_ge)]
    assert pre and set(pre) <= set(lg.index)
    for col in ("ex", "ey", "ez"):
        np.testing.assert_allclose(lg.loc[pre, col], ge.loc[pre, col], rtol=0.02, err_msg=col)
    shear = [k for k in pre if ge.loc[k, "phase"] == "shear"]
    np.testing.assert_allclose(lg.loc[shear, "gamma_oct"], ge.loc[shear, "gamma_oct"], rtol=0.02)
    tol = scene.data["liggghts"]["stress_tol"] * scene.data["loading"]["p0"]
    for a, t in (
        ("engine_sx", "target_sx"),
        ("engine_sy", "target_sy"),
        ("engine_sz", "target_sz"),
    ):
        assert (np.abs(lg[a] - lg[t]) <= tol).all(), a


@needs_liggghts
@pytest.mark.parametrize("gain", [0.2, 1.0])
def test_random1k_consolidates_only_at_the_scenes_servo_gain(tmp_path, gain):
    """random1k (999 spheres, 506 of them internal), isotropic consolidation to p0 = 2 in
    two stages, LIGGGHTS with at most 10 000 steps a stage (docs/decisions.md §13).

    Answer: at the scene's ``liggghts.servo_gain`` = 0.2 both stages are reached in about
    1 000 steps each, with the servo's stress (the boundary forces') within stress_tol·p0
    of its target. At gain 1 the
    servo adds each strain correction before the slow internal relaxation has answered
    the last one, hunts, and stage 1 is not reached (measured: not in 200 000 steps)."""
    from gem.engines import run
    from gem.core.rundir import read_run
    from gem.core.scene import load_scene

    scene_file = ROOT / "reference_runs" / "scenes" / "random1k.toml"
    overrides = ["loading.iso_increment=1.0", "loading.max_stages=1"]
    overrides += ["liggghts.max_steps_per_stage=10000", f"liggghts.servo_gain={gain!r}"]
    scene = load_scene(scene_file, overrides)
    assert load_scene(scene_file, []).data["liggghts"]["servo_gain"] == 0.2
    out = read_run(run(scene, "liggghts", tmp_path / "run"))
    iso = out.stages[out.stages["phase"] == "isotropic"]
    if gain == 1.0:
        assert out.meta["end_reason"] == "stage_not_reached" and len(iso) == 0
        assert "the servo hunts" in out.meta["end_detail"], out.meta["end_detail"]
        return
    assert list(iso["stage"]) == [1, 2]
    tol = scene.data["liggghts"]["stress_tol"] * scene.data["loading"]["p0"]
    for axis in "xyz":  # the stress the servo controls (the boundary forces')
        assert (np.abs(iso[f"engine_s{axis}"] - iso[f"target_s{axis}"]) <= tol).all(), axis


@needs_liggghts
def test_random141_loose_start_follows_gem_through_its_snap_through(tmp_path):
    """Problem: random141 with kn = 3000 (its first load steps a third as deep against the
    stiffness as the shipped scene's), 100 consolidation and 10 shear stages. At stage 1
    GEM detaches three internal spheres whose contacts carry no load (docs/model.md,
    "Snap-through: relaxation"); in LIGGGHTS two of them spin on, undamped. Answer: the
    deck's speed test does not count the spin of a sphere with fewer than two contacts
    (it carries no load at rest), so LIGGGHTS reaches all 110 stages (counting every spin,
    stage 1 was never recorded in 200 000 steps), and its strains agree with GEM's at
    every stage within the DEM method bound of gem/compare/tolerances.toml (dem_vs_gem,
    whole path, *_rel_max = 1e-2; measured ≤ 1.5e-4 over the whole 600-stage path)."""
    from gem.engines import run
    from gem.core.rundir import read_run
    from gem.core.scene import load_scene

    scene = load_scene(
        ROOT / "reference_runs" / "scenes" / "random141.toml",
        ["contact.kn=3000", "loading.max_stages=10"],
    )
    lg = read_run(run(scene, "liggghts", tmp_path / "liggghts")).stages.set_index("stage")
    ge = read_run(run(scene, "gem", tmp_path / "gem")).stages.set_index("stage")
    assert len(lg) == len(ge) == 110
    for col in ("ex", "ey", "ez", "eps_v", "gamma_oct"):
        rel = (lg[col] - ge[col]).abs().max() / ge[col].abs().max()
        assert rel < 1e-2, (col, rel)
