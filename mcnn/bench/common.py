"""Shared helpers of the benchmarks: machine facts, robust timing, atomic writers."""
from __future__ import annotations

import csv
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from ..atomic import atomic_open
def machine_info() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def timings_ms(fn, repeats: int, warmup: int = 3) -> list[float]:
    """Wall times of ``repeats`` calls of ``fn()`` in milliseconds, after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return times


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    """Median wall time of ``fn()`` in milliseconds."""
    return statistics.median(timings_ms(fn, repeats, warmup))


@torch.no_grad()
def inference_latency(model, in_features: int, batch: int, repeats: int) -> float:
    model.eval()
    x = torch.rand(batch, in_features, generator=torch.Generator().manual_seed(0))
    return median_ms(lambda: model(x), repeats)


def write_csv(rows: list[dict], path: Path) -> None:
    with atomic_open(path, "w") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def save_figure(fig, path: Path) -> None:
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format=Path(path).suffix.lstrip("."), dpi=120, bbox_inches="tight")




def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
