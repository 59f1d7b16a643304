"""Accuracy of compressed networks against the share of FC weights kept and against bytes.

The seed paper's figure (Keller, SIGGRAPH 2018): trained dense networks compressed
by backward walks that pick weights in proportion to |w| (``mcnn.compress``), for each
point set, with and without calibration (importance |w_ji| (r_i + r_mean), r the RMS of
the layer's inputs over 1000 training images), against what users would pick today:
magnitude pruning (fp32 values, and followed by int8 with per-neuron scales),
activation-aware pruning (|W| x ||x||, Wanda), and TWN, at equal nnz per layer, each
without and with a scale-only fine-tune of at most one epoch; and pruning + int8 at
equal model bytes (``mcnn.baselines.packed_bytes``: CSR pattern, value bits, scales,
biases). Stochastic methods run for every seed in ``seeds``; rows record their seed.
Every row records the seconds its method took.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from tqdm.auto import tqdm

from ..baselines import activation_prune, magnitude_prune, packed_bytes, prune_int8, ternarize_twn
from ..convert import compress, input_rms
from ..files import atomic_save_figure, atomic_write_csv, atomic_write_json
from ..layers import layer_nnz
from ..mlp import PathMLP
from ..models import LeNet5
from ..quantize import fc_density, fc_layers, freeze_all_but_scales, quantization_stats
from ..sampling import SAMPLERS
from ..train import TrainConfig, evaluate, train
from .common import machine_info, pyplot

ARCHITECTURES = {
    "mlp-784-300-300-10": lambda mean, std: PathMLP(
        (784, 300, 300, 10), walk="dense", input_mean=mean, input_std=std
    ),
    "lenet-300-100": lambda mean, std: PathMLP(
        (784, 300, 100, 10), walk="dense", input_mean=mean, input_std=std
    ),
    "lenet5": lambda mean, std: LeNet5(
        PathMLP((400, 120, 84, 10), walk="dense"), input_mean=mean, input_std=std
    ),
}
CALIBRATION_IMAGES = 1000


def _finetune(model, train_set, test_set, epochs: float, lr: float) -> tuple[float, float]:
    """Scale-only fine-tune; returns (test accuracy, seconds)."""
    freeze_all_but_scales(model)
    t0 = time.perf_counter()
    metrics = train(model, train_set, test_set, TrainConfig(epochs=epochs, lr=lr))
    return metrics["test_accuracy"], time.perf_counter() - t0


def _row(arch, method, fraction, model, seconds, base_acc, test_set, finetuned=False, acc=None, seed=None):
    acc = evaluate(model, test_set)["accuracy"] if acc is None else acc
    stats = quantization_stats(model)
    return {
        "architecture": arch,
        "method": method,
        "finetuned": finetuned,
        "seed": seed,
        "target_fraction": fraction,
        "density": fc_density(model),
        "nnz": sum(
            layer.nnz if hasattr(layer, "nnz") else layer.weight.numel() for layer in fc_layers(model)
        ),
        "bytes": packed_bytes(model),
        "test_accuracy": acc,
        "relative_accuracy": acc / base_acc,
        "seconds": seconds,
        "ternary_fraction": stats["ternary_fraction"],
        "bits_per_weight": stats["bits_per_weight"],
    }


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _at_equal_bytes(model, layer_nnz: list[int], target: int):
    """Pruning + int8 scaled to the largest per-layer nnz (layer_nnz times one factor) whose
    packed bytes do not exceed ``target``."""
    lo, hi = 0.0, 1.0
    while packed_bytes(prune_int8(model, [max(1, int(hi * n)) for n in layer_nnz])) <= target and hi < 64:
        lo, hi = hi, hi * 2
    for _ in range(14):
        mid = (lo + hi) / 2
        fits = packed_bytes(prune_int8(model, [max(1, int(mid * n)) for n in layer_nnz])) <= target
        lo, hi = (mid, hi) if fits else (lo, mid)
    dense = [layer.in_features * layer.out_features for layer in fc_layers(model)]
    return prune_int8(model, [min(d, max(1, int(lo * n))) for d, n in zip(dense, layer_nnz)])


def sampling_benchmark(
    train_set,
    test_set,
    *,
    dataset: str,
    architectures=tuple(ARCHITECTURES),
    fractions=(0.05, 0.1, 0.2, 0.3, 0.5),
    samplers=("sobol", "stratified", "uniform"),
    calibrated_samplers=("stratified", "sobol"),
    method: str = "walk",
    epochs: int = 10,
    finetune_epochs: int = 1,
    finetune_lr: float = 3e-3,
    seed: int = 0,
    seeds=(0, 1, 2),
    out_dir="runs/bench-sampling",
    progress: bool = True,
    command: str = "",
) -> dict:
    """Train each architecture densely, compress it every way, write sampling.{json,csv,png}."""
    unknown = [a for a in architectures if a not in ARCHITECTURES]
    if unknown or not architectures:
        raise ValueError(f"architectures={list(architectures)}: expected some of {', '.join(ARCHITECTURES)}")
    if not fractions or any(not 0 < f <= 1 for f in fractions):
        raise ValueError(f"fractions={list(fractions)}: expected shares of the weights in (0, 1]")
    if not samplers or any(s not in SAMPLERS for s in (*samplers, *calibrated_samplers)):
        raise ValueError(f"samplers={list(samplers)}: expected some of {', '.join(SAMPLERS)}")
    if not seeds:
        raise ValueError("seeds: need at least one seed for the stochastic methods")
    if train_set.images.shape[1] != 784:
        raise ValueError(
            f"{dataset}: images have {train_set.images.shape[1]} pixels; these architectures need 784"
        )
    mean, std = float(train_set.images.mean()), float(train_set.images.std())
    calibration = train_set.images[:CALIBRATION_IMAGES]
    rows, dense = [], {}
    for arch in architectures:
        model = ARCHITECTURES[arch](mean, std)
        t0 = time.perf_counter()
        trained = train(model, train_set, test_set, TrainConfig(epochs=epochs, seed=seed, progress=progress))
        base = trained["test_accuracy"]
        dense[arch] = {
            "test_accuracy": base,
            "train_seconds": time.perf_counter() - t0,
            "fc_weights": sum(layer.weight.numel() for layer in fc_layers(model)),
            "bytes": packed_bytes(model),
        }
        rms = input_rms(model, fc_layers(model), calibration)
        variants = [(s, False) for s in samplers] + [(s, True) for s in calibrated_samplers]
        jobs = [(f, v, sd) for f in fractions for sd in seeds for v in variants]
        reference = {}  # fraction -> (per-layer nnz, bytes) of the first variant at the first seed
        for fraction, (sampler, calibrated), sd in tqdm(jobs, desc=f"compress {arch}", disable=not progress):
            name = f"sampling-{sampler}" + ("-calibrated" if calibrated else "")
            sampled, seconds = _timed(
                lambda: compress(  # noqa: B023
                    model, fraction=fraction, sampler=sampler, method=method, seed=sd,
                    calibration=calibration if calibrated else None,  # noqa: B023
                )
            )  # fmt: skip
            rows.append(_row(arch, name, fraction, sampled, seconds, base, test_set, seed=sd))
            reference.setdefault(
                fraction, ([layer_nnz(layer) for layer in fc_layers(sampled)], rows[-1]["bytes"])
            )
            if sd == seeds[0]:
                acc, ft = _finetune(sampled, train_set, test_set, finetune_epochs, finetune_lr)
                rows.append(_row(arch, name, fraction, sampled, seconds + ft, base, test_set, True, acc, sd))
        for fraction, (kept, target_bytes) in reference.items():
            baselines = {
                "magnitude-prune": lambda n=kept: magnitude_prune(model, n),
                "magnitude-prune-int8": lambda n=kept: prune_int8(model, n),
                "activation-prune": lambda n=kept: activation_prune(model, n, rms),
                "twn": lambda n=kept: ternarize_twn(model, n),
                "magnitude-prune-int8-equal-bytes": lambda n=kept, b=target_bytes: _at_equal_bytes(
                    model, n, b
                ),
            }
            for name, build in baselines.items():
                compressed, seconds = _timed(build)
                rows.append(_row(arch, name, fraction, compressed, seconds, base, test_set))
                if name in ("twn", "magnitude-prune-int8", "magnitude-prune-int8-equal-bytes"):
                    acc, ft = _finetune(compressed, train_set, test_set, finetune_epochs, finetune_lr)
                    rows.append(
                        _row(arch, name, fraction, compressed, seconds + ft, base, test_set, True, acc)
                    )
        twn, seconds = _timed(lambda: ternarize_twn(model))  # noqa: B023  the paper's delta = 0.7 mean |W|
        rows.append(_row(arch, "twn-delta-0.7", None, twn, seconds, base, test_set))
    result = {
        "benchmark": "sampling",
        "command": command,
        "dataset": dataset,
        "method": method,
        "epochs": epochs,
        "finetune_epochs": finetune_epochs,
        "finetune_lr": finetune_lr,
        "seed": seed,
        "seeds": list(seeds),
        "calibration_images": CALIBRATION_IMAGES,
        "machine": machine_info(),
        "dense": dense,
        "rows": rows,
        "summary": _summary(rows, dense),
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "sampling.json")
    atomic_write_csv(rows, out_dir / "sampling.csv")
    _plot(rows, dense, dataset, out_dir / "sampling.png")
    return result


def _mean_by(rows, key) -> dict:
    groups = {}
    for r in rows:
        groups.setdefault(key(r), []).append(r["test_accuracy"])
    return {k: (statistics.mean(v), (max(v) - min(v)) / 2) for k, v in groups.items()}


def _summary(rows, dense) -> dict:
    """Per architecture and fraction: the best sampling variant (mean over seeds, its
    half-range) against each baseline at equal nnz, and against pruning + int8 at equal bytes."""
    out = {}
    for arch in dense:
        mine = [r for r in rows if r["architecture"] == arch and r["target_fraction"] is not None]
        plain = [r for r in mine if not r["finetuned"]]
        sampling = _mean_by(
            [r for r in plain if r["method"].startswith("sampling-")],
            lambda r: (r["target_fraction"], r["method"]),
        )
        baseline = {
            (r["target_fraction"], r["method"]): r["test_accuracy"]
            for r in plain
            if not r["method"].startswith("sampling-")
        }
        tuned = {(r["target_fraction"], r["method"]): r["test_accuracy"] for r in mine if r["finetuned"]}
        per_fraction = {}
        for f in sorted({k[0] for k in sampling}):
            best_method, (best, spread) = max(
                ((m, v) for (ff, m), v in sampling.items() if ff == f), key=lambda t: t[1][0]
            )
            per_fraction[str(f)] = {
                "best_sampling": best_method,
                "best_sampling_accuracy": best,
                "best_sampling_half_range": spread,
                **{
                    f"{m}_accuracy": baseline.get((f, m))
                    for m in (
                        "magnitude-prune",
                        "magnitude-prune-int8",
                        "activation-prune",
                        "twn",
                        "magnitude-prune-int8-equal-bytes",
                    )
                },
                "beats_pruning_and_twn_at_equal_nnz": best
                >= max(baseline.get((f, "magnitude-prune"), 0), baseline.get((f, "twn"), 0)),
                "beats_prune_int8_at_equal_bytes": best
                >= baseline.get((f, "magnitude-prune-int8-equal-bytes"), 0),
                "best_sampling_finetuned_relative": max(
                    (v for (ff, m), v in tuned.items() if ff == f and m.startswith("sampling-")), default=0
                )
                / dense[arch]["test_accuracy"],
            }
        out[arch] = per_fraction
    return out


def _plot(rows, dense, dataset, path: Path) -> None:
    plt = pyplot()
    archs = list(dense)
    fig, axes = plt.subplots(2, len(archs), figsize=(5.2 * len(archs), 8.4), squeeze=False)
    for col, arch in enumerate(archs):
        mine = [r for r in rows if r["architecture"] == arch and r["target_fraction"] is not None]
        for ax, x_key, scale, label_x in (
            (axes[0][col], "density", 100, "FC weights kept (%)"),
            (axes[1][col], "bytes", 1e-3, "FC model bytes (kB, packed)"),
        ):
            for method in dict.fromkeys(r["method"] for r in mine):
                for finetuned in (False, True):
                    group = [r for r in mine if r["method"] == method and r["finetuned"] == finetuned]
                    if not group:
                        continue
                    by_fraction = {}
                    for r in group:  # mean over seeds
                        by_fraction.setdefault(r["target_fraction"], []).append(r)
                    pts = sorted(
                        (statistics.mean(r[x_key] for r in g), statistics.mean(r["test_accuracy"] for r in g))
                        for g in by_fraction.values()
                    )
                    ax.plot(
                        [scale * x for x, _ in pts],
                        [100 * y for _, y in pts],
                        "--" if finetuned else "-",
                        marker="o",
                        ms=3,
                        label=method + (" + scale fine-tune" if finetuned else ""),
                    )
            ax.axhline(100 * dense[arch]["test_accuracy"], color="k", lw=1, label="dense")
            ax.set_xscale("log")
            top = 100 * dense[arch]["test_accuracy"]
            ax.set_ylim(max(10, top - 30), top + 2)
            ax.set_xlabel(label_x)
            ax.set_ylabel("test accuracy (%)")
            ax.set_title(arch)
            ax.grid(alpha=0.3, which="both")
    axes[0][0].legend(fontsize=5, loc="lower right")
    fig.suptitle(f"{dataset}: compressed networks vs pruning, pruning + int8, Wanda and TWN (mean of seeds)")
    atomic_save_figure(fig, path)
    plt.close(fig)
