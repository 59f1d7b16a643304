"""``mcnn-render bench guiding`` at equal time: each guide against unguided tracing within
the same time budgets, training counted, on scenes that need guiding.

Every run starts from scratch: a guide trains in the render's own iterations and the
budget counts from the first pass to the final image (``render(time_budget=)``; the
compile of the path loop and of the guide's code is outside it). Errors are measured
against a reference of two independent halves A and B (MIS, independent sampler), and
corrected for the reference's own noise: with R = (A + B) / 2, E[(A - B)^2] / 4 is the
variance of R, so

    MSE = mean((I - R)^2 - (A - B)^2 / 4),  relMSE = mean(((I - R)^2 - (A - B)^2 / 4) / (R^2 + 0.01))

are unbiased for the errors against the true image (the reference's noise would
otherwise be added to every method's error alike and pull every ratio towards 1).
``reference_self_rel_mse`` (of A against B) says how noisy the reference is. The direct
share is the mean of a direct-light-only render (``max_depth=1``) over the reference's:
that part of the image is next-event estimation's to get right, not a guide's.
"""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np

from mcnn.bench.common import machine_info, pyplot
from mcnn.files import atomic_open, atomic_save_figure, atomic_write_csv, atomic_write_json, cache_dir

from ..driver import RenderSettings, render
from ..guiding import GUIDES, make_guide
from ..guiding import guide_options as guide_options_of
from ..image import read_exr, srgb, write_exr
from ..scene.builtin import builtin_scene

SCENES = ("door-ajar", "window", "uplight", "cornell-box", "door", "door-glossy")
LABELS = {
    "none": "unguided",
    "q-learning": "Q-learning guide",
    "sd-tree": "SD-tree guide",
    "neural": "neural guide",
}
COLORS = {"none": "C2", "q-learning": "C3", "sd-tree": "C0", "neural": "C1"}


def reference_halves(
    scene: str,
    size: int,
    spp: int,
    strategy: str = "mis",
    progress: bool = False,
    max_depth: int | None = None,
):
    """Two independent renders (A, B) of ``spp`` spp each, independent sampler, seeds 12345
    and 54321, cached in $XDG_CACHE_HOME/mcnn/render (``max_depth``: RenderSettings'
    default unless given)."""
    halves = []
    depth = {} if max_depth is None else {"max_depth": max_depth}
    suffix = "" if max_depth is None else f"-depth{max_depth}"
    for seed in (12345, 54321):
        name = f"{scene}-{size}x{size}-{spp}spp-{strategy}-seed{seed}{suffix}.exr"
        path = Path(cache_dir()) / "render" / name
        if not path.is_file():
            settings = RenderSettings(
                width=size, height=size, spp=spp, sampler="independent", seed=seed, strategy=strategy, **depth
            )
            write_exr(path, render(builtin_scene(scene), settings, progress=progress).image)
        halves.append(read_exr(path).astype(np.float64))
    return halves


def corrected_errors(image: np.ndarray, a: np.ndarray, b: np.ndarray) -> dict:
    """MSE and relMSE of ``image`` against the true image, from the reference halves (the
    module's docstring); the raw ones against R = (A + B) / 2 beside them."""
    ref = (a + b) / 2
    sq = (image.astype(np.float64) - ref) ** 2
    noise = (a - b) ** 2 / 4
    weight = 1.0 / (ref**2 + 0.01)
    return {
        "mse": float(np.mean(sq - noise)),
        "rel_mse": float(np.mean((sq - noise) * weight)),
        "raw_mse": float(np.mean(sq)),
        "raw_rel_mse": float(np.mean(sq * weight)),
    }


def guiding_time_benchmark(
    scenes=SCENES,
    size: int = 128,
    budgets=(5.0, 15.0, 45.0),
    reference_spp: int = 12288,
    methods=GUIDES,
    bsdf_scenes=("door-ajar",),
    out_dir="runs/bench-guiding",
    progress: bool = True,
    command: str = "",
    guide_options: dict | None = None,
    fallback: bool = True,
    seeds=(1,),
) -> dict:
    """Rows per (scene, strategy, method, budget): spp reached, corrected MSE / relMSE,
    zero-contribution fraction, time per sample of the frozen and the learning iterations,
    whether the final iteration sampled the guide (``fallback``: ``render``'s, on by
    default, traces unguided once a guide does not pay; its probe is not counted as
    learning); the strategy is MIS everywhere and also BSDF-only (no NEE: the guide must
    find the light) on ``bsdf_scenes``. Each (budget, seed) runs its methods back to back,
    so a drift of the machine's speed (up to 2x within minutes on the shared 2-core
    machine) meets the rows a ratio compares alike; with several ``seeds`` the summary's
    figures are medians over them (``_summary``) and the images are the first seed's.
    Writes guiding.{json,csv,png} and guiding_images.png."""
    for scene in scenes:
        builtin_scene(scene)  # unknown names fail before any long render
    if size < 1 or reference_spp < 1 or not budgets or min(budgets) <= 0 or not seeds:
        raise ValueError(
            f"size={size}, budgets={list(budgets)}, reference_spp={reference_spp}, seeds={list(seeds)}: "
            "need positive values and at least one seed"
        )
    options = {m: guide_options_of(m, (guide_options or {}).get(m)) for m in methods}
    rows, images, references = [], {}, {}
    for scene_name in scenes:
        scene = builtin_scene(scene_name)
        a, b = reference_halves(scene_name, size, reference_spp, progress=progress)
        references[scene_name] = (a + b) / 2
        direct = render(
            scene, RenderSettings(width=size, height=size, spp=256, max_depth=1, seed=7)
        ).image.numpy()
        ref_info = {
            "reference_self_rel_mse": float(np.mean((a - b) ** 2 / (((a + b) / 2) ** 2 + 0.01))),
            "direct_share": float(direct.mean() / max(references[scene_name].mean(), 1e-300)),
        }
        for strategy in ("mis", "bsdf") if scene_name in bsdf_scenes else ("mis",):
            # each (budget, seed)'s methods back to back: they meet the same machine load
            for budget, seed, method in itertools.product(budgets, seeds, ("none", *methods)):
                guide = None if method == "none" else make_guide(method, scene, options[method])
                settings = RenderSettings(width=size, height=size, seed=int(seed), strategy=strategy)
                r = render(scene, settings, guide=guide, time_budget=float(budget), fallback=fallback)
                image = r.image.numpy()
                images.setdefault((scene_name, strategy, method, budget), image)
                its = r.stats["iterations"]
                pixels = size * size
                final, learning = its[-1], [it for it in its[:-1] if it["guided"]]
                learn_passes = sum(it["passes"] for it in learning)
                rows.append(
                    {
                        "scene": scene_name,
                        "strategy": strategy,
                        "method": method,
                        "budget": float(budget),
                        "seed": int(seed),
                        "seconds": r.stats["seconds"],
                        "spp": r.stats["spp"],
                        **corrected_errors(image, a, b),
                        "zero_contribution_fraction": r.stats["zero_contribution_fraction"],
                        "mean_path_length": r.stats["mean_path_length"],
                        "us_per_sample_final": 1e6 * final["seconds"] / max(final["passes"] * pixels, 1),
                        # per ray traced (camera ray and bounces): the guide's own cost, apart
                        # from its paths' length (a guide that avoids escaping traces longer paths)
                        "us_per_ray_final": 1e6
                        * final["seconds"]
                        / max(final["passes"] * pixels + final["segments"], 1),
                        "us_per_sample_learning": (
                            1e6 * sum(it["seconds"] for it in learning) / (learn_passes * pixels)
                            if learn_passes
                            else None
                        ),
                        "training_passes": learn_passes,
                        "guided_final": r.stats["guided_final"],
                        **ref_info,
                    }
                )
    summary = _summary(rows)
    result = {
        "benchmark": "guiding",
        "regime": "equal time, training counted",
        "command": command,
        "size": size,
        "budgets": [float(b) for b in budgets],
        "reference_spp": 2 * reference_spp,
        "reference": "two halves of MIS path tracing, independent sampler, seeds 12345 and 54321; errors "
        "corrected for the reference's noise",
        "methods": ["none", *methods],
        "seeds": [int(s) for s in seeds],
        "fallback": fallback,
        "guide": {m: dataclasses.asdict(o) for m, o in options.items()},
        "machine": machine_info(),
        "summary": summary,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "guiding.json")
    atomic_write_csv(rows, out_dir / "guiding.csv")
    with atomic_open(out_dir / "guiding.md", "w") as f:  # the results page's table
        f.write(markdown_table(result))
    _plot(rows, out_dir / "guiding.png")
    _side_by_side(
        images, references, scenes, ("none", *methods), max(budgets), out_dir / "guiding_images.png"
    )
    return result


def _runs(rows: list[dict]) -> dict:
    """Rows grouped by (scene, strategy, method, budget): one row per seed, in seed order."""
    runs: dict = {}
    for row in rows:
        runs.setdefault((row["scene"], row["strategy"], row["method"], row["budget"]), []).append(row)
    return runs


def _median(group: list[dict], field: str):
    values = [r[field] for r in group if r[field] is not None]
    return float(np.median(values)) if values else None


def _summary(rows: list[dict]) -> dict:
    """Per scene and strategy, per guide: relMSE and MSE ratios to unguided at each budget,
    the frozen guide's and the learning iterations' time per sample against unguided's
    (and the frozen guide's time per ray, which its paths' length does not change);
    with several seeds each figure is the ratio of the medians over the seeds (the frozen
    time over the seeds whose final iteration was guided), ``rel_mse_ratio_seeds`` the
    single seeds' ratios and ``guided_final`` a list, one per seed."""
    summary: dict = {}
    runs = _runs(rows)
    for (scene, strategy, method, budget), group in runs.items():
        if method == "none":
            continue
        plain = runs[(scene, strategy, "none", budget)]
        entry = summary.setdefault(scene, {}).setdefault(strategy, {}).setdefault(method, {})
        key = f"{budget:g}"

        def ratio(x, y):
            return x / y if x is not None and y else None

        entry.setdefault("rel_mse_ratio", {})[key] = ratio(
            _median(group, "rel_mse"), _median(plain, "rel_mse")
        )
        entry.setdefault("mse_ratio", {})[key] = ratio(_median(group, "mse"), _median(plain, "mse"))
        entry.setdefault("zero_contribution", {})[key] = _median(group, "zero_contribution_fraction")
        guided = [r for r in group if r["guided_final"]]
        entry.setdefault("frozen_time_per_sample_ratio", {})[key] = ratio(
            _median(guided, "us_per_sample_final") if guided else None, _median(plain, "us_per_sample_final")
        )
        entry.setdefault("frozen_time_per_ray_ratio", {})[key] = ratio(
            _median(guided, "us_per_ray_final") if guided else None, _median(plain, "us_per_ray_final")
        )
        finals = [r["guided_final"] for r in group]
        entry.setdefault("guided_final", {})[key] = finals[0] if len(finals) == 1 else finals
        if len(group) > 1:
            entry.setdefault("rel_mse_ratio_seeds", {})[key] = [
                ratio(r["rel_mse"], p["rel_mse"]) for r, p in zip(group, plain)
            ]
        learning = ratio(_median(group, "us_per_sample_learning"), _median(plain, "us_per_sample_final"))
        if learning is not None:
            entry.setdefault("learning_time_per_sample_ratio", {})[key] = learning
        entry["direct_share"] = group[0]["direct_share"]
    return summary


def _plot(rows: list[dict], path: Path) -> None:
    plt = pyplot()
    panels = sorted({(r["scene"], r["strategy"]) for r in rows}, key=lambda p: (SCENES + (p[0],)).index(p[0]))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4), squeeze=False)
    for ax, (scene, strategy) in zip(axes[0], panels):
        for method in LABELS:
            mine = sorted(  # the median over seeds at each budget
                (budget, _median(group, "rel_mse"))
                for (sc, st, m, budget), group in _runs(rows).items()
                if (sc, st, m) == (scene, strategy, method)
            )
            if mine:
                ax.plot(
                    [budget for budget, _ in mine],
                    [max(value, 1e-12) for _, value in mine],
                    marker="o",
                    ms=3,
                    color=COLORS[method],
                    label=LABELS[method],
                )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("seconds (training included)")
        ax.set_ylabel("relMSE (reference noise removed)")
        ax.set_title(f"{scene} ({strategy})", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_save_figure(fig, path)
    plt.close(fig)


def _side_by_side(images, references, scenes, methods, budget, path: Path) -> None:
    """Each method's MIS image at the largest budget and the reference, per scene, exposed
    so the reference's 99th percentile maps to white."""
    plt = pyplot()
    cols = len(methods) + 1
    fig, axes = plt.subplots(len(scenes), cols, figsize=(2.6 * cols, 2.8 * len(scenes)), squeeze=False)
    for i, scene in enumerate(scenes):
        ref = references[scene]
        exposure = 1.0 / max(float(np.percentile(ref, 99)), 1e-6)
        panels = [(images[(scene, "mis", m, budget)], f"{LABELS[m]}, {budget:g} s") for m in methods]
        for ax, (img, title) in zip(axes[i], [*panels, (ref, "reference")]):
            ax.imshow(srgb(img, exposure), interpolation="nearest")
            ax.set_title(f"{scene}: {title}" if ax is axes[i][0] else title, fontsize=7)
            ax.axis("off")
    atomic_save_figure(fig, path)
    plt.close(fig)


def markdown_table(result: dict) -> str:
    """The results page's table of an equal-time run (``guiding.json``): per scene and
    strategy, each guide's relMSE ratio to unguided at every budget (medians over seeds),
    the spp reached at the largest budget, the frozen (in brackets: per ray) and learning
    time per sample against unguided's ("final unguided" where the guide did not pay and
    the fallback traced the rest unguided)."""
    budgets = [f"{b:g}" for b in result["budgets"]]
    rows = result["rows"]
    head = "| scene | strategy | guide | " + " | ".join(f"relMSE ratio at {b} s" for b in budgets)
    head += " | spp at the largest budget (unguided) | frozen / learning time per sample |"
    lines = [head, "|" + "---|" * (len(budgets) + 5)]
    for scene, strategies in result["summary"].items():
        for strategy, methods in strategies.items():
            for method, entry in methods.items():
                ratios = " | ".join(
                    "-" if entry["rel_mse_ratio"].get(b) is None else f"{entry['rel_mse_ratio'][b]:.2f}x"
                    for b in budgets
                )
                last = float(budgets[-1])

                def spp(m):  # the median over seeds
                    return round(_median(_runs(rows)[(scene, strategy, m, last)], "spp"))

                frozen = entry["frozen_time_per_sample_ratio"].get(budgets[-1])
                learning = entry.get("learning_time_per_sample_ratio", {}).get(budgets[-1])
                per_ray = entry.get("frozen_time_per_ray_ratio", {}).get(budgets[-1])
                cost = "final unguided" if frozen is None else f"{frozen:.2f}x"
                cost += "" if per_ray is None else f" ({per_ray:.2f}x per ray)"
                cost += " / "
                cost += "-" if learning is None else f"{learning:.2f}x"
                lines.append(
                    f"| {scene} | {strategy} | {method} | {ratios} | {spp(method)} ({spp('none')}) | {cost} |"
                )
    return "\n".join(lines) + "\n"
