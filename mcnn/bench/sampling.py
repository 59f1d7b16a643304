"""Accuracy of sampled integer/ternary networks against the share of FC weights kept.

The seed paper's figure (Keller, SIGGRAPH 2018): trained dense networks compressed
by backward walks that pick weights in proportion to |w|, for each point set,
against magnitude pruning (torch.nn.utils.prune) and TWN ternarization at equal
nnz per layer, each without and with a scale-only fine-tune of at most one epoch.
Every row records the seconds its method took.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from tqdm.auto import tqdm

from ..files import atomic_save_figure, atomic_write_csv, atomic_write_json
from ..layers import PathMLP
from ..models import LeNet5
from ..quantize import (
    fc_density,
    freeze_all_but_scales,
    magnitude_prune,
    paths_for_fraction,
    quantization_stats,
    sample_model,
    ternarize_twn,
)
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


def _finetune(model, train_set, test_set, epochs: float, lr: float) -> tuple[float, float]:
    """Scale-only fine-tune; returns (test accuracy, seconds)."""
    freeze_all_but_scales(model)
    t0 = time.perf_counter()
    metrics = train(model, train_set, test_set, TrainConfig(epochs=epochs, lr=lr))
    return metrics["test_accuracy"], time.perf_counter() - t0


def _row(arch, method, fraction, model, seconds, base_acc, test_set, finetuned=False, acc=None, paths=None):
    acc = evaluate(model, test_set)["accuracy"] if acc is None else acc
    stats = quantization_stats(model)
    return {
        "architecture": arch,
        "method": method,
        "finetuned": finetuned,
        "target_fraction": fraction,
        "density": fc_density(model),
        "nnz": model.nnz,
        "test_accuracy": acc,
        "relative_accuracy": acc / base_acc,
        "seconds": seconds,
        "paths": paths,
        "ternary_fraction": stats["ternary_fraction"],
        "bits_per_weight": stats["bits_per_weight"],
    }


def sampling_benchmark(
    train_set,
    test_set,
    *,
    dataset: str,
    architectures=tuple(ARCHITECTURES),
    fractions=(0.05, 0.1, 0.2, 0.3, 0.5),
    samplers=("sobol", "stratified", "uniform"),
    method: str = "walk",
    epochs: int = 10,
    finetune_epochs: int = 1,
    finetune_lr: float = 3e-3,
    seed: int = 0,
    out_dir="benchmarks",
    progress: bool = True,
    command: str = "",
) -> dict:
    """Train each architecture densely, compress it every way, write sampling.{json,csv,png}."""
    unknown = [a for a in architectures if a not in ARCHITECTURES]
    if unknown or not architectures:
        raise ValueError(f"architectures={list(architectures)}: expected some of {', '.join(ARCHITECTURES)}")
    if not fractions or any(not 0 < f <= 1 for f in fractions):
        raise ValueError(f"fractions={list(fractions)}: expected shares of the weights in (0, 1]")
    if not samplers or any(s not in SAMPLERS for s in samplers):
        raise ValueError(f"samplers={list(samplers)}: expected some of {', '.join(SAMPLERS)}")
    if train_set.images.shape[1] != 784:
        raise ValueError(
            f"{dataset}: images have {train_set.images.shape[1]} pixels; these architectures need 784"
        )
    mean, std = float(train_set.images.mean()), float(train_set.images.std())
    rows, dense = [], {}
    for arch in architectures:
        model = ARCHITECTURES[arch](mean, std)
        t0 = time.perf_counter()
        trained = train(model, train_set, test_set, TrainConfig(epochs=epochs, seed=seed, progress=progress))
        base = trained["test_accuracy"]
        dense[arch] = {
            "test_accuracy": base,
            "train_seconds": time.perf_counter() - t0,
            "fc_weights": model.dense_nnz,
        }
        jobs = [(f, s) for f in fractions for s in samplers]
        for fraction, sampler in tqdm(jobs, desc=f"sample {arch}", disable=not progress):
            t0 = time.perf_counter()
            paths = paths_for_fraction(model, fraction, method, sampler, seed)
            sampled = sample_model(model, paths, method, sampler, seed)
            seconds = time.perf_counter() - t0
            name = f"sampling-{sampler}"
            rows.append(_row(arch, name, fraction, sampled, seconds, base, test_set, paths=paths))
            acc, ft_seconds = _finetune(sampled, train_set, test_set, finetune_epochs, finetune_lr)
            rows.append(
                _row(
                    arch,
                    name,
                    fraction,
                    sampled,
                    seconds + ft_seconds,
                    base,
                    test_set,
                    finetuned=True,
                    acc=acc,
                    paths=paths,
                )
            )
            if sampler != samplers[0]:
                continue
            # baselines at the per-layer nnz of this sampled model
            layer_nnz = [layer.nnz for layer in sampled.layers]
            t0 = time.perf_counter()
            pruned = magnitude_prune(model, layer_nnz)
            rows.append(
                _row(arch, "magnitude-prune", fraction, pruned, time.perf_counter() - t0, base, test_set)
            )
            t0 = time.perf_counter()
            twn = ternarize_twn(model, layer_nnz)
            seconds = time.perf_counter() - t0
            rows.append(_row(arch, "twn", fraction, twn, seconds, base, test_set))
            acc, ft_seconds = _finetune(twn, train_set, test_set, finetune_epochs, finetune_lr)
            rows.append(
                _row(
                    arch, "twn", fraction, twn, seconds + ft_seconds, base, test_set, finetuned=True, acc=acc
                )
            )
        t0 = time.perf_counter()
        twn = ternarize_twn(model)  # the paper's delta = 0.7 mean |W|
        rows.append(_row(arch, "twn-delta-0.7", None, twn, time.perf_counter() - t0, base, test_set))
    result = {
        "benchmark": "sampling",
        "command": command,
        "dataset": dataset,
        "method": method,
        "epochs": epochs,
        "finetune_epochs": finetune_epochs,
        "finetune_lr": finetune_lr,
        "seed": seed,
        "machine": machine_info(),
        "dense": dense,
        "rows": rows,
        "summary": _summary(rows),
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "sampling.json")
    atomic_write_csv(rows, out_dir / "sampling.csv")
    _plot(rows, dense, dataset, out_dir / "sampling.png")
    return result


def _summary(rows) -> dict:
    """Per architecture: does sampling beat pruning at every density <= 50 %? best at <= 30 %."""
    out = {}
    for arch in dict.fromkeys(r["architecture"] for r in rows):
        mine = [r for r in rows if r["architecture"] == arch and not r["finetuned"]]
        prune = {r["target_fraction"]: r["test_accuracy"] for r in mine if r["method"] == "magnitude-prune"}
        sampling = [r for r in mine if r["method"].startswith("sampling-")]
        best = {}
        for r in sampling:
            f = r["target_fraction"]
            best[f] = max(best.get(f, 0.0), r["test_accuracy"])
        tuned = [
            r
            for r in rows
            if r["architecture"] == arch
            and r["finetuned"]
            and r["method"].startswith("sampling-")
            and r["density"] <= 0.3 + 1e-3
        ]
        untuned30 = [r for r in sampling if r["density"] <= 0.3 + 1e-3]
        out[arch] = {
            "sampling_beats_pruning": {str(f): best[f] > prune[f] for f in sorted(prune) if f <= 0.5},
            "best_relative_at_30pct": max((r["relative_accuracy"] for r in untuned30), default=None),
            "best_relative_at_30pct_finetuned": max((r["relative_accuracy"] for r in tuned), default=None),
            "median_sampling_seconds": statistics.median(r["seconds"] for r in sampling)
            if sampling
            else None,
        }
    return out


def _plot(rows, dense, dataset, path: Path) -> None:
    plt = pyplot()
    archs = list(dense)
    fig, axes = plt.subplots(1, len(archs), figsize=(5.2 * len(archs), 4.2), squeeze=False)
    for ax, arch in zip(axes[0], archs):
        mine = [r for r in rows if r["architecture"] == arch and r["target_fraction"] is not None]
        for method in dict.fromkeys(r["method"] for r in mine):
            for finetuned in (False, True):
                pts = sorted(
                    (r for r in mine if r["method"] == method and r["finetuned"] == finetuned),
                    key=lambda r: r["density"],
                )
                if not pts:
                    continue
                style = "--" if finetuned else "-"
                label = method + (" + scale fine-tune" if finetuned else "")
                ax.plot(
                    [100 * r["density"] for r in pts],
                    [100 * r["test_accuracy"] for r in pts],
                    style,
                    marker="o",
                    ms=3,
                    label=label,
                )
        ax.axhline(100 * dense[arch]["test_accuracy"], color="k", lw=1, label="dense")
        ax.set_xscale("log")
        ax.set_ylim(max(10, 100 * dense[arch]["test_accuracy"] - 30), 100 * dense[arch]["test_accuracy"] + 2)
        ax.set_xlabel("FC weights kept (%)")
        ax.set_ylabel("test accuracy (%)")
        ax.set_title(arch)
        ax.grid(alpha=0.3, which="both")
    axes[0][0].legend(fontsize=6, loc="lower right")
    fig.suptitle(f"{dataset}: sampled integer/ternary networks vs pruning and TWN (no retraining)")
    atomic_save_figure(fig, path)
    plt.close(fig)
