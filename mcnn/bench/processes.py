"""Throughput against process count: ``mcnn train`` and ``mcnn-render render`` with 1 and 2
ranks, timed by the runs themselves (``metrics.json`` / the render's JSON), so start-up and
data loading are left out and what is compared is the work the ranks share.

Configurations (on a machine of C cores): one process of 1 thread, one process of C
threads, and N processes of C / N threads each. Training: the same global batch and seed,
so the N-rank run computes the same steps (tested to float tolerance); rendering: the same
image (tested). The rendering half runs the ``mcnn-render`` console script in a
subprocess (mcnn never imports the rendering client).

Projection to more machines (a model, not a measurement): a training step of one rank
costs T_1 / N of compute plus a ring all-reduce of the gradient bytes G, which moves
2 (N - 1) / N G bytes per rank, so T_N = T_1 / N + c (N - 1) / N with c fitted at N = 2
(c = 2 (T_2 - T_1 / 2)), and the speed-up is S(N) = T_1 / T_N. Rendering shares only one
film reduction per render (3 films x H x W x 3 float64), so its model is linear:
S(N) = S(2) N / 2.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from ..files import atomic_save_figure, atomic_write_csv, atomic_write_json
from .common import machine_info, pyplot


def _run(argv: list[str]) -> None:
    result = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(argv[:3])} failed: {result.stderr.strip()[-1500:]}")


def _configs(cores: int, nproc: int) -> list[tuple[int, int]]:
    """(processes, threads per process) to compare."""
    configs = [(1, 1), (1, cores), (nproc, max(1, cores // nproc))]
    return list(dict.fromkeys(configs))


def train_throughput(procs: int, threads: int, train_args: list[str], work: Path) -> dict:
    out = work / f"train-{procs}x{threads}"
    _run(
        [
            "mcnn.cli",
            "train",
            *train_args,
            "--nproc",
            str(procs),
            "--threads",
            str(threads),
            "--out",
            str(out),
        ]
    )
    metrics = json.loads((out / "metrics.json").read_text())
    last = metrics["history"][-1]  # the last epoch: after warm-up
    return {
        "task": "train",
        "processes": procs,
        "threads_per_process": threads,
        "epoch_seconds": last["seconds"],
        "examples_per_second": sum(last["rank_examples_per_second"]),
        "test_accuracy": metrics["test_accuracy"],
        "allreduce_bytes_per_step": metrics["allreduce_bytes_per_step"],
        "rank_examples_per_second": metrics["rank_examples_per_second"],
    }


def render_throughput(procs: int, threads: int, render_args: list[str], work: Path) -> dict:
    out = work / f"render-{procs}x{threads}.exr"
    _run(
        ["rendering.cli", "render", *render_args, "--nproc", str(procs), "--threads", str(threads)]
        + ["--no-progress", "--out", str(out)]
    )
    stats = json.loads(out.with_suffix(".json").read_text())
    film_bytes = 3 * stats["width"] * stats["height"] * 3 * 8 if procs > 1 else 0
    return {
        "task": "render",
        "processes": procs,
        "threads_per_process": threads,
        "seconds": stats["seconds"],
        "samples_per_second": stats["samples_per_second"],
        "reduced_bytes_per_render": film_bytes,
    }


def processes_benchmark(
    nproc: int = 2,
    train_args: list[str] | None = None,
    render_args: list[str] | None = None,
    repeats: int = 2,
    out_dir="benchmarks",
    command: str = "",
) -> dict:
    """Measure every configuration ``repeats`` times (interleaved) and keep the fastest."""
    cores = os.cpu_count() or 1
    train_args = train_args or ["--dataset", "fashion-mnist", "--epochs", "2", "--no-progress"]
    render_args = render_args or [
        "--scene",
        "cornell-box",
        "--width",
        "128",
        "--height",
        "128",
        "--spp",
        "32",
    ]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(repeats):
            for procs, threads in _configs(cores, nproc):
                work = Path(tmp) / str(repeat)
                rows.append({**train_throughput(procs, threads, train_args, work), "repeat": repeat})
                rows.append({**render_throughput(procs, threads, render_args, work), "repeat": repeat})
    best = {}
    for row in rows:
        key = (row["task"], row["processes"], row["threads_per_process"])
        if key not in best or _speed(row) > _speed(best[key]):
            best[key] = row
    summary = _summary(best, cores, nproc)
    result = {
        "command": command,
        "machine": machine_info(),
        "train_args": train_args,
        "render_args": render_args,
        "rows": rows,
        "best": list(best.values()),
        "summary": summary,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "processes.json")
    atomic_write_csv([_csv_row(r) for r in best.values()], out_dir / "processes.csv")
    _plot(best, summary, out_dir / "processes.png")
    return result


def _csv_row(row: dict) -> dict:
    train = row["task"] == "train"
    return {
        "task": row["task"],
        "processes": row["processes"],
        "threads_per_process": row["threads_per_process"],
        "seconds": row["epoch_seconds"] if train else row["seconds"],
        "throughput": _speed(row),
        "unit": "training examples/s" if train else "camera samples/s",
        "communicated_bytes": row["allreduce_bytes_per_step"] if train else row["reduced_bytes_per_render"],
        "per": "step" if train else "render",
    }


def _speed(row: dict) -> float:
    return row["examples_per_second"] if row["task"] == "train" else row["samples_per_second"]


def _summary(best: dict, cores: int, nproc: int) -> dict:
    threads = max(1, cores // nproc)
    t1 = best[("train", 1, 1)]["epoch_seconds"]
    tc = best[("train", 1, cores)]["epoch_seconds"]
    tn = best[("train", nproc, threads)]["epoch_seconds"]
    r1 = best[("render", 1, 1)]["samples_per_second"]
    rc = best[("render", 1, cores)]["samples_per_second"]
    rn = best[("render", nproc, threads)]["samples_per_second"]
    comm = max(tn - t1 / nproc, 0.0) / ((nproc - 1) / nproc)  # c of T_N = T_1 / N + c (N - 1) / N
    projection = {
        str(n): {"train_speedup": t1 / (t1 / n + comm * (n - 1) / n), "render_speedup": rn / r1 * n / nproc}
        for n in (2, 4, 8, 16)
    }
    return {
        "train_speedup_vs_1x1": t1 / tn,
        "train_speedup_vs_1_process_all_threads": tc / tn,
        "train_efficiency": t1 / (nproc * tn),
        "render_speedup_vs_1x1": rn / r1,
        "render_speedup_vs_1_process_all_threads": rn / rc,
        "render_efficiency": rn / (nproc * r1),
        "train_communication_seconds_per_epoch": tn - t1 / nproc,
        "projection_model": (
            "train: T_N = T_1 / N + c (N - 1) / N with c fitted at N = 2 (ring all-reduce volume); "
            "render: S(N) = S(2) N / 2 (one film reduction per render)"
        ),
        "projection": projection,
    }


def _plot(best: dict, summary: dict, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, task, key, unit in (
        (axes[0], "train", "examples_per_second", "training examples / s"),
        (axes[1], "render", "samples_per_second", "camera samples / s"),
    ):
        rows = [r for (t, _, _), r in best.items() if t == task]
        labels = [f"{r['processes']} proc x {r['threads_per_process']} thr" for r in rows]
        ax.bar(labels, [r[key] for r in rows], color=["#999", "#69c", "#c63"][: len(rows)])
        ax.set_ylabel(unit)
        ax.set_title(task)
    fig.suptitle(
        f"processes: train {summary['train_speedup_vs_1x1']:.2f}x, render "
        f"{summary['render_speedup_vs_1x1']:.2f}x over 1 process x 1 thread"
    )
    fig.tight_layout()
    atomic_save_figure(fig, path)
