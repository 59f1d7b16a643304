"""Every sampler's error at equal spp and at equal time, ours and Mitsuba 3's, on the same
scenes, for ``mcnn-render bench convergence``.

Renderers: our compiled core with the Owen-scrambled Sobol' sampler (the default), with
the independent sampler, and with Sobol' and Mitsuba's roulette depth (``rr_depth`` 5
bounces, ours is 3: it tells the roulette's share of our error per sample); Mitsuba 3
LLVM (``mitsuba_peer``, the same scene exported, ``max_depth`` + 1) with each of its
samplers: independent, stratified, multijitter, ldsampler, orthogonal. Errors are
against a reference of two independent halves rendered by us (MIS, independent
sampler) and corrected for the reference's noise (``guiding_time.corrected_errors``):
RMSE = sqrt(mean((I - R)^2 - (A - B)^2 / 4)). Times are each renderer's own: ours
``stats["seconds"]`` (the path loop compiled before the clock), Mitsuba's after an
untimed run of the same render up to 2^24 samples (``mitsuba_peer.render_scene``).
Equal-time RMSE: each renderer's RMSE at each budget on its log-log line of RMSE
against seconds (``tracer._equal_time_rmse``).
"""

from __future__ import annotations

import math

from ..driver import RenderSettings, render
from ..scene.builtin import builtin_scene
from . import mitsuba_peer
from .guiding_time import corrected_errors, reference_halves

SCENES = ("cornell-box", "door", "boxes")
OURS = {
    "mcnn sobol": {"sampler": "sobol"},
    "mcnn independent": {"sampler": "independent"},
    "mcnn sobol rr5": {"sampler": "sobol", "rr_depth": 5},
}


def _row(scene, renderer, spp, seconds, image, halves, size) -> dict:
    errors = corrected_errors(image, *halves)
    return {
        "scene": scene,
        "renderer": renderer,
        "spp": spp,
        "seconds": seconds,
        "samples_per_second": size * size * spp / seconds,
        "rmse": math.sqrt(max(errors["mse"], 0.0)),
        "rel_mse": errors["rel_mse"],
        "raw_rmse": math.sqrt(errors["raw_mse"]),
    }


def sampler_comparison(
    scenes=SCENES,
    size: int = 256,
    spps=(16, 64, 256, 1024),
    reference_spp: int = 2048,
    max_depth: int = 7,
    budgets=(1.0, 4.0, 16.0),
    progress: bool = False,
) -> tuple[list[dict], dict]:
    """(rows, summary): one row per scene, renderer and spp; the summary gives each
    renderer's equal-time RMSE at ``budgets`` seconds, Mitsuba's best sampler there and
    our Sobol' core's ratio to it, and the equal-spp RMSE ratio of our Sobol' core to each
    Mitsuba sampler. Mitsuba's rows are left out when it is not installed."""
    from .tracer import _equal_time_rmse

    peers = mitsuba_peer.SAMPLERS if mitsuba_peer.available() else ()
    rows = []
    for scene in scenes:
        halves = reference_halves(scene, size, reference_spp, progress=progress, max_depth=max_depth)
        description = builtin_scene(scene)
        for name, options in OURS.items():
            for spp in spps:
                settings = RenderSettings(
                    width=size, height=size, spp=spp, max_depth=max_depth, seed=1, **options
                )
                result = render(description, settings)
                image = result.image.float().numpy()
                rows.append(_row(scene, name, spp, result.stats["seconds"], image, halves, size))
        for sampler in peers:
            for spp in spps:
                image, seconds, taken, warmed = mitsuba_peer.render_scene(
                    description, size, spp, max_depth, 1, sampler
                )
                rows.append(
                    {
                        **_row(scene, f"mitsuba {sampler}", taken, seconds, image, halves, size),
                        "warmed": warmed,
                    }
                )
    summary = {"size": size, "max_depth_ours": max_depth, "reference_spp_per_half": reference_spp}
    summary["mitsuba_version"] = mitsuba_peer.version()
    for scene in scenes:
        mine = [r for r in rows if r["scene"] == scene]
        names = list(dict.fromkeys(r["renderer"] for r in mine))
        at = {
            name: {
                str(b): _equal_time_rmse(
                    [(r["seconds"], r["rmse"]) for r in mine if r["renderer"] == name], b
                )
                for b in budgets
            }
            for name in names
        }
        entry = {"equal_time_rmse": at}
        peers_here = [n for n in names if n.startswith("mitsuba")]
        if peers_here:
            # (a renderer without two positive errors has no line: None, left out of the best;
            # an error of 0, below the reference's noise, cannot be divided by: left out too)
            best = {
                str(b): min(
                    (n for n in peers_here if at[n][str(b)] is not None and at[n][str(b)] > 0),
                    key=lambda n: at[n][str(b)],
                    default=None,
                )
                for b in budgets
            }
            entry["mitsuba_best_at_budget"] = best
            entry["sobol_over_mitsuba_best_at_budget"] = {
                b: at["mcnn sobol"][b] / at[n][b] if n and at["mcnn sobol"][b] is not None else None
                for b, n in best.items()
            }
            by = {(r["renderer"], r["spp"]): r for r in mine}
            entry["sobol_over_mitsuba_equal_spp"] = {
                n: {
                    str(spp): by[("mcnn sobol", spp)]["rmse"] / by[(n, spp)]["rmse"]
                    for spp in spps
                    if (n, spp) in by and by[(n, spp)]["rmse"] > 0
                }
                for n in peers_here
            }
        top = max(spps)
        entry["samples_per_second_at_max_spp"] = {
            r["renderer"]: r["samples_per_second"] for r in mine if r["spp"] >= top
        }
        summary[scene] = entry
    return rows, summary


def plot(rows: list[dict], path) -> None:
    from mcnn.bench.common import pyplot
    from mcnn.files import atomic_save_figure

    plt = pyplot()
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    fig, axes = plt.subplots(len(scenes), 2, figsize=(11, 4 * len(scenes)), squeeze=False)
    for i, scene in enumerate(scenes):
        mine = [r for r in rows if r["scene"] == scene]
        for name in dict.fromkeys(r["renderer"] for r in mine):
            pts = sorted((r for r in mine if r["renderer"] == name), key=lambda r: r["spp"])
            style = "-" if name.startswith("mcnn") else "--"
            for ax, key in zip(axes[i], ("spp", "seconds")):
                ax.plot([r[key] for r in pts], [r["rmse"] for r in pts], style, marker="o", ms=3, label=name)
        for ax, xlabel in zip(axes[i], ("samples per pixel", "seconds")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("RMSE (reference noise removed)")
            ax.set_title(scene)
            ax.grid(alpha=0.3, which="both")
        axes[i][0].legend(fontsize=7)
    fig.suptitle("our compiled core (solid) against Mitsuba 3 LLVM's samplers (dashed)")
    atomic_save_figure(fig, path)
    plt.close(fig)
