"""The tracer against its peer and against itself, for ``mcnn-render bench convergence``.

* Peer: the Cornell box at ``size`` x ``size`` and Mitsuba's ``max_depth`` 8 (our
  ``max_depth`` 7): samples/s and RMSE against one reference (ours, high spp, the same
  depth) for our compiled core, our torch core and Mitsuba 3 LLVM (independent and
  low-discrepancy samplers) when installed, in the same run. Every timed render is
  preceded by an untimed one of the same spp (JIT compilation and kernel caches warm
  in both renderers); our first-call compile time is reported separately.
  Equal-time RMSE: each renderer's RMSE at the time our core takes for the largest
  spp, interpolated on its log-log RMSE-time line.
* BVH: time per sample of the ``boxes`` scene (606 quads) against the Cornell box's
  (18 quads).
* Guiding: time per sample of a learning and of a frozen Q-guide against unguided
  tracing, on each core.
* Memory: peak resident memory of ``mcnn-render render`` at 1024 x 1024, 256 spp (a
  child process, its ru_maxrss).
"""

from __future__ import annotations

import math
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from mcnn.bench.common import loglog_slope

from ..driver import RenderSettings, render, train_guide
from ..guiding.qlearning import QGuide
from ..image import rmse
from ..scene.builtin import builtin_scene
from ..tracer.pathtracer_numba import compile_seconds
from . import mitsuba_peer
from .reference import reference_image


def _ours(core: str, size: int, spp: int, max_depth: int, seed: int, scene: str = "cornell-box"):
    settings = RenderSettings(width=size, height=size, spp=spp, max_depth=max_depth, seed=seed, core=core)
    render(builtin_scene(scene), RenderSettings(**{**settings.__dict__, "spp": 1}))  # warm
    result = render(builtin_scene(scene), settings)
    return result.image.float().numpy(), result.stats["seconds"]


def _equal_time_rmse(points: list[tuple[float, float]], seconds: float) -> float | None:
    """RMSE at ``seconds`` on the log-log line through (seconds, rmse) points."""
    pts = [(math.log(t), math.log(e)) for t, e in points if t > 0 and e > 0]
    if len(pts) < 2:
        return None
    slope, intercept = np.polyfit([p[0] for p in pts], [p[1] for p in pts], 1)
    return float(math.exp(intercept + slope * math.log(seconds)))


def peer_comparison(
    size=256, spps=(4, 16, 64), reference_spp=2048, max_depth=7, torch_max_spp=16, progress=False
):
    ref = reference_image("cornell-box", size, reference_spp, progress, max_depth=max_depth)
    renderers = {"mcnn-numba": None, "mcnn-torch": None}
    if mitsuba_peer.available():
        renderers.update({"mitsuba-llvm-independent": "independent", "mitsuba-llvm-ldsampler": "ldsampler"})
    rows = []
    for name, mitsuba_sampler in renderers.items():
        for spp in spps:
            if name == "mcnn-torch" and spp > torch_max_spp:
                continue
            if mitsuba_sampler is None:
                image, seconds = _ours(name.split("-")[1], size, spp, max_depth, seed=1)
            else:
                image, seconds, _, _ = mitsuba_peer.render_scene(  # warmed at its own spp
                    builtin_scene("cornell-box"), size, spp, max_depth, 1, mitsuba_sampler
                )
            rows.append(
                {
                    "renderer": name,
                    "spp": spp,
                    "seconds": seconds,
                    "samples_per_second": size * size * spp / seconds,
                    "rmse": rmse(image, ref),
                }
            )
    ours_time = max(r["seconds"] for r in rows if r["renderer"] == "mcnn-numba")
    summary = {"size": size, "max_depth_ours": max_depth, "mitsuba_max_depth": max_depth + 1}
    summary["mitsuba_version"] = mitsuba_peer.version()
    summary["compile_seconds"] = compile_seconds()
    for name in renderers:
        mine = [r for r in rows if r["renderer"] == name]
        top = max(mine, key=lambda r: r["spp"])
        summary[name] = {
            "samples_per_second_at_max_spp": top["samples_per_second"],
            "max_spp": top["spp"],
            "rmse_at_equal_time": _equal_time_rmse([(r["seconds"], r["rmse"]) for r in mine], ours_time),
            "rmse_slope_vs_spp": loglog_slope([r["spp"] for r in mine], [r["rmse"] for r in mine]),
        }
    summary["equal_time_seconds"] = ours_time
    return rows, summary


def bvh_scaling(size=256, spp=16, max_depth=7) -> dict:
    out = {}
    for scene in ("cornell-box", "boxes"):
        _, seconds = _ours("numba", size, spp, max_depth, seed=1, scene=scene)
        out[scene] = {
            "quads": len(builtin_scene(scene).quads),
            "us_per_sample": 1e6 * seconds / (size * size * spp),
        }
    out["ratio"] = out["boxes"]["us_per_sample"] / out["cornell-box"]["us_per_sample"]
    return out


def guiding_overhead(size=64, spp=16) -> dict:
    """Time per sample of a learning Q-guide, and of a frozen one (trained on 16 spp first),
    against unguided tracing, on each core."""
    scene = builtin_scene("cornell-box")
    out = {}
    for core in ("numba", "torch"):
        settings = RenderSettings(width=size, height=size, spp=spp, core=core)
        for name, guide in (
            ("unguided", None),
            ("q-learning", QGuide.for_scene(scene)),
            ("frozen", "frozen"),
        ):
            if guide == "frozen":
                guide = QGuide.for_scene(scene)
                train_guide(scene, settings, guide, 16)
            result = render(scene, settings, guide=guide)
            out[f"{name}-{core}"] = {"us_per_sample": 1e6 * result.stats["seconds"] / (size * size * spp)}
        for name in ("q-learning", "frozen"):
            ratio = out[f"{name}-{core}"]["us_per_sample"] / out[f"unguided-{core}"]["us_per_sample"]
            out[f"{name}_over_unguided_{core}"] = ratio
    return out


def peak_memory(size=1024, spp=256) -> dict:
    """Peak RSS (MB) of a child ``mcnn-render render`` at size x size, spp."""
    with tempfile.TemporaryDirectory() as tmp:
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        subprocess.run(
            [sys.executable, "-m", "rendering.cli", "render", "--width", str(size), "--height", str(size)]
            + ["--spp", str(spp), "--no-progress", "--out", str(Path(tmp) / "big.exr")],
            check=True,
            capture_output=True,
        )
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"size": size, "spp": spp, "peak_rss_mb": max(peak, before) / 1024}


def stage_profile(
    scene: str = "cornell-box", size: int = 256, spp: int = 16, max_depth: int = 7, repeats: int = 5
):
    """Where a sample's time goes in the compiled core, on one thread (the least noisy
    measurement here), by subtraction and by microbenchmarks; nanoseconds per sample,
    the fastest of ``repeats`` interleaved runs of every variant over a quarter of the
    pixels:

    * ``camera_first_hit``: ``max_depth`` 0 (camera ray, its sample values, the first
      hit, emission, first-hit AOVs, film);
    * ``bounces``: BSDF-only tracing less ``camera_first_hit`` (the bounce rays, their
      sample values, shading, roulette), also per segment;
    * ``nee``: MIS less BSDF-only (light sampling, shadow rays, MIS weights);
    * ``sobol_over_independent``: the Sobol' sampler's cost over the hash sampler's;
    * microbenchmarks: a nearest-hit and an any-hit query on random rays from inside the
      scene's bounds, one 4-value Sobol' dimension set; ``traversal_estimate`` is the
      nearest-hit cost times the camera and bounce rays per sample (shadow rays are in
      ``nee``).
    """
    import time

    import numba
    from numba import njit

    from ..scene.packed import pack
    from ..tracer.intersect_numba import nearest_hits
    from ..tracer.pathtracer_numba import trace_pixels
    from ..tracer.sampler_numba import TABLES, pixel_dimension_set, pixel_key

    packed = pack(builtin_scene(scene))
    compiled = packed.compiled
    pixels = np.arange(0, size * size, 4)
    samples = np.arange(spp)
    variants = {
        "mis": {},
        "bsdf": {"strategy": "bsdf"},
        "camera_first_hit": {"max_depth": 0},
        "independent": {"sampler": "independent"},
    }
    settings = {
        k: RenderSettings(**{"width": size, "height": size, "max_depth": max_depth, **v})
        for k, v in variants.items()
    }
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        for s in settings.values():
            trace_pixels(compiled, s, pixels[:2], samples)  # compiled before any clock
        times = {k: [] for k in variants}
        segments = 0.0
        for _ in range(repeats):
            for k, s in settings.items():
                t0 = time.perf_counter()
                out = trace_pixels(compiled, s, pixels, samples)
                times[k].append((time.perf_counter() - t0) / (pixels.size * spp) * 1e9)
                if k == "mis":
                    segments = float(out["segments"].sum()) / (pixels.size * spp)
        ns = {k: min(v) for k, v in times.items()}
        rng = np.random.default_rng(0)
        n = 1 << 18
        description = builtin_scene(scene)  # the compiled scene's positions are relative to its centre
        lo, hi = ((b - description.center()).numpy() for b in description.bounds())
        origins = rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo), (n, 3))
        directions = rng.normal(size=(n, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        ray_ns = {}
        for any_hit in (False, True):
            nearest_hits(compiled, origins[:4], directions[:4], any_hit=any_hit)
            best = math.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                reach = np.full(n, 0.5 * float(np.max(hi - lo)))
                nearest_hits(compiled, origins, directions, t_max=reach, any_hit=any_hit)
                best = min(best, time.perf_counter() - t0)
            ray_ns["any_hit" if any_hit else "nearest_hit"] = best / n * 1e9

        @njit
        def _sets(count, tables):
            total = 0.0
            key = pixel_key(1, 7)
            for i in range(count):
                a, b, c, d = pixel_dimension_set(0, key, i, 1 + (i & 7), 4, tables)
                total += a + b + c + d
            return total

        _sets(4, TABLES)
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            _sets(1 << 20, TABLES)
            best = min(best, time.perf_counter() - t0)
        set_ns = best / (1 << 20) * 1e9
    finally:
        numba.set_num_threads(threads)
    bounces = ns["bsdf"] - ns["camera_first_hit"]
    return {
        "scene": scene,
        "size": size,
        "spp": spp,
        "max_depth": max_depth,
        "threads": 1,
        "ns_per_sample": ns,
        "segments_per_sample": segments,
        "stages_ns_per_sample": {
            "camera_first_hit": ns["camera_first_hit"],
            "bounces": bounces,
            "nee": ns["mis"] - ns["bsdf"],
        },
        "bounce_ns_per_segment": bounces / segments if segments else None,
        "sobol_over_independent_ns_per_sample": ns["mis"] - ns["independent"],
        "microbenchmarks_ns": {**ray_ns, "sobol_dimension_set_4": set_ns},
        "traversal_estimate_ns_per_sample": ray_ns["nearest_hit"] * (1 + segments),
        "sampler_estimate_ns_per_sample": set_ns * (0.5 + min(segments + 1, max_depth)),
    }
