"""High-spp reference images of the built-in scenes, rendered once and cached outside git."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcnn.files import cache_dir

from ..driver import RenderSettings, render
from ..image import read_exr, write_exr
from ..scene.builtin import builtin_scene


def reference_image(
    scene: str, size: int, spp: int, progress: bool, max_depth: int | None = None
) -> np.ndarray:
    """MIS, independent sampler, seed 12345, cached in $XDG_CACHE_HOME/mcnn/render
    (``max_depth``: RenderSettings' default unless given)."""
    depth = "" if max_depth is None else f"-depth{max_depth}"
    path = Path(cache_dir()) / "render" / f"{scene}-{size}x{size}-{spp}spp{depth}-reference.exr"
    if path.is_file():
        return read_exr(path)
    extra = {} if max_depth is None else {"max_depth": max_depth}
    result = render(
        builtin_scene(scene),
        RenderSettings(width=size, height=size, spp=spp, sampler="independent", seed=12345, **extra),
        progress=progress,
    )
    write_exr(path, result.image)
    return read_exr(path)


def check_benchmark_args(scenes, size: int, spps, reference_spp: int) -> None:
    """Refuse unknown scenes and non-positive sizes before any (long) reference render."""
    for scene in scenes:
        builtin_scene(scene)  # raises SceneError naming the known scenes
    if not scenes or size < 1 or reference_spp < 1 or not spps or min(spps) < 1:
        raise ValueError(
            f"scenes={list(scenes)}, size={size}, spp={list(spps)}, reference_spp={reference_spp}: "
            "need at least one scene and sizes and sample counts >= 1"
        )
