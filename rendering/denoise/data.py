"""Training and evaluation data for the denoiser, rendered by the project's own tracer.

A *view* is a built-in scene with a randomised camera (origin, target, field of view),
light colour and intensity, and wall colours (``random_view``). For every view the
generator renders, with independent seeds,

* for each input spp s (default 1, 4, 16, 64): two noisy images ``noisy_a_s``,
  ``noisy_b_s`` (a Noise2Noise pair: same view, independent noise) and each one's
  variance AOV ``variance_a_s``, ``variance_b_s`` (H, W, 1): the variance of each
  pixel's estimate, ``RenderResult.variance``, and ``reflected_variance_a_s``,
  ``reflected_variance_b_s``, that of its reflected radiance (the image less the emission
  seen directly), ``RenderResult.reflected_variance``;
* the albedo, normal and emission AOVs of the first hit (from the highest-spp render);
* a high-spp ``clean`` image, used only by the clean-target baseline and for
  evaluation (Noise2Noise never sees it); with ``reference_halves`` it is the mean of
  two independent renders of half the spp each, kept as ``clean_a`` and ``clean_b``, so
  the reference's own noise is measured (``bench denoise`` reports it).

Views are cached as one ``.npz`` per view under ``$XDG_CACHE_HOME/mcnn/denoise/<set>``
(written atomically; a cached view is reused when its settings match; one cached
before the variance, emission or reflected-variance AOVs is completed by rendering its noisy images again,
the same seeds giving the same images, its clean target kept), and the seconds spent on
noisy and on clean renders are recorded per view, so the cost of noisy targets against
clean ones is measured, not assumed.
"""

from __future__ import annotations

import copy
import hashlib
import json
import random
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from mcnn.files import atomic_open, cache_dir

from ..driver import RenderSettings, render
from ..scene.builtin import BUILTIN, LIGHT_RADIANCE
from ..scene.description import scene_from_dict

# the built-in scenes views are drawn from (the Cornell box twice: the scene users render most)
SCENES = ("cornell-box", "cornell-box", "occluded", "uplight", "door", "boxes")


@dataclass(frozen=True)
class DataSpec:
    """What a view set holds; its hash names the cache folder."""

    name: str = "train"  # "train" and "heldout" draw views from different seed streams
    views: int = 40
    size: int = 256
    input_spp: tuple = (1, 4, 16, 64)
    clean_spp: int = 512  # 0: no clean targets (views for Noise2Noise only)
    scenes: tuple = SCENES  # drawn uniformly (``scene_order``)
    seed: int = 0
    max_depth: int = 8
    reference_halves: bool = False  # clean = the mean of two independent half-spp renders
    scene_order: str = "random"  # "random": drawn uniformly; "cycle": view i shows scenes[i % len]

    def __post_init__(self):
        if self.scene_order not in ("random", "cycle"):
            raise ValueError(f"scene_order={self.scene_order!r}: expected 'random' or 'cycle'")
        unknown = [s for s in self.scenes if s not in BUILTIN]
        if unknown:
            raise ValueError(f"scenes: {unknown} are not built-in scenes ({', '.join(BUILTIN)})")

    def folder(self) -> Path:
        """The cache folder: a hash of every setting but ``views`` (view i depends only on
        the others, so a set grows by rendering the views it lacks); ``reference_halves``
        and ``scene_order`` enter only when not at their defaults, so the sets cached
        before them keep their folders."""
        key = {k: v for k, v in asdict(self).items() if k != "views"}
        for name, default in (("reference_halves", False), ("scene_order", "random")):
            if key[name] == default:
                del key[name]
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
        return cache_dir() / "denoise" / f"{self.name}-{digest}"


def random_view(scene_name: str, rng: random.Random) -> dict:
    """A randomised copy of a built-in scene's dict (camera, light, wall colours)."""
    d = copy.deepcopy(BUILTIN[scene_name]())
    d["name"] = f"{scene_name}-view"
    d["camera"] = {
        "origin": [rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.5), rng.uniform(2.6, 4.2)],
        "target": [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 0.0],
        "up": [0, 1, 0],
        "vfov_degrees": rng.uniform(30.0, 45.0),
    }
    intensity = rng.uniform(0.3, 3.0)
    tint = [rng.uniform(0.5, 1.5) for _ in range(3)]
    d["materials"]["light"]["emission"] = [c * t * intensity for c, t in zip(LIGHT_RADIANCE, tint)]
    for wall in ("red", "green"):
        d["materials"][wall]["reflectance"] = [rng.uniform(0.03, 0.9) for _ in range(3)]
    d["materials"]["white"]["reflectance"] = [
        c * rng.uniform(0.75, 1.0) for c in d["materials"]["white"]["reflectance"]
    ]
    return d


def _render(scene, spec: DataSpec, spp: int, seed: int):
    settings = RenderSettings(width=spec.size, height=spec.size, spp=spp, seed=seed, max_depth=spec.max_depth)
    return render(scene, settings)


def _view_scene(spec: DataSpec, index: int):
    """(scene name, randomised scene dict, the view's base seed) of view ``index``."""
    stream = {"train": 0, "heldout": 1}.get(spec.name, 2)
    rng = random.Random(f"mcnn-denoise-{spec.seed}-{stream}-{index}")
    scene_name = rng.choice(spec.scenes)
    if spec.scene_order == "cycle":  # every scene equally often, in order
        scene_name = spec.scenes[index % len(spec.scenes)]
    view = random_view(scene_name, rng)
    return scene_name, view, (spec.seed * 1000003 + stream * 7919 + index) * 16


def _noisy_renders(spec: DataSpec, index: int) -> tuple[dict, float, dict]:
    """The view's noisy renders and AOVs (arrays), their seconds, and seconds per spp."""
    _, view, base = _view_scene(spec, index)
    scene = scene_from_dict(view)
    out, seconds, by_spp = {}, 0.0, {}
    for j, spp in enumerate(spec.input_spp):
        for k, tag in enumerate("ab"):
            r = _render(scene, spec, spp, base + 2 * j + k)
            out[f"noisy_{tag}_{spp}"] = r.image.float().numpy()
            out[f"variance_{tag}_{spp}"] = r.variance[..., :1].float().numpy()
            out[f"reflected_variance_{tag}_{spp}"] = r.reflected_variance[..., :1].float().numpy()
            seconds += r.stats["seconds"]
            by_spp.setdefault(str(spp), []).append(r.stats["seconds"])
            if tag == "a" and spp == max(spec.input_spp):
                out["albedo"], out["normal"] = r.albedo.float().numpy(), r.normal.float().numpy()
                out["emission"] = r.emission.float().numpy()
    return out, seconds, by_spp


def generate_view(spec: DataSpec, index: int) -> dict:
    """Render one view: arrays (H, W, 3) float32 ((H, W, 1) variances) and the seconds spent."""
    scene_name, view, base = _view_scene(spec, index)
    scene = scene_from_dict(view)
    out, noisy_seconds, by_spp = _noisy_renders(spec, index)
    t0 = time.perf_counter()
    if spec.clean_spp and spec.reference_halves:  # two independent halves: the reference's noise
        half = max(spec.clean_spp // 2, 1)
        out["clean_a"] = _render(scene, spec, half, base + 14).image.float().numpy()
        out["clean_b"] = _render(scene, spec, half, base + 15).image.float().numpy()
        out["clean"] = (out["clean_a"] + out["clean_b"]) / 2
    elif spec.clean_spp:  # 0: a Noise2Noise-only view, no clean target
        out["clean"] = _render(scene, spec, spec.clean_spp, base + 15).image.float().numpy()
    clean_seconds = time.perf_counter() - t0
    out["meta"] = np.array(
        json.dumps(
            {
                "scene": scene_name,
                "view": view,
                "noisy_seconds": noisy_seconds,
                "noisy_seconds_by_spp": by_spp,
                "clean_seconds": clean_seconds,
            }
        )
    )
    return out


def load_views(spec: DataSpec, progress: bool = True) -> list[dict]:
    """All views of a set, rendering (and caching) the missing ones."""
    folder = spec.folder()
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_open(folder / "spec.json", "w") as f:
        json.dump(asdict(spec), f, indent=1)
    views = []
    for i in tqdm(range(spec.views), desc=f"views ({spec.name})", disable=not progress):
        path = folder / f"view_{i:05d}.npz"
        view = _read_view(path) if path.is_file() else None
        first = spec.input_spp[0]
        aovs = (f"variance_a_{first}", f"reflected_variance_a_{first}", "emission")
        if view is not None and not all(k in view for k in aovs):
            view = _complete(view, spec, i)  # cached before the variance, emission or reflected-variance AOVs
            _write_view(path, view)
        if view is None:
            _write_view(path, generate_view(spec, i))
            view = _read_view(path)
        views.append(view)
    return views


def _write_view(path: Path, arrays: dict) -> None:
    meta = arrays["meta"]
    arrays = {**arrays, "meta": meta if isinstance(meta, np.ndarray) else np.array(json.dumps(meta))}
    with atomic_open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def _complete(view: dict, spec: DataSpec, index: int) -> dict:
    """A view cached without the variance, emission or reflected-variance AOVs, completed:
    its noisy renders are made again (the same seeds: the same images, checked) and the
    clean target kept."""
    arrays, _, _ = _noisy_renders(spec, index)
    key = f"noisy_a_{spec.input_spp[0]}"
    if not np.array_equal(arrays[key], view[key]):
        raise RuntimeError(
            f"{spec.folder()}: view {index}'s noisy render differs from its cache (another tracer "
            "version?); delete the folder to render the set again"
        )
    return {**view, **arrays}


def _read_view(path: Path) -> dict | None:
    """A cached view, or None (named in a warning) when the file is damaged: the caller
    renders it again. A view holds float arrays of one height and width ((H, W, 3) images,
    (H, W, 1) variances) and its JSON meta."""
    try:
        with np.load(path, allow_pickle=False) as z:
            view = {k: z[k] for k in z.files}
        view["meta"] = json.loads(str(view["meta"]))
        images = [a for k, a in view.items() if k != "meta"]
        sizes = {a.shape[:2] for a in images}
        if (
            not isinstance(view["meta"], dict)
            or len(sizes) != 1
            or any(a.ndim != 3 or a.shape[2] not in (1, 3) for a in images)
        ):
            raise ValueError("arrays of different sizes, or no meta")
        if not all(a.dtype.kind == "f" and np.isfinite(a).all() for a in images):
            raise ValueError("non-float or non-finite pixels")
    except Exception as err:  # zipfile, zlib, numpy and json each raise their own types
        warnings.warn(
            f"{path}: a damaged cached view ({type(err).__name__}); rendering it again", stacklevel=3
        )
        return None
    return view


def generation_cost(views: list[dict], spec: DataSpec) -> dict:
    """Seconds for the noisy pairs and the clean targets, and what one clean target
    costs against one noisy target of each spp (per-render times where recorded)."""
    noisy = sum(v["meta"]["noisy_seconds"] for v in views)
    clean = sum(v["meta"]["clean_seconds"] for v in views)
    per_target = {}
    for s in spec.input_spp:
        times = [t for v in views for t in v["meta"].get("noisy_seconds_by_spp", {}).get(str(s), [])]
        if times:
            per_target[str(s)] = clean / len(views) / (sum(times) / len(times))
    return {
        "views": len(views),
        "noisy_pair_seconds": noisy,
        "clean_seconds": clean,
        "noisy_pair_spp": 2 * sum(spec.input_spp),
        "clean_spp": spec.clean_spp,
        "clean_over_noisy_time": clean / max(noisy, 1e-12),
        "clean_over_one_noisy_target": per_target,
    }
