"""Linear in time and space: dense against path networks as the width grows.

784 -> w -> w -> 10 for w = 256, 512, ..., 8192. The path network has a fixed
number of Sobol' paths per hidden neuron (P = k w, default k = 32), so its nnz is
~ k (784 + 2 w) and its cost ~ w, where the dense network's is ~ w^2. Measured per
width: one Adam training step (batch 128), inference in torch and ONNX Runtime
(batch 64; dense: fp32, path: sparse/gather, whose cost ~ nnz), and memory of
parameters + Adam state (+ the path net's index buffers). Log-log slopes against
width come from the widths >= 1024; the crossover is the first width where the path
net's training step is faster. Accuracy after ``accuracy_epochs`` on Fashion-MNIST
for the widths up to ``accuracy_max_width``.
"""

from __future__ import annotations

import gc
import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..export import OnnxClassifier, export_onnx
from ..files import atomic_save_figure, atomic_write_json
from ..layers import PathMLP
from ..train import TrainConfig, train
from .common import loglog_slope, machine_info, pyplot, timing


def model_bytes(model, optimizer) -> dict:
    """Bytes of parameters, optimizer state and index buffers of a model."""
    params = sum(p.numel() * p.element_size() for p in model.parameters())
    state = sum(
        t.numel() * t.element_size()
        for s in optimizer.state.values()
        for t in s.values()
        if torch.is_tensor(t) and t.dim() > 0
    )
    buffers = sum(b.numel() * b.element_size() for b in model.buffers())
    return {
        "parameter_bytes": params,
        "optimizer_bytes": state,
        "buffer_bytes": buffers,
        "total_bytes": params + state + buffers,
    }


def _measure(model, batch: int, repeats: int, tmp: Path, fmt: str, compute: str) -> dict:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch, 784, generator=g)
    y = torch.randint(0, 10, (batch,), generator=g)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step():
        optimizer.zero_grad(set_to_none=True)
        F.cross_entropy(model(x), y).backward()
        optimizer.step()

    out = {"train_step_ms": timing(step, repeats, warmup=2).median_ms}
    out.update(model_bytes(model, optimizer))
    xb = x[:64]
    with torch.no_grad():
        out["torch_inference_ms"] = timing(lambda: model(xb), repeats, warmup=2).median_ms
    path = export_onnx(model, tmp / "model.onnx", fmt, compute)
    session = OnnxClassifier(path)
    xn = xb.numpy()
    out["ort_inference_ms"] = timing(lambda: session(xn), repeats, warmup=2).median_ms
    out["ort_format"] = f"{fmt}/{compute}" if fmt == "sparse" else fmt
    out["onnx_bytes"] = path.stat().st_size
    path.unlink()
    return out


def scaling_benchmark(
    train_set=None,
    test_set=None,
    *,
    widths=(256, 512, 1024, 2048, 4096, 8192),
    paths_per_neuron: int = 32,
    batch: int = 128,
    repeats: int = 10,
    accuracy_epochs: int = 1,
    accuracy_max_width: int = 4096,
    out_dir="benchmarks",
    progress: bool = True,
    command: str = "",
) -> dict:
    """Measure dense and path nets at every width; write scaling.{json,png}."""
    rows = []
    mean = float(train_set.images.mean()) if train_set is not None else 0.0
    std = float(train_set.images.std()) if train_set is not None else 1.0
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(w, kind) for w in widths for kind in ("dense", "path")]
        for width, kind in tqdm(jobs, desc="bench scaling", disable=not progress):
            sizes = (784, width, width, 10)
            if kind == "dense":
                model = PathMLP(sizes, walk="dense", input_mean=mean, input_std=std)
                fmt, compute = "fp32", "densify"
            else:
                model = PathMLP(
                    sizes, walk="sobol", num_paths=paths_per_neuron * width, input_mean=mean, input_std=std
                )
                fmt, compute = "sparse", "gather"
            row = {
                "width": width,
                "kind": kind,
                "nnz": model.nnz,
                "density": model.nnz / model.dense_nnz,
                "kernels": [getattr(l, "kernel", "dense") for l in model.layers],
            }
            row.update(_measure(model, batch, repeats, Path(tmp), fmt, compute))
            if train_set is not None and width <= accuracy_max_width:
                fresh = PathMLP(
                    sizes,
                    walk="dense" if kind == "dense" else "sobol",
                    num_paths=None if kind == "dense" else paths_per_neuron * width,
                    input_mean=mean,
                    input_std=std,
                )
                metrics = train(fresh, train_set, test_set, TrainConfig(epochs=accuracy_epochs))
                row["test_accuracy"] = metrics["test_accuracy"]
                row["epoch_seconds"] = metrics["train_seconds"] / accuracy_epochs
            rows.append(row)
            del model
            gc.collect()
    summary = {}
    for kind in ("dense", "path"):
        mine = [r for r in rows if r["kind"] == kind and r["width"] >= 1024]
        ws = [r["width"] for r in mine]
        summary[kind] = {
            key: loglog_slope(ws, [r[key] for r in mine])
            for key in ("train_step_ms", "torch_inference_ms", "ort_inference_ms", "total_bytes")
        }
    by = {(r["width"], r["kind"]): r for r in rows}
    ratios = {}
    for w in widths:
        d, p = by[(w, "dense")], by[(w, "path")]
        ratios[str(w)] = {
            "train_step_speedup": d["train_step_ms"] / p["train_step_ms"],
            "memory_ratio": d["total_bytes"] / p["total_bytes"],
            "torch_inference_speedup": d["torch_inference_ms"] / p["torch_inference_ms"],
            "ort_inference_speedup": d["ort_inference_ms"] / p["ort_inference_ms"],
        }
    crossover = next((w for w in widths if ratios[str(w)]["train_step_speedup"] > 1), None)
    result = {
        "benchmark": "scaling",
        "command": command,
        "paths_per_neuron": paths_per_neuron,
        "batch": batch,
        "accuracy_epochs": accuracy_epochs,
        "machine": machine_info(),
        "slopes_width_ge_1024": summary,
        "dense_over_path": ratios,
        "train_step_crossover_width": crossover,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "scaling.json")
    _plot(rows, summary, out_dir / "scaling.png")
    return result


def _plot(rows, summary, path: Path) -> None:
    plt = pyplot()
    keys = (
        ("train_step_ms", "training step, batch 128 (ms)"),
        ("torch_inference_ms", "torch inference, batch 64 (ms)"),
        ("ort_inference_ms", "ORT inference, batch 64 (ms)"),
        ("total_bytes", "parameters + Adam state (bytes)"),
    )
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 4), squeeze=False)
    for ax, (key, label) in zip(axes[0], keys):
        for kind, marker in (("dense", "s"), ("path", "o")):
            mine = sorted((r for r in rows if r["kind"] == kind), key=lambda r: r["width"])
            s = summary[kind][key]
            ax.plot(
                [r["width"] for r in mine],
                [r[key] for r in mine],
                marker=marker,
                label=f"{kind} (slope {s:.2f})" if s is not None else kind,
            )
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("hidden width w (784-w-w-10)")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle("Linear in time and space: dense vs Sobol' path nets (32 paths per neuron)")
    atomic_save_figure(fig, path)
    plt.close(fig)
