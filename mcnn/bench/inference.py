"""Inference latency (median, p90) at batch 1, 64 and 256, torch against ONNX Runtime,
and mcnn's int8 against ONNX Runtime's own quantizers in the same run.

Networks (on Fashion-MNIST): 784/300/300/10 as the dense MLP, a Sobol' path MLP with
20 paths per input, a Sobol' block path MLP (B = 16) at about the same nnz, and the
dense MLP sampled to 30 % of its weights (integer/ternary levels); with
``wide_epochs`` > 0 also a dense 784-4096-4096-10 (``dense-wide``; fp32, int8 and
the peers only). Engines: torch (the model itself); ORT with the fp32, int8
(calibrated static activation ranges, ``mcnn export``'s default), int8 per-sample,
sparse/densify, sparse/gather, block and block-int8 (block nets only) and auto exports; and the
peers ``onnxruntime.quantization.quantize_dynamic`` and ``quantize_static`` (QOperator,
per-channel, MinMax on the same calibration images) of the fp32 export. Integer
engines run at the better of 1 and 2 ORT threads per batch (recorded). Each row has
its test accuracy, argmax agreement with torch and file size; the summary compares
every network's auto export with the dense net's int8 export, and mcnn's int8 with
``quantize_dynamic``, measured in the same run. The JSON names the CPU and its ISA.
"""

from __future__ import annotations

import logging
import statistics
import tempfile
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..cpu import int8_saturates
from ..export import OnnxClassifier, export_onnx, integer_kernels
from ..files import atomic_open, atomic_save_figure, atomic_write_json
from ..mlp import PathMLP
from ..quantize import paths_for_fraction, quantization_stats, sample_model
from ..train import TrainConfig, evaluate, train
from .common import Timing, machine_info, pyplot, timing

CALIBRATION_IMAGES = 1000  # the training images int8 ranges are calibrated on (`mcnn export`'s default)
# (engine, ONNX format, sparse compute, int8 activations or peer quantizer, ORT threads:
# None = OnnxClassifier's default (ORT's one per core for float formats), "best" = the
# faster of 1 and 2 per batch)
ENGINES = (
    ("torch", None, None, None, None),
    ("ort-fp32", "fp32", "densify", None, None),
    ("ort-fp32-1thread", "fp32", "densify", None, 1),
    ("ort-int8", "int8", "densify", "auto", "best"),
    ("ort-int8-per-sample", "int8", "densify", "per-sample", "best"),
    ("ort-quantize-dynamic", "fp32", "densify", "quantize_dynamic", "best"),
    ("ort-quantize-static", "fp32", "densify", "quantize_static", "best"),
    ("ort-sparse", "sparse", "densify", None, None),
    ("ort-sparse-gather", "sparse", "gather", None, None),
    ("ort-block", "block", "densify", None, None),
    ("ort-block-int8", "block-int8", "densify", "auto", "best"),
    ("ort-auto", "auto", "densify", "auto", None),
)
WIDE = "dense-wide"  # the dense 784-w-w-10 (w = ``wide_width``, 4096) timed with the int8 engines
WIDE_ENGINES = (
    "torch",
    "ort-fp32",
    "ort-int8",
    "ort-int8-per-sample",
    "ort-quantize-dynamic",
    "ort-quantize-static",
)


def ort_quantized(fp32_path: Path, out: Path, quantizer: str, calibration: np.ndarray) -> Path:
    """ONNX Runtime's own quantization of an fp32 export: ``quantize_dynamic`` (int8
    weights, per-batch dynamic uint8 activations) or ``quantize_static`` (QOperator
    QLinearMatMul, per-channel int8 weights, uint8 activations calibrated by MinMax on
    ``calibration``), as an ORT user would call them: with ``reduce_range`` (7-bit
    weights) on a CPU whose u8 x s8 products saturate (no VNNI, ``mcnn.cpu``), as ORT's
    documentation advises there and as ``mcnn export``'s "auto" weight bits do."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    reduce_range = int8_saturates()

    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)  # its advice to run onnxruntime's pre-processing script first
    try:
        if quantizer == "quantize_dynamic":
            quantize_dynamic(str(fp32_path), str(out), weight_type=QuantType.QInt8, reduce_range=reduce_range)
            return out
        _quantize_static(fp32_path, out, calibration, reduce_range)
        return out
    finally:
        logging.disable(previous)


def _quantize_static(fp32_path: Path, out: Path, calibration: np.ndarray, reduce_range: bool) -> None:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.batches = iter(
                [{"images": calibration[i : i + 100]} for i in range(0, len(calibration), 100)]
            )

        def get_next(self):
            return next(self.batches, None)

    quantize_static(
        str(fp32_path),
        str(out),
        Reader(),
        quant_format=QuantFormat.QOperator,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        per_channel=True,
        reduce_range=reduce_range,
    )


def _engine(model, net_name, engine, fmt, compute, mode, threads, tmp, calibration) -> tuple[dict, dict]:
    """One engine's row (without accuracy and times) and its runners by thread count
    (both 1 and 2 threads for the integer engines, timed each; torch runs the model)."""
    model = model.eval()
    row = {"network": net_name, "engine": engine, "format": fmt, "sparse_compute": compute, "nnz": model.nnz}
    if fmt is None:

        def run(x):
            with torch.no_grad():
                return model(torch.from_numpy(x)).numpy()

        row["file_bytes"] = None
        return row, {threads: run}
    path = Path(tmp) / f"{net_name}-{engine}.onnx"
    if mode in ("quantize_dynamic", "quantize_static"):
        fp32 = export_onnx(model, Path(tmp) / f"{net_name}-fp32-for-peer.onnx", "fp32")
        path = ort_quantized(fp32, path, mode, calibration)
        row["reduce_range"] = int8_saturates()  # the peer's 7-bit weights (no VNNI)
    else:
        int8_activations = mode or "auto"
        path = export_onnx(
            model,
            path,
            fmt,
            compute,
            int8_activations=int8_activations,
            calibration=calibration if int8_activations == "auto" else None,
        )
    row["file_bytes"] = path.stat().st_size
    if fmt in ("int8", "block-int8") or mode:
        row["integer_kernels"] = integer_kernels(path)
    counts = (1, 2) if threads == "best" else (threads,)
    runs = {t: OnnxClassifier(path, threads=t) for t in counts}
    row["chosen_format"] = next(iter(runs.values())).metadata.get("format", fmt)
    return row, runs


TIMING_ROUNDS = 5  # engines alternate in this many rounds, so a slow spell of a shared machine hits all


def _time_interleaved(measured, x, batch: int, wide: bool, repeats: int | None) -> None:
    """Median and p90 latency of every runner on ``x``, the engines timed in turn over
    ``TIMING_ROUNDS`` rounds; a row gets its faster thread count's figures."""
    times = {}
    for round_ in range(TIMING_ROUNDS):
        for k, (row, runs) in enumerate(measured):
            n = 300 if batch <= 64 else 100
            if row["sparse_compute"] == "gather":
                n = 20  # tens of ms per call
            if wide and batch > 1:  # milliseconds per call
                n = max(n // 10, 10)
            n = max((repeats or n) // TIMING_ROUNDS, 1)
            for t_count, run in runs.items():
                t = timing(lambda: run(x), n, warmup=5 if round_ == 0 else 1)
                times.setdefault((k, t_count), []).extend(t.times_ms)
    for k, (row, runs) in enumerate(measured):
        best = min(runs, key=lambda t_count: statistics.median(times[(k, t_count)]))
        t = Timing(tuple(times[(k, best)]))
        row[f"median_ms_batch{batch}"], row[f"p90_ms_batch{batch}"] = t.median_ms, t.p90_ms
        if len(runs) > 1:
            row[f"threads_batch{batch}"] = best


def _networks(
    train_set, test_set, epochs: int, seed: int, progress: bool, wide_epochs: int = 0, wide_width: int = 4096
) -> dict:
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
    if wide_epochs > 0:
        sizes = (784, wide_width, wide_width, 10)
        wide = PathMLP(sizes, walk="dense", seed=seed, input_mean=mean, input_std=std)
        train(wide, train_set, test_set, TrainConfig(epochs=wide_epochs, seed=seed, progress=progress))
        nets[WIDE] = wide
    return nets


def inference_benchmark(
    train_set,
    test_set,
    *,
    dataset: str,
    epochs: int = 10,
    batches=(1, 64, 256),
    seed: int = 0,
    out_dir="runs/bench-inference",
    repeats: int | None = None,
    progress: bool = True,
    command: str = "",
    wide_epochs: int = 0,
    wide_width: int = 4096,
) -> dict:
    """Train/sample the networks, time every engine, write inference.{json,png}."""
    if not batches or min(batches) < 1:
        raise ValueError(f"batches={list(batches)}: expected batch sizes >= 1")
    if train_set.images.shape[1] != 784:
        raise ValueError(
            f"{dataset}: images have {train_set.images.shape[1]} pixels; the 784/300/300/10 nets need 784"
        )
    nets = _networks(train_set, test_set, epochs, seed, progress, wide_epochs, wide_width)
    x_test = test_set.images.numpy()
    labels = test_set.labels.numpy()
    calibration = train_set.images[:CALIBRATION_IMAGES].numpy().astype(np.float32)
    rng = np.random.default_rng(seed)
    inputs = {b: x_test[rng.choice(len(x_test), b, replace=False)] for b in batches}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [
            (n, e)
            for n in nets
            for e in ENGINES
            if (e[1] not in ("block", "block-int8") or "block" in n) and (n != WIDE or e[0] in WIDE_ENGINES)
        ]
        bar = tqdm(total=len(jobs), desc="bench inference", disable=not progress)
        for net_name in nets:
            measured = []  # (row, {threads: runner}) of this network's engines, timed together
            for engine, fmt, compute, mode, threads in [e for n, e in jobs if n == net_name]:
                row, runs = _engine(
                    nets[net_name], net_name, engine, fmt, compute, mode, threads, tmp, calibration
                )
                predicted = np.concatenate(
                    [next(iter(runs.values()))(x_test[i : i + 1000]) for i in range(0, len(x_test), 1000)]
                ).argmax(1)
                if fmt is None:
                    reference = predicted
                row["test_accuracy"] = float((predicted == labels).mean())
                row["argmax_agreement"] = float((predicted == reference).mean())  # with torch
                measured.append((row, runs))
                bar.update()
            for b in batches:
                _time_interleaved(measured, inputs[b], b, net_name == WIDE, repeats)
            rows.extend(row for row, _ in measured)
        bar.close()
    torch_acc = {n: evaluate(m, test_set)["accuracy"] for n, m in nets.items()}
    summary = {}
    b = 64 if 64 in batches else max(batches)  # the batch the targets are stated at
    dense_int8 = next(r for r in rows if r["network"] == "dense" and r["engine"] == "ort-int8")
    dense_torch = next(r for r in rows if r["network"] == "dense" and r["engine"] == "torch")
    for n in nets:
        mine = {r["engine"]: r for r in rows if r["network"] == n}
        t = {
            e: mine[e][f"median_ms_batch{b}"]
            for e in ("ort-fp32", "ort-fp32-1thread", "ort-int8")
            if e in mine
        }
        entry = {
            f"int8_speedup_vs_fp32_batch{b}": t["ort-fp32"] / t["ort-int8"],
            "int8_accuracy_delta_points": 100
            * (mine["ort-int8"]["test_accuracy"] - mine["ort-fp32"]["test_accuracy"]),
            "int8_argmax_agreement": mine["ort-int8"]["argmax_agreement"],
            "torch_accuracy": torch_acc[n],
        }
        for peer in ("quantize-dynamic", "quantize-static"):  # above 1: mcnn's int8 is faster
            entry[f"{peer.replace('-', '_')}_argmax_agreement"] = mine[f"ort-{peer}"]["argmax_agreement"]
            for bb in batches:
                entry[f"int8_speedup_vs_{peer.replace('-', '_')}_batch{bb}"] = (
                    mine[f"ort-{peer}"][f"median_ms_batch{bb}"] / mine["ort-int8"][f"median_ms_batch{bb}"]
                )
        if "ort-fp32-1thread" in t:
            entry[f"int8_speedup_vs_fp32_1thread_batch{b}"] = t["ort-fp32-1thread"] / t["ort-int8"]
        if "ort-auto" in mine:
            entry["auto_format"] = mine["ort-auto"]["chosen_format"]
            for bb in batches:
                entry[f"auto_speedup_vs_dense_int8_batch{bb}"] = (
                    dense_int8[f"median_ms_batch{bb}"] / mine["ort-auto"][f"median_ms_batch{bb}"]
                )
        if n != WIDE:
            for bb in batches:
                entry[f"torch_speedup_vs_dense_torch_batch{bb}"] = (
                    dense_torch[f"median_ms_batch{bb}"] / mine["torch"][f"median_ms_batch{bb}"]
                )
        summary[n] = entry
    summary["sampled-30pct"].update(quantization_stats(nets["sampled-30pct"]))
    result = {
        "benchmark": "inference",
        "command": command,
        "dataset": dataset,
        "epochs": epochs,
        "wide_epochs": wide_epochs,
        "wide_width": wide_width,
        "calibration_images": len(calibration),
        "machine": machine_info(),
        "threads": {"torch": torch.get_num_threads(), "ort": "default; integer engines: best of 1 and 2"},
        "summary": summary,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "inference.json")
    with atomic_open(out_dir / "inference.md", "w") as f:  # the results page's tables
        f.write(markdown_tables(result))
    _plot(rows, list(nets), batches, out_dir / "inference.png")
    return result


def markdown_tables(result: dict) -> str:
    """The results page's tables: every row (latency median / p90 in ms), then mcnn's
    int8 against ORT's quantizers (ratio > 1: mcnn faster)."""
    rows = result["rows"]
    batches = sorted(
        int(k.removeprefix("median_ms_batch")) for k in rows[0] if k.startswith("median_ms_batch")
    )
    head = "| network | engine | format | test accuracy (%) | argmax agreement (%) | file (bytes) | "
    head += " | ".join(f"batch {b}" for b in batches) + " |\n"
    lines = [head, "|" + "---|" * (6 + len(batches)) + "\n"]
    for r in rows:
        cells = [
            r["network"],
            r["engine"],
            r.get("chosen_format") or "-",
            f"{100 * r['test_accuracy']:.2f}",
            f"{100 * r['argmax_agreement']:.2f}",
            str(r["file_bytes"]) if r["file_bytes"] else "-",
        ]
        for b in batches:
            cell = f"{r[f'median_ms_batch{b}']:.3f} / {r[f'p90_ms_batch{b}']:.3f}"
            if f"threads_batch{b}" in r:
                cell += f" ({r[f'threads_batch{b}']}t)"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |\n")
    lines.append(
        "\n| network | "
        + " | ".join(
            f"vs {peer} at batch {b}" for peer in ("quantize_dynamic", "quantize_static") for b in batches
        )
        + " | argmax agreement: mcnn int8 / quantize_dynamic / quantize_static (%) |\n"
    )
    lines.append("|" + "---|" * (2 + 2 * len(batches)) + "\n")
    for net, entry in result["summary"].items():
        ratios = [
            f"{entry[f'int8_speedup_vs_{peer}_batch{b}']:.2f}x"
            for peer in ("quantize_dynamic", "quantize_static")
            for b in batches
        ]
        agree = " / ".join(
            f"{100 * entry[k]:.2f}"
            for k in (
                "int8_argmax_agreement",
                "quantize_dynamic_argmax_agreement",
                "quantize_static_argmax_agreement",
            )
        )
        lines.append(f"| {net} | " + " | ".join(ratios) + f" | {agree} |\n")
    return "".join(lines)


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
