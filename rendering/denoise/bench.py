"""Denoising benchmark: held-out views at several spp, every method against the
high-spp reference, with inference times.

Methods: the noisy input; our Noise2Noise model (fp32, path-sparse 1x1 layers) and
its integer version (1x1 weights drawn by |w|-proportional sampling, one scale per
channel, no retraining), both run in ONNX Runtime; the same model trained on clean targets;
scikit-image's non-local means, total variation and bilateral filters on the
tonemapped image (each with its strength picked by PSNR on training views); and
Intel Open Image Denoise through ``pyoidn`` (HDR, with albedo and normal) when it is
installed. Metrics: PSNR and SSIM on sRGB at exposure 1 (scikit-image), relMSE on
HDR radiance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcnn.bench.common import Timing, machine_info, pyplot, timing
from mcnn.files import atomic_save_figure, atomic_write_csv, atomic_write_json

from ..film import linear_from_srgb, psnr, rel_mse, srgb, ssim
from .data import DataSpec, generation_cost, load_views
from .export import OnnxDenoiser, export_denoiser
from .model import level_stats, sample_weights
from .train import DenoiserConfig, finished_checkpoint, load_checkpoint, train_denoiser

SKIMAGE_GRIDS = {"nl-means": (0.03, 0.06, 0.12, 0.24), "tv": (0.03, 0.1, 0.3), "bilateral": (0.05, 0.1, 0.2)}


def skimage_denoise(method: str, color: np.ndarray, strength: float) -> np.ndarray:
    """A scikit-image filter on the tonemapped image, mapped back to linear radiance
    (values above 1, clamped by the tonemap, are kept from the input)."""
    from skimage.restoration import denoise_bilateral, denoise_nl_means, denoise_tv_chambolle

    ldr = srgb(color)
    if method == "nl-means":
        out = denoise_nl_means(
            ldr, h=strength, patch_size=5, patch_distance=6, channel_axis=-1, fast_mode=True
        )
    elif method == "tv":
        out = denoise_tv_chambolle(ldr, weight=strength, channel_axis=-1)
    elif method == "bilateral":
        out = denoise_bilateral(ldr, sigma_color=strength, sigma_spatial=2, channel_axis=-1)
    else:
        raise ValueError(f"method={method!r}: expected one of {', '.join(SKIMAGE_GRIDS)}")
    linear = linear_from_srgb(out).astype(np.float32)
    return np.where(color > 1, color, linear)


def oidn_denoise(color, albedo, normal):
    """OIDN's RT filter (HDR, with auxiliary images), or None if pyoidn is missing."""
    try:
        import pyoidn
    except ImportError:
        return None
    return pyoidn.denoise(
        np.ascontiguousarray(color, np.float32),
        np.ascontiguousarray(albedo, np.float32),
        np.ascontiguousarray(normal, np.float32),
        hdr=True,
    )


def _pick_strengths(views, spp_levels) -> dict:
    """Each scikit-image filter's strength with the best mean PSNR on training views."""
    best = {}
    for method, grid in SKIMAGE_GRIDS.items():
        scores = {
            s: np.mean(
                [
                    psnr(skimage_denoise(method, v[f"noisy_a_{p}"], s), v["clean"])
                    for v in views
                    for p in spp_levels
                ]
            )
            for s in grid
        }
        best[method] = max(scores, key=scores.get)
    return best


def denoise_benchmark(
    train_spec: DataSpec | None = None,
    heldout_spec: DataSpec | None = None,
    train_config: DenoiserConfig | None = None,
    out_dir="benchmarks",
    runs_dir="runs/denoise",
    progress: bool = True,
    command: str = "",
) -> dict:
    train_spec = train_spec or DataSpec()
    heldout_spec = heldout_spec or DataSpec(name="heldout", views=8, clean_spp=4096)
    train_config = train_config or DenoiserConfig()
    runs_dir = Path(runs_dir)
    train_views = load_views(train_spec, progress)
    heldout = load_views(heldout_spec, progress)
    cost = generation_cost(train_views, train_spec)

    models, training = {}, {}
    for target in ("noisy", "clean"):
        cfg = DenoiserConfig(**{**train_config.__dict__, "target": target})
        finished = finished_checkpoint(runs_dir / target / "checkpoint.pt", cfg)
        if finished:  # a finished run with the same configuration: reuse it
            model, hist = load_checkpoint(runs_dir / target / "checkpoint.pt"), finished
        else:
            model, hist = train_denoiser(train_views, cfg, runs_dir / target, progress)
        models[target] = model
        training[target] = {
            "seconds": hist["seconds"],
            "final_loss": float(np.mean(hist["losses"][-100:])),
            "steps": cfg.steps,
            **model.stats(),
        }
    models["noisy-sampled"] = sample_weights(models["noisy"])
    training["noisy-sampled"] = {**models["noisy-sampled"].stats(), **level_stats(models["noisy-sampled"])}
    sessions = {}
    for name, model in models.items():
        path = export_denoiser(model, runs_dir / f"{name}.onnx", {"target": name})
        sessions[name] = OnnxDenoiser(path)
        training[name]["onnx_bytes"] = path.stat().st_size
    strengths = _pick_strengths(train_views[:8], train_spec.input_spp)

    labels = {
        "noisy": "Noise2Noise (ORT, path-sparse fp32)",
        "noisy-sampled": "Noise2Noise, integer-sampled 1x1 (ORT)",
        "clean": "clean-target model (ORT)",
    }
    rows, crops = [], []
    spps = list(heldout_spec.input_spp)
    crop_spp = 16 if 16 in spps else spps[len(spps) // 2]
    for vi, view in enumerate(heldout):
        ref = view["clean"]
        for spp in heldout_spec.input_spp:
            color = view[f"noisy_a_{spp}"]
            outputs = {"noisy input": Timing((0.0,), color)}
            for name, sess in sessions.items():
                outputs[labels[name]] = timing(lambda s=sess: s(color, view["albedo"], view["normal"]))
            for method, strength in strengths.items():
                outputs[f"skimage {method}"] = timing(
                    lambda m=method, s=strength: skimage_denoise(m, color, s)
                )
            oidn = timing(lambda: oidn_denoise(color, view["albedo"], view["normal"]))
            if oidn.result is not None:
                outputs["OIDN (pyoidn, albedo+normal)"] = oidn
            for method, t in outputs.items():
                img, seconds = t.result, t.seconds
                rows.append(
                    {
                        "view": vi,
                        "scene": view["meta"]["scene"],
                        "spp": spp,
                        "method": method,
                        "psnr": psnr(img, ref),
                        "ssim": ssim(img, ref),
                        "rel_mse": rel_mse(img, ref),
                        "seconds": seconds,
                    }
                )
            if spp == crop_spp and len(crops) < 3:
                crops.append((vi, {k: t.result for k, t in outputs.items()}, ref))

    methods = list(dict.fromkeys(r["method"] for r in rows))
    table = {}
    for m in methods:
        for spp in heldout_spec.input_spp:
            mine = [r for r in rows if r["method"] == m and r["spp"] == spp]
            table[f"{m} @ {spp} spp"] = {
                k: float(np.mean([r[k] for r in mine])) for k in ("psnr", "ssim", "rel_mse", "seconds")
            }
    t256 = _ort_time_256(sessions["noisy"])
    n2n, clean = labels["noisy"], labels["clean"]
    summary = {
        "n2n_minus_clean_target_db": {
            str(s): table[f"{n2n} @ {s} spp"]["psnr"] - table[f"{clean} @ {s} spp"]["psnr"]
            for s in heldout_spec.input_spp
        },
        "n2n_gain_over_input_db": {
            str(s): table[f"{n2n} @ {s} spp"]["psnr"] - table[f"noisy input @ {s} spp"]["psnr"] for s in spps
        },
        "n2n_minus_best_skimage_db": {
            str(s): table[f"{n2n} @ {s} spp"]["psnr"]
            - max(table[f"skimage {m} @ {s} spp"]["psnr"] for m in strengths)
            for s in heldout_spec.input_spp
        },
        "ort_256x256_seconds": t256,
        "skimage_strengths": strengths,
    }
    if any(r["method"].startswith("OIDN") for r in rows):
        oidn_name = [m for m in methods if m.startswith("OIDN")][0]
        summary["n2n_minus_oidn_db"] = {
            str(s): table[f"{n2n} @ {s} spp"]["psnr"] - table[f"{oidn_name} @ {s} spp"]["psnr"]
            for s in heldout_spec.input_spp
        }
    result = {
        "benchmark": "denoise",
        "command": command,
        "machine": machine_info(),
        "train_spec": train_spec.__dict__,
        "heldout_spec": heldout_spec.__dict__,
        "train_config": train_config.__dict__,
        "data_cost": cost,
        "training": training,
        "summary": summary,
        "table": table,
        "rows": rows,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, out_dir / "denoise.json")
    atomic_write_csv(rows, out_dir / "denoise.csv")
    _plot(table, methods, heldout_spec.input_spp, crops, out_dir / "denoise.png")
    return result


def _ort_time_256(session, repeats: int = 10) -> float:
    """Median seconds of one 256x256 denoise in ORT (random HDR-like input)."""
    rng = np.random.default_rng(0)
    color = rng.gamma(1.0, 0.5, (256, 256, 3)).astype(np.float32)
    albedo = rng.random((256, 256, 3), dtype=np.float32)
    normal = rng.random((256, 256, 3), dtype=np.float32) * 2 - 1
    return timing(lambda: session(color, albedo, normal), repeats, warmup=1).median_ms / 1e3


def _plot(table, methods, spps, crops, path: Path) -> None:
    plt = pyplot()
    fig = plt.figure(figsize=(3 * len(methods) / 1.5, 4 + 2.2 * len(crops)))
    grid = fig.add_gridspec(
        1 + len(crops), len(methods) + 1, height_ratios=[2] + [1] * len(crops), hspace=0.45
    )
    ax = fig.add_subplot(grid[0, :])
    for m in methods:
        ax.plot(spps, [table[f"{m} @ {s} spp"]["psnr"] for s in spps], marker="o", label=m)
    ax.set_xscale("log")
    ax.xaxis.set_minor_locator(plt.NullLocator())
    ax.set_xticks(spps, [str(s) for s in spps])
    ax.set_xlabel(f"input samples per pixel (images below: held-out views at {spps[len(spps) // 2]} spp)")
    ax.set_ylabel("PSNR (dB, sRGB) vs reference")
    ax.set_title("held-out views")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    for row, (_vi, outputs, ref) in enumerate(crops, start=1):
        panels = list(outputs.items()) + [("reference", ref)]
        for col, (name, img) in enumerate(panels[: len(methods) + 1]):
            a = fig.add_subplot(grid[row, col])
            a.imshow(srgb(img), interpolation="nearest")
            a.set_title(
                name.split(" (")[0].replace(", integer-sampled 1x1", "\ninteger-sampled") if row == 1 else "",
                fontsize=6,
            )
            a.axis("off")
    atomic_save_figure(fig, path)
    plt.close(fig)
