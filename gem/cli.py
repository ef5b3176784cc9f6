"""``gemwb``: the command line. It only wires the modules together (SPEC §4).

Exit codes: 0 ok; 1 a comparison failed a tolerance, or an engine crashed or timed out;
2 bad input (one line naming file, key and value; no traceback).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gem.errors import BadInput, EngineError


def _scene(args):
    from gem.scene import load_scene

    return load_scene(args.scene, args.set or [])


def cmd_pack(args) -> int:
    from gem import packing

    if args.kind == "fcc14":
        p = packing.fcc14(args.diameter if args.diameter is not None else 0.02)
    else:
        from gem import random_packing

        kw = {}
        if args.diameter is not None:
            raise BadInput("--diameter applies to fcc14 only (random141 draws diameters in [0.4, 0.8])", key="--diameter", value=args.diameter)
        gen = random_packing.generate(seed=args.seed, **kw)
        p = packing.Packing(pos=gen["pos"], radius=gen["radius"], boundary=gen["boundary"], source="random141")
    packing.validate(p)
    packing.write_packing(p, args.output)
    info = packing.summary(p)
    print(f"wrote {args.output}: {info['n']} spheres ({info['n_boundary']} boundary, {info['n_internal']} internal), "
          f"{info['n_contacts']} contacts, internal coordination {info['coordination_internal']:.2f}, "
          f"rattlers {info['rattlers'] or 'none'}")
    return 0


def cmd_check(args) -> int:
    from gem.packing import read_packing, summary
    from gem.scene import to_toml

    scene = _scene(args)
    pk = read_packing(scene.packing_path, touch_tol=scene.data["gem"]["touch_tol"])
    print(f"# {scene.source}: valid; packing {scene.packing_path.name}: {json.dumps(summary(pk))}")
    print(to_toml(scene.resolved()), end="")
    return 0


def cmd_run(args) -> int:
    from gem.api import run

    scene = _scene(args)
    out = Path(args.output) if args.output else Path("runs") / f"{scene.name}-{args.engine}"
    r = run(scene, args.engine, out)
    path = r.path
    st, m = r.stages, r.meta
    slips = int(st["n_slip_onsets"].sum()) if len(st) else 0
    print(f"{scene.name} [{args.engine}]: {len(st)} stages, {slips} slip onsets, end: {m['end_reason']}"
          f" ({m.get('end_detail', '')}), {m.get('wall_s', 0):.2f} s -> {path}")
    return 0


def cmd_export(args) -> int:
    from gem.engines import adapter

    scene = _scene(args)
    if args.engine == "gem":
        raise BadInput("export is for the DEM engines", key="--engine", value="gem")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    script = adapter(args.engine).export(scene, out)
    print(f"wrote {script}")
    return 0


def cmd_compare(args) -> int:
    from gem import compare

    return compare.main(args)


def cmd_tradeoff(args) -> int:
    from gem import tradeoff

    argv = list(args.scenes) + ["--engines", args.engines] + (["-o", args.output] if args.output else [])
    for item in args.set or []:
        argv += ["--set", item]
    return tradeoff.main(argv)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gemwb", description="GEM verification workbench")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("pack", help="generate a packing CSV")
    p.add_argument("kind", choices=["fcc14", "random141"])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--diameter", type=float, default=None, help="fcc14 sphere diameter (default 0.02 cm)")
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_pack)

    def scene_args(q):
        q.add_argument("scene", help="scene TOML")
        q.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key (repeatable)")

    p = sub.add_parser("check", help="validate a scene and print it resolved")
    scene_args(p)
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("run", help="run a scene on an engine into a run directory")
    scene_args(p)
    p.add_argument("--engine", default="gem", choices=["gem", "yade", "liggghts"])
    p.add_argument("-o", "--output")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("export", help="write a standalone YADE script / LIGGGHTS deck")
    scene_args(p)
    p.add_argument("--engine", required=True, choices=["yade", "liggghts"])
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
    p.set_defaults(func=cmd_tradeoff)
    return ap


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
    except KeyboardInterrupt:
        print("gemwb: interrupted; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
