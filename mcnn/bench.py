"""Benchmarks that write JSON/CSV plus a PNG plot under ``benchmarks/``.

* ``accuracy_vs_paths``: test accuracy (mean and std over seeds) of path networks
  against paths per input, with nnz, training seconds per epoch and inference
  latency (batch 1 and 256), next to the dense baseline (after Keller, SIGGRAPH 2018,
  and Keller & Van keirsbilck, MCQMC 2020).
* ``kernel_crossover``: one PathLinear training step (forward + backward) with the
  CSR kernel against the dense-masked kernel over densities, which sets the
  crossover densities in ``mcnn.layers``.
"""
from __future__ import annotations

import csv
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from .layers import PathLinear
from .topology import EdgeSet
from .models import build_model
from .train import TrainConfig, atomic_write_json, train


def machine_info() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    """Median wall time of ``fn()`` in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


@torch.no_grad()
def inference_latency(model, in_features: int, batch: int, repeats: int) -> float:
    model.eval()
    x = torch.rand(batch, in_features, generator=torch.Generator().manual_seed(0))
    return median_ms(lambda: model(x), repeats)


def _write_csv(rows: list[dict], path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _save_figure(fig, path: Path) -> None:
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)


def accuracy_vs_paths(train_set, test_set, *, dataset: str, sizes=(784, 300, 300, 10),
                      paths_per_input=(10, 20, 50, 100, 200, 300),
                      walks=("sobol", "uniform", "dense"), seeds: int = 3,
                      config: TrainConfig | None = None, out_dir="benchmarks",
                      progress: bool = True, command: str = "") -> dict:
    """Train every (walk, paths per input, seed) and write accuracy_vs_paths.{json,csv,png}."""
    config = config or TrainConfig()
    mean, std = float(train_set.images.mean()), float(train_set.images.std())
    jobs = [(walk, None if walk == "dense" else k, seed)
            for seed in range(seeds) for walk in walks
            for k in ([None] if walk == "dense" else paths_per_input)]
    runs = []
    for walk, k, seed in tqdm(jobs, desc="bench paths", disable=not progress):
        model_config = {"sizes": list(sizes), "walk": walk, "paths_per_input": k, "seed": seed,
                        "input_mean": mean, "input_std": std}
        model = build_model(model_config)
        cfg = TrainConfig(**{**config.__dict__, "seed": seed, "progress": False})
        metrics = train(model, train_set, test_set, cfg, model_config=model_config, dataset=dataset)
        runs.append({
            "walk": walk, "paths_per_input": k, "seed": seed,
            "num_paths": model.paths.num_paths if model.paths is not None else None,
            "test_accuracy": metrics["test_accuracy"], "nnz": metrics["nnz"],
            "density": metrics["density"],
            "seconds_per_epoch": metrics["train_seconds"] / max(metrics["epochs"], 1),
            "latency_ms_batch1": inference_latency(model, sizes[0], 1, 300),
            "latency_ms_batch256": inference_latency(model, sizes[0], 256, 50),
            "kernels": [layer["kernel"] for layer in metrics["layers"]],
        })
    summary = _summarise(runs)
    result = {"benchmark": "accuracy_vs_paths", "command": command, "dataset": dataset,
              "sizes": list(sizes), "seeds": seeds, "train_config": config.__dict__,
              "machine": machine_info(), "summary": summary, "runs": runs}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "accuracy_vs_paths.json")
    _write_csv(summary, out_dir / "accuracy_vs_paths.csv")
    _plot_accuracy_vs_paths(summary, dataset, sizes, out_dir / "accuracy_vs_paths.png")
    return result


def _summarise(runs: list[dict]) -> list[dict]:
    groups: dict = {}
    for run in runs:
        groups.setdefault((run["walk"], run["paths_per_input"]), []).append(run)
    rows = []
    for (walk, k), group in groups.items():
        acc = [r["test_accuracy"] for r in group]
        rows.append({
            "walk": walk, "paths_per_input": k, "seeds": len(group),
            "accuracy_mean": statistics.fmean(acc),
            "accuracy_std": statistics.stdev(acc) if len(acc) > 1 else 0.0,
            "nnz": round(statistics.fmean(r["nnz"] for r in group)),
            "density": statistics.fmean(r["density"] for r in group),
            "seconds_per_epoch": statistics.median(r["seconds_per_epoch"] for r in group),
            "latency_ms_batch1": statistics.median(r["latency_ms_batch1"] for r in group),
            "latency_ms_batch256": statistics.median(r["latency_ms_batch256"] for r in group),
        })
    return rows


def _plot_accuracy_vs_paths(summary, dataset, sizes, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_paths, ax_time) = plt.subplots(1, 2, figsize=(11, 4.2))
    for walk in dict.fromkeys(r["walk"] for r in summary):
        rows = sorted((r for r in summary if r["walk"] == walk),
                      key=lambda r: r["paths_per_input"] or 0)
        acc = [100 * r["accuracy_mean"] for r in rows]
        err = [100 * r["accuracy_std"] for r in rows]
        secs = [r["seconds_per_epoch"] for r in rows]
        if walk == "dense":
            ax_paths.axhline(acc[0], color="k", ls="--", label=f"dense ({acc[0]:.2f} %)")
            ax_paths.axhspan(acc[0] - err[0], acc[0] + err[0], color="k", alpha=0.1)
            ax_time.errorbar(secs, acc, yerr=err, fmt="ks", label="dense")
            continue
        ks = [r["paths_per_input"] for r in rows]
        ax_paths.errorbar(ks, acc, yerr=err, marker="o", capsize=3, label=walk)
        ax_time.errorbar(secs, acc, yerr=err, marker="o", capsize=3, label=walk)
        for k, s, a in zip(ks, secs, acc):
            ax_time.annotate(str(k), (s, a), textcoords="offset points", xytext=(3, -10), fontsize=7)
    ax_paths.set_xscale("log")
    ax_paths.set_xlabel("paths per input")
    ax_time.set_xlabel("training seconds per epoch (median)")
    for ax in (ax_paths, ax_time):
        ax.set_ylabel("test accuracy (%)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"{dataset}, {'/'.join(map(str, sizes))}: accuracy against paths and time")
    _save_figure(fig, path)
    plt.close(fig)


def kernel_crossover(shapes=((784, 300), (4096, 4096)),
                     densities=(0.01, 0.03, 0.1, 0.2, 0.3, 0.5), batch: int = 128,
                     repeats: int = 15, out_dir="benchmarks", progress: bool = True,
                     command: str = "") -> dict:
    """Time one training step of PathLinear per kernel; write kernels.{json,csv,png}."""
    rows = []
    jobs = [(shape, d) for shape in shapes for d in densities]
    for (n_in, n_out), density in tqdm(jobs, desc="bench kernels", disable=not progress):
        g = torch.Generator().manual_seed(0)
        nnz = max(1, int(density * n_in * n_out))
        flat = torch.randperm(n_in * n_out, generator=g)[:nnz]
        edges = EdgeSet.from_pairs(flat // n_in, flat % n_in, n_in, n_out)
        x = torch.randn(batch, n_in, generator=g)
        row = {"in_features": n_in, "out_features": n_out, "density": density, "batch": batch}
        for kernel in ("csr", "dense"):
            layer = PathLinear(n_in, n_out, edges, kernel=kernel, generator=g)

            def step():
                layer.zero_grad(set_to_none=True)
                layer(x).square().mean().backward()

            row[f"{kernel}_ms"] = median_ms(step, repeats)
        row["dense_over_csr"] = row["dense_ms"] / row["csr_ms"]
        rows.append(row)
    crossover = {}
    for n_in, n_out in shapes:
        mine = [r for r in rows if (r["in_features"], r["out_features"]) == (n_in, n_out)]
        slower = [r["density"] for r in mine if r["csr_ms"] > r["dense_ms"]]
        crossover[f"{n_in}x{n_out}"] = min(slower) if slower else None
    result = {"benchmark": "kernels", "command": command, "machine": machine_info(),
              "crossover_density": crossover, "rows": rows}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "kernels.json")
    _write_csv(rows, out_dir / "kernels.csv")
    _plot_kernels(rows, shapes, batch, out_dir / "kernels.png")
    return result


def _plot_kernels(rows, shapes, batch, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for n_in, n_out in shapes:
        mine = [r for r in rows if (r["in_features"], r["out_features"]) == (n_in, n_out)]
        d = [100 * r["density"] for r in mine]
        line, = ax.plot(d, [r["csr_ms"] for r in mine], "o-", label=f"csr {n_in}x{n_out}")
        ax.plot(d, [r["dense_ms"] for r in mine], "s--", color=line.get_color(),
                label=f"dense-masked {n_in}x{n_out}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("density (% of dense weights)")
    ax.set_ylabel(f"training step, batch {batch} (ms, median)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("PathLinear kernels: forward + backward")
    _save_figure(fig, path)
    plt.close(fig)
