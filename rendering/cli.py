"""The ``mcnn-render`` console script; argv is parsed here and nowhere else in rendering."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

from mcnn.cli_args import (
    INTERRUPTED,
    add_default_argument,
    add_distributed_arguments,
    add_results_out,
    float_tuple,
    int_tuple,
    run_main,
    seed_arg,
    stop_on_signals,
)
from mcnn.files import (
    atomic_open,
    atomic_write_json,
    check_output_dir,
    check_output_files,
    locked_output_dir,
    locked_output_file,
)

from .guiding import GUIDE_OPTIONS, GUIDES, make_guide


def _scene(name: str):
    from .scene.builtin import BUILTIN, builtin_scene
    from .scene.description import load_scene

    return builtin_scene(name) if name in BUILTIN or not name.endswith(".json") else load_scene(name)


def build_parser() -> argparse.ArgumentParser:
    from .denoise.train import DenoiserConfig
    from .driver import STRATEGIES, RenderSettings
    from .scene.builtin import BUILTIN
    from .tracer.sampler import SAMPLERS

    parser = argparse.ArgumentParser(prog="mcnn-render", description="quasi-Monte Carlo path tracer")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene to EXR + PNG + JSON")
    r.set_defaults(func=cmd_render)
    r.add_argument("--scene", default="cornell-box", help=f"{', '.join(BUILTIN)}, or a scene .json file")
    add_default_argument(r, "--spp", RenderSettings, help="samples per pixel")
    add_default_argument(r, "--width", RenderSettings)
    add_default_argument(r, "--height", RenderSettings)
    add_default_argument(r, "--sampler", RenderSettings, choices=tuple(SAMPLERS))
    add_default_argument(r, "--strategy", RenderSettings, choices=STRATEGIES)
    add_default_argument(
        r,
        "--max-depth",
        RenderSettings,
        help="bounces after the camera ray, pbrt's convention; Mitsuba 3's max_depth counts "
        "one more (its max_depth 8 is our --max-depth 7)",
    )
    add_default_argument(r, "--rr-depth", RenderSettings, help="bounces before Russian roulette")
    add_default_argument(r, "--seed", RenderSettings, type=seed_arg)
    add_default_argument(r, "--wavefront", RenderSettings, help="camera paths traced at once")
    add_default_argument(
        r,
        "--core",
        RenderSettings,
        choices=("auto", "numba", "torch"),
        help="tracer core: numba (compiled; unguided and both guides), torch (the reference; "
        "unguided and q-learning), auto (numba when installed)",
    )
    r.add_argument(
        "--aovs",
        action="store_true",
        help="also write OUT.albedo.exr, OUT.normal.exr, OUT.emission.exr (the emission seen "
        "directly), OUT.variance.exr (the variance of each pixel's estimate of its mean-of-RGB "
        "radiance, in R, G and B) and OUT.reflected-variance.exr (the same for the image less the "
        "emission seen directly), the inputs of mcnn-render denoise",
    )
    r.add_argument(
        "--guiding",
        default="none",
        choices=("none", *GUIDES),
        help="path guiding, trained in iterations of 1, 2, 4, ... passes, the last (at least half "
        "the passes or time) frozen: q-learning (Dahm & Keller, rendering/guiding/qlearning.py), "
        "sd-tree (Mueller et al.'s practical path guiding, rendering/guiding/sdtree.py; compiled core "
        "only) or neural (an mcnn path net over the Q-guide's cells, rendering/guiding/neural.py); "
        "each guide's options are the --guide-* flags that name it",
    )
    _guide_arguments(r)
    r.add_argument(
        "--guide-training-spp",
        type=int,
        default=0,
        help="passes traced first only to train the guide (their own seed, iterations of 1, 2, "
        "4, ... passes), then frozen for all the render's passes (default 0: the render's own "
        "iterations train it)",
    )
    r.add_argument("--no-progress", action="store_true")
    r.add_argument(
        "--time-budget",
        type=float,
        default=None,
        metavar="SECONDS",
        help="trace passes until this many seconds are spent (guide training included) instead of "
        "--spp; the JSON records passes, spp and seconds",
    )
    r.add_argument(
        "--no-guide-fallback",
        action="store_true",
        help="within --time-budget, keep sampling the guide even where it does not pay (by default the "
        "render starts with 2 unguided passes, and when training ends frozen guided and unguided passes "
        "alternate; where the guide is the less efficient, relative variance x seconds a pass, the rest is "
        "traced unguided; JSON guided_final)",
    )
    r.add_argument(
        "--guide-balance",
        action="store_true",
        help="within --time-budget, also stop training where it stops paying: after the first training "
        "iteration whose predicted final variance, relative variance x seconds a pass over the budget "
        "left at its start, exceeds the one before it (Mueller et al. 2017's balance of learning and "
        "rendering; by default training runs to half the budget)",
    )
    r.add_argument(
        "--out",
        default=None,
        help="the .exr file; the .png and .json (and with --aovs the albedo, normal, emission and "
        "variance) go "
        "beside it (default: out/SCENE.exr)",
    )
    r.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_distributed_arguments(r)
    d = sub.add_parser("denoise", help="denoise an EXR render with its albedo and normal AOVs (ONNX Runtime)")
    d.set_defaults(func=cmd_denoise)
    d.add_argument("--model", default=None, help="denoiser .onnx (default: the model shipped with mcnn)")
    d.add_argument("--in", dest="input", required=True, help="noisy radiance .exr")
    d.add_argument("--albedo", required=True, help="albedo AOV .exr (mcnn-render render --aovs)")
    d.add_argument("--normal", required=True, help="normal AOV .exr")
    d.add_argument(
        "--emission",
        default=None,
        help="emission AOV .exr (OUT.emission.exr of render --aovs): lights seen directly are kept out "
        "of the filter and added back, so they do not bloom into their neighbours; give it whenever the "
        "image shows a light",
    )
    d.add_argument(
        "--variance",
        default=None,
        help="variance AOV .exr of render --aovs: needed by a model trained with --variance, unused by "
        "one without; the variance of what the model filters: OUT.reflected-variance.exr with --emission "
        "for a model trained with --reflected-variance, else OUT.variance.exr",
    )
    d.add_argument("--out", required=True, help="denoised .exr; a .png preview goes beside it")
    d.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out (never one of the inputs: that is refused always)",
    )
    d.add_argument("--threads", type=int, default=None, help="ONNX Runtime intra-op threads")
    d.add_argument(
        "--tile",
        type=int,
        default=None,
        help="denoise in tiles of this many pixels a side (bounded memory: 2048x2048 peaks at 1.27 GB "
        "with 384); 0: the whole image at once (default: the denoiser's, 384)",
    )
    t = sub.add_parser("train-denoiser", help="render training pairs and train a denoiser")
    t.set_defaults(func=cmd_train_denoiser)
    t.add_argument(
        "--target",
        default="noisy",
        choices=("noisy", "clean"),
        help="noisy: Noise2Noise (independent noisy targets); clean: high-spp targets",
    )
    _data_arguments(t)
    add_default_argument(t, "--steps", DenoiserConfig, help="optimizer steps")
    add_default_argument(t, "--batch", DenoiserConfig, help="crops per step")
    add_default_argument(t, "--crop", DenoiserConfig, help="crop size (a multiple of the stride)")
    add_default_argument(t, "--lr", DenoiserConfig)
    add_default_argument(t, "--density", DenoiserConfig, help="Sobol' paths per dense 1x1 weight (1: dense)")
    add_default_argument(t, "--widths", DenoiserConfig, type=int_tuple, help="channels per U-Net level")
    add_default_argument(
        t, "--kernel", DenoiserConfig, help="predicted filter size (0: predict radiance directly)"
    )
    add_default_argument(t, "--scales", DenoiserConfig, help="U-Net levels that predict a kernel")
    t.add_argument(
        "--noisy-target",
        default="pooled",
        choices=("pooled", "pair"),
        help="Noise2Noise targets: the other half's renders pooled, or the same spp (default pooled)",
    )
    t.add_argument("--no-augment", action="store_true", help="no random flips or channel permutations")
    t.add_argument(
        "--variance",
        action="store_true",
        help="the model also reads the render's variance AOV (denoise it with --variance OUT.variance.exr)",
    )
    t.add_argument(
        "--noise-guide",
        action="store_true",
        help="with --variance: the kernels also stop at radiance steps larger than the pixels' noise "
        "(a noise-normalised cross-bilateral distance)",
    )
    _loss_arguments(t)
    t.add_argument("--out", required=True, help="folder for checkpoint.pt, model.onnx, train.json")
    t.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last checkpoint (the same options; Ctrl-C stops a run, "
        "its last checkpoint stays)",
    )
    t.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    t.add_argument("--no-progress", action="store_true")
    sc = sub.add_parser(
        "dump-scene",
        help="write a built-in scene as a JSON scene file (the format of docs/scene-format.md), to edit "
        "and render with --scene FILE",
    )
    sc.set_defaults(func=cmd_dump_scene)
    sc.add_argument("name", choices=tuple(BUILTIN), help="the built-in scene")
    sc.add_argument("--out", default=None, help="the .json file (default: standard output)")
    sc.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    b = sub.add_parser("bench", help="run a benchmark").add_subparsers(dest="bench", required=True)
    c = b.add_parser("convergence", help="RMSE against spp and time vs a cached reference")
    c.set_defaults(func=cmd_bench_convergence)
    c.add_argument("--scenes", default="cornell-box,occluded")
    c.add_argument("--size", type=int, default=64, help="image width and height")
    c.add_argument(
        "--spp", type=int_tuple, default=(1, 4, 16, 64, 256), help="spp of each row, comma-separated"
    )
    c.add_argument("--reference-spp", type=int, default=4096)
    c.add_argument(
        "--no-peer", action="store_true", help="skip Mitsuba, BVH, guiding-overhead and memory rows"
    )
    c.add_argument("--peer-size", type=int, default=256)
    c.add_argument("--peer-spp", type=int_tuple, default=(4, 16, 64), help="spp of the Mitsuba rows")
    c.add_argument("--peer-reference-spp", type=int, default=2048)
    c.add_argument("--memory-size", type=int, default=1024, help="image side of the memory check (0: skip)")
    c.add_argument("--memory-spp", type=int, default=256)
    c.add_argument(
        "--sampler-scenes",
        default="cornell-box,door,boxes",
        help="scenes of the every-sampler comparison with Mitsuba (empty: skip it)",
    )
    c.add_argument("--sampler-size", type=int, default=256)
    c.add_argument("--sampler-spp", type=int_tuple, default=(16, 64, 256, 1024))
    c.add_argument("--sampler-reference-spp", type=int, default=2048, help="spp of each reference half")
    c.add_argument(
        "--budgets", type=float_tuple, default=(1.0, 4.0, 16.0), help="equal-time budgets in seconds"
    )
    c.add_argument("--profile-scenes", default="cornell-box,boxes", help="scenes of the per-stage profile")
    add_results_out(c, "render_convergence.json", "bench-convergence")
    c.add_argument("--no-progress", action="store_true")
    g = b.add_parser("guiding", help="each guide vs unguided tracing: equal-time relMSE (or equal spp)")
    g.set_defaults(func=cmd_bench_guiding)
    g.add_argument(
        "--scenes",
        default=None,
        help="comma-separated (default: door-ajar,window,uplight,"
        "cornell-box,door,door-glossy; with --spp: cornell-box,uplight,door,occluded)",
    )
    g.add_argument("--methods", default=",".join(GUIDES), help="guides to compare with unguided tracing")
    g.add_argument(
        "--size", type=int, default=None, help="image width and height (default 128; with --spp 64)"
    )
    g.add_argument(
        "--budgets",
        type=float_tuple,
        default=(5.0, 15.0, 45.0),
        help="seconds of each equal-time row, training counted (default 5,15,45)",
    )
    g.add_argument("--bsdf-scenes", default="door-ajar", help="scenes also run BSDF-only (no NEE)")
    g.add_argument(
        "--seeds",
        type=int_tuple,
        default=(1,),
        help="equal time: render seeds, each (budget, seed)'s methods back to back; the summary's "
        "figures are medians over them (default 1)",
    )
    g.add_argument(
        "--no-guide-fallback",
        action="store_true",
        help="equal time: every guide samples to the end, even where it does not pay (render's "
        "--no-guide-fallback); by default a guide that does not pay hands the rest of the budget "
        "to unguided tracing",
    )
    g.add_argument(
        "--spp",
        type=int_tuple,
        default=None,
        help="the equal-spp regime instead: spp of each row (e.g. 16,64,256,1024,4096)",
    )
    g.add_argument(
        "--reference-spp",
        type=int,
        default=None,
        help="spp of each reference half (default 12288; with --spp: 65536, one image)",
    )
    add_results_out(g, "guiding.json", "bench-guiding")
    g.add_argument("--no-progress", action="store_true")
    _guide_arguments(g)
    o = b.add_parser(
        "guide-options", help="one guide's options against each other and unguided: equal time, seeds"
    )
    o.set_defaults(func=cmd_bench_guide_options)
    o.add_argument("--method", default="sd-tree", choices=GUIDES, help="the guide whose options are compared")
    o.add_argument(
        "--configs",
        default=None,
        help="JSON object: name -> that guide's option fields, e.g. "
        '\'{"box": {"directional_filter": "box"}}\' (default for sd-tree: its defaults, each of '
        "PPG 2019's filters and share losses alone, and all together); a configuration's "
        '"fallback": true lets render hand a guide that does not pay over to unguided tracing, '
        '"balance": true stops its training where it stops paying (render --guide-balance)',
    )
    o.add_argument("--scenes", default="door-ajar,window", help="comma-separated")
    o.add_argument("--size", type=int, default=128, help="image width and height")
    o.add_argument("--budget", type=float, default=15.0, help="seconds of every run, training counted")
    o.add_argument("--seeds", type=int_tuple, default=(1, 2, 3), help="render seeds; medians are over them")
    o.add_argument("--reference-spp", type=int, default=12288, help="spp of each reference half")
    add_results_out(o, "guide_options.json", "bench-guide-options")
    pr = b.add_parser("processes", help="rendering throughput against process count (1 and N ranks)")
    pr.set_defaults(func=cmd_bench_processes)
    pr.add_argument("--nproc", type=int, default=2, help="processes of the multi-process runs (default 2)")
    pr.add_argument("--repeats", type=int, default=2, help="runs of every configuration; the fastest is kept")
    pr.add_argument(
        "--render-args",
        default=None,
        help="arguments of mcnn-render render (default: Cornell box 128x128, 32 spp)",
    )
    add_results_out(pr, "render_processes.json", "bench-render-processes")
    ds = b.add_parser(
        "denoise-scenes",
        help="trained denoisers on the built-in scenes' own cameras (minutes; references cached)",
    )
    ds.set_defaults(func=cmd_bench_denoise_scenes)
    ds.add_argument(
        "--models",
        required=True,
        help="name=model.onnx pairs, comma-separated (e.g. shipped=rendering/models/denoiser.onnx,"
        "new=runs/n2n/model.onnx)",
    )
    ds.add_argument(
        "--scenes",
        default=None,
        help="built-in scenes, comma-separated (default: bench guiding's six, whose references it reuses)",
    )
    ds.add_argument("--size", type=int, default=256)
    ds.add_argument("--spp", type=int_tuple, default=(4, 16, 64, 256), help="input spp scored")
    ds.add_argument(
        "--reference-spp", type=int, default=4096, help="spp of each reference half (bench guiding's)"
    )
    ds.add_argument("--no-peers", action="store_true", help="models only: no OIDN, no NL-means")
    add_results_out(ds, "denoise_scenes.json", "bench-denoise-scenes")
    ds.add_argument("--no-progress", action="store_true")
    n = b.add_parser("denoise", help="denoisers on held-out views: PSNR/SSIM/relMSE and time")
    n.set_defaults(func=cmd_bench_denoise)
    _data_arguments(n)
    n.add_argument(
        "--heldout-views", type=int, default=12, help="held-out views, two per scene family in turn"
    )
    n.add_argument("--heldout-size", type=int, default=256, help="held-out view width and height")
    n.add_argument("--heldout-spp", type=int_tuple, default=(4, 16, 64, 256), help="input spp scored")
    n.add_argument(
        "--heldout-clean-spp",
        type=int,
        default=4096,
        help="spp of the held-out references (rendered as two halves, so their own noise is measured)",
    )
    n.add_argument(
        "--cornell-reference-spp",
        type=int,
        default=4096,
        help="reference spp of the Cornell-box check (16 spp at --size; 0: skip it)",
    )
    n.add_argument("--no-clean-target", action="store_true", help="skip the model trained on clean targets")
    n.add_argument("--variance", action="store_true", help="the Noise2Noise model reads the variance AOV")
    n.add_argument(
        "--noise-guide",
        action="store_true",
        help="with --variance: a noise-normalised radiance distance in the kernels (train-denoiser's)",
    )
    _loss_arguments(n)
    n.add_argument("--no-dense-twin", action="store_true", help="skip the dense (density 1) twin")
    n.add_argument("--tiled-size", type=int, default=2048, help="image side of the tiled memory check")
    n.add_argument(
        "--timing-sizes",
        type=int_tuple,
        default=(256, 512),
        help="image sides the models and OIDN are timed at",
    )
    add_default_argument(n, "--steps", DenoiserConfig, help="optimizer steps of each model")
    add_results_out(n, "denoise.json", "bench-denoise")
    n.add_argument("--runs", default="runs/denoise", help="where the benchmark's models are written")
    n.add_argument("--no-progress", action="store_true")
    return parser


def _loss_arguments(p) -> None:
    p.add_argument(
        "--spp-weighting",
        default="uniform",
        choices=("uniform", "sqrt"),
        help="each crop's loss weight by its input spp: uniform, or sqrt(spp) (more weight on the "
        "high-spp crops, which equal weights leave blurred; default uniform)",
    )
    p.add_argument(
        "--emission",
        action="store_true",
        help="train on color - emission (the emission AOV kept out, as `denoise --emission` does)",
    )
    p.add_argument(
        "--reflected-variance",
        action="store_true",
        help="with --variance and --emission: the variance AOV of the image less the emission seen "
        "directly (OUT.reflected-variance.exr, what the model filters), so a light's antialiased edge "
        "does not make its dark neighbours look noisy",
    )
    p.add_argument(
        "--pooled-inputs",
        type=float,
        default=0.0,
        help="share of crops whose input is one half's renders pooled (85 spp for 1,4,16,64; its target "
        "the other half pooled): higher-spp inputs at no rendering cost (default 0)",
    )
    p.add_argument(
        "--input-levels",
        type=int_tuple,
        default=(),
        help="spp of the single-render inputs drawn, a subset of --input-spp (default: all); pooled "
        "inputs and targets still pool every --input-spp level",
    )


def _data_arguments(p) -> None:
    from .denoise.data import DataSpec

    add_default_argument(p, "--views", DataSpec, help="training views (rendered once, cached)")
    add_default_argument(p, "--size", DataSpec, help="view width and height")
    add_default_argument(p, "--input-spp", DataSpec, type=int_tuple, help="spp of the noisy renders")
    add_default_argument(p, "--clean-spp", DataSpec, help="spp of the clean targets")
    add_default_argument(p, "--seed", DataSpec, type=seed_arg)


def _data_spec(args, name="train", views=None, clean_spp=None, input_spp=None):
    from .denoise.data import DataSpec

    spps = tuple(input_spp or args.input_spp)
    if min(spps) < 1:
        raise ValueError(f"--input-spp {','.join(map(str, spps))}: expected positive integers like 4,16,64")
    return DataSpec(
        name=name,
        views=views or args.views,
        size=args.size,
        input_spp=spps,
        clean_spp=clean_spp or args.clean_spp,
        seed=args.seed,
    )


def _guide_arguments(p) -> None:
    """One ``--guide-NAME`` flag per field of every guide's options dataclass
    (``rendering.guiding.GUIDE_OPTIONS``); a field several guides have is one flag whose
    help names each guide's own default (left out, each guide keeps its own)."""
    owners: dict = {}
    for method, cls in GUIDE_OPTIONS.items():
        for f in dataclasses.fields(cls):
            owners.setdefault(f.name, []).append((method, f))
    for name, fields in owners.items():
        texts = {f.metadata["help"] for _, f in fields}
        if len(texts) == 1:  # one meaning: "q-learning/sd-tree: ..."
            text = "/".join(m for m, _ in fields) + ": " + texts.pop()
        else:  # the guides mean different things by it: each says its own
            text = "; ".join(f"{m}: {f.metadata['help']}" for m, f in fields)
        defaults = ", ".join(f"{m} {f.default}" for m, f in fields)
        kind = type(next((f.default for _, f in fields if f.default is not None), 0.0))
        how = {"action": argparse.BooleanOptionalAction} if kind is bool else {"type": kind}
        p.add_argument(
            "--guide-" + name.replace("_", "-"), default=None, help=f"{text} (default: {defaults})", **how
        )


def _guide_options(args, method: str, strict: bool = True) -> dict:
    """The ``--guide-*`` values given for ``method`` (the rest keep the guide's defaults);
    ``strict``: a flag given that ``method`` has no option for is an error."""
    mine = {f.name for f in dataclasses.fields(GUIDE_OPTIONS[method])}
    given = {
        name: getattr(args, "guide_" + name)
        for cls in GUIDE_OPTIONS.values()
        for name in (f.name for f in dataclasses.fields(cls))
        if getattr(args, "guide_" + name, None) is not None
    }
    foreign = sorted(set(given) - mine)
    if strict and foreign:
        flags = ", ".join("--guide-" + n.replace("_", "-") for n in foreign)
        raise ValueError(
            f"{flags}: not an option of --guiding {method} (its options: "
            f"{', '.join('--guide-' + n.replace('_', '-') for n in sorted(mine))})"
        )
    return {k: v for k, v in given.items() if k in mine}


def _check_writable_parent(out: Path) -> None:
    """The folder of an output file exists (made if needed) and takes a file, before any work."""
    if out.is_dir():
        raise ValueError(f"--out {out}: is a directory; give a .exr file name")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", suffix=".probe"):
            pass  # a unique name: ranks of one run probe the same folder at once
    except OSError as err:
        raise ValueError(
            f"--out {out}: cannot write into {out.parent} ({err.strerror}); choose another"
        ) from None


AOV_SUFFIXES = (".albedo.exr", ".normal.exr", ".emission.exr", ".variance.exr", ".reflected-variance.exr")


def _render_outputs(out: Path, aovs: bool) -> list[Path]:
    """The files ``render --out OUT`` writes: OUT.exr, .png, .json and with --aovs each AOV."""
    suffixes = (".exr", ".png", ".json") + (AOV_SUFFIXES if aovs else ())
    return [out.with_suffix(suffix) for suffix in suffixes]


def cmd_render(args) -> int:
    from mcnn.distributed import process_group

    scene = _scene(args.scene)  # a bad scene is named before anything about --out
    if args.out is None:
        args.out = str(Path("out") / f"{Path(args.scene).stem}.exr")
    out = Path(args.out)
    if out.suffix.lower() != ".exr":
        raise ValueError(f"--out {out}: expected a .exr file name")
    _check_writable_parent(out)  # before the render, not after it
    # every file the render writes, checked before any work (every rank refuses alike)
    outputs = _render_outputs(out, args.aovs)
    check_output_files(outputs, overwrite=args.overwrite, inputs={"--scene": args.scene})
    with process_group(args.timeout, args.threads) as world:
        if not world.is_main:
            return _render(args, world, scene)
        with locked_output_file(out, overwrite=True):  # rank 0 writes: a second run on --out stops
            return _render(args, world, scene)


def _say_if_compiling(settings, world, guide=None) -> None:
    """One line on stderr before a first run compiles the tracer's path loop for this guide."""
    from .driver import resolve_core

    if world.is_main and resolve_core(settings, guide) == "numba":
        from .guiding.options import GUIDE_NONE
        from .tracer.pathtracer_numba import compile_notice

        what = "the tracer's path loop" + ("" if guide is None else f" for {guide.method}")
        notice = compile_notice(GUIDE_NONE if guide is None else guide.kind, what)
        if notice:
            print(f"mcnn-render: {notice}", file=sys.stderr, flush=True)


def _render(args, world, scene) -> int:
    from .driver import RenderSettings, render, train_guide
    from .image import write_exr, write_png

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
        core=args.core,
    )
    out = Path(args.out)  # checked and locked by cmd_render
    guide, training = None, None
    if args.guide_training_spp < 0:
        raise ValueError(f"--guide-training-spp {args.guide_training_spp}: must be >= 0")
    if args.guiding != "none":
        guide = make_guide(args.guiding, scene, _guide_options(args, args.guiding))
        _say_if_compiling(settings, world, guide)
        if args.guide_training_spp:
            training = train_guide(
                scene, settings, guide, args.guide_training_spp, not args.no_progress, world=world
            )
    elif args.guide_training_spp:
        raise ValueError("--guide-training-spp needs --guiding q-learning or sd-tree")
    else:
        _say_if_compiling(settings, world)
    budget = args.time_budget
    if budget is not None:
        if not (budget > 0 and budget < float("inf")):
            raise ValueError(f"--time-budget {budget}: expected a positive number of seconds")
        budget -= training["seconds"] if training else 0.0
        if budget <= 0:
            raise ValueError(
                f"--time-budget {args.time_budget}: the guide's training alone took "
                f"{training['seconds']:.2f} s; give a larger budget or fewer --guide-training-spp"
            )
    with stop_on_signals() as stop:  # Ctrl-C / SIGTERM: the passes done are written, marked partial
        result = render(
            scene,
            settings,
            progress=not args.no_progress,
            guide=guide,
            world=world,
            time_budget=budget,
            fallback=not args.no_guide_fallback,
            balance=args.guide_balance,
            stop=stop,
        )
    if not world.is_main:  # rank 0 writes the image
        return INTERRUPTED if result.stats["partial"] else 0
    result.stats["total_seconds"] = result.stats["seconds"] + (training["seconds"] if training else 0.0)
    if training is not None:
        result.stats["guiding"]["training"] = training
    write_exr(out, result.image)
    write_png(out.with_suffix(".png"), result.image)
    if args.aovs:
        aovs = (result.albedo, result.normal, result.emission, result.variance, result.reflected_variance)
        for suffix, image in zip(AOV_SUFFIXES, aovs):
            write_exr(out.with_suffix(suffix), image)
    stats = {**result.stats, "scene": args.scene}
    outputs = _render_outputs(out, args.aovs)
    with atomic_open(out.with_suffix(".json"), "w") as f:
        json.dump(stats, f, indent=2, sort_keys=True)
    if stats["partial"]:
        asked = f"--time-budget {args.time_budget} s" if stats["spp_asked"] is None else ""
        asked = asked or f"{stats['spp_asked']} spp asked"
        print(
            f"mcnn-render render: interrupted after {stats['spp']} spp ({asked}, {stats['seconds']:.1f} s); "
            f"kept: {', '.join(str(p) for p in outputs)} hold the {stats['spp']} finished passes, marked "
            '"partial": true in the JSON. A render does not resume: rerun with --overwrite for the rest.',
            file=sys.stderr,
        )
        return INTERRUPTED
    print(
        f"{args.scene}: {stats['samples_per_second'] / 1e6:.3f} M samples/s, "
        f"{stats['rays_per_second'] / 1e6:.3f} M rays/s, zero-contribution "
        f"{100 * stats['zero_contribution_fraction']:.1f} %, mean path length "
        f"{stats['mean_path_length']:.2f} -> {out}"
    )
    return 0


def cmd_dump_scene(args) -> int:
    from .scene.builtin import BUILTIN, builtin_scene

    builtin_scene(args.name)  # every built-in scene loads (validated) before it is written
    # indented, with each list of numbers (a colour, a matrix row) on one line
    text = re.sub(
        r"\[\s+([-+0-9.eE,\s]+?)\s+\]",
        lambda m: "[" + " ".join(m.group(1).split()) + "]",
        json.dumps(BUILTIN[args.name](), indent=2),
    )
    text += "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise ValueError(f"--out {out}: expected a .json file name")
    check_output_files([out], overwrite=args.overwrite)
    with atomic_open(out, "w") as f:
        f.write(text)
    print(f"wrote {args.name} -> {out} (render it with mcnn-render render --scene {out})")
    return 0


def cmd_bench_convergence(args) -> int:
    from .bench.convergence import convergence_benchmark

    result = convergence_benchmark(
        scenes=[s for s in args.scenes.split(",") if s],
        size=args.size,
        spps=list(args.spp),
        reference_spp=args.reference_spp,
        out_dir=args.out,
        progress=not args.no_progress,
        command=args.command_line,
        peer=not args.no_peer,
        peer_size=args.peer_size,
        peer_spps=list(args.peer_spp),
        peer_reference_spp=args.peer_reference_spp,
        memory_size=args.memory_size,
        memory_spp=args.memory_spp,
        sampler_scenes=[s for s in args.sampler_scenes.split(",") if s],
        sampler_size=args.sampler_size,
        sampler_spps=list(args.sampler_spp),
        sampler_reference_spp=args.sampler_reference_spp,
        budgets=list(args.budgets),
        profile_scenes=[s for s in args.profile_scenes.split(",") if s],
    )
    print(json.dumps({k: result.get(k) for k in ("summary", "bvh", "guiding_overhead", "memory")}, indent=1))
    if "peer" in result:
        print(json.dumps(result["peer"]["summary"], indent=1))
    if "samplers" in result:
        print(json.dumps(result["samplers"]["summary"], indent=1))
    print(f"wrote {args.out}/render_convergence.{{json,png}}")
    return 0


def cmd_bench_guiding(args) -> int:
    from .bench.guiding import guiding_benchmark

    methods = [m for m in args.methods.split(",") if m]
    for m in methods:
        if m not in GUIDES:
            raise ValueError(
                f"--methods {args.methods}: {m!r} is not a guide (expected some of {', '.join(GUIDES)})"
            )
    options = {m: _guide_options(args, m, strict=False) for m in methods}
    if args.spp is None:
        from .bench.guiding_time import SCENES, guiding_time_benchmark

        result = guiding_time_benchmark(
            scenes=[s for s in args.scenes.split(",") if s] if args.scenes else SCENES,
            size=args.size or 128,
            budgets=list(args.budgets),
            reference_spp=args.reference_spp or 12288,
            methods=methods,
            bsdf_scenes=[s for s in args.bsdf_scenes.split(",") if s],
            out_dir=args.out,
            progress=not args.no_progress,
            command=args.command_line,
            guide_options=options,
            fallback=not args.no_guide_fallback,
            seeds=args.seeds,
        )
        print(json.dumps(result["summary"], indent=1))
        print(f"wrote {args.out}/guiding.{{json,csv,png}} and {args.out}/guiding_images.png")
        return 0
    result = guiding_benchmark(
        scenes=[s for s in (args.scenes or "cornell-box,uplight,door,occluded").split(",") if s],
        size=args.size or 64,
        spps=list(args.spp),
        reference_spp=args.reference_spp or 65536,
        out_dir=args.out,
        progress=not args.no_progress,
        guide_options=options,
        command=args.command_line,
        methods=methods,
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/guiding.{{json,csv,png}} and {args.out}/guiding_images.png")
    return 0


def cmd_bench_guide_options(args) -> int:
    from .bench.guide_options import guide_options_benchmark

    configs = None
    if args.configs is not None:
        try:
            configs = json.loads(args.configs)
        except json.JSONDecodeError as err:
            raise ValueError(
                f"--configs {args.configs!r}: not JSON ({err.msg}); give an object of objects"
            ) from None
        if not (isinstance(configs, dict) and configs and all(isinstance(v, dict) for v in configs.values())):
            raise ValueError(
                f"--configs {args.configs!r}: expected a non-empty JSON object of name -> option fields"
            )
    result = guide_options_benchmark(
        method=args.method,
        configs=configs,
        scenes=[s for s in args.scenes.split(",") if s],
        size=args.size,
        budget=args.budget,
        seeds=list(args.seeds),
        reference_spp=args.reference_spp,
        out_dir=args.out,
        command=args.command_line,
    )
    for scene, entries in result["summary"].items():
        for config, e in entries.items():
            seeds = ", ".join("n/a" if x is None else f"{x:.2f}" for x in e["seed_ratios"])
            ratio = "n/a (unguided's error is below the reference's noise)"
            ratio = ratio if e["rel_mse_ratio"] is None else f"{e['rel_mse_ratio']:.3f}"
            print(f"{scene:12s} {config:28s} relMSE ratio {ratio} ({seeds})  spp {e['spp']:.0f}")
    print(f"wrote {args.out}/guide_options.{{json,csv,png}}")
    return 0


def cmd_bench_processes(args) -> int:
    import shlex

    from .bench.processes import render_processes_benchmark

    result = render_processes_benchmark(
        nproc=args.nproc,
        render_args=shlex.split(args.render_args) if args.render_args else None,
        repeats=args.repeats,
        out_dir=args.out,
        command=args.command_line,
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/render_processes.{{json,csv,png}}")
    return 0


def cmd_denoise(args) -> int:
    from .denoise.export import DEFAULT_TILE, OnnxDenoiser
    from .image import read_exr, write_exr, write_png

    out = Path(args.out)
    if out.suffix.lower() != ".exr":
        raise ValueError(f"--out {out}: expected a .exr file name")
    _check_writable_parent(out)
    inputs = {"--in": args.input, "--albedo": args.albedo, "--normal": args.normal, "--model": args.model}
    inputs.update({"--emission": args.emission, "--variance": args.variance})
    check_output_files([out, out.with_suffix(".png")], overwrite=args.overwrite, inputs=inputs)
    denoiser = OnnxDenoiser(args.model, threads=args.threads)
    # RGBA keeps its alpha through; NaN/Inf pixels are the denoiser's to repair
    color, alpha = read_exr(args.input, with_alpha=True, finite=False)
    albedo, normal = (read_exr(p, finite=False) for p in (args.albedo, args.normal))
    t0 = time.perf_counter()
    tile = DEFAULT_TILE if args.tile is None else args.tile
    if tile < 0:
        raise ValueError(f"--tile {tile}: expected a tile side in pixels, or 0 for the whole image")
    emission = None if args.emission is None else read_exr(args.emission, finite=False)
    variance = None if args.variance is None else read_exr(args.variance, finite=False)
    wanted = (
        "reflected-variance" if denoiser.variance_aov == "reflected" and emission is not None else "variance"
    )
    reflected = denoiser.variance_aov == "reflected"  # trained with the emission kept out (--emission)
    if variance is None and "variance" in denoiser.inputs:
        given = "" if emission is not None or not reflected else "--emission OUT.emission.exr "
        raise ValueError(
            f"--model {denoiser.path}: reads the render's variance AOV (trained with --variance"
            f"{' --emission --reflected-variance' if reflected else ''}); give {given}--variance "
            f"OUT.{'reflected-variance' if reflected else 'variance'}.exr (render --aovs writes them)"
        )
    if reflected and emission is None:
        warnings.warn(
            f"--model {denoiser.path}: trained with the emission seen directly kept out of the filter; give "
            "--emission OUT.emission.exr and --variance OUT.reflected-variance.exr, or the lights bloom",
            stacklevel=1,
        )
    if (
        variance is not None
        and wanted == "reflected-variance"
        and not args.variance.endswith(".reflected-variance.exr")
    ):
        warnings.warn(
            f"--variance {args.variance}: the model was trained on the reflected variance with the emission "
            "kept out; with --emission give it OUT.reflected-variance.exr (the variance of the image less "
            "the emission seen directly), or a light's edge blurs",
            stacklevel=1,
        )
    image = denoiser(color, albedo, normal, tile=tile or None, emission=emission, variance=variance)
    seconds = time.perf_counter() - t0
    write_exr(out, image, alpha)
    write_png(out.with_suffix(".png"), image)
    print(
        f"denoised {color.shape[1]}x{color.shape[0]} in {seconds:.3f} s (the model reads "
        f"{', '.join(denoiser.inputs)}) -> {out} (+ .png)"
    )
    return 0


def cmd_train_denoiser(args) -> int:

    from .denoise.data import generation_cost, load_views
    from .denoise.export import export_denoiser
    from .denoise.train import DenoiserConfig, check_input_levels, train_denoiser

    spec = _data_spec(args)
    if args.crop > spec.size:
        raise ValueError(
            f"--crop {args.crop}: larger than the training views (--size {spec.size}); give a crop of at "
            "most the view size or render larger views"
        )
    config = DenoiserConfig(
        target=args.target,
        steps=args.steps,
        batch=args.batch,
        crop=args.crop,
        lr=args.lr,
        density=args.density,
        seed=args.seed,
        kernel=args.kernel,
        widths=tuple(args.widths),
        scales=args.scales,
        noisy_target=args.noisy_target,
        augment=not args.no_augment,
        variance=args.variance,
        noise_guide=args.noise_guide,
        spp_weighting=args.spp_weighting,
        emission=args.emission,
        pooled_inputs=args.pooled_inputs,
        input_levels=tuple(args.input_levels),
        reflected_variance=args.reflected_variance,
    )
    check_input_levels(config, spec.input_spp)
    out = check_output_dir(args.out, "checkpoint.pt", resume=args.resume, overwrite=args.overwrite)
    with locked_output_dir(out):  # a second run on the same --out stops at once, before any work
        views = load_views(spec, progress=not args.no_progress)
        model, history = train_denoiser(views, config, out, progress=not args.no_progress, resume=args.resume)
        aov = "reflected" if config.reflected_variance else "image"
        export_denoiser(
            model, out / "model.onnx", {"target": args.target, "steps": args.steps, "variance_aov": aov}
        )
        report = {
            "data": {**spec.__dict__, "folder": str(spec.folder())},
            "data_cost": generation_cost(views, spec),
            "train": config.__dict__,
            "seconds": history["seconds"],
            "final_loss": sum(history["losses"][-100:]) / len(history["losses"][-100:]),
            "inputs": list(model.inputs),
            **model.stats(),
        }
        atomic_write_json(report, out / "train.json")
    print(
        f"trained in {history['seconds']:.0f} s, final loss {report['final_loss']:.4f} -> "
        f"{out}/checkpoint.pt, {out}/model.onnx"
    )
    return 0


def cmd_bench_denoise_scenes(args) -> int:
    from .bench.denoise_scenes import SCENES, denoise_scenes_benchmark

    models = {}
    for pair in (p for p in args.models.split(",") if p):
        name, sep, path = pair.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--models {args.models!r}: {pair!r} is not name=model.onnx")
        if not Path(path).is_file():
            raise FileNotFoundError(f"--models: {path} (model {name!r}) does not exist")
        models[name] = path
    result = denoise_scenes_benchmark(
        models,
        scenes=[s for s in args.scenes.split(",") if s] if args.scenes else SCENES,
        size=args.size,
        spps=tuple(args.spp),
        reference_spp=args.reference_spp,
        peers=not args.no_peers,
        out_dir=args.out,
        progress=not args.no_progress,
        command=args.command_line,
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/denoise_scenes.{{json,csv,png}}")
    return 0


def cmd_bench_denoise(args) -> int:
    from .bench.denoise import HELDOUT, denoise_benchmark
    from .denoise.train import DenoiserConfig, check_input_levels

    if min(args.heldout_spp) < 1 or args.heldout_views < 1 or args.heldout_clean_spp < 2:
        raise ValueError(
            f"--heldout-spp {args.heldout_spp}, --heldout-views {args.heldout_views}, --heldout-clean-spp "
            f"{args.heldout_clean_spp}: expected positive spp, >= 1 view and >= 2 reference spp (two halves)"
        )
    heldout = dataclasses.replace(
        HELDOUT,
        views=args.heldout_views,
        size=args.heldout_size,
        input_spp=tuple(args.heldout_spp),
        clean_spp=args.heldout_clean_spp,
        seed=args.seed,
    )
    spec = _data_spec(args)
    config = DenoiserConfig(
        steps=args.steps,
        seed=args.seed,
        variance=args.variance,
        noise_guide=args.noise_guide,
        spp_weighting=args.spp_weighting,
        emission=args.emission,
        pooled_inputs=args.pooled_inputs,
        input_levels=tuple(args.input_levels),
        reflected_variance=args.reflected_variance,
    )
    check_input_levels(config, spec.input_spp)
    result = denoise_benchmark(
        spec,
        heldout,
        config,
        out_dir=args.out,
        runs_dir=args.runs,
        progress=not args.no_progress,
        command=args.command_line,
        dense_twin=not args.no_dense_twin,
        cornell_reference_spp=args.cornell_reference_spp,
        tiled_size=args.tiled_size,
        timing_sizes=args.timing_sizes,
        clean_target=not args.no_clean_target,
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/denoise.{{json,csv,png}}")
    return 0


def main(argv=None) -> int:
    return run_main("mcnn-render", build_parser(), argv, main)


if __name__ == "__main__":
    sys.exit(main())
