"""Mitsuba 3 (its LLVM backend) as the tracer's peer, on the same Cornell box.

Our ``cornell-box`` is Mitsuba's ``mitsuba.cornell_box()`` (geometry, reflectances,
emitter, camera). For the comparison Mitsuba's film gets a box reconstruction filter
(ours averages the samples of each pixel; Mitsuba's default Gaussian would blur) and
``max_depth`` = ours + 1 (Mitsuba counts the camera segment). Optional: without
``mitsuba`` installed (``pip install mitsuba``; its LLVM backend needs Debian's
``libllvm19``, found through ``DRJIT_LIBLLVM_PATH`` or the usual library paths),
``available()`` is False and the benchmark leaves the rows out.
"""

from __future__ import annotations

import glob
import os
import time

import numpy as np

VARIANT = "llvm_ad_rgb"
LIBLLVM_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
)
_mitsuba = None


def _load():
    """The mitsuba module on its LLVM variant, or None (not installed, or no libLLVM)."""
    global _mitsuba
    if _mitsuba is not None:
        return _mitsuba or None
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        found = sorted(p for pattern in LIBLLVM_GLOBS for p in glob.glob(pattern))
        if found:
            os.environ["DRJIT_LIBLLVM_PATH"] = found[-1]
    try:
        import mitsuba as mi

        mi.set_variant(VARIANT)
    except (ImportError, AttributeError, RuntimeError, ValueError):
        _mitsuba = False
        return None
    _mitsuba = mi
    return mi


def available() -> bool:
    return _load() is not None


def version() -> str | None:
    mi = _load()
    return None if mi is None else mi.__version__


def render_cornell_box(size: int, spp: int, max_depth: int, seed: int = 0, sampler: str = "independent"):
    """(image (size, size, 3) float32, seconds) of Mitsuba's Cornell box; ``max_depth`` in
    our convention (bounces after the camera ray). The scene is loaded before the clock
    starts; the render (kernel compilation included unless cached by an earlier call of
    the same spp) is timed to completion."""
    mi = _load()
    if mi is None:
        raise RuntimeError(
            "mitsuba (LLVM variant) is not available: pip install mitsuba, apt-get install libllvm19"
        )
    scene_dict = mi.cornell_box()
    scene_dict["integrator"] = {"type": "path", "max_depth": max_depth + 1}
    sensor = scene_dict["sensor"]
    sensor["film"] = {**sensor["film"], "width": size, "height": size, "rfilter": {"type": "box"}}
    sensor["sampler"] = {"type": sampler, "sample_count": spp}
    scene = mi.load_dict(scene_dict)
    t0 = time.perf_counter()
    image = mi.render(scene, spp=spp, seed=seed)
    array = np.array(image, dtype=np.float32)  # forces the evaluation
    return array[..., :3], time.perf_counter() - t0
