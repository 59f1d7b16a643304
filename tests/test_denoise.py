import json
import sys

import numpy as np
import pytest
import torch

from rendering.denoise.data import DataSpec, generation_cost, load_views
from rendering.denoise.export import OnnxDenoiser, export_denoiser
from rendering.denoise.model import Denoiser, default_model_path, denoise_torch, level_stats, sample_weights
from rendering.denoise.train import (
    DenoiserConfig,
    _augment,
    load_checkpoint,
    pooled_render,
    relative_l2,
    train_denoiser,
    training_batch,
)
from rendering.image import read_exr, rel_mse, write_exr


def _images(h, w, seed=0, scale=3.0):
    rng = np.random.default_rng(seed)
    return (
        rng.gamma(1.0, scale / 3, (h, w, 3)).astype(np.float32),
        rng.random((h, w, 3), dtype=np.float32),
        (rng.random((h, w, 3), dtype=np.float32) * 2 - 1),
    )


@pytest.fixture(scope="module")
def small_model():
    return Denoiser(widths=(8, 12, 16), density=0.5, seed=3)


@pytest.mark.parametrize("h, w", [(37, 51), (8, 8), (3, 5), (1, 1)])
def test_onnx_runtime_matches_torch_at_any_size(small_model, tmp_path, h, w):
    color, albedo, normal = _images(h, w)
    path = export_denoiser(small_model, tmp_path / "d.onnx")
    ort_out = OnnxDenoiser(path)(color, albedo, normal)
    ref = denoise_torch(small_model, color, albedo, normal)
    assert ort_out.shape == (h, w, 3) and ref.shape == (h, w, 3)
    np.testing.assert_allclose(ort_out, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "options",
    [
        {"kernel": 0},
        {"demodulate": False},
        {"kernel": 3, "density": 1.0},
        {"scales": 1},
        {"scales": 2},
        {"guided": False},
    ],
)
def test_every_head_and_input_option_matches_in_ort(options, tmp_path):
    """Direct prediction (kernel=0), no albedo demodulation, a dense 3x3-kernel model, one
    scale and two of three, no cross-bilateral terms, with random heads (alpha far from its
    initial 0.5) and random guide weights."""
    model = Denoiser(widths=(8, 12, 16), seed=4, **{"density": 0.5, **options})
    with torch.no_grad():
        for head in model.heads:
            head.layer.weight.normal_()
            head.layer.bias.normal_()
        if model.guided:
            model.guide_log_weights.normal_()
    color, albedo, normal = _images(19, 22, seed=5)
    out = OnnxDenoiser(export_denoiser(model, tmp_path / "d.onnx"))(color, albedo, normal)
    assert np.isfinite(out).all() and out.std() > 1e-3  # a real image, not a constant
    np.testing.assert_allclose(out, denoise_torch(model, color, albedo, normal), rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_sampled_model_has_integer_levels_and_matches_in_ort(small_model, tmp_path):
    from mcnn.quantize import QuantizedLinear

    tern = sample_weights(small_model)
    layers = [l for l in tern.pointwise_layers() if isinstance(l, QuantizedLinear)]
    assert len(layers) == 10 and all(l.levels.dtype in (torch.int8, torch.int16) for l in layers)
    stats = level_stats(tern)
    assert 0 < stats["unit_level_fraction"] <= 1 and stats["max_level"] >= 1
    # with one sample per neuron every row is ternary
    assert all(
        bool(l.ternary_rows().all())
        for l in sample_weights(small_model, samples_per_neuron=1).pointwise_layers()
        if isinstance(l, QuantizedLinear)
    )
    # unbiased: the mean of many sampled weights approaches the trained ones
    layer = small_model.pointwise_layers()[1]
    with torch.no_grad():
        mean = (
            sum(sample_weights(small_model, seed=s).pointwise_layers()[1].dense_weight() for s in range(200))
            / 200
        )
        assert float((mean - layer.dense_weight()).abs().max()) < 0.2 * float(
            layer.dense_weight().abs().max()
        )
    color, albedo, normal = _images(20, 24, seed=1)
    out = OnnxDenoiser(export_denoiser(tern, tmp_path / "t.onnx"))(color, albedo, normal)
    np.testing.assert_allclose(out, denoise_torch(tern, color, albedo, normal), rtol=1e-4, atol=1e-5)


def test_fireflies_hdr_nan_inf_and_black_images_stay_finite(small_model, tmp_path):
    session = OnnxDenoiser(export_denoiser(small_model, tmp_path / "d.onnx"))
    color, albedo, normal = _images(16, 16)
    color[3, 4] = 1e4
    color[5, 5] = np.inf
    color[6, 6] = np.nan
    color[7, 7] = -5
    albedo[0, 0] = np.nan
    normal[1, 1] = -np.inf
    for c in (color, np.zeros_like(color), np.full_like(color, 1e4)):
        for fn in (session, lambda *a: denoise_torch(small_model, *a)):
            out = fn(c, albedo, normal)
            assert np.isfinite(out).all() and (out >= 0).all()


@pytest.mark.parametrize(
    "shapes, match",
    [
        (((8, 8, 3), (8, 9, 3), (8, 8, 3)), "sizes differ"),
        (((8, 8, 3), (8, 8, 4), (8, 8, 3)), "albedo"),
        (((8, 8), (8, 8, 3), (8, 8, 3)), "color"),
        (((0, 8, 3), (0, 8, 3), (0, 8, 3)), "empty"),
    ],
)
def test_mismatched_or_malformed_aovs_are_clear_errors(small_model, tmp_path, shapes, match):
    session = OnnxDenoiser(export_denoiser(small_model, tmp_path / "d.onnx"))
    arrays = [np.zeros(s, np.float32) for s in shapes]
    with pytest.raises(ValueError, match=match):
        session(*arrays)


def test_scale_options_are_checked():
    assert Denoiser(widths=(8, 12, 16)).scales == 3  # 0: every level
    assert Denoiser(widths=(8, 12, 16), kernel=0).scales == 1
    with pytest.raises(ValueError, match="scales=4"):
        Denoiser(widths=(8, 12, 16), scales=4)
    with pytest.raises(ValueError, match="scales=2"):
        Denoiser(widths=(8, 12, 16), kernel=0, scales=2)


def test_coarse_scales_widen_the_filter():
    """Uniform kernels at every scale with alpha = beta = 1 average a flat noisy image over
    far more than one k x k window: the noise falls by 1.6x or more per scale."""
    rng = np.random.default_rng(0)
    color = rng.gamma(1.0, 1.0, (64, 64, 3)).astype(np.float32)
    albedo, normal = np.full_like(color, 0.5), np.zeros_like(color)
    stds = []
    for scales in (1, 2, 3):
        model = Denoiser(widths=(8, 12, 16), scales=scales, seed=1, guided=False)
        with torch.no_grad():
            for head in model.heads:
                head.layer.weight.zero_()
                head.layer.bias.zero_()
                if head.layer.out_features > 25:
                    head.layer.bias[25:] = 30.0  # alpha = beta = sigmoid(30) = 1
        stds.append(float(denoise_torch(model, color, albedo, normal)[16:48, 16:48].std()))
    assert stds[0] > 1.6 * stds[1] > 1.6**2 * stds[2], stds


def test_cross_bilateral_terms_stop_the_kernel_at_albedo_edges():
    """With zero heads the kernels are the guide terms alone: on a flat noisy image split into
    two albedos (filtered without demodulation, which would hide the step), strong albedo
    weights keep each side's mean (no bleeding across), weak ones blur the step."""
    rng = np.random.default_rng(0)
    albedo = np.full((32, 32, 3), 0.2, np.float32)
    albedo[:, 16:] = 0.8
    color = (albedo * rng.gamma(20.0, 1 / 20, (32, 32, 3))).astype(np.float32)  # radiance = albedo x noise
    normal = np.zeros_like(color)
    errors = {}
    for albedo_weight in (1e-3, 1e3):
        model = Denoiser(widths=(8,), seed=1, demodulate=False)
        with torch.no_grad():
            model.heads[0].layer.weight.zero_()
            model.guide_log_weights[:] = torch.log(torch.tensor([1e-3, albedo_weight, 1e-3]))
        out = denoise_torch(model, color, albedo, normal)
        errors[albedo_weight] = float(np.abs(out[:, 14:18] - albedo[:, 14:18]).mean())
    assert errors[1e3] < 0.5 * errors[1e-3], errors


def test_augmentation_moves_every_image_alike_and_turns_the_normals():
    rng = np.random.default_rng(3)
    x = torch.from_numpy(rng.random((3, 6, 5), dtype=np.float32))
    n = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(3, 6, 5)).astype(np.float32)), dim=0)
    seen = set()
    for seed in range(40):
        out = _augment(
            {"input": x, "target": x.clone(), "albedo": x.clone(), "normal": n}, np.random.default_rng(seed)
        )
        assert torch.equal(out["input"], out["target"]) and torch.equal(out["input"], out["albedo"])
        torch.testing.assert_close(out["normal"].norm(dim=0), torch.ones(out["normal"].shape[1:]))
        seen.add(tuple(out["input"].shape))
        # the same pixel values, moved and with channels permuted
        np.testing.assert_allclose(np.sort(out["input"].flatten().numpy()), np.sort(x.flatten().numpy()))
    assert seen == {(3, 6, 5), (3, 5, 6)}  # transposes happen


def test_pooled_targets_weight_renders_by_spp_and_come_from_the_other_half(tiny_views):
    train, _ = tiny_views
    view = train[0]
    np.testing.assert_allclose(
        pooled_render(view, "b"), (2 * view["noisy_b_2"] + 8 * view["noisy_b_8"]) / 10, rtol=1e-6
    )
    config = DenoiserConfig(batch=16, crop=16, augment=False)
    feat, target, _ = training_batch([view], config, np.random.default_rng(0))
    halves = set()
    for f, t in zip(feat, target):
        t = t.permute(1, 2, 0).numpy()
        (half,) = [h for h in "ab" if np.array_equal(t, pooled_render(view, h))]
        other = "b" if half == "a" else "a"
        x = torch.expm1(f[:3]).permute(1, 2, 0).numpy()
        assert any(np.allclose(x, view[f"noisy_{other}_{s}"], rtol=1e-4, atol=1e-5) for s in (2, 8))
        halves.add(half)
    assert halves == {"a", "b"}


def test_input_levels_restrict_the_drawn_inputs_but_targets_pool_every_level(tiny_views):
    train, _ = tiny_views
    view = train[0]
    config = DenoiserConfig(batch=16, crop=16, augment=False, input_levels=(8,), spp_weighting="sqrt")
    feat, target, weights = training_batch([view], config, np.random.default_rng(0))
    for f, t in zip(feat, target):
        t = t.permute(1, 2, 0).numpy()
        (half,) = [h for h in "ab" if np.array_equal(t, pooled_render(view, h))]  # pooled over 2 and 8
        x = torch.expm1(f[:3]).permute(1, 2, 0).numpy()
        other = "b" if half == "a" else "a"
        np.testing.assert_allclose(x, view[f"noisy_{other}_8"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(weights, torch.ones(16))  # sqrt(8) / mean over the drawn levels
    with pytest.raises(ValueError, match=r"no renders at \[4\] spp"):
        training_batch([view], DenoiserConfig(input_levels=(4, 8)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="input_levels="):
        DenoiserConfig(input_levels=(0, 8))


def test_relative_l2_is_minimised_by_the_mean():
    rng = np.random.default_rng(0)
    y = torch.from_numpy(rng.exponential(2.0, 20000))  # noisy targets of mean 2
    values = torch.linspace(1.0, 3.0, 201, dtype=torch.float64)
    losses = []
    for v in values:  # the gradient sees a fixed denominator: minimise over f with f_detached = f
        f = torch.full_like(y, float(v), requires_grad=True)
        relative_l2(f, y).backward()
        losses.append(float(f.grad.sum()))
    zero = float(values[int(np.argmin(np.abs(losses)))])
    assert abs(zero - float(y.mean())) < 0.02


@pytest.fixture(scope="module")
def tiny_views(tmp_path_factory):
    patch = pytest.MonkeyPatch()
    patch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("cache")))
    train = load_views(
        DataSpec(name="train", views=6, size=16, input_spp=(2, 8), clean_spp=256), progress=False
    )
    held = load_views(
        DataSpec(name="heldout", views=2, size=16, input_spp=(2, 8), clean_spp=1024), progress=False
    )
    yield train, held
    patch.undo()


def test_views_are_cached_deterministic_and_costed(tiny_views):
    train, held = tiny_views
    spec = DataSpec(name="train", views=6, size=16, input_spp=(2, 8), clean_spp=256)
    again = load_views(spec, progress=False)  # from the cache
    np.testing.assert_array_equal(again[0]["noisy_a_2"], train[0]["noisy_a_2"])
    assert not np.array_equal(train[0]["noisy_a_2"], train[0]["noisy_b_2"])  # independent noise
    assert {"albedo", "normal", "clean"} <= set(train[0])
    cost = generation_cost(train, spec)
    assert cost["clean_over_noisy_time"] > 1
    # from the recorded per-render times (their order between 2 and 8 spp is left to the
    # clock: at 16x16 a render's fixed cost dominates and a loaded machine reorders them)
    for spp in ("2", "8"):
        times = [t for v in train for t in v["meta"]["noisy_seconds_by_spp"][spp]]
        want = cost["clean_seconds"] / len(train) / (sum(times) / len(times))
        assert cost["clean_over_one_noisy_target"][spp] == pytest.approx(want) and want > 1
    no_clean = [{k: v for k, v in view.items() if k != "clean"} for view in train]
    with pytest.raises(ValueError, match="clean targets"):
        train_denoiser(
            no_clean, DenoiserConfig(target="clean", steps=1, crop=16, widths=(8, 16)), progress=False
        )
    assert not np.array_equal(held[0]["clean"], train[0]["clean"])


@pytest.mark.slow
def test_a_tiny_model_trained_noise2noise_lowers_the_error(tiny_views, tmp_path):
    train, held = tiny_views
    config = DenoiserConfig(
        target="noisy",
        steps=200,
        batch=8,
        crop=16,
        lr=5e-3,
        widths=(8, 16),
        density=0.5,
        seed=0,
        checkpoint_every=100,
    )
    model, history = train_denoiser(train, config, tmp_path, progress=False)
    assert len(history["losses"]) == 200 and np.isfinite(history["losses"]).all()
    before = np.mean([rel_mse(v["noisy_a_2"], v["clean"]) for v in held])
    after = np.mean(
        [rel_mse(denoise_torch(model, v["noisy_a_2"], v["albedo"], v["normal"]), v["clean"]) for v in held]
    )
    assert after < 0.8 * before, (before, after)
    restored = load_checkpoint(tmp_path / "checkpoint.pt")
    v = held[0]
    np.testing.assert_allclose(
        denoise_torch(restored, v["noisy_a_2"], v["albedo"], v["normal"]),
        denoise_torch(model, v["noisy_a_2"], v["albedo"], v["normal"]),
    )


def test_checkpoints_from_before_scales_still_load(tmp_path):
    """Checkpoints written before multi-scale heads (one `head`, no `scales`) load as one scale."""
    model = Denoiser(widths=(8, 12), scales=1, seed=2)
    config = {k: v for k, v in model.config().items() if k != "scales"}
    state = {k.replace("heads.0.", "head.", 1): v for k, v in model.state_dict().items()}
    torch.save({"kind": "mcnn-denoiser", "model": config, "state": state}, tmp_path / "old.pt")
    restored = load_checkpoint(tmp_path / "old.pt")
    color, albedo, normal = _images(12, 12)
    np.testing.assert_array_equal(
        denoise_torch(restored, color, albedo, normal), denoise_torch(model, color, albedo, normal)
    )


def test_bad_checkpoint_and_model_files(tmp_path):
    bad = tmp_path / "x.pt"
    torch.save({"kind": "something else"}, bad)
    with pytest.raises(ValueError, match="not an mcnn denoiser"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        OnnxDenoiser(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not onnx")
    with pytest.raises(ValueError, match="not a valid ONNX"):
        OnnxDenoiser(tmp_path / "junk.onnx")
    with pytest.raises(ValueError, match="target"):
        DenoiserConfig(target="other")


def test_a_light_seen_directly_is_kept_out_of_the_filter(small_model, tmp_path):
    """denoise(c + E, emission=E) = denoise(c) + E: a light's own radiance (the emission
    AOV) is added back unfiltered, so it neither blooms into its neighbours nor darkens;
    without the AOV the same light changes pixels far outside it."""
    color, albedo, normal = _images(32, 40, scale=0.5)
    light = np.zeros_like(color)
    light[4:9, 10:20] = [18.4, 14.0, 6.8]
    path = export_denoiser(small_model, tmp_path / "d.onnx")
    onnx_denoiser = OnnxDenoiser(path)
    for denoise in (lambda *a, **k: denoise_torch(small_model, *a, **k), onnx_denoiser):
        plain = denoise(color, albedo, normal)
        kept = denoise(color + light, albedo, normal, emission=light)
        np.testing.assert_allclose(kept, plain + light, rtol=1e-4, atol=1e-4)
        bloomed = denoise(color + light, albedo, normal)
        assert np.abs(bloomed - plain)[20:].max() > 1e-3  # rows 11 and more below the light
    tiled = onnx_denoiser(color + light, albedo, normal, tile=16, emission=light)
    np.testing.assert_allclose(tiled, kept, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"emission: shape \(32, 39, 3\), expected the color's"):
        onnx_denoiser(color, albedo, normal, emission=light[:, :39])


@pytest.mark.slow
def test_shipped_model_and_denoise_cli(tmp_path, capsys):
    from rendering.cli import main

    assert default_model_path().is_file()
    meta = OnnxDenoiser().metadata
    assert meta["kind"] == "denoiser" and json.loads(meta["stats"])["pointwise_density"] < 1
    color, albedo, normal = _images(20, 30, scale=1.0)
    variance = 0.05 * color**2  # the shipped model may read the variance AOV: every call gives it
    for name, img in (("noisy", color), ("albedo", albedo), ("normal", normal), ("variance", variance)):
        write_exr(tmp_path / f"{name}.exr", img)
    var = ["--variance", str(tmp_path / "variance.exr")]
    rc = main(
        [
            "denoise",
            "--in",
            str(tmp_path / "noisy.exr"),
            "--albedo",
            str(tmp_path / "albedo.exr"),
            "--normal",
            str(tmp_path / "normal.exr"),
            "--out",
            str(tmp_path / "clean.exr"),
            *var,
        ]
    )
    assert rc == 0 and (tmp_path / "clean.png").is_file()
    out = read_exr(tmp_path / "clean.exr")
    assert out.shape == (20, 30, 3) and np.isfinite(out).all()
    write_exr(tmp_path / "small.exr", albedo[:10])
    rc = main(
        [
            "denoise",
            "--in",
            str(tmp_path / "noisy.exr"),
            "--albedo",
            str(tmp_path / "small.exr"),
            "--normal",
            str(tmp_path / "normal.exr"),
            "--out",
            str(tmp_path / "c2.exr"),
            *var,
        ]
    )
    assert rc == 2 and "sizes differ" in capsys.readouterr().err
    # an RGBA render (the common layout) is denoised and keeps its alpha
    alpha = np.full((20, 30), 0.5, np.float32)
    write_exr(tmp_path / "rgba.exr", color, alpha)
    args = ["denoise", "--in", str(tmp_path / "rgba.exr"), "--albedo", str(tmp_path / "albedo.exr")]
    assert (
        main([*args, "--normal", str(tmp_path / "normal.exr"), *var, "--out", str(tmp_path / "c3.exr")]) == 0
    )
    rgb, kept = read_exr(tmp_path / "c3.exr", with_alpha=True)
    np.testing.assert_array_equal(rgb, out)
    np.testing.assert_array_equal(kept, alpha)
    # --emission: the light seen directly is added back, not filtered
    light = np.zeros_like(color)
    light[2:6, 3:9] = 20.0
    write_exr(tmp_path / "lit.exr", color + light)
    write_exr(tmp_path / "emission.exr", light)
    # the same variance as the variance of what is filtered (the shipped model reads the reflected one)
    write_exr(tmp_path / "lit.reflected-variance.exr", variance)
    var = ["--variance", str(tmp_path / "lit.reflected-variance.exr")]
    args = ["denoise", "--in", str(tmp_path / "lit.exr"), "--albedo", str(tmp_path / "albedo.exr")]
    args += ["--normal", str(tmp_path / "normal.exr"), "--emission", str(tmp_path / "emission.exr"), *var]
    assert main([*args, "--out", str(tmp_path / "c4.exr")]) == 0
    np.testing.assert_allclose(read_exr(tmp_path / "c4.exr"), out + light, rtol=1e-3, atol=1e-3)


@pytest.mark.slow
def test_train_denoiser_and_bench_denoise_cli(tmp_path, monkeypatch):
    from rendering.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    data = ["--views", "2", "--size", "16", "--input-spp", "2,4", "--clean-spp", "8"]
    rc = main(
        [
            "train-denoiser",
            *data,
            "--steps",
            "5",
            "--widths",
            "8,16",
            "--crop",
            "16",
            "--scales",
            "1",
            "--noisy-target",
            "pair",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ]
    )
    assert rc == 0
    report = json.loads((tmp_path / "run" / "train.json").read_text())
    assert report["data_cost"]["views"] == 2 and (tmp_path / "run" / "checkpoint.pt").is_file()
    assert (
        report["train"]["noisy_target"] == "pair"
        and load_checkpoint(tmp_path / "run" / "checkpoint.pt").scales == 1
    )
    assert OnnxDenoiser(tmp_path / "run" / "model.onnx").metadata["target"] == "noisy"
    heldout = ["--heldout-views", "1", "--heldout-size", "16", "--heldout-clean-spp", "16"]
    heldout += ["--heldout-spp", "2,4", "--tiled-size", "80", "--steps", "3", "--no-progress"]
    heldout += ["--timing-sizes", "24"]  # (256 and 512 by default: half a minute a run)
    rc = main(
        ["bench", "denoise", *data, *heldout, "--cornell-reference-spp", "32"]
        + ["--out", str(tmp_path / "bench"), "--runs", str(tmp_path / "runs")]
    )
    assert rc == 0
    result = json.loads((tmp_path / "bench" / "denoise.json").read_text())
    assert set(result["summary"]["n2n_gain_over_input_db"]) == {"2", "4"}
    assert {"noisy", "noisy-dense", "clean", "noisy-sampled"} <= set(result["training"])
    assert result["training"]["noisy-dense"]["pointwise_density"] == 1.0
    cornell = result["summary"]["cornell_box"]
    assert cornell["size"] == 16 and np.isfinite(cornell["n2n_gain_over_input_db"])
    assert set(result["summary"]["ort_seconds"]) == set(result["summary"]["oidn_seconds"]) == {"24"}
    assert result["summary"]["tiled"]["size"] == 80 and result["summary"]["tiled"]["peak_rss_mb"] > 10
    assert (tmp_path / "bench" / "denoise.png").is_file()
    assert result["heldout_spec"]["reference_halves"] and result["heldout_spec"]["scene_order"] == "cycle"
    (family,) = result["summary"]["per_family"]  # one view: the first family, the Cornell box
    assert family == "cornell-box" and set(result["summary"]["per_family"][family]["psnr"]) == {"2", "4"}
    worst = result["summary"]["worst_family_minus_nl_means_db"]
    assert worst["4"] == {
        "family": "cornell-box",
        "db": result["summary"]["per_family"][family]["n2n_minus_nl_means_db"]["4"],
    }
    references = result["summary"]["references"]
    assert np.isfinite(references["mean_reference_psnr_estimate"]) and set(references["margin_db"]) == {
        "2",
        "4",
    }
    assert "shipped model (ORT, rendering/models)" in {r["method"] for r in result["rows"]}
    # Noise2Noise-only training views (no clean targets): no clean-target model, filters tuned
    # on views of their own; a model that reads the variance AOV
    no_clean = [a if a != "8" else "0" for a in data]
    rc = main(
        ["bench", "denoise", *no_clean, *heldout, "--cornell-reference-spp", "0"]
        + ["--no-clean-target", "--no-dense-twin", "--variance", "--emission", "--spp-weighting", "sqrt"]
        + ["--out", str(tmp_path / "bench2"), "--runs", str(tmp_path / "runs2")]
    )
    assert rc == 0
    result = json.loads((tmp_path / "bench2" / "denoise.json").read_text())
    assert set(result["training"]) == {"noisy", "noisy-sampled"}
    assert result["training"]["noisy"]["inputs"][-1] == "variance"
    assert result["summary"]["n2n_row"] == "Noise2Noise, emission AOV kept out (ORT)"
    assert result["train_config"]["emission"] and result["train_config"]["spp_weighting"] == "sqrt"


@pytest.mark.slow
def test_tiled_denoising_equals_the_whole_image():
    """Tiles read a HALO-pixel margin (>= the receptive field) from stride-aligned origins,
    so tiling changes nothing: the shipped model on a 300 x 420 image in 64-pixel tiles
    (sub-images of up to 256 x 256 inside, cut by the image's edges)."""
    rng = np.random.default_rng(0)
    color = (rng.random((300, 420, 3)) * 3).astype(np.float32)
    albedo = rng.random((300, 420, 3)).astype(np.float32)
    normal = rng.normal(size=(300, 420, 3)).astype(np.float32)
    normal /= np.linalg.norm(normal, axis=2, keepdims=True)
    variance = 0.05 * color[..., :1] ** 2
    denoiser = OnnxDenoiser()
    whole = denoiser(color, albedo, normal, tile=None, variance=variance)
    tiled = denoiser(color, albedo, normal, tile=64, variance=variance)
    np.testing.assert_allclose(tiled, whole, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="multiple of the model's stride"):
        denoiser(color, albedo, normal, tile=60, variance=variance)


def test_bad_pixels_are_repaired_locally_and_named():
    """One NaN albedo pixel or one +Inf colour pixel is replaced by its neighbours' mean
    (a RuntimeWarning names it) instead of being clamped to the range's end, which the
    kernels spread into every pixel (up to 5.4e5 before)."""
    g = np.random.default_rng(0)
    y, x = np.mgrid[0:48, 0:48] / 48.0
    color = np.stack([0.2 + 0.3 * x, 0.3 + 0.2 * y, 0.25 + 0.1 * x * y], -1).astype(np.float32)
    color += g.normal(0, 0.02, color.shape).astype(np.float32)
    albedo = np.full((48, 48, 3), 0.6, np.float32)
    normal = np.zeros((48, 48, 3), np.float32)
    normal[..., 2] = 1
    variance = np.full((48, 48, 1), 0.02**2, np.float32)
    denoiser = OnnxDenoiser()
    clean = denoiser(color, albedo, normal, variance=variance)
    for which, row, col, value in (("albedo", 20, 30, np.nan), ("color", 10, 12, np.inf)):
        images = {"color": color.copy(), "albedo": albedo.copy()}
        images[which][row, col, 1] = value
        with pytest.warns(
            RuntimeWarning, match=f"{which}: 1 NaN/Inf pixels \\(the first at row {row}, column {col}\\)"
        ):
            out = denoiser(images["color"], images["albedo"], normal, variance=variance)
        change = np.abs(out - clean).max(-1)
        assert np.isfinite(out).all() and change.max() < 0.05 * float(clean.max())
        assert (change > 1e-3).mean() < 0.2  # a neighbourhood, not the image


def test_a_crop_larger_than_the_training_views_is_refused(tmp_path, capsys):
    from rendering.cli import main

    argv = ["train-denoiser", "--views", "1", "--size", "16", "--crop", "32", "--out", str(tmp_path / "r")]
    assert main([*argv, "--no-progress"]) == 2
    assert "--crop 32: larger than the training views (--size 16)" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_tiled_memory_is_the_childs_own_peak_not_its_parents(tmp_path):
    """ru_maxrss survives fork and exec on Linux: the child of a process holding 1.5 GB would
    report 1.5 GB. The address space's high-water mark (VmHWM) is the run's own."""
    from rendering.bench.denoise import tiled_run_memory

    model = export_denoiser(Denoiser(widths=(8, 16), seed=0, variance=True), tmp_path / "m.onnx")
    ballast = np.ones(3 * 2**30 // 16)  # 1.5 GB resident here
    result = tiled_run_memory(model, 64, tile=32)
    assert ballast[-1] == 1.0
    if sys.platform == "linux":
        assert result["peak_from"] == "VmHWM"
        assert 10 < result["peak_rss_mb"] < 1000  # python, torch and ORT: a few hundred MB


def test_worst_family_is_the_lowest_margin_over_nl_means_at_each_spp():
    from rendering.bench.denoise import _worst_family

    per_family = {
        "door": {"n2n_minus_nl_means_db": {"16": 3.0, "256": -0.8}},
        "boxes": {"n2n_minus_nl_means_db": {"16": 0.9, "256": 4.1}},
    }
    assert _worst_family(per_family) == {
        "16": {"family": "boxes", "db": 0.9},
        "256": {"family": "door", "db": -0.8},
    }
