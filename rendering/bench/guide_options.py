"""``mcnn-render bench guide-options``: one guide's options against each other and against
unguided tracing, at equal time, training counted, over several seeds.

``bench guiding`` compares guides at their defaults, one run each; choosing a guide's
options needs a change measured alone against the same runs. Here every configuration
(a dict of the guide's option fields; ``{}`` is its defaults) and unguided tracing
render each scene once per seed within the same budget, errors against the reference
halves of ``guiding_time`` (the reference's noise removed, ``corrected_errors``); the
summary gives each configuration's median relMSE ratio to unguided's median over the
seeds, the ratios of the single seeds beside it, and the median spp reached. A guided
run samples its guide to the end (``render``'s unguided fallback off), so the options are
compared as they are, unless its configuration says ``"fallback": true`` (then the rows
say whether the final iteration was guided: ``guided_final``); ``"balance": true`` stops
its training where it stops paying (``render``'s ``balance``); each seed runs every
configuration back to back, so a drift in the machine's speed meets them alike.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcnn.bench.common import machine_info, pyplot
from mcnn.files import atomic_save_figure, atomic_write_csv, atomic_write_json

from ..driver import RenderSettings, render
from ..guiding import GUIDES, make_guide
from ..guiding import guide_options as guide_options_of
from ..scene.builtin import builtin_scene
from .guiding_time import corrected_errors, reference_halves

RENDER_KEYS = ("fallback", "balance")  # ``render``'s switches, off unless a configuration sets them
# PPG 2019's additions to the SD-tree, one at a time and together (``sdtree.SDTreeGuide``)
SD_TREE_CONFIGS = {
    "defaults": {},
    "stochastic spatial filter": {"spatial_filter": "stochastic"},
    "box directional filter": {"directional_filter": "box"},
    "learnt share (KL)": {"share_loss": "kl"},
    "learnt share (variance)": {"share_loss": "variance"},
    "all, KL": {"spatial_filter": "stochastic", "directional_filter": "box", "share_loss": "kl"},
    "all, variance": {"spatial_filter": "stochastic", "directional_filter": "box", "share_loss": "variance"},
}


def guide_options_benchmark(
    method: str = "sd-tree",
    configs: dict | None = None,
    scenes=("door-ajar", "window"),
    size: int = 128,
    budget: float = 15.0,
    seeds=(1, 2, 3),
    reference_spp: int = 12288,
    out_dir="runs/bench-guide-options",
    command: str = "",
) -> dict:
    """Rows per (scene, configuration or "unguided", seed): spp, seconds, corrected MSE /
    relMSE, the guide's mean share where it reports one; writes guide_options.{json,csv,png}."""
    if method not in GUIDES:
        raise ValueError(f"method={method!r}: expected one of {', '.join(GUIDES)}")
    configs = dict(
        SD_TREE_CONFIGS if configs is None and method == "sd-tree" else configs or {"defaults": {}}
    )
    render_options = {}  # render's own switches a configuration may set
    for name, given in configs.items():
        for key in RENDER_KEYS:
            if not isinstance(given.get(key, False), bool):
                raise ValueError(f"configs[{name!r}]: {key}={given[key]!r}: expected true or false")
        render_options[name] = {key: given.get(key, False) for key in RENDER_KEYS}
    options = {  # bad ones fail now
        name: guide_options_of(method, {k: v for k, v in given.items() if k not in RENDER_KEYS})
        for name, given in configs.items()
    }
    if "unguided" in configs:
        raise ValueError('configs: "unguided" names the unguided rows; call the configuration otherwise')
    if not (size >= 1 and budget > 0 and seeds and reference_spp >= 1):
        raise ValueError(
            f"size={size}, budget={budget}, seeds={list(seeds)}, reference_spp={reference_spp}: "
            "need a positive size, budget and reference spp and at least one seed"
        )
    for name in scenes:
        builtin_scene(name)  # an unknown scene fails before any render
    rows = []
    for scene_name in scenes:
        scene = builtin_scene(scene_name)
        a, b = reference_halves(scene_name, size, reference_spp)
        for seed in seeds:  # each seed's configurations back to back: they meet the same machine load
            for config in ("unguided", *configs):
                guide = None if config == "unguided" else make_guide(method, scene, options[config])
                r = render(
                    scene,
                    RenderSettings(width=size, height=size, seed=int(seed)),
                    guide=guide,
                    time_budget=budget,
                    **render_options.get(config, dict.fromkeys(RENDER_KEYS, False)),
                )
                rows.append(
                    {
                        "scene": scene_name,
                        "config": config,
                        "seed": int(seed),
                        "spp": r.stats["spp"],
                        "seconds": r.stats["seconds"],
                        **corrected_errors(r.image.numpy(), a, b),
                        "share_mean": (r.stats.get("guiding") or {}).get("share_mean"),
                        "guided_final": r.stats["guided_final"],
                        "mean_path_length": r.stats["mean_path_length"],
                    }
                )
    summary = _summary(rows, scenes, ("unguided", *configs))
    result = {
        "benchmark": "guide_options",
        "regime": "equal time, training counted, medians over seeds",
        "command": command,
        "method": method,
        "configs": configs,
        "size": size,
        "budget": float(budget),
        "seeds": [int(s) for s in seeds],
        "reference_spp": reference_spp,
        "machine": machine_info(),
        "rows": rows,
        "summary": summary,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "guide_options.json")
    atomic_write_csv(rows, out_dir / "guide_options.csv")
    _plot(summary, scenes, out_dir / "guide_options.png", f"{method}, {size}x{size}, {budget:g} s")
    return result


def _summary(rows, scenes, configs) -> dict:
    """Per scene and configuration: the median relMSE over the seeds / unguided's median,
    each seed's ratio to that median, the median spp and share."""
    summary: dict = {}
    for scene in scenes:
        plain = float(
            np.median([r["rel_mse"] for r in rows if (r["scene"], r["config"]) == (scene, "unguided")])
        )
        for config in configs:
            mine = [r for r in rows if (r["scene"], r["config"]) == (scene, config)]
            shares = [r["share_mean"] for r in mine if r["share_mean"] is not None]
            summary.setdefault(scene, {})[config] = {
                "rel_mse_ratio": float(np.median([r["rel_mse"] for r in mine])) / plain
                if plain > 0
                else None,
                "seed_ratios": [r["rel_mse"] / plain if plain > 0 else None for r in mine],
                "spp": float(np.median([r["spp"] for r in mine])),
                "share_mean": float(np.median(shares)) if shares else None,
                "guided_final": [r["guided_final"] for r in mine],
            }
    return summary


def _plot(summary, scenes, path: Path, title: str) -> None:
    plt = pyplot()
    configs = list(next(iter(summary.values())))
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(configs), 3.6))
    width = 0.8 / len(scenes)
    for i, scene in enumerate(scenes):
        x = np.arange(len(configs)) + (i - (len(scenes) - 1) / 2) * width
        ratios = [summary[scene][c]["rel_mse_ratio"] or 0.0 for c in configs]
        ax.bar(x, ratios, width, label=scene)
        for xi, c in zip(x, configs):
            seeds = [s for s in summary[scene][c]["seed_ratios"] if s is not None]
            ax.plot([xi] * len(seeds), seeds, "k.", ms=3)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(configs)))
    ax.set_xticklabels(configs, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("relMSE / unguided (median over seeds; dots: seeds)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_save_figure(fig, path)
    plt.close(fig)
