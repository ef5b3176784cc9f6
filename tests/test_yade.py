"""YADE adapter: real YADE runs (skipped only where the ``yade`` binary is missing).

Scenes used here:
- ``octa7``: one internal sphere (r = 0.01) at the origin between six boundary spheres
  (R = 0.02, twice as large) on the axes at L = r + R = 0.03, all six pairs exactly
  touching. By symmetry the internal sphere stays at the origin and carries no shear, so
  under an isotropic boundary strain ε every contact has overlap L·ε and
  fn = kn·L·ε; with V = (4/3)L³(1−ε)³ (octahedron of the boundary centres) and branch
  length L(1−ε) the Love–Weber stress is σ = 2·kn·L²·ε·(1−ε) / V
  = 3·kn·ε / (2·L·(1−ε)²).
- ``fcc14``: the shipped scene (docs/decisions.md §1, d = 0.02 cm).
"""

from __future__ import annotations

import json
import math
import re
import socket
import subprocess
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gem.core.rundir import read_run

import gem
from conftest import write_scene
from gem.engines import yade as Y
from gem.core.packing import Packing

ROOT = Path(__file__).resolve().parents[1]
FCC14 = ROOT / "reference_runs" / "scenes" / "fcc14.toml"

pytestmark = pytest.mark.engine
needs_yade = pytest.mark.skipif(
    not Y.available(), reason="yade is not installed (apt-get install yade; CI installs it)"
)

KN, KT = 142.2, 99.54
R_IN, R_OUT = 0.01, 0.02
L = R_IN + R_OUT


def _octa7(tmp_path: Path, p0: float = 0.06, extra: str = "") -> Path:
    """One internal sphere (id 0, radius R_IN) touching six boundary spheres on ±x, ±y, ±z."""
    pos = [[0.0, 0.0, 0.0]]
    for axis in range(3):
        for sign in (-1.0, 1.0):
            xyz = [0.0, 0.0, 0.0]
            xyz[axis] = sign * L
            pos.append(xyz)
    packing = Packing(
        pos=np.array(pos),
        radius=np.array([R_IN] + [R_OUT] * 6),
        boundary=np.array([False] + [True] * 6),
    )
    return write_scene(
        tmp_path,
        packing,
        name="octa7",
        kn=KN,
        kt=KT,
        friction_deg=25.0,
        p0=p0,
        iso_increment=p0,
        path="isotropic",
        increment=0.01,
        extra=f"[yade]\n{extra}\n",
    )


HELD_PORTS = (9000, 21000)  # where YADE starts looking for its TCP prompt and XML-RPC ports


def _run_script(script: Path, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run(
        Y.command(script),
        cwd=script.parent,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


def _config(script_text: str) -> dict:
    block = script_text[
        script_text.index("# ==== BEGIN CONFIG") : script_text.index("# ==== END CONFIG")
    ]
    ns: dict = {}
    exec(block, ns)  # the block is plain literals
    return ns


@needs_yade
def test_version_from_binary():
    """`yade --version` on Debian 12 prints "Yade version: 2023.02a"; version() returns
    that token."""
    v = Y.version()
    assert re.fullmatch(r"\d{4}\.\d{2}[a-z]?", v), v


@needs_yade
def test_constant_kn_ks_for_polydisperse_pair(tmp_path):
    """Problem: octa7 (radii 0.01 and 0.02, a 2x ratio) exported with kn = 142.2, kt = 99.54;
    after the run every YADE interaction's i.phys.kn and i.phys.ks are read back.
    Answer: kn = 142.2 and ks = 99.54 (relative 1e-12) for all six pairs, although YADE's
    default (one material) would give kn = 2·E·R1·R2/(R1+R2), different for every radius pair."""
    from gem.core.scene import load_scene

    scene = load_scene(_octa7(tmp_path))
    script = Y.export(scene, tmp_path / "x")
    text = script.read_text()
    hook = "O.run()\nO.wait()\n"
    assert hook in text
    probe = (
        "import json as _j\n"
        "_j.dump([[i.id1, i.id2, i.phys.kn, i.phys.ks, "
        "O.bodies[i.id1].shape.radius, O.bodies[i.id2].shape.radius]"
        " for i in O.interactions if i.isReal], open('probe.json', 'w'))\n"
    )
    script.write_text(text.replace(hook, hook + probe, 1))
    res = _run_script(script)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    rows = json.loads((script.parent / "probe.json").read_text())
    assert len(rows) == 6
    for id1, id2, kn, ks, r1, r2 in rows:
        assert {r1, r2} == {R_IN, R_OUT}
        assert kn == pytest.approx(KN, rel=1e-12)
        assert ks == pytest.approx(KT, rel=1e-12)


@needs_yade
def test_octa7_isotropic_stage_matches_spring_answer(tmp_path):
    """Problem: octa7, one isotropic stage to sigma = 0.06 (stress_tol 1e-5, unbalanced 1e-6).
    Answer: the boundary strain solves 3·kn·ε/(2·L·(1−ε)²) = σ_reached, i.e.
    ε ≈ 0.06·2·0.03/(3·142.2) = 8.4388e-6, to 1e-3 relative; each of the 6 contacts has
    fn = kn·overlap, overlap = L·ε; the run dir's stress (recomputed from contacts) agrees."""
    from gem.engines.dem import run_dem
    from gem.core.scene import load_scene

    scene = load_scene(_octa7(tmp_path), ["yade.stress_tol=1e-5", "yade.unbalanced_tol=1e-6"])
    out = run_dem(scene, Y, tmp_path / "run")
    st = pd.read_csv(out / "stages.csv")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["end_reason"] == "path_complete"
    assert len(st) == 1
    row = st.iloc[0]
    sigma = 0.06
    # solve 3 kn e / (2 L (1-e)^2) = sigma by fixed point
    e = 0.0
    for _ in range(50):
        e = sigma * 2 * L * (1 - e) ** 2 / (3 * KN)
    assert e == pytest.approx(8.4388e-6, rel=1e-4)
    for col in ("ex", "ey", "ez"):
        assert row[col] == pytest.approx(e, rel=1e-3)
    for col in ("sx", "sy", "sz"):
        assert row[col] == pytest.approx(sigma, rel=1e-3)
    c = read_run(out).contacts
    assert len(c) == 6
    np.testing.assert_allclose(c["fn"], KN * c["overlap"], rtol=1e-9)
    np.testing.assert_allclose(c["overlap"], L * row["ex"], rtol=1e-6)
    assert meta["stress_check_max_rel"] < 1e-4


@needs_yade
def test_fcc14_strain_driven_sanity_figure(tmp_path):
    """Problem: fcc14 (d = 0.02, kn 142.2, kt 99.54, 25 deg, damping 0.8) driven by strain
    along the proportional path to E = (1e-3, 1e-3, 3e-3) in 30 equal stages, relaxed to
    unbalanced 1e-4 at each. Answer (docs/engines.md, YADE and LIGGGHTS agree to 0.05 %):
    sigma_x = 27.470, sigma_z = 61.010 (compression positive, V = current cube volume), to 1e-3."""
    from gem.core.scene import load_scene

    scene = load_scene(FCC14)
    n = 30
    script = Y.export(
        scene,
        tmp_path,
        strain_stages=[(1e-3 * k / n, 1e-3 * k / n, 3e-3 * k / n) for k in range(1, n + 1)],
    )
    res = _run_script(script)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    raw = Y.parse(tmp_path)
    assert raw.end_reason == "path_complete"
    last = raw.stages.iloc[-1]
    assert (last["ex"], last["ey"], last["ez"]) == (1e-3, 1e-3, 3e-3)
    assert last["sx"] == pytest.approx(27.470, rel=1e-3)
    assert last["sy"] == pytest.approx(27.470, rel=1e-3)
    assert last["sz"] == pytest.approx(61.010, rel=1e-3)


def test_exported_script_text(tmp_path):
    """Problem: export fcc14 (no yade needed). Answer: the script names scene, settings and
    gem.__version__ in its header; has no gravity engine; gives sphere i young = kn/R_i and
    poisson = kt/kn; blocks boundary DOFs 'xyzXYZ'; PyRunner with initRun=True; its CONFIG
    block holds the scene's kn, kt, friction and the full [yade] settings; the targets file
    holds stage_targets(scene) exactly; the packing is copied byte for byte."""
    from gem.core.loadpath import stage_targets
    from gem.core.scene import load_scene

    scene = load_scene(FCC14, ["yade.damping=0.7"])
    script = Y.export(scene, tmp_path)
    text = script.read_text()
    header = text[: text.index("#  Run:")]
    assert "fcc14" in header and f"gem-workbench {gem.__version__}" in header
    assert '"damping": 0.7' in header and "yade.damping=0.7" in header
    assert "GravityEngine" not in text
    assert (
        "young=KN / rad" in text
        and "poisson=POISSON" in text
        and "POISSON = KT / KN if KT > 0.0" in text
    )
    assert 'blockedDOFs = "xyzXYZ"' in text
    assert "initRun=True" in text
    assert 'NewtonIntegrator(damping=S["damping"])' in text
    cfg = _config(text)
    assert (cfg["KN"], cfg["KT"], cfg["FRICTION_DEG"]) == (142.2, 99.54, 25.0)
    assert cfg["SETTINGS"]["damping"] == 0.7
    for k, v in scene.data["yade"].items():
        assert cfg["SETTINGS"][k] == v
    assert cfg["V0"] == pytest.approx((0.02 * math.sqrt(2)) ** 3, rel=1e-12)
    t = pd.read_csv(tmp_path / "targets.csv", **Y._EXACT)
    ref = stage_targets(scene)
    assert list(t["stage"]) == list(ref["stage"]) and list(t["phase"]) == list(ref["phase"])
    for c in ("target_sx", "target_sy", "target_sz"):
        assert t[c].tolist() == ref[c].tolist()  # bit-exact
    assert (tmp_path / "packing.csv").read_bytes() == scene.packing_path.read_bytes()
    assert Y.command(script)[:4] == [Y.BINARY, "-j1", "-n", "-x"]


@needs_yade
def test_stage_budget_ends_path_and_parallel_runs_do_not_collide(tmp_path):
    """Problem: two exports run at the same time: octa7, and fcc14 with
    max_steps_per_stage = 100 (its stage 1 needs ~250 steps), with YADE's first TCP
    prompt and XML-RPC ports (9000, 21000) held by the test. Answer: both exit 0 and both
    moved past the held ports (YADE binds and retries); the starved run ends
    `stage_not_reached` with its one row converged = 0 and no contacts recorded, the other
    `path_complete`. (Asserting that the two runs' ports differ was timing-dependent: on a
    loaded machine one run could end before the other bound its port, and both then rightly
    took the first free one.)"""
    from gem.core.scene import load_scene

    ok = Y.export(load_scene(_octa7(tmp_path)), tmp_path / "ok")
    starved = Y.export(
        load_scene(FCC14, ["yade.max_steps_per_stage=100", "loading.max_stages=1"]),
        tmp_path / "starved",
    )
    results = {}
    held = {}
    for port in HELD_PORTS:
        sock = socket.socket()
        try:
            sock.bind(("", port))
            sock.listen(1)
        except OSError:  # in use already, by a process that may free it at any time
            sock.close()
            continue
        held[port] = sock

    def go(name, script):
        results[name] = _run_script(script)

    threads = [threading.Thread(target=go, args=a) for a in (("ok", ok), ("starved", starved))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for sock in held.values():
        sock.close()
    ports = {}
    for name, res in results.items():
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
        log = res.stdout + res.stderr
        ports[name] = (
            re.search(r"TCP python prompt on \S+:(\d+)", log).group(1),
            re.search(r"XMLRPC info provider on http://\S+:(\d+)", log).group(1),
        )
    # only the ports this test held: one another process had could be free again by the
    # time YADE binds (a second test run on the machine took 9000 and let it go)
    for prompt, xmlrpc in ports.values():
        assert int(prompt) not in held and int(xmlrpc) not in held, ports
    a, b = Y.parse(ok.parent), Y.parse(starved.parent)
    assert a.end_reason == "path_complete" and list(a.stages["converged"]) == [1]
    assert b.end_reason == "stage_not_reached" and list(b.stages["converged"]) == [0]
    assert len(b.contacts) == 0


@needs_yade
def test_script_error_exits_nonzero(tmp_path):
    """Problem: an exported octa7 whose targets.csv lost its columns. Answer: YADE exits 1
    (a Python error in the script), and parse() refuses the directory (EngineError)."""
    from gem.core.errors import EngineError
    from gem.core.scene import load_scene

    script = Y.export(load_scene(_octa7(tmp_path)), tmp_path / "x")
    (script.parent / "targets.csv").write_text("stage,phase\n1,isotropic\n")
    res = _run_script(script)
    assert res.returncode == 1
    with pytest.raises(EngineError):
        Y.parse(script.parent)


def _first_slip(st: pd.DataFrame) -> int:
    s = st[st["n_sliding"] > 0]
    return int(s["stage"].min())


@needs_yade
@pytest.mark.parametrize("mu", [-1.0, 1.0])
def test_fcc14_matches_gem_through_first_slip(tmp_path, mu):
    """Problem: fcc14, isotropic to p0 = 5 in steps of 0.06 (84 stages), then constant p
    with mu_sigma = mu, 30 shear stages of 0.06 (covers the first slip), YADE defaults vs
    the GEM reference at matched stages. Answer: the first slip (first stage with a sliding
    contact) is the same stage within one increment (measured: 108 for mu = -1, 99 for
    +1, both engines); before it, ex, ey, ez agree within 2 % at every stage (measured
    max 1.2e-4 / 2.1e-4), and YADE reaches every stage GEM reaches. The 36 exactly
    touching pairs of the packing are all loaded contacts from stage 1 on in both."""
    from gem.engines import run
    from gem.core.scene import load_scene

    scene = load_scene(FCC14, [f"loading.mu_sigma={mu}", "loading.max_stages=30"])
    y = pd.read_csv(run(scene, "yade", tmp_path / "yade") / "stages.csv").set_index(
        "stage", drop=False
    )
    g = pd.read_csv(run(scene, "gem", tmp_path / "gem") / "stages.csv").set_index(
        "stage", drop=False
    )
    assert y.loc[1, "n_contacts"] == g.loc[1, "n_contacts"] == 36
    fy, fg = _first_slip(y), _first_slip(g)
    assert abs(fy - fg) <= 1, (fy, fg)
    pre = [s for s in g.index if s < min(fy, fg)]
    assert set(pre) <= set(y.index)
    for col in ("ex", "ey", "ez"):
        rel = ((y.loc[pre, col] - g.loc[pre, col]) / g.loc[pre, col]).abs()
        assert rel.max() < 0.02, (col, rel.idxmax(), rel.max())


@needs_yade
def test_random141_loose_start_follows_yade_through_its_snap_through(tmp_path):
    """Problem: random141 with kn = 3000 (its first load steps a third as deep against the
    stiffness as the shipped scene's), 100 consolidation and 10 shear stages. The packing
    as given is not rigid under them: GEM has no quasi-static equilibrium at stage 2 and
    relaxes through it (docs/model.md, "Snap-through: relaxation"); YADE moves through it
    dynamically. Answer: both reach all 110 stages, GEM's stage 2 is marked relaxed, and
    the strains agree at every stage within the DEM method bound of
    gem/compare/tolerances.toml (dem_vs_gem, whole path, *_rel_max = 1e-2; measured
    4.9e-5 … 7.1e-4). A relaxation that lands elsewhere fails it: the one that left three
    spheres detached was 1.9e-2 (γoct) to 4.6e-2 (εy) off over these stages."""
    from gem.core.scene import load_scene
    from gem.engines import run

    scene = load_scene(
        ROOT / "reference_runs" / "scenes" / "random141.toml",
        ["contact.kn=3000", "loading.max_stages=10"],
    )
    y = pd.read_csv(run(scene, "yade", tmp_path / "yade") / "stages.csv").set_index("stage")
    g_dir = run(scene, "gem", tmp_path / "gem")
    g = pd.read_csv(g_dir / "stages.csv").set_index("stage")
    assert len(y) == len(g) == 110
    assert 2 in json.loads((g_dir / "meta.json").read_text())["model"]["relaxed_stages"]
    for col in ("ex", "ey", "ez", "eps_v", "gamma_oct"):
        rel = (g[col] - y[col]).abs().max() / y[col].abs().max()
        assert rel < 1e-2, (col, rel)


@needs_yade
def test_fcc14_rough_leaves_the_unstable_equilibrium_on_yades_branch(tmp_path):
    """Problem: fcc14, μσ = 0, friction 45°. At stage 163 Newton's equilibrium (28
    contacts, 16 sliding) is unstable for damped motion, and the path that continues it
    ends at a peak at 166 (docs/model.md, "Unstable equilibria"). Answer: with
    gem.unstable = "leave", GEM's stages 163–166 have YADE's contact statuses there —
    24 contacts of which 4, 4, 8, 8 slide (the other branch keeps 28 and 16) — and both
    complete the path at 167. The strains there are not held to the quasi-static bound: the
    equilibrium a jump lands on depends on the damping (measured: εx 4 % apart at 163)."""
    from gem.core.scene import load_scene
    from gem.engines import run

    scene = load_scene(FCC14, ["loading.mu_sigma=0", "contact.friction_deg=45"])
    y = pd.read_csv(run(scene, "yade", tmp_path / "yade") / "stages.csv").set_index("stage")
    leave = load_scene(
        FCC14, ["loading.mu_sigma=0", "contact.friction_deg=45", "gem.unstable=leave"]
    )
    g = pd.read_csv(run(leave, "gem", tmp_path / "gem") / "stages.csv").set_index("stage")
    assert y.index.max() == g.index.max() == 167
    statuses = ["n_contacts", "n_sliding"]
    assert g.loc[163:166, statuses].equals(y.loc[163:166, statuses])
    assert g.loc[163:166, "n_contacts"].tolist() == [24] * 4
