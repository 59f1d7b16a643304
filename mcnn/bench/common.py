"""Shared helpers of the benchmarks: machine facts, the timer, the plotting backend."""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..cpu import cpu_isa


def machine_info() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        **cpu_isa(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),  # mcnn.threads
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


@dataclass(frozen=True)
class Timing:
    """Wall times of repeated calls of one function (after warm-up), and its last result."""

    times_ms: tuple[float, ...]
    result: Any = None

    @property
    def median_ms(self) -> float:
        return statistics.median(self.times_ms)

    @property
    def p90_ms(self) -> float:
        return float(np.percentile(self.times_ms, 90))

    @property
    def seconds(self) -> float:
        """Total wall time of the timed calls in seconds."""
        return sum(self.times_ms) / 1e3


def timing(fn, repeats: int = 1, warmup: int = 0) -> Timing:
    """Time ``repeats`` calls of ``fn()`` after ``warmup`` untimed ones (the one timer of mcnn)."""
    if repeats < 1:
        raise ValueError(f"repeats={repeats}: need at least one timed call")
    for _ in range(warmup):
        fn()
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return Timing(tuple(times), result)


def loglog_slope(x, y) -> float | None:
    """Least-squares slope of log y against log x over the pairs with x, y > 0 (None if < 2)."""
    pts = [(math.log(a), math.log(b)) for a, b in zip(x, y) if a and b and a > 0 and b > 0]
    if len(pts) < 2:
        return None
    return float(np.polyfit([p[0] for p in pts], [p[1] for p in pts], 1)[0])


@torch.no_grad()
def inference_latency(model, in_features: int, batch: int, repeats: int) -> float:
    model.eval()
    x = torch.rand(batch, in_features, generator=torch.Generator().manual_seed(0))
    return timing(lambda: model(x), repeats, warmup=3).median_ms


def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def reset_peak_rss() -> int:
    """This process's resident set now (bytes), after resetting its peak to it (Linux's
    ``/proc/self/clear_refs`` "5", since 4.0), so ``peak_rss()`` then measures what comes after;
    elsewhere the peak is not reset (``ru_maxrss`` keeps the process's whole history)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _proc_status_kb("VmRSS") * 1024
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def peak_rss() -> int:
    """This process's peak resident set (bytes) since start or the last ``reset_peak_rss``."""
    try:
        return _proc_status_kb("VmHWM") * 1024
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _proc_status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise OSError(f"/proc/self/status has no {key}")
