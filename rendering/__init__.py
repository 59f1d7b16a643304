"""rendering: the light-transport client of mcnn (may import mcnn, never the reverse).

The face: ``render`` and ``RenderSettings`` (``driver``), ``load_scene`` and
``builtin_scene`` (``scene``), ``make_guide`` (``guiding``). The rest lives in
``scene/`` (description, built-in scenes, packed form, BVH), ``tracer/`` (the torch and
compiled cores), ``guiding/`` (Q-learning, SD-tree, neural), ``denoise/`` (the Noise2Noise
denoiser), ``image`` (EXR/PNG, metrics), ``bench/`` and ``cli`` (``mcnn-render``);
ARCHITECTURE.md is the map.
"""

import mcnn  # noqa: F401  (first: it picks OpenMP's wait policy before torch loads, mcnn.threads)

from .driver import RenderResult, RenderSettings, render, train_guide
from .guiding import GUIDES, make_guide
from .scene import builtin_scene, load_scene

__all__ = ["GUIDES", "RenderResult", "RenderSettings", "builtin_scene", "load_scene", "make_guide", "render",
           "train_guide"]  # fmt: skip
