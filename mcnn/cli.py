"""The ``mcnn`` console script; argv is parsed here and nowhere else."""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

from . import __version__
from .cli_args import (
    add_default_argument,
    add_distributed_arguments,
    add_results_out,
    int_tuple,
    nonnegative_int,
    positive_int,
    run_main,
    seed_arg,
)
from .files import check_output_dir, locked_output_dir

DEFAULT_SIZES = "784,300,300,10"


def _int_list(text: str) -> list[int]:
    """Comma-separated integers as a list (checkpoint configs hold lists)."""
    return list(int_tuple(text))


def _float_list(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected comma-separated numbers, e.g. 10,20,50"
        ) from None
    return [int(v) if v.is_integer() else v for v in values]


def _str_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _add_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default="fashion-mnist", help="fashion-mnist, mnist or digits")
    p.add_argument("--data-dir", default=None, help="directory searched first for the dataset files")
    p.add_argument("--no-download", action="store_true", help="fail instead of downloading missing files")


def _add_train_args(p: argparse.ArgumentParser) -> None:
    from .train import TrainConfig

    add_default_argument(p, "--epochs", TrainConfig, help="passes over the training set")
    add_default_argument(p, "--batch-size", TrainConfig, help="examples per optimizer step")
    add_default_argument(p, "--lr", TrainConfig, help="peak learning rate")
    add_default_argument(p, "--optimizer", TrainConfig, choices=("adam", "sgd"))
    add_default_argument(
        p,
        "--schedule",
        TrainConfig,
        choices=("cosine", "constant"),
        help="learning-rate schedule over all steps (cosine: decay to 0)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the tqdm progress bars")


def build_parser() -> argparse.ArgumentParser:
    from .export import FORMATS
    from .layers import INITS, KERNELS
    from .mlp import PathMLP
    from .paths import WALKS
    from .train import TrainConfig

    parser = argparse.ArgumentParser(prog="mcnn", description="Sparse Monte Carlo neural networks")
    parser.add_argument("--version", action="version", version=f"mcnn {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a path network (or the dense baseline)")
    t.set_defaults(func=cmd_train)
    _add_data_args(t)
    _add_train_args(t)
    t.add_argument(
        "--sizes",
        type=_int_list,
        default=_int_list(DEFAULT_SIZES),
        help=f"layer widths, default {DEFAULT_SIZES}",
    )
    add_default_argument(t, "--walk", PathMLP, choices=(*WALKS, "dense"))
    t.add_argument(
        "--paths-per-input",
        type=float,
        default=None,
        help="paths per input neuron k (P = k * sizes[0]); default 20",
    )
    t.add_argument("--num-paths", type=int, default=None, help="total paths P instead of --paths-per-input")
    t.add_argument(
        "--block",
        type=int,
        default=None,
        help="walk over blocks of B neurons, each path edge a dense B x B block; --num-paths then "
        "counts block paths, --paths-per-input k gives P = k * sizes[0] / B (default: neuron paths)",
    )
    add_default_argument(t, "--kernel", PathMLP, choices=KERNELS)
    add_default_argument(t, "--init", PathMLP, choices=INITS)
    t.add_argument("--seed", type=seed_arg, default=0)
    t.add_argument("--out", required=True, help="directory for checkpoint.pt and metrics.json")
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    t.add_argument(
        "--overwrite", action="store_true", help="replace the run already in OUT (default: refuse)"
    )
    add_distributed_arguments(t)

    sp = sub.add_parser("sample", help="compress a trained model by weight-proportional path sampling")
    sp.set_defaults(func=cmd_sample)
    sp.add_argument("--checkpoint", required=True, help="checkpoint.pt of a trained model")
    sp.add_argument("--paths", type=int, default=None, help="number of backward paths P")
    sp.add_argument(
        "--fraction",
        type=float,
        default=None,
        help="instead of --paths: the share of FC weights to keep (0, 1]",
    )
    sp.add_argument("--sampler", default="stratified", choices=("sobol", "stratified", "uniform"))
    sp.add_argument(
        "--method",
        default="walk",
        choices=("walk", "per-neuron"),
        help="backward walks from the outputs, or N samples at every neuron",
    )
    sp.add_argument("--seed", type=seed_arg, default=0)
    sp.add_argument(
        "--calibrate",
        type=int,
        default=1000,
        metavar="N",
        help="importance |w| x RMS of each input over N training images, the best variant measured "
        "(benchmarks/sampling.json; 0: plain |w|) (default 1000)",
    )
    sp.add_argument(
        "--finetune-epochs",
        type=nonnegative_int,
        default=0,
        help="scale-only fine-tune epochs after sampling (default 0: none)",
    )
    add_default_argument(sp, "--finetune-lr", TrainConfig, "lr", help="scale-only fine-tune learning rate")
    sp.add_argument("--data-dir", default=None)
    sp.add_argument("--no-download", action="store_true")
    sp.add_argument("--no-progress", action="store_true")
    sp.add_argument("--out", required=True, help="directory for checkpoint.pt and metrics.json")
    sp.add_argument(
        "--overwrite", action="store_true", help="replace the model already in OUT (default: refuse)"
    )

    ex = sub.add_parser("export", help="export a checkpoint to ONNX")
    ex.set_defaults(func=cmd_export)
    ex.add_argument("--checkpoint", required=True)
    ex.add_argument("--format", default="fp32", choices=FORMATS, help="ONNX form (default fp32)")
    ex.add_argument(
        "--sparse-compute",
        default="densify",
        choices=("densify", "gather"),
        help="how ORT computes the sparse format (default densify)",
    )
    ex.add_argument("--out", required=True, help="the .onnx file to write")
    ex.add_argument(
        "--calibration-images",
        type=nonnegative_int,
        default=1000,
        metavar="N",
        help="int8: fix each hidden layer's activation range on the first N training images of the "
        "checkpoint's dataset (batch-independent, ORT's fused kernels; 0: per-sample scales) "
        "(default 1000)",
    )
    ex.add_argument(
        "--int8-weight-bits",
        default="auto",
        choices=("auto", "7", "8"),
        help="int8: weight levels of 8 bits, or 7 for x86 CPUs without VNNI, whose ONNX Runtime "
        "kernels saturate 8-bit weights (auto: 7 exactly when this CPU is one; 8 for block-int8) "
        "(default auto)",
    )
    ex.add_argument(
        "--expected-batch",
        type=positive_int,
        default=1,
        metavar="N",
        help="auto: the batch size the model will mostly run at; block nets take block-int8 from "
        "batch 32 on, block below (default 1)",
    )
    ex.add_argument(
        "--int8-block-activations",
        default="auto",
        choices=("auto", "s8", "u8"),
        help="block-int8: s8 activations (ORT's VNNI kernel) or u8 (no kernel saturates on CPUs "
        "without VNNI) (auto: s8 exactly when this CPU has VNNI) (default auto)",
    )
    ex.add_argument("--data-dir", default=None, help="directory searched first for the dataset files")
    ex.add_argument("--no-download", action="store_true", help="fail instead of downloading missing files")

    bench = sub.add_parser("bench", help="run a benchmark").add_subparsers(dest="bench", required=True)
    b = bench.add_parser("paths", help="accuracy against paths per input")
    b.set_defaults(func=cmd_bench_paths)
    _add_data_args(b)
    _add_train_args(b)
    b.add_argument("--sizes", type=_int_list, default=_int_list(DEFAULT_SIZES))
    b.add_argument("--paths-per-input", type=_float_list, default=[10, 20, 50, 100, 200, 300])
    b.add_argument("--walk", type=_str_list, default=["sobol", "uniform", "dense"])
    b.add_argument("--seeds", type=int, default=3)
    b.add_argument(
        "--block",
        type=_int_list,
        default=[],
        help="block sizes B (comma-separated) whose Sobol' block walks get rows at the nnz of each "
        "--paths-per-input (P = k * sizes[0] / B^2 block paths); default none",
    )
    b.add_argument(
        "--peers",
        type=_str_list,
        default=[],
        help="sparse-training libraries (comma-separated: sparselab, rigl) whose rows are trained beside "
        "each Sobol' row at its per-layer nnz (pip install -e '.[peers]'; a missing one is skipped); "
        "default none",
    )
    add_results_out(b, "accuracy_vs_paths.json", "bench-paths")
    b.add_argument(
        "--resume",
        action="store_true",
        help="skip the configurations an earlier run of the same settings wrote into --out "
        "(results are written after every configuration)",
    )

    s = bench.add_parser("sampling", help="sampled networks vs pruning and TWN at equal nnz")
    s.set_defaults(func=cmd_bench_sampling)
    _add_data_args(s)
    s.add_argument("--fractions", type=_float_list, default=[0.05, 0.1, 0.2, 0.3, 0.5])
    s.add_argument("--samplers", type=_str_list, default=["sobol", "stratified", "uniform"])
    s.add_argument(
        "--architectures", type=_str_list, default=["mlp-784-300-300-10", "lenet-300-100", "lenet5"]
    )
    s.add_argument(
        "--calibrated-samplers",
        type=_str_list,
        default=["stratified", "sobol"],
        help="samplers also run with calibration (|w| x input RMS importance); '' for none",
    )
    s.add_argument(
        "--seeds",
        type=_int_list,
        default=[0, 1, 2],
        help="sampling seeds of the stochastic methods (default 0,1,2)",
    )
    s.add_argument("--method", default="walk", choices=("walk", "per-neuron"))
    s.add_argument("--epochs", type=int, default=10, help="dense training epochs per architecture")
    s.add_argument("--finetune-epochs", type=int, default=1)
    s.add_argument("--seed", type=seed_arg, default=0)
    add_results_out(s, "sampling.json", "bench-sampling")
    s.add_argument("--no-progress", action="store_true")

    i = bench.add_parser("inference", help="torch vs ONNX Runtime latency and accuracy")
    i.set_defaults(func=cmd_bench_inference)
    _add_data_args(i)
    i.add_argument("--epochs", type=int, default=10)
    i.add_argument(
        "--wide-epochs",
        type=nonnegative_int,
        default=1,
        help="training epochs of the dense 784-4096-4096-10 also timed against ORT's quantizers "
        "(0: leave it out) (default 1)",
    )
    i.add_argument("--batches", type=_int_list, default=[1, 64, 256])
    i.add_argument("--seed", type=seed_arg, default=0)
    add_results_out(i, "inference.json", "bench-inference")
    i.add_argument("--no-progress", action="store_true")

    pr = bench.add_parser("processes", help="training throughput against process count")
    pr.set_defaults(func=cmd_bench_processes)
    pr.add_argument("--nproc", type=int, default=2, help="processes of the multi-process runs (default 2)")
    pr.add_argument("--repeats", type=int, default=2, help="runs of every configuration; the fastest is kept")
    pr.add_argument(
        "--train-args", default=None, help="arguments of mcnn train (default: Fashion-MNIST, 2 epochs)"
    )
    add_results_out(pr, "processes.json", "bench-processes")

    sc = bench.add_parser("scaling", help="dense vs path nets over hidden widths")
    sc.set_defaults(func=cmd_bench_scaling)
    _add_data_args(sc)
    sc.add_argument("--widths", type=_int_list, default=[256, 512, 1024, 2048, 4096, 8192])
    sc.add_argument("--paths-per-neuron", type=int, default=32)
    sc.add_argument(
        "--peers",
        type=_str_list,
        default=[],
        help="sparse-training libraries timed beside each width's path net at its per-layer nnz "
        "(sparselab; pip install -e '.[peers]'; a missing one is skipped); default none",
    )
    sc.add_argument("--block", type=int, default=16, help="block size B of the block path nets")
    sc.add_argument(
        "--block-paths-per-block", type=int, default=4, help="block paths per hidden block (P = c w / B)"
    )
    sc.add_argument(
        "--repeats", type=int, default=10, help="timed calls per measurement (the median is kept)"
    )
    sc.add_argument("--accuracy-epochs", type=int, default=1)
    sc.add_argument(
        "--accuracy-max-width",
        type=int,
        default=4096,
        help="train for accuracy only up to this width (0: skip accuracy)",
    )
    add_results_out(sc, "scaling.json", "bench-scaling")
    sc.add_argument("--no-progress", action="store_true")

    k = bench.add_parser("kernels", help="PathLinear CSR vs dense-masked kernel crossover")
    k.set_defaults(func=cmd_bench_kernels)
    k.add_argument("--densities", type=_float_list, default=[0.01, 0.03, 0.1, 0.2, 0.3, 0.5])
    k.add_argument("--batch", type=int, default=128)
    add_results_out(k, "kernels.json", "bench-kernels")
    k.add_argument("--no-progress", action="store_true")
    return parser


def _load(args):
    from .data import load_dataset

    return load_dataset(args.dataset, args.data_dir, download_missing=not args.no_download)


def _train_config(args, seed: int):
    from .train import TrainConfig

    return TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        optimizer=args.optimizer,
        schedule=args.schedule,
        seed=seed,
        progress=not args.no_progress,
    )


def cmd_train(args) -> int:
    from .distributed import process_group
    from .models import build_model
    from .train import train

    if args.walk == "dense":
        paths_per_input, num_paths = None, None
    elif args.num_paths is None and args.paths_per_input is None:
        paths_per_input, num_paths = 20, None
    else:
        paths_per_input, num_paths = args.paths_per_input, args.num_paths
    if isinstance(paths_per_input, float) and paths_per_input.is_integer():
        paths_per_input = int(paths_per_input)
    config = _train_config(args, args.seed)  # bad values end here, before anything is read or made
    check_output_dir(args.out, "checkpoint.pt", resume=args.resume, overwrite=args.overwrite)
    train_set, test_set = _load(args)
    if train_set.images.shape[1] != args.sizes[0]:
        raise ValueError(
            f"--sizes starts with {args.sizes[0]} inputs but {args.dataset} images "
            f"have {train_set.images.shape[1]} pixels; use --sizes "
            f"{train_set.images.shape[1]},...,{train_set.num_classes}"
        )
    if args.sizes[-1] < train_set.num_classes:
        raise ValueError(
            f"--sizes ends with {args.sizes[-1]} outputs but {args.dataset} has {train_set.num_classes} "
            f"classes; use --sizes ...,{train_set.num_classes}"
        )
    model_config = {
        "sizes": args.sizes,
        "walk": args.walk,
        "paths_per_input": paths_per_input,
        "num_paths": num_paths,
        "seed": args.seed,
        "kernel": args.kernel,
        "init": args.init,
        "input_mean": float(train_set.images.mean()),
        "input_std": float(train_set.images.std()),
    }
    if args.block is not None:
        model_config["block"] = args.block
    model = build_model(model_config)
    with process_group(args.timeout, args.threads) as world:
        metrics = train(
            model,
            train_set,
            test_set,
            config,
            out_dir=args.out,
            resume=args.resume,
            model_config=model_config,
            dataset=args.dataset,
            overwrite=args.overwrite,
            world=world,
        )
    if not world.is_main:
        return 0
    print(
        f"{args.walk} {args.sizes}: test accuracy {100 * metrics['test_accuracy']:.2f} %, "
        f"nnz {metrics['nnz']} ({100 * metrics['density']:.1f} % of dense), "
        f"{metrics['train_seconds']:.1f} s -> {args.out}/metrics.json"
    )
    return 0


def cmd_bench_paths(args) -> int:
    from .bench.paths import accuracy_vs_paths

    train_set, test_set = _load(args)
    result = accuracy_vs_paths(
        train_set,
        test_set,
        dataset=args.dataset,
        sizes=args.sizes,
        paths_per_input=args.paths_per_input,
        walks=args.walk,
        blocks=args.block,
        seeds=args.seeds,
        config=_train_config(args, 0),
        out_dir=args.out,
        progress=not args.no_progress,
        command=args.command_line,
        resume=args.resume,
        peers=args.peers,
    )
    for line in result["peers_skipped"]:
        print(line)
    for row in result["summary"]:
        k = row["paths_per_input"]
        print(
            f"{row['walk']:>16} k={'-' if k is None else k:>5}: "
            f"{100 * row['accuracy_mean']:.2f} +- {100 * row['accuracy_std']:.2f} %, "
            f"density {100 * row['density']:.1f} %, {row['seconds_per_epoch']:.2f} s/epoch"
        )
    print(f"wrote {args.out}/accuracy_vs_paths.{{json,csv,png}}")
    return 0


def cmd_sample(args) -> int:
    import time

    from .data import load_dataset
    from .quantize import (
        fc_density,
        freeze_all_but_scales,
        paths_for_fraction,
        quantization_stats,
        sample_model,
    )
    from .train import TrainConfig, evaluate, load_checkpoint, train

    if (args.paths is None) == (args.fraction is None):
        raise ValueError("give exactly one of --paths N and --fraction F")
    check_output_dir(args.out, "checkpoint.pt", overwrite=args.overwrite)
    model, source = load_checkpoint(args.checkpoint)
    from .quantize import MAX_PATHS_PER_WEIGHT

    if args.paths is not None and not 1 <= args.paths <= MAX_PATHS_PER_WEIGHT * model.dense_nnz:
        raise ValueError(
            f"--paths {args.paths}: expected 1 .. {MAX_PATHS_PER_WEIGHT * model.dense_nnz} "
            f"({MAX_PATHS_PER_WEIGHT} per dense weight; beyond that every weight's level only grows)"
        )
    dataset = source.get("dataset") or "fashion-mnist"
    train_set, test_set = load_dataset(dataset, args.data_dir, download_missing=not args.no_download)
    if args.calibrate < 0 or args.calibrate > len(train_set.images):
        raise ValueError(
            f"--calibrate {args.calibrate}: expected 0 (no calibration) to {len(train_set.images)} "
            f"training images of {dataset}"
        )
    t0 = time.perf_counter()
    if args.calibrate:  # importance |w_ji| (r_i + r_mean): the measured best (benchmarks/sampling.json)
        from .convert import compress
        from .quantize import fc_layers, with_fc_layers

        compressed, counts = compress(
            model,
            fraction=args.fraction,
            paths=args.paths,
            sampler=args.sampler,
            method=args.method,
            seed=args.seed,
            calibration=train_set.images[: args.calibrate],
            return_paths=True,
        )
        sampled, paths = with_fc_layers(model, fc_layers(compressed)), counts[0]
    else:
        paths = (
            args.paths
            if args.paths is not None
            else paths_for_fraction(model, args.fraction, args.method, args.sampler, args.seed)
        )
        sampled = sample_model(model, paths, args.method, args.sampler, args.seed)
    sample_seconds = time.perf_counter() - t0
    source_accuracy = evaluate(model, test_set)["accuracy"]
    accuracy = evaluate(sampled, test_set)["accuracy"]
    metrics = {
        "test_accuracy": accuracy,
        "test_accuracy_before_finetune": accuracy,
        "source_test_accuracy": source_accuracy,
        "source_checkpoint": str(args.checkpoint),
        "nnz": sampled.nnz,
        "dense_nnz": sampled.dense_nnz,
        "density": fc_density(sampled),
        "paths": paths,
        "sampler": args.sampler,
        "method": args.method,
        "seed": args.seed,
        "fraction": args.fraction,
        "calibration_images": args.calibrate,
        "sample_seconds": sample_seconds,
        "dataset": dataset,
        "finetune_epochs": args.finetune_epochs,
        **quantization_stats(sampled),
    }
    if args.finetune_epochs > 0:
        freeze_all_but_scales(sampled)
        tuned = train(
            sampled,
            train_set,
            test_set,
            TrainConfig(epochs=args.finetune_epochs, lr=args.finetune_lr, progress=not args.no_progress),
        )
        metrics.update(test_accuracy=tuned["test_accuracy"], finetune_seconds=tuned["train_seconds"])
        for p in sampled.parameters():
            p.requires_grad_(True)
    with locked_output_dir(args.out):
        ckpt = _write_sampled(args, sampled, source, dataset, metrics)
    print(
        f"{args.sampler} {args.method}, {paths} paths: test accuracy {100 * metrics['test_accuracy']:.2f} % "
        f"(dense {100 * source_accuracy:.2f} %), {100 * metrics['density']:.1f} % of weights, "
        f"ternary neurons {100 * metrics['ternary_fraction']:.0f} %, "
        f"{metrics['bits_per_weight']:.2f} bits/weight -> {ckpt.parent}/metrics.json"
    )
    return 0


def _write_sampled(args, sampled, source, dataset, metrics) -> Path:
    """OUT/checkpoint.pt and OUT/metrics.json of a sampled model (the checkpoint first)."""

    from .files import atomic_write_json
    from .quantize import model_config_of
    from .train import save_checkpoint

    ckpt = save_checkpoint(
        os.path.join(args.out, "checkpoint.pt"),
        sampled,
        model_config_of(sampled, source["model_config"]),
        dataset=dataset,
        sampling={k: metrics[k] for k in ("paths", "sampler", "method", "seed")},
    )
    metrics["size_bytes"] = os.path.getsize(ckpt)
    atomic_write_json(metrics, os.path.join(args.out, "metrics.json"))
    return Path(ckpt)


def cmd_bench_sampling(args) -> int:
    from .bench.sampling import sampling_benchmark

    train_set, test_set = _load(args)
    result = sampling_benchmark(
        train_set,
        test_set,
        dataset=args.dataset,
        architectures=args.architectures,
        fractions=args.fractions,
        samplers=args.samplers,
        calibrated_samplers=args.calibrated_samplers,
        method=args.method,
        epochs=args.epochs,
        finetune_epochs=args.finetune_epochs,
        seed=args.seed,
        seeds=args.seeds,
        out_dir=args.out,
        progress=not args.no_progress,
        command=args.command_line,
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/sampling.{{json,csv,png}}")
    return 0


def cmd_export(args) -> int:
    from .export import export_onnx, integer_kernels, resolve_format
    from .train import load_checkpoint

    model, checkpoint = load_checkpoint(args.checkpoint)
    config = checkpoint.get("model_config") or {}
    sampling = checkpoint.get("sampling") or {}
    metadata = {
        k: v
        for k, v in {
            "walk": config.get("walk"),
            "paths_per_input": config.get("paths_per_input"),
            "paths": sampling.get("paths"),
            "sampler": sampling.get("sampler"),
            "seed": config.get("seed", sampling.get("seed")),
            "dataset": checkpoint.get("dataset"),
            "checkpoint": str(args.checkpoint),
        }.items()
        if v is not None
    }
    calibration = None
    if args.calibration_images and resolve_format(model, args.format, args.expected_batch) in (
        "int8",
        "block-int8",
    ):
        from .data import load_dataset

        dataset = checkpoint.get("dataset") or "fashion-mnist"
        train_set, _ = load_dataset(dataset, args.data_dir, download_missing=not args.no_download)
        if args.calibration_images > len(train_set.images):
            raise ValueError(
                f"--calibration-images {args.calibration_images}: {dataset} has "
                f"{len(train_set.images)} training images; pass at most that (or 0 for per-sample scales)"
            )
        calibration = train_set.images[: args.calibration_images]
    path = export_onnx(
        model, args.out, args.format, args.sparse_compute, metadata, calibration=calibration,
        int8_weight_bits=args.int8_weight_bits, block_int8_activations=args.int8_block_activations,
        batch=args.expected_batch,
    )  # fmt: skip
    line = f"wrote {path} ({path.stat().st_size} bytes, format {args.format})"
    if args.format in ("int8", "block-int8"):
        line += f"; ORT integer kernels: {', '.join(integer_kernels(path))}"
    print(line)
    return 0


def cmd_bench_inference(args) -> int:
    from .bench.inference import inference_benchmark

    train_set, test_set = _load(args)
    result = inference_benchmark(
        train_set,
        test_set,
        dataset=args.dataset,
        epochs=args.epochs,
        wide_epochs=args.wide_epochs,
        batches=args.batches,
        seed=args.seed,
        out_dir=args.out,
        progress=not args.no_progress,
        command=args.command_line,
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/inference.{{json,png}}")
    return 0


def cmd_bench_processes(args) -> int:
    import shlex

    from .bench.processes import processes_benchmark

    result = processes_benchmark(
        nproc=args.nproc,
        train_args=shlex.split(args.train_args) if args.train_args else None,
        repeats=args.repeats,
        out_dir=args.out,
        command=args.command_line,
    )
    print(json.dumps(result["summary"], indent=1))
    print(f"wrote {args.out}/processes.{{json,csv,png}}")
    return 0


def cmd_bench_scaling(args) -> int:
    from .bench.scaling import scaling_benchmark

    train_set, test_set = _load(args) if args.accuracy_max_width > 0 else (None, None)
    result = scaling_benchmark(
        train_set,
        test_set,
        widths=args.widths,
        paths_per_neuron=args.paths_per_neuron,
        block=args.block,
        block_paths_per_block=args.block_paths_per_block,
        repeats=args.repeats,
        accuracy_epochs=args.accuracy_epochs,
        accuracy_max_width=args.accuracy_max_width,
        out_dir=args.out,
        progress=not args.no_progress,
        command=args.command_line,
        peers=args.peers,
    )
    for line in result["peers_skipped"]:
        print(line)
    keys = ("slopes_width_ge_1024", "dense_over_path", "train_step_crossover_width", "path_over_peer")
    print(json.dumps({k: result[k] for k in keys}, indent=1))
    print(f"wrote {args.out}/scaling.{{json,png}}")
    return 0


def cmd_bench_kernels(args) -> int:
    from .bench.kernels import kernel_crossover

    result = kernel_crossover(
        densities=args.densities,
        batch=args.batch,
        out_dir=args.out,
        progress=not args.no_progress,
        command=args.command_line,
    )
    print(json.dumps(result["crossover_density"]))
    print(f"wrote {args.out}/kernels.{{json,csv,png}}")
    return 0


def main(argv=None) -> int:
    warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")
    return run_main("mcnn", build_parser(), argv, main)


if __name__ == "__main__":
    sys.exit(main())
