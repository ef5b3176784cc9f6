"""GEM benchmarks (``make bench`` = ``python -m gem.bench``) → ``reports/bench/``.

Timings are benchmarks, never tests. Cases, each in a fresh subprocess (so that the
peak resident memory ``ru_maxrss`` belongs to that case alone):

- ``fcc14`` for μσ ∈ {−1, −0.5, 0, 0.5, 1}, full paths (the shipped scene);
- ``random141``, full path (the shipped scene and committed packing);
- ``fccblock-M``: a generated FCC block of equal spheres (M lattice sites per edge, sites
  with even index sum, nearest neighbours exactly touching), the outer shell of sites as
  boundary particles — fcc14 is the M = 3 member of this family. Sizes 500, 2048 and
  9842 spheres by default (``--sizes 10,16,22,27`` adds 5324); 4 stages each (isotropic
  consolidation to p0 in 2 stages, then 2 triaxial stages of Δσz = 2, still elastic —
  the lattice slips only at (εz − εx)/(εz + εx) = (kn/kt)·tan φ). fcc14's contact law, p0.

Per case: spheres, unknowns (internal DOFs + 3 boundary strains), stages, NR iterations
(linear solves), wall time, time per iteration and its split into force evaluation
(``kinematics.evaluate``), Jacobian assembly (``newton.jacobian``) and the sparse solve
(``newton._solve``), measured by wrapping those functions at run time (the solver is not
modified), and peak RSS. Writes ``gem.csv``, ``scaling.csv`` (exponent of time per
iteration against N from the fccblock cases), ``scaling.png``, ``solver_experiment.csv``
(alternatives to SuperLU with COLAMD ordering, the current ``newton._solve``, on the last
linear system of fcc14 μσ = −1, random141 and two FCC blocks).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "reference_runs" / "scenes"
OUT = ROOT / "reports" / "bench"
MU_SIGMAS = (-1.0, -0.5, 0.0, 0.5, 1.0)
BLOCK_SIZES = (10, 16, 27)   # 500, 2048, 9842 spheres (22 → 5324 also works)


# ---------------------------------------------------------------- generated packing

def fcc_block(m: int, d: float = 0.02):
    """FCC block: sites (i, j, k) ∈ {0..m−1}³ with i + j + k even, spacing d/√2, so every
    nearest-neighbour pair is exactly touching (12 contacts for an interior sphere).
    Boundary = sites on the outer faces of the block. m = 3 is fcc14."""
    from gem.packing import Packing

    idx = np.stack(np.meshgrid(*[np.arange(m)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = idx[idx.sum(axis=1) % 2 == 0]
    pos = (idx - 0.5 * (m - 1)) * (d / math.sqrt(2.0))
    boundary = np.any((idx == 0) | (idx == m - 1), axis=1)
    return Packing(pos=pos.astype(float), radius=np.full(len(idx), d / 2.0), boundary=boundary, source=f"fccblock-{m}")


def block_scene(m: int, workdir: Path):
    from gem.packing import write_packing
    from gem.scene import scene_from_dict

    pk = fcc_block(m)
    csv = workdir / f"fccblock-{m}.csv"
    write_packing(pk, csv)
    raw = {
        "name": f"fccblock-{m}",
        "description": f"generated FCC block, {pk.n} spheres (benchmark)",
        "packing": {"file": csv.name},
        "contact": {"kn": 142.2, "kt": 99.54, "friction_deg": 25.0},
        "boundary": {"rotation": "fixed"},
        "loading": {"p0": 5.0, "iso_increment": 2.5, "path": "triaxial", "increment": 2.0, "max_stages": 2},
        "gem": {"tolerance": 1e-10, "timeout_s": 3000.0},
    }
    return scene_from_dict(raw, workdir / f"fccblock-{m}.toml")


# ------------------------------------------------------------------ instrumentation

class Probe:
    """Wrap the solver's inner functions (at run time, in this process only) and time them."""

    def __init__(self, dump_jacobian: Path | None = None):
        self.t = {"evaluate": 0.0, "jacobian": 0.0, "solve": 0.0, "neighbours": 0.0, "stage": 0.0, "read_packing": 0.0}
        self.n = {"evaluate": 0, "jacobian": 0, "solve": 0}
        self.n_dofs = None
        self.max_nnz = 0
        self.dump = dump_jacobian
        self.last = None

    def save_last(self):
        if self.dump is not None and self.last is not None:
            import scipy.sparse as sp

            sp.save_npz(self.dump, self.last[0].tocsc(), compressed=False)
            np.save(self.dump.with_suffix(".rhs.npy"), self.last[1])

    def install(self):
        from gem.solver import kinematics, newton, path

        def timed(name, fn, after=None):
            def wrapper(*a, **k):
                t0 = time.perf_counter()
                out = fn(*a, **k)
                self.t[name] += time.perf_counter() - t0
                if name in self.n:
                    self.n[name] += 1
                if after:
                    after(a, out)
                return out
            return wrapper

        def on_solve(args, out):
            J, rhs = args[0], args[1]
            self.max_nnz = max(self.max_nnz, J.nnz)
            if self.dump is not None:
                self.last = (J, rhs)   # the latest solve's system (loaded, sliding contacts)

        def on_build(args, prob):
            self.n_dofs = int(prob.dofs.size)

        kinematics.evaluate = timed("evaluate", kinematics.evaluate)
        newton.jacobian = timed("jacobian", newton.jacobian)
        newton._solve = timed("solve", newton._solve, on_solve)
        newton.candidate_pairs = timed("neighbours", newton.candidate_pairs)
        path.candidate_pairs = newton.candidate_pairs
        path.build_problem = _with(path.build_problem, on_build)
        path.solve_stage = timed("stage", path.solve_stage)
        from gem.engines import gem as engine

        engine.read_packing = timed("read_packing", engine.read_packing)


def _with(fn, after):
    def wrapper(*a, **k):
        out = fn(*a, **k)
        after(a, out)
        return out
    return wrapper


def run_case(case: dict) -> dict:
    """Run one case in this process; returns the CSV row."""
    from gem.engines.gem import simulate
    from gem.scene import load_scene

    with tempfile.TemporaryDirectory(prefix="gem-bench-") as tmp:
        tmp = Path(tmp)
        dump = Path(case["dump"]) if case.get("dump") else None
        probe = Probe(dump)
        probe.install()
        t_setup = time.perf_counter()
        if case["kind"] == "scene":
            scene = load_scene(SCENES / case["scene"], case.get("overrides", []))
        else:
            scene = block_scene(case["m"], tmp)
        t0 = time.perf_counter()
        stages, contacts, meta = simulate(scene, progress=False)
        wall = time.perf_counter() - t0
        probe.save_last()
    iters = probe.n["solve"]
    n = len(meta["model"]["rattlers"])
    from gem.packing import read_packing

    n_spheres = int(case.get("n") or read_packing(scene.packing_path).n) if case["kind"] == "scene" else int(len(fcc_block(case["m"]).radius))
    shear = stages[stages["phase"] == "shear"] if len(stages) else stages
    return {
        "case": case["name"],
        "n_spheres": n_spheres,
        "n_dofs": probe.n_dofs,
        "n_rattlers": n,
        "n_contacts_last": int(stages["n_contacts"].iloc[-1]) if len(stages) else 0,
        "stages": int(len(stages)),
        "shear_stages": int(len(shear)),
        "nr_iterations": int(iters),
        "meta_total_iterations": int(meta.get("total_iterations", -1)),
        "wall_s": wall,
        "s_per_iteration": wall / max(iters, 1),
        "evaluate_s_per_it": probe.t["evaluate"] / max(iters, 1),
        "jacobian_s_per_it": probe.t["jacobian"] / max(iters, 1),
        "solve_s_per_it": probe.t["solve"] / max(iters, 1),
        "newton_s_per_it": probe.t["stage"] / max(iters, 1),
        "neighbours_s": probe.t["neighbours"],
        "newton_s": probe.t["stage"],
        "read_packing_s": probe.t["read_packing"],
        "outside_newton_s": wall - probe.t["stage"],
        "solve_share": probe.t["solve"] / wall if wall else 0.0,
        "max_jacobian_nnz": probe.max_nnz,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "end_reason": meta.get("end_reason", ""),
        "setup_s": t0 - t_setup,
    }


def run_in_subprocess(case: dict, timeout_s: float) -> dict:
    cmd = [sys.executable, "-m", "gem.bench", "--one", json.dumps(case)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
                           env={**os.environ, "MPLBACKEND": "Agg"})
    except subprocess.TimeoutExpired:
        return {"case": case["name"], "end_reason": f"bench timeout {timeout_s:g} s", "wall_s": time.perf_counter() - t0}
    if p.returncode != 0:
        tail = "\n".join(p.stderr.strip().splitlines()[-8:])
        print(f"  {case['name']}: failed (exit {p.returncode})\n{tail}", file=sys.stderr)
        return {"case": case["name"], "end_reason": f"crashed (exit {p.returncode})", "wall_s": time.perf_counter() - t0}
    return json.loads(p.stdout.strip().splitlines()[-1])


def baseline_rss_mb() -> float:
    """RSS of a child that imports the solver and does nothing (the floor of peak_rss_mb)."""
    code = ("import resource, gem.engines.gem, gem.solver.newton, scipy.sparse.linalg, pandas;"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss/1024)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    return float(p.stdout.strip() or "nan")


# ------------------------------------------------------------------ solver experiment

def _lu(J, b, **kw):
    import scipy.sparse.linalg as spla

    F = spla.splu(J, **kw)
    return F.solve(b), f"nnz(L+U) = {F.L.nnz + F.U.nnz}"


def _ilu_krylov(J, b, method: str, drop_tol=1e-4, fill=10.0, rtol=1e-12):
    import scipy.sparse.linalg as spla

    ilu = spla.spilu(J, drop_tol=drop_tol, fill_factor=fill, permc_spec="MMD_AT_PLUS_A")
    M = spla.LinearOperator(J.shape, ilu.solve)
    it = [0]

    def cb(_):
        it[0] += 1
    if method == "gmres":
        x, info = spla.gmres(J, b, M=M, rtol=rtol, atol=0.0, restart=100, maxiter=20, callback=cb, callback_type="pr_norm")
    else:
        x, info = spla.bicgstab(J, b, M=M, rtol=rtol, atol=0.0, maxiter=500, callback=cb)
    return x, f"info {info}, {it[0]} iterations, ilu nnz {ilu.L.nnz + ilu.U.nnz}"


def _block_jacobi_gmres(J, b, rtol=1e-12, method="gmres"):
    """GMRES preconditioned by the inverse 6×6 diagonal block of each sphere (free DOFs
    are sorted by global index, so sphere k owns unknowns 6k..6k+5; the last 3 unknowns
    are the boundary strains, preconditioned by their 3×3 block)."""
    import scipy.sparse.linalg as spla

    n = J.shape[0]
    nf = n - 3
    nsph = nf // 6
    C = J.tocoo()
    r, c, v = C.row, C.col, C.data
    k = (r < nf) & (c < nf) & (r // 6 == c // 6)
    blocks = np.zeros((nsph, 6, 6))
    np.add.at(blocks, (r[k] // 6, r[k] % 6, c[k] % 6), v[k])
    inv = np.linalg.inv(blocks)
    tail = J[nf:, nf:].toarray()
    tail_inv = np.linalg.inv(tail)

    def apply(v):
        out = np.empty_like(v)
        out[:nf] = np.einsum("kab,kb->ka", inv, v[:nf].reshape(nsph, 6)).ravel()
        out[nf:] = tail_inv @ v[nf:]
        return out
    M = spla.LinearOperator(J.shape, apply)
    it = [0]

    def cb(_):
        it[0] += 1
    if method == "gmres":
        x, info = spla.gmres(J, b, M=M, rtol=rtol, atol=0.0, restart=50, maxiter=60, callback=cb, callback_type="pr_norm")
    else:
        x, info = spla.bicgstab(J, b, M=M, rtol=rtol, atol=0.0, maxiter=3000, callback=cb)
    return x, f"info {info}, {it[0]} {'inner ' if method == 'gmres' else ''}iterations"


# name → (function(J, b), run above this many unknowns?)
SOLVERS = {
    "splu COLAMD (current newton._solve)": (lambda J, b: _lu(J, b), True),
    "splu MMD_AT_PLUS_A": (lambda J, b: _lu(J, b, permc_spec="MMD_AT_PLUS_A"), False),
    "splu MMD_AT_PLUS_A + SymmetricMode": (lambda J, b: _lu(J, b, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                                              options=dict(SymmetricMode=True)), False),
    "gmres + spilu(drop 1e-4, fill 10)": (lambda J, b: _ilu_krylov(J, b, "gmres"), False),
    "bicgstab + spilu(drop 1e-4, fill 10)": (lambda J, b: _ilu_krylov(J, b, "bicgstab"), False),
    "gmres(50) + block-Jacobi 6x6": (_block_jacobi_gmres, True),
    "bicgstab + block-Jacobi 6x6": (lambda J, b: _block_jacobi_gmres(J, b, method="bicgstab"), True),
}
LARGE = 20000   # unknowns above which the slow variants are skipped (measured slower than COLAMD at 2k–10k)


def solver_experiment(cases: list[tuple[str, Path, Path]], out_csv: Path, methods=None) -> list[dict]:
    """Alternatives to ``splu(J)`` (SuperLU, COLAMD) on saved Jacobians: time, relative
    residual ‖J x − b‖/‖b‖ and, for factorisations, the fill nnz(L+U)."""
    import csv

    import scipy.sparse as sp

    rows = []
    for label, jac, rhs_path in cases:
        J = sp.load_npz(jac).tocsc()
        b = np.load(rhs_path)
        nb = np.linalg.norm(b)
        for name, (fn, large_ok) in SOLVERS.items():
            if methods and name not in methods:
                continue
            if J.shape[0] > LARGE and not large_ok:
                continue
            t0 = time.perf_counter()
            try:
                x, info = fn(J, b)
            except Exception as exc:  # noqa: BLE001 - an experiment: record the failure
                x, info = None, f"failed: {type(exc).__name__}: {exc}"[:160]
            dt = time.perf_counter() - t0
            ok = x is not None and np.all(np.isfinite(x))
            res = float(np.linalg.norm(J @ x - b) / nb) if ok else float("nan")
            rows.append({"jacobian": label, "n_unknowns": J.shape[0], "nnz": J.nnz, "method": name, "seconds": dt,
                         "rel_residual": res, "info": str(info)})
            print(f"  {label:14s} {name:40s} {dt:9.3f} s  residual {res:.2e}  {info}", file=sys.stderr, flush=True)
    if rows:
        with open(out_csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return rows


# ------------------------------------------------------------------------------ main

def cases(sizes) -> list[dict]:
    out = [{"name": f"fcc14 mu_sigma={mu:+g}", "kind": "scene", "scene": "fcc14.toml",
            "overrides": [f"loading.mu_sigma={mu}"]} for mu in MU_SIGMAS]
    if (ROOT / "reference_runs" / "packings" / "random141.csv").is_file():
        out.append({"name": "random141", "kind": "scene", "scene": "random141.toml"})
    else:
        print("gem.bench: reference_runs/packings/random141.csv missing; random141 skipped", file=sys.stderr)
    for m in sizes:
        out.append({"name": f"fccblock-{m}", "kind": "block", "m": m})
    return out


def fit_exponent(n, t):
    n, t = np.asarray(n, float), np.asarray(t, float)
    k = np.isfinite(t) & (t > 0)
    if k.sum() < 2:
        return float("nan"), float("nan")
    b, a = np.polyfit(np.log(n[k]), np.log(t[k]), 1)
    return float(b), float(math.exp(a))


def run_cases(todo, sizes, jdir: Path, args):
    largest = max(sizes) if sizes else None
    rows, saved = [], []
    base = baseline_rss_mb()
    print(f"baseline RSS (imports only): {base:.0f} MB", file=sys.stderr)
    for c in todo:
        if not args.no_experiment and (c["name"] == "random141" or c["name"] == "fcc14 mu_sigma=-1"
                                       or (c["kind"] == "block" and c["m"] in (largest, 16))):
            c["dump"] = str(jdir / (c["name"].replace(" ", "_").replace("=", "") + ".npz"))
        print(f"running {c['name']} …", file=sys.stderr, flush=True)
        r = run_in_subprocess(c, args.timeout)
        r["baseline_rss_mb"] = base
        rows.append(r)
        print(f"  {r['case']}: {r.get('stages', '?')} stages, {r.get('nr_iterations', '?')} NR iterations, "
              f"{r.get('wall_s', float('nan')):.2f} s, {1e3 * r.get('s_per_iteration', float('nan')):.2f} ms/iteration "
              f"(solve {1e3 * r.get('solve_s_per_it', float('nan')):.2f} ms), peak RSS {r.get('peak_rss_mb', float('nan')):.0f} MB, "
              f"{r.get('end_reason', '')}", file=sys.stderr, flush=True)
        if c.get("dump") and Path(c["dump"]).is_file():
            saved.append((c["name"], Path(c["dump"]), Path(c["dump"]).with_suffix(".rhs.npy")))
    return rows, saved


def scaling(df, out: Path) -> None:
    import pandas as pd

    if "nr_iterations" not in df:
        return
    blocks = df[df["case"].str.startswith("fccblock")].dropna(subset=["nr_iterations"])
    if len(blocks) < 2:
        return
    srows = []
    sizes = " ".join(str(int(v)) for v in blocks["n_spheres"])
    for col in ("s_per_iteration", "newton_s_per_it", "evaluate_s_per_it", "jacobian_s_per_it", "solve_s_per_it"):
        b, a = fit_exponent(blocks["n_spheres"], blocks[col])
        srows.append({"quantity": col, "exponent": b, "prefactor_s": a, "sizes": sizes})
    b, a = fit_exponent(blocks["n_spheres"], blocks["newton_s_per_it"] - blocks["solve_s_per_it"])
    srows.append({"quantity": "newton_s_per_it minus solve", "exponent": b, "prefactor_s": a, "sizes": sizes})
    sc = pd.DataFrame(srows)
    sc.to_csv(out / "scaling.csv", index=False, float_format="%.6g")
    print(sc.to_string(index=False), file=sys.stderr)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.8, 4.8), constrained_layout=True)
    for col, lab in (("s_per_iteration", "whole run / NR iterations"), ("newton_s_per_it", "Newton (solve_stage) / NR iterations"),
                     ("solve_s_per_it", "sparse solve (splu)"), ("jacobian_s_per_it", "Jacobian assembly"),
                     ("evaluate_s_per_it", "force evaluation")):
        b = sc.loc[sc["quantity"] == col, "exponent"].iloc[0]
        ax.loglog(blocks["n_spheres"], blocks[col], "o-", label=f"{lab}: ∝ N^{b:.2f}")
    nn = np.array([blocks["n_spheres"].min(), blocks["n_spheres"].max()], float)
    t0 = float(blocks["newton_s_per_it"].iloc[0])
    ax.loglog(nn, t0 * (nn / nn[0]) ** 1.3, "k:", lw=0.8, label="N^1.3 (target)")
    ax.set_xlabel("spheres N (FCC block)")
    ax.set_ylabel("seconds per NR iteration")
    ax.set_title("GEM: time per Newton–Raphson iteration against N", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    fig.savefig(out / "scaling.png", dpi=130)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gem.bench", description="GEM benchmarks → reports/bench/")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("-o", "--output", default=str(OUT))
    ap.add_argument("--sizes", default=",".join(map(str, BLOCK_SIZES)), help="FCC block edge sites M (N ≈ M³/2)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="per case, seconds")
    ap.add_argument("--no-experiment", action="store_true", help="skip the sparse-solver experiment")
    ap.add_argument("--only", default=None, help="comma-separated case-name prefixes")
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(run_case(json.loads(args.one))))
        return 0
    import pandas as pd

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    todo = cases(sizes)
    if args.only:
        pre = args.only.split(",")
        todo = [c for c in todo if any(c["name"].startswith(p) for p in pre)]
    with tempfile.TemporaryDirectory(prefix="gem-bench-jac-") as jdir:
        rows, saved = run_cases(todo, sizes, Path(jdir), args)
        df = pd.DataFrame(rows)
        df.to_csv(out / "gem.csv", index=False, float_format="%.6g")
        scaling(df, out)
        if saved and not args.no_experiment:
            print("sparse-solver experiment on saved Jacobians (the last linear system of each run):", file=sys.stderr)
            solver_experiment(saved, out / "solver_experiment.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
