"""The ``mcnn-render`` console script; argv is parsed here and nowhere else in rendering."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from mcnn.files import atomic_open, atomic_write_json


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
    r.add_argument(
        "--guiding",
        default="none",
        choices=("none", "q-learning"),
        help="path guiding (q-learning: Dahm & Keller's guide, see rendering/guiding.py)",
    )
    _guide_arguments(r)
    r.add_argument(
        "--guide-training-spp",
        type=int,
        default=0,
        help="passes traced first only to train the guide, then frozen for the render "
        "(default 0: fully online, the guide learns from the rendered passes)",
    )
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--out", required=True, help="the .exr file; the .png and .json go beside it")
    d = sub.add_parser("denoise", help="denoise an EXR render with its albedo and normal AOVs (ONNX Runtime)")
    d.add_argument("--model", default=None, help="denoiser .onnx (default: the model shipped with mcnn)")
    d.add_argument("--in", dest="input", required=True, help="noisy radiance .exr")
    d.add_argument("--albedo", required=True, help="albedo AOV .exr (mcnn-render render --aovs)")
    d.add_argument("--normal", required=True, help="normal AOV .exr")
    d.add_argument("--out", required=True, help="denoised .exr; a .png preview goes beside it")
    d.add_argument("--threads", type=int, default=None, help="ONNX Runtime intra-op threads")
    t = sub.add_parser("train-denoiser", help="render training pairs and train a denoiser")
    t.add_argument(
        "--target",
        default="noisy",
        choices=("noisy", "clean"),
        help="noisy: Noise2Noise (independent noisy targets); clean: high-spp targets",
    )
    _data_arguments(t)
    t.add_argument("--steps", type=int, default=6000)
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--crop", type=int, default=48)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--density", type=float, default=0.5, help="Sobol' paths per dense 1x1 weight (1: dense)")
    t.add_argument("--widths", default="32,48,64,80", help="channels per U-Net level")
    t.add_argument(
        "--kernel", type=int, default=5, help="predicted filter size (0: predict radiance directly)"
    )
    t.add_argument("--out", required=True, help="folder for checkpoint.pt, model.onnx, train.json")
    t.add_argument("--no-progress", action="store_true")
    b = sub.add_parser("bench", help="run a benchmark").add_subparsers(dest="bench", required=True)
    c = b.add_parser("convergence", help="RMSE against spp and time vs a cached reference")
    c.add_argument("--scenes", default="cornell-box,occluded")
    c.add_argument("--size", type=int, default=64, help="image width and height")
    c.add_argument("--spp", default="1,4,16,64,256")
    c.add_argument("--reference-spp", type=int, default=4096)
    c.add_argument("--out", default="benchmarks")
    c.add_argument("--no-progress", action="store_true")
    g = b.add_parser("guiding", help="Q-guided vs BSDF+NEE (MIS): equal-spp and equal-time RMSE")
    g.add_argument("--scenes", default="occluded,cornell-box")
    g.add_argument("--size", type=int, default=64, help="image width and height")
    g.add_argument("--spp", default="16,32,64,128,256,512,1024")
    g.add_argument("--reference-spp", type=int, default=16384)
    g.add_argument("--out", default="benchmarks")
    g.add_argument("--no-progress", action="store_true")
    _guide_arguments(g)
    n = b.add_parser("denoise", help="denoisers on held-out views: PSNR/SSIM/relMSE and time")
    _data_arguments(n)
    n.add_argument("--heldout-views", type=int, default=8)
    n.add_argument("--heldout-clean-spp", type=int, default=4096)
    n.add_argument("--steps", type=int, default=6000)
    n.add_argument("--out", default="benchmarks")
    n.add_argument("--runs", default="runs/denoise", help="where the benchmark's models are written")
    n.add_argument("--no-progress", action="store_true")
    return parser


def _data_arguments(p) -> None:
    p.add_argument("--views", type=int, default=64, help="training views (rendered once, cached)")
    p.add_argument("--size", type=int, default=64, help="view width and height")
    p.add_argument("--input-spp", default="4,16,64", help="spp of the noisy renders")
    p.add_argument("--clean-spp", type=int, default=512, help="spp of the clean targets")
    p.add_argument("--seed", type=int, default=0)


def _data_spec(args, name="train", views=None, clean_spp=None):
    from .denoise.data import DataSpec

    spps = tuple(int(s) for s in args.input_spp.split(",") if s)
    if not spps or min(spps) < 1:
        raise ValueError(f"--input-spp {args.input_spp}: expected positive integers like 4,16,64")
    return DataSpec(
        name=name,
        views=views or args.views,
        size=args.size,
        input_spp=spps,
        clean_spp=clean_spp or args.clean_spp,
        seed=args.seed,
    )


def _guide_arguments(p) -> None:
    p.add_argument(
        "--guide-cell-size",
        type=float,
        default=None,
        help="hash-grid cell size (default: the scene extent / 8)",
    )
    p.add_argument("--guide-beta", type=float, default=0.5, help="share of directions the guide draws")
    p.add_argument("--guide-rows", type=int, default=8, help="patch rows of each hemisphere")
    p.add_argument("--guide-cols", type=int, default=16, help="patch columns of each hemisphere")
    p.add_argument(
        "--guide-alpha",
        type=float,
        default=None,
        help="constant learning rate (default: 1 / (1 + visits), the running mean)",
    )


def _guide_options(args) -> dict:
    return {
        "cell_size": args.guide_cell_size,
        "beta": args.guide_beta,
        "rows": args.guide_rows,
        "cols": args.guide_cols,
        "constant_alpha": args.guide_alpha,
    }


def cmd_render(args) -> int:
    from .film import write_exr, write_png
    from .integrator import RenderSettings, render, train_guide

    settings = RenderSettings(
        width=args.width,
        height=args.height,
        spp=args.spp,
        max_depth=args.max_depth,
        rr_depth=args.rr_depth,
        strategy=args.strategy,
        sampler=args.sampler,
        seed=args.seed,
        wavefront=args.wavefront,
    )
    out = Path(args.out)
    if out.suffix.lower() != ".exr":
        raise ValueError(f"--out {out}: expected a .exr file name")
    scene = _scene(args.scene)
    guide, training = None, None
    if args.guide_training_spp < 0:
        raise ValueError(f"--guide-training-spp {args.guide_training_spp}: must be >= 0")
    if args.guiding == "q-learning":
        from .guiding import QGuide

        guide = QGuide.for_scene(scene, **_guide_options(args))
        if args.guide_training_spp:
            training = train_guide(scene, settings, guide, args.guide_training_spp, not args.no_progress)
    elif args.guide_training_spp:
        raise ValueError("--guide-training-spp needs --guiding q-learning")
    result = render(scene, settings, progress=not args.no_progress, guide=guide)
    if training is not None:
        result.stats["guiding"]["training"] = training
    write_exr(out, result.image)
    write_png(out.with_suffix(".png"), result.image)
    if args.aovs:
        write_exr(out.with_suffix(".albedo.exr"), result.albedo)
        write_exr(out.with_suffix(".normal.exr"), result.normal)
    stats = {**result.stats, "scene": args.scene}
    with atomic_open(out.with_suffix(".json"), "w") as f:
        json.dump(stats, f, indent=2, sort_keys=True)
    print(
        f"{args.scene}: {stats['samples_per_second'] / 1e6:.3f} M samples/s, "
        f"{stats['rays_per_second'] / 1e6:.3f} M rays/s, zero-contribution "
        f"{100 * stats['zero_contribution_fraction']:.1f} %, mean path length "
        f"{stats['mean_path_length']:.2f} -> {out}"
    )
    return 0


def cmd_bench_convergence(args) -> int:
    from .bench.convergence import convergence_benchmark

    result = convergence_benchmark(
        scenes=[s for s in args.scenes.split(",") if s],
        size=args.size,
        spps=[int(s) for s in args.spp.split(",") if s],
        reference_spp=args.reference_spp,
        out_dir=args.out,
        progress=not args.no_progress,
        command="mcnn-render " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/render_convergence.{{json,png}}")
    return 0


def cmd_bench_guiding(args) -> int:
    from .bench.guiding import guiding_benchmark

    options = {k: v for k, v in _guide_options(args).items() if v is not None}
    result = guiding_benchmark(
        scenes=[s for s in args.scenes.split(",") if s],
        size=args.size,
        spps=[int(s) for s in args.spp.split(",") if s],
        reference_spp=args.reference_spp,
        out_dir=args.out,
        progress=not args.no_progress,
        guide_options=options,
        command="mcnn-render " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/guiding.{{json,csv,png}} and {args.out}/guiding_images.png")
    return 0


def cmd_denoise(args) -> int:
    from .denoise.export import OnnxDenoiser
    from .film import read_exr, write_exr, write_png

    out = Path(args.out)
    if out.suffix.lower() != ".exr":
        raise ValueError(f"--out {out}: expected a .exr file name")
    denoiser = OnnxDenoiser(args.model, threads=args.threads)
    color, albedo, normal = (read_exr(p) for p in (args.input, args.albedo, args.normal))
    t0 = time.perf_counter()
    image = denoiser(color, albedo, normal)
    seconds = time.perf_counter() - t0
    write_exr(out, image)
    write_png(out.with_suffix(".png"), image)
    print(f"denoised {color.shape[1]}x{color.shape[0]} in {seconds:.3f} s -> {out} (+ .png)")
    return 0


def cmd_train_denoiser(args) -> int:

    from .denoise.data import generation_cost, load_views
    from .denoise.export import export_denoiser
    from .denoise.train import DenoiserConfig, train_denoiser

    spec = _data_spec(args)
    config = DenoiserConfig(
        target=args.target,
        steps=args.steps,
        batch=args.batch,
        crop=args.crop,
        lr=args.lr,
        density=args.density,
        seed=args.seed,
        kernel=args.kernel,
        widths=tuple(int(w) for w in args.widths.split(",") if w),
    )
    views = load_views(spec, progress=not args.no_progress)
    out = Path(args.out)
    model, history = train_denoiser(views, config, out, progress=not args.no_progress)
    export_denoiser(model, out / "model.onnx", {"target": args.target, "steps": args.steps})
    report = {
        "data": {**spec.__dict__, "folder": str(spec.folder())},
        "data_cost": generation_cost(views, spec),
        "train": config.__dict__,
        "seconds": history["seconds"],
        "final_loss": sum(history["losses"][-100:]) / len(history["losses"][-100:]),
        **model.stats(),
    }
    atomic_write_json(report, out / "train.json")
    print(
        f"trained in {history['seconds']:.0f} s, final loss {report['final_loss']:.4f} -> "
        f"{out}/checkpoint.pt, {out}/model.onnx"
    )
    return 0


def cmd_bench_denoise(args) -> int:
    from .denoise.bench import denoise_benchmark
    from .denoise.train import DenoiserConfig

    result = denoise_benchmark(
        _data_spec(args),
        _data_spec(args, "heldout", args.heldout_views, args.heldout_clean_spp),
        DenoiserConfig(steps=args.steps, seed=args.seed),
        out_dir=args.out,
        runs_dir=args.runs,
        progress=not args.no_progress,
        command="mcnn-render " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/denoise.{{json,csv,png}}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "bench":
        handler = {
            "convergence": cmd_bench_convergence,
            "guiding": cmd_bench_guiding,
            "denoise": cmd_bench_denoise,
        }[args.bench]
    else:
        handler = {"render": cmd_render, "denoise": cmd_denoise, "train-denoiser": cmd_train_denoiser}[
            args.command
        ]
    try:
        return handler(args)
    except (ValueError, FileNotFoundError, RuntimeError) as err:
        print(f"mcnn-render {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
