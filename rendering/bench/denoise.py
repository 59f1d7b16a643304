"""Denoising benchmark: held-out views at several spp, every method against the
high-spp reference, with inference times.

Methods: the noisy input; our Noise2Noise model (fp32, path-sparse 1x1 layers; with
``variance`` in its training config it also reads the render's variance AOV) and its
integer version (1x1 weights drawn by |w|-proportional sampling, one scale per
channel, no retraining), both run in ONNX Runtime; the model shipped in the package
(``rendering/models/denoiser.onnx``), to compare a new model with it; the same model
trained on clean targets (``clean_target``); scikit-image's non-local means, total
variation and bilateral filters on the tonemapped image (each with its strength
picked by PSNR on training views, or on ``tune`` views when the training views have
no clean targets); and Intel Open Image Denoise through ``pyoidn`` (HDR, with albedo
and normal) when it is installed. Every method gets the same inputs.

Held-out views (``HELDOUT``): two of each scene family in turn, references rendered as
two independent halves, so each reference's own noise is measured: the PSNR of one
half against the other plus 10 log10(4) = 6.02 dB estimates the reference's PSNR
against the truth (the mean of two halves has a quarter of the variance of their
difference), reported beside the best method's score (the margin should be >= 6 dB
for the scores to be the methods', not the reference's). Metrics: PSNR and SSIM on
sRGB at exposure 1 (scikit-image), relMSE on HDR radiance, per view, per scene family
and over all views.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcnn.bench.common import machine_info, pyplot, timing
from mcnn.files import atomic_save_figure, atomic_write_csv, atomic_write_json

from ..denoise.data import DataSpec, generation_cost, load_views
from ..denoise.export import DEFAULT_TILE, OnnxDenoiser, export_denoiser
from ..denoise.model import default_model_path, level_stats, sample_weights
from ..denoise.train import DenoiserConfig, finished_checkpoint, load_checkpoint, train_denoiser
from ..denoise.train import spp_levels as spp_levels_of
from ..image import linear_from_srgb, psnr, rel_mse, srgb, ssim

HELDOUT_SCENES = ("cornell-box", "occluded", "boxes", "uplight", "door", "window")
HELDOUT = DataSpec(
    name="heldout",
    views=12,
    input_spp=(4, 16, 64, 256),
    clean_spp=4096,
    scenes=HELDOUT_SCENES,
    scene_order="cycle",
    reference_halves=True,
)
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


def _pick_strengths(views, spps) -> dict:
    """Each scikit-image filter's strength with the best mean PSNR on training views, at the
    input spp of ``spps`` the training views have (all of theirs if none)."""
    spp_levels = [p for p in spps if f"noisy_a_{p}" in views[0]] or spp_levels_of(views[0])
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


LABELS = {
    "shipped": "shipped model (ORT, rendering/models)",
    "shipped-emission": "shipped model, emission AOV kept out (ORT)",
    "noisy": "Noise2Noise (ORT, path-sparse fp32)",
    "noisy-emission": "Noise2Noise, emission AOV kept out (ORT)",
    "noisy-dense": "Noise2Noise, dense twin (ORT)",
    "noisy-sampled": "Noise2Noise, integer-sampled 1x1 (ORT)",
    "clean": "clean-target model (ORT)",
    "clean-emission": "clean-target model, emission AOV kept out (ORT)",
}
OIDN_LABEL = "OIDN (pyoidn, albedo+normal)"


def _train_or_reuse(views, config: DenoiserConfig, folder: Path, progress: bool):
    """A finished run with exactly this configuration is reused, else trained."""
    finished = finished_checkpoint(folder / "checkpoint.pt", config)
    if finished:
        return load_checkpoint(folder / "checkpoint.pt"), finished
    return train_denoiser(views, config, folder, progress)


def denoise_benchmark(
    train_spec: DataSpec | None = None,
    heldout_spec: DataSpec | None = None,
    train_config: DenoiserConfig | None = None,
    out_dir="runs/bench-denoise",
    runs_dir="runs/denoise",
    progress: bool = True,
    command: str = "",
    dense_twin: bool = True,
    cornell_reference_spp: int = 4096,
    tiled_size: int = 2048,
    clean_target: bool = True,
    timing_sizes=(256, 512),
) -> dict:
    """Train (or reuse) the models, then score every method on the held-out views and on
    the Cornell box as users render it (``cornell_reference_spp`` 0: skip that part);
    time the models and OIDN at ``timing_sizes`` pixels a side and measure the memory of one
    ``tiled_size`` image denoised in tiles. ``clean_target`` False: no clean-target
    model (the training views may then have no clean targets)."""
    if not timing_sizes or min(timing_sizes) < 1:  # before any work
        raise ValueError(f"timing_sizes={list(timing_sizes)}: need at least one image side >= 1")
    train_spec = train_spec or DataSpec()
    heldout_spec = heldout_spec or HELDOUT
    train_config = train_config or DenoiserConfig()
    runs_dir = Path(runs_dir)
    train_views = load_views(train_spec, progress)
    heldout = load_views(heldout_spec, progress)
    cost = generation_cost(train_views, train_spec)

    variants = {"noisy": {}}
    if clean_target:
        variants["clean"] = {"target": "clean"}
    if dense_twin:
        variants["noisy-dense"] = {"density": 1.0}
    models, training, aov_of = {}, {}, {}
    for name, change in variants.items():
        cfg = DenoiserConfig(**{**train_config.__dict__, **change})
        model, hist = _train_or_reuse(train_views, cfg, runs_dir / name, progress)
        models[name] = model
        aov_of[name] = "reflected" if cfg.reflected_variance else "image"
        training[name] = {
            "seconds": hist["seconds"],
            "final_loss": float(np.mean(hist["losses"][-100:])),
            "steps": cfg.steps,
            **model.stats(),
        }
    models["noisy-sampled"] = sample_weights(models["noisy"])
    aov_of["noisy-sampled"] = aov_of["noisy"]
    training["noisy-sampled"] = {**models["noisy-sampled"].stats(), **level_stats(models["noisy-sampled"])}
    sessions = {}
    for name, model in models.items():
        path = export_denoiser(
            model, runs_dir / f"{name}.onnx", {"target": name, "variance_aov": aov_of[name]}
        )
        sessions[name] = OnnxDenoiser(path)
        training[name]["onnx_bytes"] = path.stat().st_size
        training[name]["inputs"] = list(model.inputs)
    sessions["shipped"] = OnnxDenoiser(default_model_path())
    spps = list(heldout_spec.input_spp)
    tuning = train_views[:4]
    if not all("clean" in v for v in tuning):  # Noise2Noise-only training views: tune on views of their own
        tune_spec = DataSpec(
            name="tune",
            views=4,
            size=train_spec.size,
            input_spp=tuple(spps),
            clean_spp=512,
            scenes=train_spec.scenes,
            seed=train_spec.seed,
            max_depth=train_spec.max_depth,
        )
        tuning = load_views(tune_spec, progress)
    strengths = _pick_strengths(tuning, spps)
    methods = _methods(sessions, strengths)

    rows, crops, references = [], [], []
    crop_spp = 16 if 16 in spps else spps[len(spps) // 2]
    for vi, view in enumerate(heldout):
        if "clean_a" in view:
            self_psnr = psnr(view["clean_a"], view["clean_b"])
            references.append(
                {
                    "view": vi,
                    "scene": view["meta"]["scene"],
                    "halves_psnr": self_psnr,
                    "reference_psnr_estimate": self_psnr + 10 * np.log10(4.0),
                }
            )
        for spp in spps:
            variances = {"image": view[f"variance_a_{spp}"], "reflected": view[f"reflected_variance_a_{spp}"]}
            aovs = (view["albedo"], view["normal"], variances, view["emission"])
            outputs = _score(methods, view[f"noisy_a_{spp}"], *aovs)
            for method, (img, seconds) in outputs.items():
                rows.append(
                    {
                        "view": vi,
                        "scene": view["meta"]["scene"],
                        "spp": spp,
                        "method": method,
                        **_metrics(img, view["clean"]),
                        "seconds": seconds,
                    }
                )
            if spp == crop_spp and len(crops) < 3:
                crops.append(
                    (f"held-out view {vi}", {k: img for k, (img, _) in outputs.items()}, view["clean"])
                )

    names = list(dict.fromkeys(r["method"] for r in rows))
    table = {}
    for m in names:
        for spp in spps:
            mine = [r for r in rows if r["method"] == m and r["spp"] == spp]
            table[f"{m} @ {spp} spp"] = {
                k: float(np.mean([r[k] for r in mine])) for k in ("psnr", "ssim", "rel_mse", "seconds")
            }
    # the Noise2Noise model as it is meant to run: with the emission AOV when trained without lights
    n2n = LABELS["noisy-emission"] if train_config.emission else LABELS["noisy"]
    summary = _summary(table, names, spps, strengths, n2n)
    summary["per_family"] = _per_family(rows, names, spps, n2n)
    summary["worst_family_minus_nl_means_db"] = _worst_family(summary["per_family"])
    if references:
        summary["references"] = _reference_noise(references, table, names, spps)
    summary["ort_seconds"] = {
        size: {name: _ort_time(session, size) for name, session in sessions.items()} for size in timing_sizes
    }
    summary["oidn_seconds"] = {size: _oidn_time(size) for size in timing_sizes}
    summary["tiled"] = tiled_run_memory(runs_dir / "noisy.onnx", tiled_size)
    if cornell_reference_spp:
        cornell = _cornell_box(
            methods, train_spec.size, cornell_reference_spp, heldout_spec.max_depth, progress, n2n
        )
        images, reference = cornell.pop("images"), cornell.pop("reference")
        summary["cornell_box"] = cornell
        crops.insert(0, ("Cornell box", images, reference))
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
    _plot(table, names, spps, crops[:3], out_dir / "denoise.png")
    return result


def _methods(sessions: dict, strengths: dict) -> dict:
    """name -> f(color, albedo, normal, variances, emission): every denoiser of the benchmark,
    on equal inputs (``variances``: {"image": the variance AOV, "reflected": the reflected
    variance AOV}, read by the models trained with one, by no other; the emission AOV by
    the "emission AOV kept out" rows of the new, the shipped and the clean-target model,
    as ``mcnn-render denoise --emission`` uses it: lights seen directly kept out of the
    filter, each model given the variance AOV it was trained on, ``OnnxDenoiser.variance_aov``)."""
    methods = {
        LABELS[name]: lambda c, a, n, v, e, s=s: s(c, a, n, variance=v["image"])
        for name, s in sessions.items()
    }
    for name in ("noisy", "shipped", "clean"):
        if name not in sessions:
            continue
        methods[LABELS[f"{name}-emission"]] = lambda c, a, n, v, e, s=sessions[name]: s(
            c, a, n, variance=v[s.variance_aov], emission=e
        )
    for method, strength in strengths.items():
        methods[f"skimage {method}"] = lambda c, a, n, v, e, m=method, s=strength: skimage_denoise(m, c, s)
    if oidn_denoise(*(np.zeros((8, 8, 3), np.float32),) * 3) is not None:
        methods[OIDN_LABEL] = lambda c, a, n, v, e: oidn_denoise(c, a, n)
    return methods


def _score(methods: dict, color, albedo, normal, variance, emission) -> dict:
    """method -> (image, seconds), the noisy input first."""
    outputs = {"noisy input": (color, 0.0)}
    for name, fn in methods.items():
        t = timing(lambda f=fn: f(color, albedo, normal, variance, emission))
        outputs[name] = (t.result, t.seconds)
    return outputs


def _per_family(rows: list[dict], names, spps, n2n: str) -> dict:
    """{scene family: {spp: {method: mean PSNR}, "n2n_minus_nl_means_db": {spp: dB}}}."""
    out = {}
    for scene in dict.fromkeys(r["scene"] for r in rows):
        mine = [r for r in rows if r["scene"] == scene]
        psnrs = {
            str(s): {
                m: float(np.mean([r["psnr"] for r in mine if r["method"] == m and r["spp"] == s]))
                for m in names
            }
            for s in spps
        }
        out[scene] = {
            "views": len({r["view"] for r in mine}),
            "psnr": psnrs,
            "n2n_minus_nl_means_db": {s: p[n2n] - p["skimage nl-means"] for s, p in psnrs.items()},
        }
        if OIDN_LABEL in names:
            out[scene]["n2n_minus_oidn_db"] = {s: p[n2n] - p[OIDN_LABEL] for s, p in psnrs.items()}
    return out


def _worst_family(per_family: dict) -> dict:
    """{spp: {"family", "db"}}: the scene family where the Noise2Noise row is furthest below
    (or least above) NL-means at each input spp, the issue's "not worse on any family" check."""
    spps = next(iter(per_family.values()))["n2n_minus_nl_means_db"]
    worst = {}
    for s in spps:
        family = min(per_family, key=lambda f: per_family[f]["n2n_minus_nl_means_db"][s])
        worst[s] = {"family": family, "db": per_family[family]["n2n_minus_nl_means_db"][s]}
    return worst


def _reference_noise(references: list[dict], table: dict, names, spps) -> dict:
    """The references' own PSNR (estimated from their halves) against the best method's mean
    score per input spp: the margin should be >= 6 dB."""
    estimate = float(np.mean([r["reference_psnr_estimate"] for r in references]))
    best = {str(s): max(table[f"{m} @ {s} spp"]["psnr"] for m in names if m != "noisy input") for s in spps}
    return {
        "per_view": references,
        "mean_reference_psnr_estimate": estimate,
        "lowest_reference_psnr_estimate": float(min(r["reference_psnr_estimate"] for r in references)),
        "best_method_psnr": best,
        "margin_db": {s: estimate - b for s, b in best.items()},
    }


def _metrics(image, reference) -> dict:
    return {
        "psnr": psnr(image, reference),
        "ssim": ssim(image, reference),
        "rel_mse": rel_mse(image, reference),
    }


def _summary(table: dict, names, spps, strengths, n2n: str) -> dict:
    """The issue's margins in dB, per input spp, of the Noise2Noise row ``n2n``."""

    def margin(a, b):
        return {str(s): table[f"{a} @ {s} spp"]["psnr"] - table[f"{b} @ {s} spp"]["psnr"] for s in spps}

    best_skimage = {str(s): max(table[f"skimage {m} @ {s} spp"]["psnr"] for m in strengths) for s in spps}
    summary = {
        "n2n_row": n2n,
        "n2n_gain_over_input_db": margin(n2n, "noisy input"),
        "n2n_minus_nl_means_db": margin(n2n, "skimage nl-means"),
        "n2n_minus_best_skimage_db": {
            str(s): table[f"{n2n} @ {s} spp"]["psnr"] - best_skimage[str(s)] for s in spps
        },
        "skimage_strengths": strengths,
    }
    if LABELS["clean"] in names:  # like with like: both with the emission AOV, or both without
        clean = LABELS["clean-emission"] if n2n == LABELS["noisy-emission"] else LABELS["clean"]
        summary["n2n_minus_clean_target_db"] = margin(n2n, clean)
    # against the shipped model run the same way (with or without the emission AOV)
    summary["n2n_minus_shipped_db"] = margin(
        n2n, LABELS["shipped-emission"] if n2n == LABELS["noisy-emission"] else LABELS["shipped"]
    )
    summary["n2n_gain_16_to_64_db"] = (
        table[f"{n2n} @ 64 spp"]["psnr"] - table[f"{n2n} @ 16 spp"]["psnr"] if {16, 64} <= set(spps) else None
    )
    if LABELS["noisy-dense"] in names:
        summary["n2n_minus_dense_twin_db"] = margin(n2n, LABELS["noisy-dense"])
    if OIDN_LABEL in names:
        summary["n2n_minus_oidn_db"] = margin(n2n, OIDN_LABEL)
    return summary


def _cornell_box(
    methods: dict, size: int, reference_spp: int, max_depth: int, progress: bool, n2n_row: str
) -> dict:
    """Every method on the Cornell box at ``size`` and 16 spp (the render a user makes with
    ``mcnn-render render --scene cornell-box --spp 16 --aovs``) against a cached
    ``reference_spp`` independent-sampler reference."""
    from ..driver import RenderSettings, render
    from ..scene.builtin import builtin_scene
    from .reference import reference_image

    result = render(
        builtin_scene("cornell-box"),
        RenderSettings(width=size, height=size, spp=16, max_depth=max_depth),
    )
    reference = reference_image("cornell-box", size, reference_spp, progress, max_depth)
    color, albedo, normal = (x.float().numpy() for x in (result.image, result.albedo, result.normal))
    variances = {
        "image": result.variance[..., :1].float().numpy(),
        "reflected": result.reflected_variance[..., :1].float().numpy(),
    }
    outputs = _score(methods, color, albedo, normal, variances, result.emission.float().numpy())
    scores = {name: _metrics(img, reference) for name, (img, _) in outputs.items()}
    n2n = scores[n2n_row]["psnr"]
    out = {
        "size": size,
        "spp": 16,
        "reference_spp": reference_spp,
        "psnr_ssim_rel_mse": scores,
        "n2n_gain_over_input_db": n2n - scores["noisy input"]["psnr"],
        "n2n_minus_nl_means_db": n2n - scores["skimage nl-means"]["psnr"],
        "images": {name: img for name, (img, _) in outputs.items()},
        "reference": reference,
    }
    if OIDN_LABEL in scores:
        out["n2n_minus_oidn_db"] = n2n - scores[OIDN_LABEL]["psnr"]
    return out


def _test_images(size: int):
    """Random HDR-like (color, albedo, normal, variance) of size x size pixels."""
    rng = np.random.default_rng(0)
    color = rng.gamma(1.0, 0.5, (size, size, 3)).astype(np.float32)
    albedo = rng.random((size, size, 3), dtype=np.float32)
    normal = rng.random((size, size, 3), dtype=np.float32) * 2 - 1
    variance = (0.1 * color.mean(-1, keepdims=True) ** 2).astype(np.float32)
    return color, albedo, normal, variance


def _ort_time(session, size: int, repeats: int = 7) -> float:
    """Median seconds of one size x size denoise in ORT (random HDR-like input)."""
    c, a, n, v = _test_images(size)
    return timing(lambda: session(c, a, n, variance=v), repeats, warmup=1).median_ms / 1e3


def tiled_run_memory(model_path, size: int, tile: int = DEFAULT_TILE) -> dict:
    """Seconds and peak resident memory of one size x size denoise in ``tile`` tiles, run in a
    fresh process, so the peak is that run's alone: its address space's high-water mark
    (VmHWM of /proc/self/status, ``peak_from`` "VmHWM"). Not ru_maxrss, which Linux carries
    over from the parent through fork and exec: spawned from a benchmark holding 2.4 GB it
    read 2398 MB for a run whose own peak was 1437 MB (the figures of 2026-12-20 and
    earlier were read so). Where /proc is missing, ru_maxrss (``peak_from`` "ru_maxrss")."""
    import subprocess
    import sys

    code = (
        "import resource, time\n"
        "from rendering.bench.denoise import _test_images\n"
        "from rendering.denoise.export import OnnxDenoiser\n"
        f"d = OnnxDenoiser({str(model_path)!r}); c, a, n, v = _test_images({size})\n"
        f"t = time.perf_counter(); d(c, a, n, tile={tile}, variance=v); t = time.perf_counter() - t\n"
        "try:\n"
        "    status = open('/proc/self/status').read().split('\\n')\n"
        "    peak, source = [l.split()[1] for l in status if l.startswith('VmHWM:')][0], 'VmHWM'\n"
        "except (OSError, IndexError):\n"
        "    peak, source = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, 'ru_maxrss'\n"
        "print(t, peak, source)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    seconds, peak_kb, source = run.stdout.split()[-3:]
    return {
        "size": size,
        "tile": tile,
        "seconds": float(seconds),
        "peak_rss_mb": int(peak_kb) / 1024,
        "peak_from": source,
    }


def _oidn_time(size: int, repeats: int = 7) -> float | None:
    """Median seconds of one size x size OIDN denoise (None without pyoidn)."""
    images = _test_images(size)[:3]
    if oidn_denoise(*images) is None:
        return None
    return timing(lambda: oidn_denoise(*images), repeats, warmup=1).median_ms / 1e3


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
    ax.set_xlabel("input samples per pixel (below: the central half of images at 16 spp)")
    ax.set_ylabel("PSNR (dB, sRGB) vs reference")
    ax.set_title("held-out views")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    for row, (title, outputs, ref) in enumerate(crops, start=1):
        panels = list(outputs.items()) + [("reference", ref)]
        h, w = ref.shape[:2]
        window = (slice(h // 4, h // 4 + h // 2), slice(w // 4, w // 4 + w // 2))  # the central half
        for col, (name, img) in enumerate(panels[: len(methods) + 1]):
            a = fig.add_subplot(grid[row, col])
            a.imshow(srgb(img[window]), interpolation="nearest")
            if row == 1:
                a.set_title(name.split(" (")[0].replace(", ", ",\n"), fontsize=6)
            if col == 0:
                a.text(
                    -0.08, 0.5, title, transform=a.transAxes, rotation=90, va="center", ha="right", fontsize=6
                )
            a.axis("off")
    atomic_save_figure(fig, path)
    plt.close(fig)
