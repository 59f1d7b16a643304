"""Mitsuba 3 (its LLVM backend) as the tracer's peer, on the same scenes.

Our ``cornell-box`` is Mitsuba's ``mitsuba.cornell_box()`` (geometry, reflectances,
emitter, camera); any of our scenes is exported by ``scene_dict`` (its image of the
Cornell box equals that of ``mitsuba.cornell_box()``, measured), with a box
reconstruction filter (ours averages the samples of each pixel; Mitsuba's default
Gaussian would blur) and ``max_depth`` = ours + 1 (Mitsuba counts the camera segment).
Optional: without ``mitsuba`` installed (``pip install mitsuba``; its LLVM backend needs Debian's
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


WARM_SAMPLES = 1 << 24  # renders up to this many samples are run once untimed first (render_scene)
SAMPLERS = ("independent", "stratified", "multijitter", "ldsampler", "orthogonal")


def scene_dict(
    scene, size: int, spp: int, max_depth: int, sampler: str = "independent", rr_depth=None
) -> dict:
    """Mitsuba's description of one of our scenes (``rendering.scene.description.Scene``):
    each quad a ``rectangle`` whose ``to_world`` has columns u / 2, v / 2, the unit
    normal and the centre (so Mitsuba's normal, the inverse transpose's image of +z, is
    ours), spheres, two-sided BSDFs (ours reflect on both sides; Mitsuba's
    diffuse alone is black from behind): ``diffuse``, or ``roughconductor`` with
    ``material="none"`` (a Fresnel factor of 1, as ours) and GGX, one-sided area emitters, the pinhole camera
    (``look_at``, vertical field of view), a box pixel filter (ours averages the samples
    of a pixel) and ``max_depth`` in our convention (+1 for Mitsuba's). ``rr_depth``: in
    our convention too (bounces before the roulette; Mitsuba's default, None, is 5 of
    its own)."""
    mi = _load()
    if mi is None:
        raise RuntimeError(
            "mitsuba (LLVM variant) is not available: pip install mitsuba, apt-get install libllvm19"
        )
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler={sampler!r}: expected one of {', '.join(SAMPLERS)}")

    def material(name):
        m = scene.materials[name]
        reflectance = {"type": "rgb", "value": list(m.reflectance)}
        if m.bsdf == "roughconductor":  # Fresnel factor 1 ("none"), GGX, visible normals
            bsdf = {
                "type": "roughconductor",
                "material": "none",
                "distribution": "ggx",
                "alpha": float(m.alpha),
                "sample_visible": True,
                "specular_reflectance": reflectance,
            }
        else:
            bsdf = {"type": "diffuse", "reflectance": reflectance}
        shape = {"bsdf": {"type": "twosided", "bsdf": bsdf}}  # ours reflect on both sides
        if m.emits:
            shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": list(m.emission)}}
        return shape

    out = {"type": "scene"}
    for i, q in enumerate(scene.quads):
        u, v, n, p0 = (np.array(x, dtype=np.float64) for x in (q.u, q.v, q.normal, q.p0))
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = u / 2, v / 2, n, p0 + (u + v) / 2
        out[f"quad{i}"] = {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f(m.tolist()),
            **material(q.material),
        }
    for i, sp in enumerate(scene.spheres):
        out[f"sphere{i}"] = {
            "type": "sphere",
            "center": list(sp.center),
            "radius": float(sp.radius),
            **material(sp.material),
        }
    cam = scene.camera
    integrator = {"type": "path", "max_depth": max_depth + 1}
    if rr_depth is not None:
        integrator["rr_depth"] = rr_depth + 1
    out["integrator"] = integrator
    out["sensor"] = {
        "type": "perspective",
        "fov_axis": "y",
        "fov": float(cam.vfov_degrees),
        "to_world": mi.ScalarTransform4f().look_at(
            origin=list(cam.origin), target=list(cam.target), up=list(cam.up)
        ),
        "film": {
            "type": "hdrfilm",
            "width": size,
            "height": size,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        "sampler": {"type": sampler, "sample_count": spp},
    }
    return out


def render_scene(
    scene, size: int, spp: int, max_depth: int, seed: int = 0, sampler: str = "independent", rr_depth=None
):
    """(image (size, size, 3) float32, seconds, spp, warmed) of Mitsuba's render of
    ``scene`` (ours, ``scene_dict``), timed to completion after the scene is loaded.
    Mitsuba compiles kernels per image size, spp and sampler (about 0.3-0.5 s, measured;
    a warm-up at another size or spp did not spare it), so up to ``WARM_SAMPLES``
    samples the same render runs once untimed first (``warmed``); above that its
    compile is a few per cent of the timed render and is left in. ``spp``: what the
    sampler took (``stratified``, ``multijitter`` and ``orthogonal`` round the count up);
    it is passed on every call (``mi.render(spp=)`` sets the sampler's count for later
    calls too)."""
    mi = _load()
    loaded = mi.load_dict(scene_dict(scene, size, spp, max_depth, sampler, rr_depth))
    taken = int(loaded.sensors()[0].sampler().sample_count())
    warmed = size * size * taken <= WARM_SAMPLES
    if warmed:
        np.array(mi.render(loaded, seed=seed + 1, spp=taken))
    t0 = time.perf_counter()
    image = mi.render(loaded, seed=seed, spp=taken)
    array = np.array(image, dtype=np.float32)  # forces the evaluation
    return array[..., :3], time.perf_counter() - t0, taken, warmed
