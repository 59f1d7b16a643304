"""Linear in time and space: dense against path networks as the width grows.

784 -> w -> w -> 10 for w = 256, 512, ..., 8192, three networks per width:

* ``dense``: nn.Linear layers, cost ~ w^2;
* ``path``: Sobol' neuron walks with a fixed number of paths per hidden neuron
  (P = k w, default k = 32), nnz ~ k (784 + 2 w);
* ``block``: Sobol' walks over blocks of B neurons (default B = 16) with
  ``block_paths_per_block`` paths per hidden block (P = c w / B, default c = 4, at
  least the 784 / B input blocks), each
  edge a dense B x B block, nnz ~ c B (784 + 2 w).

Measured per width: one Adam training step (batch 128); torch inference at batch 1
and 64; ONNX Runtime at batch 1 and 64 for every export form (dense: fp32, int8, ORT's
``quantize_dynamic``; path: int8, sparse/gather, auto; block: block, block-int8, int8,
auto, and auto told to expect batch 64) with file sizes; memory of parameters + Adam
state (+ index buffers). Every path and block row is compared with the *dense net's
faster integer export* (mcnn's int8 or ``quantize_dynamic``) measured in the same run:
at batch 1 its ``auto``, at batch 64 its ``auto`` for batch 64. Log-log slopes
against width come from the widths >= 1024; the crossover is the first width where
the path net's training step is faster. Accuracy after ``accuracy_epochs`` on
Fashion-MNIST for the widths up to ``accuracy_max_width``; there a block net's
block-int8 export (calibrated on 1000 training images) also gets its test accuracy and
its argmax agreement with torch.

Training memory: every row's peak resident set of a fresh process that builds the net
and runs ``RSS_STEPS`` training steps (the peak reset just before the net is built,
``common.reset_peak_rss``), next to that process's RSS at that moment (torch and the
interpreter), so ``train_rss_bytes`` (their difference) is what the net's training takes.
With ``peers=("sparselab",)``, SparseLab rows (``mcnn.bench.peers``: Static, SET,
RigL) stand beside each width's path net at its per-layer nnz: the same training step
(median), plus for SET and RigL one topology update timed alone and spread over its
update interval (``train_step_amortized_ms``).
"""

from __future__ import annotations

import gc
import multiprocessing
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ..blocks import block_widths
from ..export import OnnxClassifier, export_onnx
from ..files import atomic_open, atomic_save_figure, atomic_write_json
from ..mlp import PathMLP
from ..train import TrainConfig, train
from .common import loglog_slope, machine_info, peak_rss, pyplot, reset_peak_rss, timing
from .inference import ort_quantized
from .peers import PEERS, available_peers, peer_model

KINDS = ("dense", "path", "block")
RSS_STEPS = 3  # training steps of the peak-RSS process
# ONNX forms timed per kind: (label, format, sparse_compute, expected batch of ``auto``);
# "quantize-dynamic" is ORT's own quantizer of the fp32 export
# (``onnxruntime.quantization.quantize_dynamic``), the peer; "auto-b64" is `mcnn export
# --format auto --expected-batch 64`
ORT_FORMS = {
    "dense": (
        ("fp32", "fp32", "densify", 1),
        ("int8", "int8", "densify", 1),
        ("quantize-dynamic", "fp32", "densify", 1),
    ),
    "path": (
        ("int8", "int8", "densify", 1),
        ("sparse-gather", "sparse", "gather", 1),
        ("auto", "auto", "densify", 1),
    ),
    "block": (
        ("block", "block", "densify", 1),
        ("block-int8", "block-int8", "densify", 1),
        ("int8", "int8", "densify", 1),
        ("auto", "auto", "densify", 1),
        ("auto-b64", "auto", "densify", 64),
    ),
}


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


def build(kind: str, width: int, paths_per_neuron: int, block: int, block_paths_per_block: int, mean, std):
    sizes = (784, width, width, 10)
    if kind == "dense":
        return PathMLP(sizes, walk="dense", input_mean=mean, input_std=std)
    if kind == "path":
        return PathMLP(
            sizes, walk="sobol", num_paths=paths_per_neuron * width, input_mean=mean, input_std=std
        )
    widest = max(block_widths(sizes, block))  # every block of every layer on a path
    return PathMLP(
        sizes,
        walk="sobol",
        num_paths=max(block_paths_per_block * width // block, widest),
        block=block,
        input_mean=mean,
        input_std=std,
    )


def _train_step(model, x, y):
    """One Adam training step of ``model`` as a callable (a peer's sparse step included)."""
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    step = model.sparse_step(optimizer, 10**9) if hasattr(model, "sparse_step") else optimizer.step

    def train_step():
        optimizer.zero_grad(set_to_none=True)
        F.cross_entropy(model(x), y).backward()
        step()

    return train_step, optimizer


def _rss_child(build_args: tuple, batch: int) -> tuple[int, int]:
    """(peak RSS, RSS before the net) in bytes of this fresh process training one net."""
    before = reset_peak_rss()
    model = _build_any(*build_args)
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(batch, 784, generator=g), torch.randint(0, 10, (batch,), generator=g)
    train_step, _ = _train_step(model, x, y)
    for _ in range(RSS_STEPS):
        train_step()
    return peak_rss(), before


def _build_any(kind, width, args, layer_nnz=None):
    if kind in PEERS:
        _, _, _, mean, std = args
        return peer_model(kind, (784, width, width, 10), layer_nnz, 0, mean, std)
    return build(kind, width, *args)


def training_rss(build_args: tuple, batch: int) -> dict:
    """Peak RSS of training the net of ``build_args`` in a fresh (spawned) process. (A
    forkserver child starts 4x faster but measured 16 MB more for the same net, w = 4096:
    154 against 138 MB; the committed figures are spawn's.)"""
    with multiprocessing.get_context("spawn").Pool(1, maxtasksperchild=1) as pool:
        peak, before = pool.apply(_rss_child, (build_args, batch))
    return {"train_peak_rss_bytes": peak, "rss_before_model_bytes": before, "train_rss_bytes": peak - before}


def _torch_costs(model, batch: int, repeats: int, after_steps=None) -> tuple[dict, torch.Tensor]:
    """(training step (median), memory and torch latency at batch 1 and 64, the timing
    batch); ``after_steps(out)`` adds its figures while the net is still in training mode."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch, 784, generator=g)
    y = torch.randint(0, 10, (batch,), generator=g)
    step, optimizer = _train_step(model, x, y)
    out = {"train_step_ms": timing(step, repeats, warmup=2).median_ms}
    if after_steps is not None:
        after_steps(out)
    out.update(model_bytes(model, optimizer))
    model.eval()
    with torch.no_grad():
        for b in (1, 64):
            xb = x[:b]
            out[f"torch_inference_ms_batch{b}"] = timing(lambda: model(xb), 5 * repeats, warmup=3).median_ms
    out["torch_inference_ms"] = out["torch_inference_ms_batch64"]
    return out, x


def _measure_peer(model, batch: int, repeats: int) -> dict:
    """A peer's training step, its topology update's share, memory and torch latency."""

    def topology_update(out):
        algorithm = model.algorithm
        out["train_step_amortized_ms"] = out["train_step_ms"]
        if hasattr(algorithm, "update_freq"):  # SET / RigL: one update every update_freq steps
            t0 = time.perf_counter()
            algorithm.update()
            out["update_ms"] = 1e3 * (time.perf_counter() - t0)
            out["train_step_amortized_ms"] += out["update_ms"] / algorithm.update_freq

    return _torch_costs(model, batch, repeats, topology_update)[0]


def _measure(model, kind: str, batch: int, repeats: int, tmp: Path) -> dict:
    out, x = _torch_costs(model, batch, repeats)
    out["ort"] = {}
    for label, fmt, compute, expected in ORT_FORMS[kind]:
        # int8 calibrated as `mcnn export` does (on the timing batch: values do not change the speed)
        path = export_onnx(model, tmp / "model.onnx", fmt, compute, calibration=x.numpy(), batch=expected)
        if label == "quantize-dynamic":
            path = ort_quantized(path, tmp / "model-qd.onnx", "quantize_dynamic", x.numpy())
            (tmp / "model.onnx").unlink()
        session = OnnxClassifier(path)
        form = {"format": session.metadata["format"], "bytes": path.stat().st_size}
        for b in (1, 64):
            xn = x[:b].numpy()
            form[f"batch{b}_ms"] = timing(lambda: session(xn), 5 * repeats, warmup=3).median_ms
        out["ort"][label] = form
        path.unlink()
    # what `mcnn export --format auto` gives, told the batch (at 64: --expected-batch 64)
    best = "int8" if kind == "dense" else "auto"
    best64 = "auto-b64" if "auto-b64" in out["ort"] else best
    out["ort_inference_ms"] = out["ort"][best64]["batch64_ms"]
    out["ort_inference_ms_batch1"] = out["ort"][best]["batch1_ms"]
    out["onnx_bytes"] = out["ort"][best]["bytes"]
    return out


def _block_int8_accuracy(model, train_set, test_set, tmp: Path) -> dict:
    """Test accuracy of a trained block net's block-int8 export and its argmax agreement
    with torch (calibrated on the first 1000 training images, as `mcnn export`)."""
    path = export_onnx(model, tmp / "int8.onnx", "block-int8", calibration=train_set.images[:1000])
    session = OnnxClassifier(path)
    x = test_set.images.numpy()
    got = np.concatenate([session(x[i : i + 1000]) for i in range(0, len(x), 1000)]).argmax(1)
    path.unlink()
    with torch.no_grad():
        want = model.eval()(test_set.images).argmax(1).numpy()
    labels = test_set.labels.numpy()
    return {
        "block_int8_test_accuracy": float((got == labels).mean()),
        "block_int8_agreement": float((got == want).mean()),
    }


def scaling_benchmark(
    train_set=None,
    test_set=None,
    *,
    widths=(256, 512, 1024, 2048, 4096, 8192),
    paths_per_neuron: int = 32,
    block: int = 16,
    block_paths_per_block: int = 4,
    batch: int = 128,
    repeats: int = 10,
    accuracy_epochs: int = 1,
    accuracy_max_width: int = 4096,
    out_dir="runs/bench-scaling",
    progress: bool = True,
    command: str = "",
    peers=(),
    training_memory: bool = True,
) -> dict:
    """Measure dense, path and block nets (and ``peers``' rows) at every width; write
    scaling.{json,md,png}. ``training_memory=False`` leaves the peak-RSS processes out."""
    if not widths or min(widths) < 16:
        raise ValueError(f"widths={list(widths)}: expected hidden widths >= 16")
    if paths_per_neuron < 1 or block < 1 or block_paths_per_block < 1 or repeats < 1:
        raise ValueError(
            f"paths_per_neuron={paths_per_neuron}, block={block}, block_paths_per_block="
            f"{block_paths_per_block}, repeats={repeats}: each must be >= 1"
        )
    rows = []
    mean = float(train_set.images.mean()) if train_set is not None else 0.0
    std = float(train_set.images.std()) if train_set is not None else 1.0
    args = (paths_per_neuron, block, block_paths_per_block, mean, std)
    peer_rows, skipped = available_peers([p for p in peers if p == "sparselab"])
    skipped += [f"peer {p} skipped: bench scaling times SparseLab only (rigl-torch trains dense masked "
                "weights: the dense row's cost)" for p in peers if p != "sparselab"]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(w, kind) for w in widths for kind in (*KINDS, *peer_rows)]
        path_nnz = {}
        for width, kind in tqdm(jobs, desc="bench scaling", disable=not progress):
            if kind in PEERS:  # at the per-layer nnz of this width's path net
                build_args = (kind, width, args, path_nnz[width])
                model = _build_any(*build_args)
                row = {"width": width, "kind": kind, "nnz": model.nnz, "density": model.nnz / model.dense_nnz}
                row.update(_measure_peer(model, batch, repeats))
                row.update(training_rss(build_args, batch) if training_memory else {})
                rows.append(row)
                continue
            model = build(kind, width, *args)
            if kind == "path":
                path_nnz[width] = [layer.nnz for layer in model.layers]
            row = {
                "width": width,
                "kind": kind,
                "nnz": model.nnz,
                "density": model.nnz / model.dense_nnz,
                "kernels": [getattr(l, "kernel", "dense") for l in model.layers],
            }
            row.update(_measure(model, kind, batch, repeats, Path(tmp)))
            row.update(training_rss((kind, width, args), batch) if training_memory else {})
            if train_set is not None and width <= accuracy_max_width:
                fresh = build(kind, width, *args)
                metrics = train(fresh, train_set, test_set, TrainConfig(epochs=accuracy_epochs))
                row["test_accuracy"] = metrics["test_accuracy"]
                row["epoch_seconds"] = metrics["train_seconds"] / accuracy_epochs
                if kind == "block":
                    row.update(_block_int8_accuracy(fresh, train_set, test_set, Path(tmp)))
            rows.append(row)
            del model
            gc.collect()
    result = {
        "benchmark": "scaling",
        "command": command,
        "paths_per_neuron": paths_per_neuron,
        "block": block,
        "block_paths_per_block": block_paths_per_block,
        "batch": batch,
        "accuracy_epochs": accuracy_epochs,
        "machine": machine_info(),
        "peers_skipped": skipped,
        **summarise(rows, widths),
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "scaling.json")
    with atomic_open(out_dir / "scaling.md", "w") as f:  # the results page's table
        f.write(markdown_table(result))
    _plot(rows, result["slopes_width_ge_1024"], out_dir / "scaling.png")
    return result


def markdown_table(result: dict) -> str:
    """The results page's table: per width and kind nnz, training step, memory, torch and
    every ORT form's latency at batch 1 / 64 (``auto=F``: the form auto chose), accuracy."""
    lines = [
        "| w | kind | nnz (%) | train step (ms) | memory (MB) | training RSS (MB) | torch b1 / b64 (ms) | "
        "ORT forms b1 / b64 (ms) | accuracy (%) |\n",
        "|---|---|---|---|---|---|---|---|---|\n",
    ]
    for r in result["rows"]:
        forms = "; ".join(
            f"{label}{'=' + f['format'] if label.startswith('auto') else ''} "
            f"{f['batch1_ms']:.3f} / {f['batch64_ms']:.2f}"
            for label, f in r.get("ort", {}).items()
        )
        accuracy = f"{100 * r['test_accuracy']:.2f}" if "test_accuracy" in r else "-"
        step = f"{r['train_step_ms']:.1f}"
        if r.get("train_step_amortized_ms", r["train_step_ms"]) != r["train_step_ms"]:
            step += f" ({r['train_step_amortized_ms']:.1f} with updates)"
        rss = f"{r['train_rss_bytes'] / 2**20:.0f}" if "train_rss_bytes" in r else "-"
        lines.append(
            f"| {r['width']} | {r['kind']} | {100 * r['density']:.2f} | {step} | "
            f"{r['total_bytes'] / 1e6:.1f} | {rss} | {r['torch_inference_ms_batch1']:.3f} / "
            f"{r['torch_inference_ms_batch64']:.2f} | {forms or '-'} | {accuracy} |\n"
        )
    return "".join(lines)


def _int8_peer_ratios(dense: dict, net: dict) -> dict:
    """How much faster ``net``'s ``--format auto`` runs than ORT's ``quantize_dynamic`` of
    the dense net, and than the faster of that and mcnn's int8 export of it, at batch 64
    and 1 (empty for a run made before the peer was timed)."""
    if "quantize-dynamic" not in dense["ort"]:
        return {}
    out = {}
    for b, mine in ((64, net["ort_inference_ms"]), (1, net["ort_inference_ms_batch1"])):
        peer = dense["ort"]["quantize-dynamic"][f"batch{b}_ms"]
        out[f"ort_speedup_vs_dense_quantize_dynamic_batch{b}"] = peer / mine
        out[f"ort_speedup_vs_faster_dense_int8_batch{b}"] = (
            min(peer, dense["ort"]["int8"][f"batch{b}_ms"]) / mine
        )
    return out


def summarise(rows: list[dict], widths) -> dict:
    """Slopes (widths >= 1024), ratios against dense, and the training-step crossover."""
    slopes = {}
    for kind in KINDS:
        mine = [r for r in rows if r["kind"] == kind and r["width"] >= 1024]
        ws = [r["width"] for r in mine]
        slopes[kind] = {
            key: loglog_slope(ws, [r[key] for r in mine])
            for key in ("train_step_ms", "torch_inference_ms", "ort_inference_ms", "total_bytes")
        }
    by = {(r["width"], r["kind"]): r for r in rows}
    ratios = {}
    for w in widths:
        d = by[(w, "dense")]
        for kind in ("path", "block"):
            p = by[(w, kind)]
            key = str(w) if kind == "path" else f"{w}/block"
            ratios[key] = _int8_peer_ratios(d, p) | {
                "train_step_speedup": d["train_step_ms"] / p["train_step_ms"],
                "memory_ratio": d["total_bytes"] / p["total_bytes"],
                "torch_inference_speedup": d["torch_inference_ms"] / p["torch_inference_ms"],
                "torch_inference_speedup_batch1": d["torch_inference_ms_batch1"]
                / p["torch_inference_ms_batch1"],
                "ort_speedup_vs_dense_int8_batch64": d["ort"]["int8"]["batch64_ms"] / p["ort_inference_ms"],
                "ort_speedup_vs_dense_int8_batch1": d["ort"]["int8"]["batch1_ms"]
                / p["ort_inference_ms_batch1"],
                "ort_format": p["ort"]["auto"]["format"],
                "ort_format_batch64": p["ort"].get("auto-b64", p["ort"]["auto"])["format"],
                "accuracy_delta_points": (
                    100 * (p["test_accuracy"] - d["test_accuracy"]) if "test_accuracy" in p else None
                ),
            }
    crossover = next((w for w in widths if ratios[str(w)]["train_step_speedup"] > 1), None)
    path_vs_peers = {}  # per width and peer: the path net's step time and training memory over the peer's
    for (w, kind), r in by.items():
        if kind in PEERS:
            p = by[(w, "path")]
            path_vs_peers[f"{w}/{kind}"] = {
                "train_step_ratio": p["train_step_ms"] / r["train_step_ms"],
                "train_step_ratio_amortized": p["train_step_ms"] / r["train_step_amortized_ms"],
                "train_rss_ratio": p["train_rss_bytes"] / max(r["train_rss_bytes"], 1)
                if "train_rss_bytes" in r
                else None,
                "memory_ratio": p["total_bytes"] / r["total_bytes"],
            }
    return {
        "slopes_width_ge_1024": slopes,
        "dense_over_path": ratios,
        "train_step_crossover_width": crossover,
        "path_over_peer": path_vs_peers,
    }


def _plot(rows, slopes, path: Path) -> None:
    plt = pyplot()
    keys = (
        ("train_step_ms", "training step, batch 128 (ms)"),
        ("torch_inference_ms", "torch inference, batch 64 (ms)"),
        ("ort_inference_ms", "ORT, batch 64, fastest export (ms)"),
        ("total_bytes", "parameters + Adam state (bytes)"),
    )
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 4), squeeze=False)
    for ax, (key, label) in zip(axes[0], keys):
        peers = [(kind, "x") for kind in dict.fromkeys(r["kind"] for r in rows) if kind in PEERS]
        for kind, marker in (("dense", "s"), ("path", "o"), ("block", "^"), *peers):
            mine = sorted((r for r in rows if r["kind"] == kind and key in r), key=lambda r: r["width"])
            if not mine:
                continue
            s = (
                slopes[kind][key]
                if kind in slopes
                else loglog_slope(
                    [r["width"] for r in mine if r["width"] >= 1024],
                    [r[key] for r in mine if r["width"] >= 1024],
                )
            )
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
    fig.suptitle(
        "Linear in time and space: dense (ORT: int8) vs Sobol' neuron paths (32 per neuron) "
        "and block paths (B = 16, 4 per block)"
    )
    atomic_save_figure(fig, path)
    plt.close(fig)
