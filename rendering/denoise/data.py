"""Training and evaluation data for the denoiser, rendered by the project's own tracer.

A *view* is a built-in scene with a randomised camera (origin, target, field of view),
light colour and intensity, and wall colours (``random_view``). For every view the
generator renders, with independent seeds,

* for each input spp s (default 4, 16, 64): two noisy images ``noisy_a[s]``,
  ``noisy_b[s]`` (a Noise2Noise pair: same view, independent noise);
* the albedo and normal AOVs of the first hit (from the 64-spp render);
* a high-spp ``clean`` image, used only by the clean-target baseline and for
  evaluation (Noise2Noise never sees it).

Views are cached as one ``.npz`` per view under ``$XDG_CACHE_HOME/mcnn/denoise/<set>``
(written atomically; a cached view is reused when its settings match), and the
seconds spent on noisy and on clean renders are recorded per view, so the cost of
noisy targets against clean ones is measured, not assumed.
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
    scenes: tuple = SCENES  # drawn uniformly
    seed: int = 0
    max_depth: int = 8

    def folder(self) -> Path:
        """The cache folder: a hash of every setting but ``views`` (view i depends only on
        the others, so a set grows by rendering the views it lacks)."""
        key = {k: v for k, v in asdict(self).items() if k != "views"}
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


def generate_view(spec: DataSpec, index: int) -> dict:
    """Render one view: arrays (H, W, 3) float32 and the seconds spent."""
    stream = {"train": 0, "heldout": 1}.get(spec.name, 2)
    rng = random.Random(f"mcnn-denoise-{spec.seed}-{stream}-{index}")
    scene_name = rng.choice(spec.scenes)
    view = random_view(scene_name, rng)
    scene = scene_from_dict(view)
    base = (spec.seed * 1000003 + stream * 7919 + index) * 16
    out, noisy_seconds, by_spp = {}, 0.0, {}
    for j, spp in enumerate(spec.input_spp):
        for k, tag in enumerate("ab"):
            r = _render(scene, spec, spp, base + 2 * j + k)
            out[f"noisy_{tag}_{spp}"] = r.image.float().numpy()
            noisy_seconds += r.stats["seconds"]
            by_spp.setdefault(str(spp), []).append(r.stats["seconds"])
            if tag == "a" and spp == max(spec.input_spp):
                out["albedo"], out["normal"] = r.albedo.float().numpy(), r.normal.float().numpy()
    t0 = time.perf_counter()
    if spec.clean_spp:  # 0: a Noise2Noise-only view, no clean target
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
        if view is None:
            arrays = generate_view(spec, i)
            with atomic_open(path, "wb") as f:
                np.savez_compressed(f, **arrays)
            view = _read_view(path)
        views.append(view)
    return views


def _read_view(path: Path) -> dict | None:
    """A cached view, or None (named in a warning) when the file is damaged: the caller
    renders it again. A view holds float arrays of one (H, W, 3) shape and its JSON meta."""
    try:
        with np.load(path, allow_pickle=False) as z:
            view = {k: z[k] for k in z.files}
        view["meta"] = json.loads(str(view["meta"]))
        images = [a for k, a in view.items() if k != "meta"]
        shapes = {a.shape for a in images}
        if not isinstance(view["meta"], dict) or len(shapes) != 1 or len(next(iter(shapes))) != 3:
            raise ValueError("arrays of different shapes, or no meta")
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
