"""Inference latency (median, p90) at batch 1, 64 and 256, torch against ONNX Runtime.

Networks (784/300/300/10 on Fashion-MNIST): the dense MLP, a Sobol' path MLP with 20
paths per input, a Sobol' block path MLP (B = 16) at about the same nnz, and the
dense MLP sampled to 30 % of its weights (integer/ternary levels). Engines: torch
(the model itself), and ORT with the fp32, int8, sparse/densify, sparse/gather,
block (block nets only) and auto exports. Each row has its test accuracy, argmax
agreement with torch and file size; the summary compares every network's auto
export with the dense net's int8 export, its fastest, measured in the same run.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..export import OnnxClassifier, export_onnx, integer_kernels
from ..files import atomic_save_figure, atomic_write_json
from ..mlp import PathMLP
from ..quantize import paths_for_fraction, quantization_stats, sample_model
from ..train import TrainConfig, evaluate, train
from .common import machine_info, pyplot, timing

# (engine, ONNX format, sparse compute, ORT intra-op threads; None: OnnxClassifier's default,
# which is one thread for int8 and ORT's one per core otherwise)
ENGINES = (
    ("torch", None, None, None),
    ("ort-fp32", "fp32", "densify", None),
    ("ort-fp32-1thread", "fp32", "densify", 1),
    ("ort-int8", "int8", "densify", None),
    ("ort-sparse", "sparse", "densify", None),
    ("ort-sparse-gather", "sparse", "gather", None),
    ("ort-block", "block", "densify", None),
    ("ort-auto", "auto", "densify", None),
)


def _networks(train_set, test_set, epochs: int, seed: int, progress: bool) -> dict:
    mean, std = float(train_set.images.mean()), float(train_set.images.std())
    nets = {}
    for name, walk, k in (("dense", "dense", None), ("sobol-20", "sobol", 20)):
        model = PathMLP(
            (784, 300, 300, 10), walk=walk, paths_per_input=k, seed=seed, input_mean=mean, input_std=std
        )
        train(model, train_set, test_set, TrainConfig(epochs=epochs, seed=seed, progress=progress))
        nets[name] = model
    block = PathMLP(  # 20 x 784 / 16^2 = 61 block paths: about the nnz of sobol-20
        (784, 300, 300, 10), walk="sobol", num_paths=61, block=16, seed=seed, input_mean=mean, input_std=std
    )
    train(block, train_set, test_set, TrainConfig(epochs=epochs, seed=seed, progress=progress))
    nets["sobol-block16"] = block
    paths = paths_for_fraction(nets["dense"], 0.3, "walk", "stratified", seed)
    nets["sampled-30pct"] = sample_model(nets["dense"], paths, "walk", "stratified", seed)
    return nets


def inference_benchmark(
    train_set,
    test_set,
    *,
    dataset: str,
    epochs: int = 10,
    batches=(1, 64, 256),
    seed: int = 0,
    out_dir="benchmarks",
    repeats: int | None = None,
    progress: bool = True,
    command: str = "",
) -> dict:
    """Train/sample the networks, time every engine, write inference.{json,png}."""
    if not batches or min(batches) < 1:
        raise ValueError(f"batches={list(batches)}: expected batch sizes >= 1")
    if train_set.images.shape[1] != 784:
        raise ValueError(
            f"{dataset}: images have {train_set.images.shape[1]} pixels; the 784/300/300/10 nets need 784"
        )
    nets = _networks(train_set, test_set, epochs, seed, progress)
    x_test = test_set.images.numpy()
    labels = test_set.labels.numpy()
    rng = np.random.default_rng(seed)
    inputs = {b: x_test[rng.choice(len(x_test), b, replace=False)] for b in batches}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(n, e) for n in nets for e in ENGINES if e[1] != "block" or "block" in n]
        for net_name, (engine, fmt, compute, threads) in tqdm(
            jobs, desc="bench inference", disable=not progress
        ):
            model = nets[net_name].eval()
            extra = {}
            if fmt is None:

                def run(x):
                    with torch.no_grad():
                        return model(torch.from_numpy(x)).numpy()

                size = None
            else:
                path = export_onnx(model, Path(tmp) / f"{net_name}-{engine}.onnx", fmt, compute)
                session = OnnxClassifier(path, threads=threads)
                run, size = session, path.stat().st_size
                if fmt == "int8":
                    extra["integer_kernels"] = integer_kernels(path)
            predicted = np.concatenate(
                [run(x_test[i : i + 1000]) for i in range(0, len(x_test), 1000)]
            ).argmax(1)
            if fmt is None:
                reference = predicted
            accuracy = float((predicted == labels).mean())
            extra["argmax_agreement"] = float((predicted == reference).mean())  # with torch
            if fmt is not None:
                extra["chosen_format"] = session.metadata["format"]
            row = {
                "network": net_name,
                "engine": engine,
                "format": fmt,
                "sparse_compute": compute,
                "test_accuracy": accuracy,
                "file_bytes": size,
                "nnz": model.nnz,
                **extra,
            }
            for b in batches:
                n = 300 if b <= 64 else 100
                if compute == "gather":
                    n = 20  # tens of ms per call
                t = timing(lambda: run(inputs[b]), repeats or n, warmup=5)
                row[f"median_ms_batch{b}"], row[f"p90_ms_batch{b}"] = t.median_ms, t.p90_ms
            rows.append(row)
    torch_acc = {n: evaluate(m, test_set)["accuracy"] for n, m in nets.items()}
    summary = {}
    b = 64 if 64 in batches else max(batches)  # the batch the targets are stated at
    dense_int8 = next(r for r in rows if r["network"] == "dense" and r["engine"] == "ort-int8")
    dense_torch = next(r for r in rows if r["network"] == "dense" and r["engine"] == "torch")
    for n in nets:
        mine = {r["engine"]: r for r in rows if r["network"] == n}
        t = {e: mine[e][f"median_ms_batch{b}"] for e in ("ort-fp32", "ort-fp32-1thread", "ort-int8")}
        summary[n] = {
            f"int8_speedup_vs_fp32_batch{b}": t["ort-fp32"] / t["ort-int8"],
            f"int8_speedup_vs_fp32_1thread_batch{b}": t["ort-fp32-1thread"] / t["ort-int8"],
            "int8_accuracy_delta_points": 100
            * (mine["ort-int8"]["test_accuracy"] - mine["ort-fp32"]["test_accuracy"]),
            "int8_argmax_agreement": mine["ort-int8"]["argmax_agreement"],
            "torch_accuracy": torch_acc[n],
            "auto_format": mine["ort-auto"]["chosen_format"],
            **{
                f"auto_speedup_vs_dense_int8_batch{bb}": dense_int8[f"median_ms_batch{bb}"]
                / mine["ort-auto"][f"median_ms_batch{bb}"]
                for bb in batches
            },
            **{
                f"torch_speedup_vs_dense_torch_batch{bb}": dense_torch[f"median_ms_batch{bb}"]
                / mine["torch"][f"median_ms_batch{bb}"]
                for bb in batches
            },
        }
    summary["sampled-30pct"].update(quantization_stats(nets["sampled-30pct"]))
    result = {
        "benchmark": "inference",
        "command": command,
        "dataset": dataset,
        "epochs": epochs,
        "machine": machine_info(),
        "threads": {"torch": torch.get_num_threads(), "ort": "default"},
        "summary": summary,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "inference.json")
    _plot(rows, list(nets), batches, out_dir / "inference.png")
    return result


def _plot(rows, nets, batches, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(batches), figsize=(5 * len(batches), 4.2), squeeze=False)
    engines = [e[0] for e in ENGINES]
    width = 0.8 / len(engines)
    for ax, b in zip(axes[0], batches):
        for k, engine in enumerate(engines):
            vals = [
                next(
                    (r[f"median_ms_batch{b}"] for r in rows if r["network"] == n and r["engine"] == engine),
                    np.nan,  # the block form exists for block nets only
                )
                for n in nets
            ]
            ax.bar(np.arange(len(nets)) + (k - len(engines) / 2 + 0.5) * width, vals, width, label=engine)
        ax.set_xticks(np.arange(len(nets)), nets)
        ax.set_yscale("log")
        ax.set_ylabel("latency (ms, median)")
        ax.set_title(f"batch {b}")
        ax.grid(alpha=0.3, axis="y", which="both")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("784/300/300/10 inference: torch vs ONNX Runtime formats")
    atomic_save_figure(fig, path)
    plt.close(fig)
