"""Denoisers side by side on the built-in scenes as their cameras see them: a quick way to
compare trained models (minutes) before the held-out benchmark (``bench denoise``, an hour
of references).

For every scene and input spp the scene is rendered once (seed ``1000 + spp``, the
render a user makes with ``mcnn-render render --aovs``), and every model (``OnnxDenoiser``,
given the variance and emission AOVs), OIDN (pyoidn, HDR, albedo + normal) and
scikit-image's non-local means (the best strength of ``SKIMAGE_GRIDS`` per image: an upper
bound for it, picked on the reference) denoise it. The references are the two cached
independent halves of ``bench guiding`` (``reference_halves``: the same files), so their
own noise is measured: the PSNR of one half against the other + 6.02 dB estimates the
reference's PSNR against the truth (``reference_psnr_estimate``); a method's score close
to it is capped by the reference. PSNR and SSIM on sRGB, relMSE on HDR radiance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from mcnn.bench.common import machine_info, pyplot
from mcnn.files import atomic_save_figure, atomic_write_csv, atomic_write_json

from ..denoise.export import OnnxDenoiser
from ..image import psnr, rel_mse, ssim
from .denoise import SKIMAGE_GRIDS, oidn_denoise, skimage_denoise
from .guiding_time import reference_halves
from .reference import check_benchmark_args

SCENES = ("cornell-box", "door", "door-ajar", "door-glossy", "uplight", "window")
NL_MEANS = "nl-means (best strength per image)"


def denoise_scenes_benchmark(
    models: dict,
    scenes=SCENES,
    size: int = 256,
    spps=(4, 16, 64, 256),
    reference_spp: int = 4096,
    peers: bool = True,
    out_dir="runs/bench-denoise-scenes",
    progress: bool = True,
    command: str = "",
) -> dict:
    """``models``: name -> .onnx path. Writes ``denoise_scenes.{json,csv,png}`` to ``out_dir``."""
    from ..driver import RenderSettings, render
    from ..scene.builtin import builtin_scene

    check_benchmark_args(scenes, size, spps, reference_spp)
    if not models:
        raise ValueError("models: give at least one name=model.onnx to compare")
    sessions = {name: OnnxDenoiser(path) for name, path in models.items()}
    methods = {name: _model_method(s) for name, s in sessions.items()}
    if peers and oidn_denoise(*(np.zeros((8, 8, 3), np.float32),) * 3) is not None:
        methods["OIDN"] = lambda c, a, n, v, e: oidn_denoise(c, a, n)
    rows, references = [], {}
    for scene in tqdm(scenes, desc="scenes", disable=not progress):
        half_a, half_b = reference_halves(scene, size, reference_spp, progress=progress)
        ref = ((half_a + half_b) / 2).astype(np.float32)
        references[scene] = psnr(half_a.astype(np.float32), half_b.astype(np.float32)) + 10 * np.log10(4.0)
        for spp in spps:
            r = render(
                builtin_scene(scene), RenderSettings(width=size, height=size, spp=spp, seed=1000 + spp)
            )
            color, albedo, normal, emission = (
                x.float().numpy() for x in (r.image, r.albedo, r.normal, r.emission)
            )
            variances = {
                "image": r.variance[..., :1].float().numpy(),
                "reflected": r.reflected_variance[..., :1].float().numpy(),
            }
            outputs = {"noisy input": color}
            for name, fn in methods.items():
                outputs[name] = fn(color, albedo, normal, variances, emission)
            if peers:
                outputs[NL_MEANS] = max(
                    (skimage_denoise("nl-means", color, s) for s in SKIMAGE_GRIDS["nl-means"]),
                    key=lambda img: psnr(img, ref),
                )
            for name, img in outputs.items():
                rows.append(
                    {
                        "scene": scene,
                        "spp": int(spp),
                        "method": name,
                        "psnr": psnr(img, ref),
                        "ssim": ssim(img, ref),
                        "rel_mse": rel_mse(img, ref),
                    }
                )
    names = list(dict.fromkeys(r["method"] for r in rows))
    mean = {
        m: {
            str(s): float(np.mean([r["psnr"] for r in rows if (r["method"], r["spp"]) == (m, s)]))
            for s in spps
        }
        for m in names
    }
    result = {
        "benchmark": "denoise_scenes",
        "command": command,
        "models": {name: str(path) for name, path in models.items()},
        "scenes": list(scenes),
        "size": size,
        "spps": [int(s) for s in spps],
        "reference_spp_per_half": reference_spp,
        "reference_psnr_estimate": references,
        "machine": machine_info(),
        "rows": rows,
        "summary": {"mean_psnr": mean},
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "denoise_scenes.json")
    atomic_write_csv(rows, out_dir / "denoise_scenes.csv")
    _plot(rows, names, list(scenes), list(spps), out_dir / "denoise_scenes.png")
    return result


def _model_method(session: OnnxDenoiser):
    """A model given every AOV it can use (the variance only where it reads it: the one it was
    trained on, ``OnnxDenoiser.variance_aov``)."""
    return lambda c, a, n, v, e: session(c, a, n, variance=v[session.variance_aov], emission=e)


def _plot(rows, names, scenes, spps, path: Path) -> None:
    """PSNR against input spp, one panel per scene."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(scenes), figsize=(2.6 * len(scenes), 3.0), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        for m in names:
            ys = [
                next(r["psnr"] for r in rows if (r["scene"], r["spp"], r["method"]) == (scene, s, m))
                for s in spps
            ]
            ax.plot(spps, ys, "o-", ms=3, label=m)
        ax.set_xscale("log", base=2)
        ax.set_title(scene, fontsize=9)
        ax.set_xlabel("input spp")
    axes[0][0].set_ylabel("PSNR (dB, sRGB)")
    axes[0][-1].legend(fontsize=6)
    fig.tight_layout()
    atomic_save_figure(fig, path)
    plt.close(fig)
