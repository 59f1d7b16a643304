"""Throughput against process count: ``mcnn train`` with 1 and N ranks, timed by the runs
themselves (``metrics.json``), so start-up and data loading are left out and what is
compared is the work the ranks share. ``measure_configs`` and ``bar_plot`` are the
engine any console script's runs can use (``mcnn-render bench processes`` times renders
with them).

Configurations (on a machine of C cores): one process of 1 thread, one process of C
threads, and N processes of C / N threads each; training runs the same global batch
and seed, so the N-rank run computes the same steps (tested to float tolerance).

Projection to more machines (a model, not a measurement): a training step of one rank
costs T_1 / N of compute plus a ring all-reduce of the gradient bytes G, which moves
2 (N - 1) / N G bytes per rank, so T_N = T_1 / N + c (N - 1) / N with c fitted at N = 2
(c = 2 (T_2 - T_1 / 2)), and the speed-up is S(N) = T_1 / T_N.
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


def run_module(argv: list[str]) -> None:
    """``python -m argv...``; a failure is a RuntimeError with the end of its stderr."""
    result = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(argv[:3])} failed: {result.stderr.strip()[-1500:]}")


def configs(cores: int, nproc: int) -> list[tuple[int, int]]:
    """(processes, threads per process) to compare."""
    return list(dict.fromkeys([(1, 1), (1, cores), (nproc, max(1, cores // nproc))]))


def measure_configs(measure, speed_key: str, nproc: int, repeats: int) -> tuple[list[dict], dict]:
    """Every configuration ``repeats`` times (interleaved): ``measure(procs, threads, work)``
    -> a row; returns (all rows, the fastest row of each (processes, threads) by ``speed_key``)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(repeats):
            for procs, threads in configs(os.cpu_count() or 1, nproc):
                rows.append({**measure(procs, threads, Path(tmp) / str(repeat)), "repeat": repeat})
    best = {}
    for row in rows:
        key = (row["processes"], row["threads_per_process"])
        if key not in best or row[speed_key] > best[key][speed_key]:
            best[key] = row
    return rows, best


def bar_plot(best: dict, key: str, unit: str, title: str, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    rows = list(best.values())
    labels = [f"{r['processes']} proc x {r['threads_per_process']} thr" for r in rows]
    ax.bar(labels, [r[key] for r in rows], color=["#999", "#69c", "#c63"][: len(rows)])
    ax.set_ylabel(unit)
    ax.set_title(title)
    fig.tight_layout()
    atomic_save_figure(fig, path)


def write_results(out_dir, stem: str, rows, best: dict, summary: dict, csv: list, extra: dict, command: str):
    """``STEM.json`` (command, machine, ``extra``, every row, the best of each configuration,
    the summary) and ``STEM.csv`` (``csv``) in ``out_dir``; returns the JSON's dict."""
    result = {
        "command": command,
        "machine": machine_info(),
        **extra,
        "rows": rows,
        "best": list(best.values()),
        "summary": summary,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / f"{stem}.json")
    atomic_write_csv(csv, out_dir / f"{stem}.csv")
    return result


def train_throughput(procs: int, threads: int, train_args: list[str], work: Path) -> dict:
    out = work / f"train-{procs}x{threads}"
    run_module(
        ["mcnn.cli", "train", *train_args, "--nproc", str(procs), "--threads", str(threads)]
        + ["--out", str(out)]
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


def processes_benchmark(
    nproc: int = 2,
    train_args: list[str] | None = None,
    repeats: int = 2,
    out_dir="runs/bench-processes",
    command: str = "",
) -> dict:
    """Training throughput of each configuration (the fastest of ``repeats``), its
    speed-ups and the projection to more ranks; writes processes.{json,csv,png}."""
    cores = os.cpu_count() or 1
    train_args = train_args or ["--dataset", "fashion-mnist", "--epochs", "2", "--no-progress"]
    rows, best = measure_configs(
        lambda p, t, work: train_throughput(p, t, train_args, work), "examples_per_second", nproc, repeats
    )
    threads = max(1, cores // nproc)
    t1, tc, tn = (best[k]["epoch_seconds"] for k in ((1, 1), (1, cores), (nproc, threads)))
    comm = max(tn - t1 / nproc, 0.0) / ((nproc - 1) / nproc)  # c of T_N = T_1 / N + c (N - 1) / N
    summary = {
        "train_speedup_vs_1x1": t1 / tn,
        "train_speedup_vs_1_process_all_threads": tc / tn,
        "train_efficiency": t1 / (nproc * tn),
        "train_communication_seconds_per_epoch": tn - t1 / nproc,
        "projection_model": "T_N = T_1 / N + c (N - 1) / N with c fitted at N = 2 (ring all-reduce volume)",
        "projection": {str(n): {"train_speedup": t1 / (t1 / n + comm * (n - 1) / n)} for n in (2, 4, 8, 16)},
    }
    csv = [
        {
            k: r[k]
            for k in (
                "processes",
                "threads_per_process",
                "epoch_seconds",
                "examples_per_second",
                "allreduce_bytes_per_step",
            )
        }
        for r in best.values()
    ]
    title = f"mcnn train: {summary['train_speedup_vs_1x1']:.2f}x over 1 process x 1 thread"
    extra = {"train_args": train_args}
    result = write_results(out_dir, "processes", rows, best, summary, csv, extra, command)
    bar_plot(best, "examples_per_second", "training examples / s", title, Path(out_dir) / "processes.png")
    return result
