"""``mcnn-render bench convergence``: RMSE against spp and time per sampler and strategy."""

from __future__ import annotations

import math
import resource
from pathlib import Path

from mcnn.bench.common import loglog_slope, machine_info, pyplot
from mcnn.files import atomic_save_figure, atomic_write_json

from ..driver import RenderSettings, render
from ..image import rel_mse, rmse
from ..scene.builtin import builtin_scene
from .reference import check_benchmark_args, reference_image


def convergence_benchmark(
    scenes=("cornell-box", "occluded"),
    size: int = 64,
    spps=(1, 4, 16, 64, 256),
    reference_spp: int = 4096,
    out_dir="runs/bench-convergence",
    progress: bool = True,
    command: str = "",
    peer: bool = True,
    peer_size: int = 256,
    peer_spps=(4, 16, 64),
    peer_reference_spp: int = 2048,
    memory_size: int = 1024,
    memory_spp: int = 256,
    sampler_scenes=("cornell-box", "door", "boxes"),
    sampler_size: int = 256,
    sampler_spps=(16, 64, 256, 1024),
    sampler_reference_spp: int = 2048,
    budgets=(1.0, 4.0, 16.0),
    profile_scenes=("cornell-box", "boxes"),
) -> dict:
    """RMSE against spp and time per sampler and strategy; with ``peer``, the tracer
    against Mitsuba 3 (when installed): on the Cornell box, and every sampler of both at
    equal spp and equal time on ``sampler_scenes`` (``rendering.bench.samplers``; none:
    skipped), its BVH, the per-stage profile of the compiled core on ``profile_scenes``,
    guiding overhead and peak memory (``rendering.bench.tracer``)."""
    check_benchmark_args(scenes, size, spps, reference_spp)
    if sampler_scenes:
        check_benchmark_args(sampler_scenes, sampler_size, sampler_spps, sampler_reference_spp)
    if not budgets or min(budgets) <= 0:
        raise ValueError(f"budgets={list(budgets)}: need at least one time budget > 0 seconds")
    rows = []
    for scene in scenes:
        ref = reference_image(scene, size, reference_spp, progress)
        for sampler in ("independent", "sobol"):
            for strategy in ("bsdf", "nee", "mis"):
                for spp in spps:
                    r = render(
                        builtin_scene(scene),
                        RenderSettings(
                            width=size, height=size, spp=spp, strategy=strategy, sampler=sampler, seed=1
                        ),
                    )
                    img = r.image.float().numpy()
                    rows.append(
                        {
                            "scene": scene,
                            "sampler": sampler,
                            "strategy": strategy,
                            "spp": spp,
                            "seconds": r.stats["seconds"],
                            "rmse": rmse(img, ref),
                            "rel_mse": rel_mse(img, ref),
                            "samples_per_second": r.stats["samples_per_second"],
                            "zero_contribution_fraction": r.stats["zero_contribution_fraction"],
                            "mean_path_length": r.stats["mean_path_length"],
                        }
                    )
    summary = {"slopes": {}}
    for scene in scenes:
        for sampler in ("independent", "sobol"):
            for strategy in ("bsdf", "nee", "mis"):
                mine = [
                    r for r in rows if (r["scene"], r["sampler"], r["strategy"]) == (scene, sampler, strategy)
                ]
                summary["slopes"][f"{scene}/{sampler}/{strategy}"] = loglog_slope(
                    [r["spp"] for r in mine], [r["rmse"] for r in mine]
                )
    by = {(r["scene"], r["sampler"], r["strategy"], r["spp"]): r["rmse"] for r in rows}
    summary["sobol_below_independent_cornell_mis"] = {
        str(s): by[("cornell-box", "sobol", "mis", s)] < by[("cornell-box", "independent", "mis", s)]
        for s in spps
        if s >= 16 and "cornell-box" in scenes
    }
    throughput = render(builtin_scene("cornell-box"), RenderSettings(width=256, height=256, spp=4))
    summary["throughput_cornell_256"] = {
        k: throughput.stats[k] for k in ("samples_per_second", "rays_per_second", "seconds", "spp")
    }
    summary["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {
        "benchmark": "render_convergence",
        "command": command,
        "size": size,
        "reference_spp": reference_spp,
        "machine": machine_info(),
        "summary": summary,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if peer:
        from . import tracer

        peer_rows, peer_summary = tracer.peer_comparison(
            peer_size, peer_spps, peer_reference_spp, progress=progress
        )
        result["peer"] = {"rows": peer_rows, "summary": peer_summary}
        if sampler_scenes:
            from . import samplers

            sampler_rows, sampler_summary = samplers.sampler_comparison(
                sampler_scenes,
                sampler_size,
                sampler_spps,
                sampler_reference_spp,
                budgets=budgets,
                progress=progress,
            )
            result["samplers"] = {"rows": sampler_rows, "summary": sampler_summary}
            samplers.plot(sampler_rows, out_dir / "render_samplers.png")
        result["profile"] = [tracer.stage_profile(scene) for scene in profile_scenes]
        result["bvh"] = tracer.bvh_scaling(peer_size)
        result["guiding_overhead"] = tracer.guiding_overhead()
        if memory_size:
            result["memory"] = tracer.peak_memory(memory_size, memory_spp)
        _plot_peer(peer_rows, out_dir / "render_peer.png")
    atomic_write_json(result, out_dir / "render_convergence.json")
    _plot(rows, scenes, out_dir / "render_convergence.png")
    return result


def _plot_peer(rows, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name in dict.fromkeys(r["renderer"] for r in rows):
        mine = sorted((r for r in rows if r["renderer"] == name), key=lambda r: r["spp"])
        axes[0].plot([r["seconds"] for r in mine], [r["rmse"] for r in mine], marker="o", label=name)
        axes[1].plot(
            [r["spp"] for r in mine], [r["samples_per_second"] / 1e6 for r in mine], marker="o", label=name
        )
    axes[0].set_xscale("log")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("seconds")
    axes[0].set_ylabel("RMSE vs reference")
    axes[1].set_xscale("log")
    axes[1].set_xlabel("samples per pixel")
    axes[1].set_ylabel("M samples / s")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle("Cornell box 256x256, Mitsuba max_depth 8 (ours 7): mcnn against Mitsuba 3 LLVM")
    atomic_save_figure(fig, path)
    plt.close(fig)


def _plot(rows, scenes, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(len(scenes), 2, figsize=(10, 4 * len(scenes)), squeeze=False)
    for i, scene in enumerate(scenes):
        for sampler, style in (("independent", "--"), ("sobol", "-")):
            for strategy, color in (("bsdf", "C0"), ("nee", "C1"), ("mis", "C2")):
                mine = [
                    r for r in rows if (r["scene"], r["sampler"], r["strategy"]) == (scene, sampler, strategy)
                ]
                label = f"{sampler} {strategy}"
                axes[i][0].plot(
                    [r["spp"] for r in mine],
                    [r["rmse"] for r in mine],
                    style,
                    color=color,
                    marker="o",
                    ms=3,
                    label=label,
                )
                axes[i][1].plot(
                    [r["seconds"] for r in mine],
                    [r["rmse"] for r in mine],
                    style,
                    color=color,
                    marker="o",
                    ms=3,
                    label=label,
                )
        for ax, xlabel in zip(axes[i], ("samples per pixel", "seconds")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("RMSE vs reference")
            ax.set_title(scene)
            ax.grid(alpha=0.3, which="both")
        spps = sorted({r["spp"] for r in rows})
        base = [
            r["rmse"]
            for r in rows
            if (r["scene"], r["sampler"], r["strategy"], r["spp"]) == (scene, "independent", "mis", spps[0])
        ][0]
        axes[i][0].plot(
            spps, [base * math.sqrt(spps[0] / s) for s in spps], ":", color="gray", label="slope -1/2"
        )
        axes[i][0].legend(fontsize=7)
    atomic_save_figure(fig, path)
    plt.close(fig)
