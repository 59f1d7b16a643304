"""The ``mcnn-render`` console script; argv is parsed here and nowhere else in rendering."""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from mcnn.atomic import atomic_open


def _scene(name: str):
    from .scene import load_scene
    from .scenes import BUILTIN, builtin_scene

    return builtin_scene(name) if name in BUILTIN or not name.endswith(".json") else load_scene(name)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mcnn-render", description="quasi-Monte Carlo path tracer")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene to EXR + PNG + JSON")
    r.add_argument("--scene", default="cornell-box", help="cornell-box, occluded, furnace, or a .json file")
    r.add_argument("--spp", type=int, default=64)
    r.add_argument("--width", type=int, default=256)
    r.add_argument("--height", type=int, default=256)
    r.add_argument("--sampler", default="sobol", choices=("sobol", "independent"))
    r.add_argument("--strategy", default="mis", choices=("mis", "nee", "bsdf"))
    r.add_argument("--max-depth", type=int, default=8)
    r.add_argument("--rr-depth", type=int, default=3)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--wavefront", type=int, default=1 << 17, help="camera paths traced at once")
    r.add_argument("--aovs", action="store_true", help="also write OUT.albedo.exr and OUT.normal.exr")
    r.add_argument("--guiding", default="none", choices=("none", "q-learning"),
                   help="path guiding (q-learning: experimental, see rendering/guiding.py)")
    r.add_argument("--guide-cell-size", type=float, default=None,
                   help="hash-grid cell size (default: the scene extent / 8)")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--out", required=True, help="the .exr file; the .png and .json go beside it")
    b = sub.add_parser("bench", help="run a benchmark").add_subparsers(dest="bench", required=True)
    c = b.add_parser("convergence", help="RMSE against spp and time vs a cached reference")
    c.add_argument("--scenes", default="cornell-box,occluded")
    c.add_argument("--size", type=int, default=64, help="image width and height")
    c.add_argument("--spp", default="1,4,16,64,256")
    c.add_argument("--reference-spp", type=int, default=4096)
    c.add_argument("--out", default="benchmarks")
    c.add_argument("--no-progress", action="store_true")
    return parser


def cmd_render(args) -> int:
    from .film import write_exr, write_png
    from .integrator import RenderSettings, render

    settings = RenderSettings(width=args.width, height=args.height, spp=args.spp,
                              max_depth=args.max_depth, rr_depth=args.rr_depth,
                              strategy=args.strategy, sampler=args.sampler, seed=args.seed,
                              wavefront=args.wavefront)
    out = Path(args.out)
    if out.suffix.lower() != ".exr":
        raise ValueError(f"--out {out}: expected a .exr file name")
    scene = _scene(args.scene)
    guide = None
    if args.guiding == "q-learning":
        from .guiding import QGuide

        guide = QGuide(args.guide_cell_size or scene.extent() / 8)
    result = render(scene, settings, progress=not args.no_progress, guide=guide)
    write_exr(out, result.image)
    write_png(out.with_suffix(".png"), result.image)
    if args.aovs:
        write_exr(out.with_suffix(".albedo.exr"), result.albedo)
        write_exr(out.with_suffix(".normal.exr"), result.normal)
    stats = {**result.stats, "scene": args.scene}
    with atomic_open(out.with_suffix(".json"), "w") as f:
        json.dump(stats, f, indent=2, sort_keys=True)
    print(f"{args.scene}: {stats['samples_per_second'] / 1e6:.3f} M samples/s, "
          f"{stats['rays_per_second'] / 1e6:.3f} M rays/s, zero-contribution "
          f"{100 * stats['zero_contribution_fraction']:.1f} %, mean path length "
          f"{stats['mean_path_length']:.2f} -> {out}")
    return 0


def cmd_bench_convergence(args) -> int:
    from .bench import convergence_benchmark

    result = convergence_benchmark(
        scenes=[s for s in args.scenes.split(",") if s], size=args.size,
        spps=[int(s) for s in args.spp.split(",") if s], reference_spp=args.reference_spp,
        out_dir=args.out, progress=not args.no_progress,
        command="mcnn-render " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/render_convergence.{{json,png}}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    handler = cmd_render if args.command == "render" else cmd_bench_convergence
    try:
        return handler(args)
    except (ValueError, FileNotFoundError, RuntimeError) as err:
        print(f"mcnn-render {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
