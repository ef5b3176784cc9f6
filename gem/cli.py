"""``gemwb``: the command line. It only wires the modules together
(commands and exit codes: docs/formats.md, README).

Exit codes: 0 ok; 1 a comparison failed a tolerance, or an engine crashed or timed out;
2 bad input (one line naming file, key and value; no traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gem.core.constants import DEM_ENGINES, ENGINES
from gem.core.errors import BadInput, EngineError


def _scene(args):
    from gem.core.scene import load_scene

    return load_scene(args.scene, args.set or [])


def cmd_pack(args) -> int:
    from gem.core import packing
    from gem.core.rundir import probe_writable

    if args.seed < 0:
        raise BadInput("the seed must be >= 0", key="--seed", value=args.seed)
    probe_writable(args.output, directory=False)  # before a generation of minutes
    if args.cells is not None and args.kind != "fcc_block":
        raise BadInput("--cells applies to fcc_block only", key="--cells", value=args.cells)
    if args.kind == "fcc14":
        from gem.packings.lattice import fcc14

        p = fcc14(args.diameter if args.diameter is not None else 0.02)
    elif args.kind == "random":
        from gem.packings import random as random_packing

        if args.n is None or args.n < 20:
            raise BadInput("pack random needs --n N with N >= 20", key="--n", value=args.n)
        if args.diameter is not None:
            raise BadInput(
                "--diameter does not apply to pack random (diameters drawn in [0.4, 0.8])",
                key="--diameter",
                value=args.diameter,
            )
        say = (lambda m: print(m, file=sys.stderr)) if sys.stderr.isatty() else None
        gen = random_packing.generate_large(args.n, seed=args.seed, progress=say)
        p = packing.Packing(
            pos=gen["pos"], radius=gen["radius"], boundary=gen["boundary"], source="random"
        )
        st = gen["stats"]
        print(
            f"random --n {args.n} --seed {args.seed}: {st['n_resized']} rattlers caged, "
            f"{st['n_removed']} removed; porosity {st['porosity_hull']:.3f}; "
            f"generated in {st['timing_s']['total_s']:.1f} s"
        )
    elif args.kind == "fcc_block":
        from gem.packings.lattice import fcc_block

        if args.cells is None:
            raise BadInput("fcc_block needs --cells N (N >= 2)", key="--cells", value=None)
        p = fcc_block(args.cells, args.diameter if args.diameter is not None else 0.02)
    else:
        from gem.packings import random as random_packing

        if args.n is not None:
            raise BadInput("--n applies to pack random only", key="--n", value=args.n)
        kw = {}
        if args.diameter is not None:
            raise BadInput(
                "--diameter applies to fcc14 and fcc_block only "
                "(random141 draws diameters in [0.4, 0.8])",
                key="--diameter",
                value=args.diameter,
            )
        gen = random_packing.generate(seed=args.seed, **kw)
        p = packing.Packing(
            pos=gen["pos"], radius=gen["radius"], boundary=gen["boundary"], source="random141"
        )
    packing.validate(p)
    packing.write_packing(p, args.output)
    info = packing.summary(p)
    print(
        f"wrote {args.output}: {info['n']} spheres ({info['n_boundary']} boundary, "
        f"{info['n_internal']} internal), "
        f"{info['n_contacts']} contacts, internal coordination "
        f"{info['coordination_internal']:.2f}, "
        f"rattlers {info['rattlers'] or 'none'}"
    )
    return 0


def cmd_check(args) -> int:
    from gem.core.packing import read_packing, summary
    from gem.core.scene import to_toml

    scene = _scene(args)
    pk = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    print(f"# {scene.source}: valid; packing {scene.packing_path.name}: {json.dumps(summary(pk))}")
    print(to_toml(scene.resolved()), end="")
    return 0


def cmd_run(args) -> int:
    from gem.api import run_to
    from gem.core.rundir import stage_counts

    scene = _scene(args)
    out = Path(args.output) if args.output else Path("runs") / f"{scene.name}-{args.engine}"
    path = run_to(scene, args.engine, out, overwrite=args.overwrite)
    m = json.loads((path / "meta.json").read_text())
    n_stages, slips = stage_counts(path / "stages.csv")
    print(
        f"{scene.name} [{args.engine}]: {n_stages} stages, {slips} slip onsets, end: "
        f"{m['end_reason']}"
        f" ({m.get('end_detail', '')}), {m.get('wall_s', 0):.2f} s -> {path}"
    )
    return 0


def cmd_export(args) -> int:
    from gem.core.rundir import made_directory, probe_writable
    from gem.engines import adapter

    scene = _scene(args)
    if args.engine == "gem":
        raise BadInput("export is for the DEM engines", key="--engine", value="gem")
    out = Path(args.output)
    probe_writable(out)
    with made_directory(out):  # removed again if the export fails
        script = adapter(args.engine).export(scene, out)
    print(f"wrote {script}")
    return 0


def cmd_compare(args) -> int:
    """``gemwb compare RUNS... [-o DIR] [--reference RUN] [--tolerances FILE]``: exit 0 all
    tolerances met, 1 a tolerance exceeded (each listed), 2 runs that cannot be compared."""
    import pandas as pd

    from gem.compare.metrics import compare_runs
    from gem.compare.tolerances import load_tolerances
    from gem.core.rundir import probe_writable, read_run
    from gem.report.markdown import summary_table, write_report

    if getattr(args, "output", None):
        probe_writable(args.output)  # before the comparison and its printout
    runs = [read_run(p) for p in args.runs]
    reference = None
    if getattr(args, "reference", None):
        rp = Path(args.reference).resolve()
        reference = next((r for r in runs if Path(r.path).resolve() == rp), None) or read_run(
            args.reference
        )
    tol = load_tolerances(args.tolerances) if getattr(args, "tolerances", None) else None
    c = compare_runs(runs, reference=reference, tolerances=tol)
    print(
        f"compare {c.scene_name}: reference {c.reference_label} [{c.reference.engine}], "
        f"{len(c.runs) - 1} run(s), pre-slip stages < {c.pre_slip_end}"
    )
    s = summary_table(c)
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        cols = [
            "run",
            "engine",
            "pre-slip max rel. strain diff",
            "whole-path max rel. strain diff",
            "first slip stage",
            "last converged stage",
            "end reason",
            "wall s",
            "verdict",
        ]
        print(s[cols].to_string(index=False, na_rep="—", float_format=lambda v: f"{v:.4g}"))
    for w in c.warnings:
        print(f"warning: {w}")
    if getattr(args, "output", None):
        print(f"report: {write_report(c, args.output)}")
    if c.failures:
        print(f"FAIL: {len(c.failures)} tolerance(s) exceeded")
        for f in c.failures:
            print(f"  {f}")
        return 1
    n_checked = int((c.metrics["tolerance_key"] != "").sum())
    print(
        f"PASS: {n_checked} metric(s) within tolerance"
        if n_checked
        else "no tolerance applies: nothing checked"
    )
    return 0


def cmd_tradeoff(args) -> int:
    from gem.studies import tradeoff

    argv = (
        list(args.scenes)
        + ["--engines", args.engines]
        + (["-o", args.output] if args.output else [])
    )
    for item in args.set or []:
        argv += ["--set", item]
    if args.workers is not None:
        argv += ["--workers", str(args.workers)]
    if args.scheduler:
        argv += ["--scheduler", args.scheduler]
    return tradeoff.main(argv)


def cmd_sweep(args) -> int:
    from gem.studies import sweep

    return sweep.main(args)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gemwb", description="GEM verification workbench")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("pack", help="generate a packing CSV")
    p.add_argument("kind", choices=["fcc14", "fcc_block", "random141", "random"])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--n", type=int, default=None, help="random: number of spheres drawn")
    p.add_argument("--cells", type=int, default=None, help="fcc_block: n of the n×n×n cells")
    p.add_argument(
        "--diameter",
        type=float,
        default=None,
        help="fcc14 / fcc_block sphere diameter (default 0.02 cm)",
    )
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_pack)

    def scene_args(q):
        q.add_argument("scene", help="scene TOML")
        q.add_argument(
            "--set", action="append", metavar="KEY=VALUE", help="override a scene key (repeatable)"
        )

    p = sub.add_parser("check", help="validate a scene and print it resolved")
    scene_args(p)
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("run", help="run a scene on an engine into a run directory")
    scene_args(p)
    p.add_argument("--engine", default="gem", choices=ENGINES)
    p.add_argument("-o", "--output", help="run directory (default runs/<scene>-<engine>)")
    p.add_argument(
        "--overwrite", action="store_true", help="replace -o if it is an earlier run directory"
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("export", help="write a standalone YADE script / LIGGGHTS deck")
    scene_args(p)
    p.add_argument("--engine", required=True, choices=DEM_ENGINES)
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("compare", help="compare run directories stage by stage")
    p.add_argument("runs", nargs="+")
    p.add_argument("-o", "--output", default=None)
    p.add_argument("--reference", default=None)
    p.add_argument("--tolerances", default=None)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("tradeoff", help="speed against accuracy: sweep settings per engine")
    p.add_argument("scenes", nargs="*")
    p.add_argument("--engines", default="gem,yade,liggghts")
    p.add_argument("--set", action="append", metavar="KEY=VALUE")
    p.add_argument("-o", "--output", default=None)
    cluster_args(p)
    p.set_defaults(func=cmd_tradeoff)

    p = sub.add_parser("sweep", help="run a Cartesian grid of scene keys on engines (Dask)")
    scene_args(p)
    p.add_argument(
        "--grid", action="append", metavar="KEY=V1,V2,...", help="a grid axis (repeatable)"
    )
    p.add_argument("--engines", default="gem")
    p.add_argument("-o", "--output", required=True)
    cluster_args(p)
    p.set_defaults(func=cmd_sweep)
    return ap


def cluster_args(p) -> None:
    p.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: cores)"
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="submit to this Dask scheduler instead (default: $GEMWB_SCHEDULER)",
    )


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BadInput as exc:
        print(f"gemwb: error: {exc}", file=sys.stderr)
        return 2
    except EngineError as exc:
        print(f"gemwb: engine error: {exc}", file=sys.stderr)
        if exc.log_tail:
            print("--- log tail ---\n" + exc.log_tail, file=sys.stderr)
        return 1
    except BrokenPipeError:  # `gemwb check … | head`: the reader left, not an error of ours
        sys.stderr.close()
        return 0
    except OSError as exc:  # a file that cannot be read or written (checks missed it): one line
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"gemwb: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2 if exc.filename else 1
    except KeyboardInterrupt:
        print("gemwb: interrupted; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
