"""``mcnn-render bench guiding``: each guide against unguided tracing at equal spp and time."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from mcnn.bench.common import machine_info, pyplot
from mcnn.files import atomic_save_figure, atomic_write_csv, atomic_write_json

from ..driver import RenderSettings, render
from ..guiding import GUIDES, make_guide
from ..guiding import guide_options as guide_options_of
from ..image import rel_mse, rmse, srgb
from ..scene.builtin import builtin_scene
from .guiding_time import COLORS as TIME_COLORS
from .guiding_time import LABELS as TIME_LABELS
from .reference import check_benchmark_args, reference_image


def _interp_rmse_at(seconds: float, curve: list[dict]) -> float:
    """RMSE of a curve at a given time, interpolated in log-log (extrapolated at the ends)."""
    t = np.log([r["seconds"] for r in curve])
    e = np.log([r["rmse"] for r in curve])
    order = np.argsort(t)
    t, e = t[order], e[order]
    x = math.log(seconds)
    i = int(np.clip(np.searchsorted(t, x) - 1, 0, len(t) - 2))
    return float(math.exp(e[i] + (e[i + 1] - e[i]) * (x - t[i]) / (t[i + 1] - t[i])))


# the equal-time benchmark's labels and colours, its unguided row ("none") named "mis" here
LABELS = {"mis": "unguided (BSDF+NEE, MIS)", **{m: v for m, v in TIME_LABELS.items() if m != "none"}}
COLORS = {"mis": TIME_COLORS["none"], **{m: v for m, v in TIME_COLORS.items() if m != "none"}}


def guiding_benchmark(
    scenes=("cornell-box", "uplight", "door", "occluded"),
    size: int = 64,
    spps=(16, 64, 256, 1024, 4096),
    reference_spp: int = 65536,
    out_dir="runs/bench-guiding",
    progress: bool = True,
    command: str = "",
    guide_options: dict | None = None,  # method -> its options (dataclass or dict of fields)
    methods=GUIDES,
) -> dict:
    """Equal-spp and equal-time RMSE of each guide (``methods``) against unguided MIS
    path tracing (Sobol', max depth 8), every run from scratch: the guide trains in the
    render's own iterations and its time counts from the first pass to the final image.

    Equal time: each guided run's RMSE against the unguided curve read at the guided
    run's time (log-log interpolation). Writes guiding.{json,csv,png} and
    guiding_images.png (unguided | each guide | reference at equal spp).
    """
    check_benchmark_args(scenes, size, spps, reference_spp)
    for method in methods:
        if method not in GUIDES:
            raise ValueError(f"methods={list(methods)}: {method!r} is not one of {', '.join(GUIDES)}")
    # each guide's options dataclass (its own defaults where ``guide_options[method]`` is silent)
    options = {m: guide_options_of(m, (guide_options or {}).get(m)) for m in methods}
    rows, images, refs = [], {}, {}
    for scene_name in scenes:
        ref = reference_image(scene_name, size, reference_spp, progress)
        refs[scene_name] = ref
        scene = builtin_scene(scene_name)
        for method in ("mis", *methods):
            for spp in spps:
                guide = None if method == "mis" else make_guide(method, scene, options[method])
                r = render(scene, RenderSettings(width=size, height=size, spp=spp, seed=1), guide=guide)
                img = r.image.float().numpy()
                images[(scene_name, method, spp)] = img
                stats = guide.stats() if guide else {}
                rows.append(
                    {
                        "scene": scene_name,
                        "method": method,
                        "spp": spp,
                        "seconds": r.stats["seconds"],
                        "rmse": rmse(img, ref),
                        "rel_mse": rel_mse(img, ref),
                        "samples_per_second": r.stats["samples_per_second"],
                        "zero_contribution_fraction": r.stats["zero_contribution_fraction"],
                        "mean_path_length": r.stats["mean_path_length"],
                        "iterations": len(r.stats["iterations"]),
                        "guide_cells": stats.get("cells", 0),
                        "guide_bytes": stats.get("bytes", 0),
                    }
                )
    summary = {}
    for scene_name in scenes:
        plain = [r for r in rows if r["scene"] == scene_name and r["method"] == "mis"]
        by_spp = {r["spp"]: r for r in plain}
        summary[scene_name] = {}
        for method in methods:
            guided = [r for r in rows if r["scene"] == scene_name and r["method"] == method]
            summary[scene_name][method] = {
                "equal_spp_rmse_ratio": {str(g["spp"]): g["rmse"] / by_spp[g["spp"]]["rmse"] for g in guided},
                "equal_time_rmse_ratio": {
                    str(g["spp"]): g["rmse"] / _interp_rmse_at(g["seconds"], plain) for g in guided
                },
                "zero_contribution_ratio": {
                    str(g["spp"]): g["zero_contribution_fraction"]
                    / max(by_spp[g["spp"]]["zero_contribution_fraction"], 1e-12)
                    for g in guided
                },
                "time_per_sample_ratio": {
                    str(g["spp"]): by_spp[g["spp"]]["samples_per_second"] / g["samples_per_second"]
                    for g in guided
                },
                "guide_bytes": {str(g["spp"]): g["guide_bytes"] for g in guided},
            }
    result = {
        "benchmark": "guiding",
        "command": command,
        "size": size,
        "reference_spp": reference_spp,
        "reference": "MIS path tracing, independent sampler, seed 12345",
        "methods": ["mis", *methods],
        "guide": {m: dataclasses.asdict(o) for m, o in options.items()},
        "machine": machine_info(),
        "summary": summary,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "guiding.json")
    atomic_write_csv(rows, out_dir / "guiding.csv")
    _plot_guiding(rows, scenes, ("mis", *methods), out_dir / "guiding.png")
    side_spp = 1024 if 1024 in spps else spps[len(spps) // 2]
    _side_by_side(images, refs, scenes, ("mis", *methods), side_spp, out_dir / "guiding_images.png")
    return result


def _plot_guiding(rows, scenes, methods, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(len(scenes), 3, figsize=(14, 4 * len(scenes)), squeeze=False)
    for i, scene in enumerate(scenes):
        for method in methods:
            mine = [r for r in rows if (r["scene"], r["method"]) == (scene, method)]
            style = {"marker": "o", "ms": 3, "color": COLORS[method], "label": LABELS[method]}
            axes[i][0].plot([r["spp"] for r in mine], [r["rmse"] for r in mine], **style)
            axes[i][1].plot([r["seconds"] for r in mine], [r["rmse"] for r in mine], **style)
            axes[i][2].plot(
                [r["spp"] for r in mine], [100 * r["zero_contribution_fraction"] for r in mine], **style
            )
        for ax, xlabel, ylabel in zip(
            axes[i],
            ("samples per pixel", "seconds (training included)", "samples per pixel"),
            ("RMSE vs reference", "RMSE vs reference", "zero-contribution paths (%)"),
        ):
            ax.set_xscale("log")
            if ylabel.startswith("RMSE"):
                ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.set_title(scene)
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=8)
    atomic_save_figure(fig, path)
    plt.close(fig)


def _side_by_side(images, refs, scenes, methods, spp: int, path: Path) -> None:
    """Unguided | each guide | reference per scene, each exposed so the reference's 99th
    percentile maps to white."""
    plt = pyplot()
    cols = len(methods) + 1
    fig, axes = plt.subplots(len(scenes), cols, figsize=(3 * cols, 3.2 * len(scenes)), squeeze=False)
    for i, scene in enumerate(scenes):
        ref = refs[scene]
        exposure = 1.0 / max(float(np.percentile(ref, 99)), 1e-6)
        panels = [(images[(scene, m, spp)], f"{LABELS[m]}, {spp} spp") for m in methods] + [
            (ref, "reference")
        ]
        for ax, (img, title) in zip(axes[i], panels):
            ax.imshow(srgb(img, exposure), interpolation="nearest")
            ax.set_title(f"{scene}: {title}" if ax is axes[i][0] else title, fontsize=7)
            ax.axis("off")
    atomic_save_figure(fig, path)
    plt.close(fig)
