"""``mcnn-render bench processes``: rendering throughput against process count, timed by
the renders themselves (their JSON), with ``mcnn.bench.processes``'s engine.

Configurations (on a machine of C cores): one process of 1 thread, one of C threads, and
N processes of C / N threads; every configuration renders the same image (tested). The
ranks share one film reduction per render (3 films x H x W x 3 float64), so the
projection to more machines is linear: S(N) = S(2) N / 2 (a model, not a measurement).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from mcnn.bench.processes import bar_plot, measure_configs, run_module, write_results

DEFAULT_RENDER_ARGS = ["--scene", "cornell-box", "--width", "128", "--height", "128", "--spp", "32"]


def render_throughput(procs: int, threads: int, render_args: list[str], work: Path) -> dict:
    out = work / f"render-{procs}x{threads}.exr"
    run_module(
        ["rendering.cli", "render", *render_args, "--nproc", str(procs), "--threads", str(threads)]
        + ["--no-progress", "--out", str(out)]
    )
    stats = json.loads(out.with_suffix(".json").read_text())
    return {
        "task": "render",
        "processes": procs,
        "threads_per_process": threads,
        "seconds": stats["seconds"],
        "samples_per_second": stats["samples_per_second"],
        "reduced_bytes_per_render": 3 * stats["width"] * stats["height"] * 3 * 8 if procs > 1 else 0,
    }


def render_processes_benchmark(
    nproc: int = 2,
    render_args: list[str] | None = None,
    repeats: int = 2,
    out_dir="runs/bench-render-processes",
    command: str = "",
) -> dict:
    """Rendering throughput of each configuration (the fastest of ``repeats``) and its
    speed-ups; writes render_processes.{json,csv,png}."""
    cores = os.cpu_count() or 1
    render_args = render_args or DEFAULT_RENDER_ARGS
    rows, best = measure_configs(
        lambda p, t, work: render_throughput(p, t, render_args, work), "samples_per_second", nproc, repeats
    )
    r1, rc, rn = (
        best[k]["samples_per_second"] for k in ((1, 1), (1, cores), (nproc, max(1, cores // nproc)))
    )
    summary = {
        "render_speedup_vs_1x1": rn / r1,
        "render_speedup_vs_1_process_all_threads": rn / rc,
        "render_efficiency": rn / (nproc * r1),
        "projection_model": "S(N) = S(2) N / 2 (one film reduction per render)",
        "projection": {str(n): {"render_speedup": rn / r1 * n / nproc} for n in (2, 4, 8, 16)},
    }
    csv = [{k: v for k, v in r.items() if k != "task"} for r in best.values()]
    result = write_results(
        out_dir, "render_processes", rows, best, summary, csv, {"render_args": render_args}, command
    )
    title = f"mcnn-render render: {summary['render_speedup_vs_1x1']:.2f}x over 1 process x 1 thread"
    bar_plot(best, "samples_per_second", "camera samples / s", title, Path(out_dir) / "render_processes.png")
    return result
