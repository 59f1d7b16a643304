"""The denoiser's variance input, resumable training, and views that carry the AOVs."""

import json

import numpy as np
import pytest
import torch

import rendering.denoise.train as train_module
from rendering.denoise.data import DataSpec, load_views
from rendering.denoise.export import OnnxDenoiser, export_denoiser
from rendering.denoise.model import (
    NOISE_DISTANCE_MAX,
    NOISE_FLOOR,
    Denoiser,
    denoise_torch,
    features,
    noise_distances,
    variance_feature,
    variance_of_feature,
)
from rendering.denoise.train import (
    DenoiserConfig,
    load_checkpoint,
    pooled_render,
    pooled_variance,
    train_denoiser,
    training_batch,
)


def _images(h, w, seed=0):
    rng = np.random.default_rng(seed)
    color = rng.gamma(1.0, 1.0, (h, w, 3)).astype(np.float32)
    albedo = rng.random((h, w, 3), dtype=np.float32)
    normal = rng.random((h, w, 3), dtype=np.float32) * 2 - 1
    variance = (rng.random((h, w, 1), dtype=np.float32) ** 4) * color.mean(-1, keepdims=True) ** 2
    return color, albedo, normal, variance


def _perturbed(model):
    """The model with every weight moved off its initial value (heads start near zero)."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    return model


def test_the_variance_feature_is_the_log_relative_variance():
    color = torch.tensor([[[[2.0]], [[2.0]], [[2.0]]]])  # m = 2
    for r in (0.0, 1e-4, 1e-2, 1.0):
        var = torch.tensor([[[[r * (4 + 1e-4)]]]])
        assert float(variance_feature(color, var)) == pytest.approx(np.log10(1 + 1e4 * r) / 4, rel=1e-6)
    # fireflies, NaN and Inf stay finite: the AOV is clamped like the other inputs
    bad = torch.tensor([[[[float("nan")]]], [[[float("inf")]]], [[[1e30]]]])
    assert torch.isfinite(
        features(
            color.expand(3, -1, -1, -1),
            color.expand(3, -1, -1, -1).clamp(max=1),
            color.expand(3, -1, -1, -1).clamp(max=1),
            bad,
        )
    ).all()


@pytest.mark.parametrize("noise_guide", [False, True])
@pytest.mark.parametrize("h, w", [(37, 51), (8, 8), (1, 1)])
def test_a_variance_model_matches_in_onnx_runtime(tmp_path, h, w, noise_guide):
    model = _perturbed(
        Denoiser(widths=(8, 12, 16), density=0.5, seed=3, variance=True, noise_guide=noise_guide)
    )
    color, albedo, normal, variance = _images(h, w)
    onnx = OnnxDenoiser(export_denoiser(model, tmp_path / "v.onnx"))
    assert onnx.inputs == ("color", "albedo", "normal", "variance") == model.inputs
    ort = onnx(color, albedo, normal, variance=variance)
    ref = denoise_torch(model, color, albedo, normal, variance=variance)
    np.testing.assert_allclose(ort, ref, rtol=1e-4, atol=1e-5)
    # the AOV as written by render --aovs (three equal channels) gives the same image
    np.testing.assert_allclose(
        onnx(color, albedo, normal, variance=np.repeat(variance, 3, -1)), ort, rtol=1e-6
    )


def test_the_variance_changes_the_output_and_is_required_where_read(tmp_path):
    model = _perturbed(Denoiser(widths=(8, 12), density=0.5, seed=0, variance=True))
    color, albedo, normal, variance = _images(16, 16)
    a = denoise_torch(model, color, albedo, normal, variance=variance)
    b = denoise_torch(model, color, albedo, normal, variance=variance * 100)
    assert np.abs(a - b).max() > 1e-4  # the model reads it (a random one, weakly)
    with pytest.raises(ValueError, match="reads the render's variance AOV"):
        denoise_torch(model, color, albedo, normal)
    with pytest.raises(ValueError, match=r"variance: shape \(8, 8, 1\), expected \(16, 16\)"):
        denoise_torch(model, color, albedo, normal, variance=variance[:8, :8])
    onnx = OnnxDenoiser(export_denoiser(model, tmp_path / "v.onnx"))
    with pytest.raises(ValueError, match="reads the render's variance AOV"):
        onnx(color, albedo, normal)
    # a model without the input (old checkpoints and models) ignores a variance given
    plain = OnnxDenoiser(export_denoiser(Denoiser(widths=(8, 12), seed=1), tmp_path / "p.onnx"))
    assert plain.inputs == ("color", "albedo", "normal")
    np.testing.assert_array_equal(
        plain(color, albedo, normal, variance=variance), plain(color, albedo, normal)
    )


def test_checkpoints_without_the_variance_input_load_and_say_so(tmp_path):
    model = Denoiser(widths=(8, 12), seed=2)
    config = {k: v for k, v in model.config().items() if k not in ("variance", "noise_guide")}  # before them
    torch.save({"kind": "mcnn-denoiser", "model": config, "state": model.state_dict()}, tmp_path / "o.pt")
    restored = load_checkpoint(tmp_path / "o.pt")
    assert restored.inputs == ("color", "albedo", "normal") and restored.in_channels == 9
    assert not restored.noise_guide


def test_the_noise_distance_is_the_squared_step_in_units_of_its_noise():
    """d = (m_p - m_q)^2 / (v_p + v_q + floor), clamped; the variance recovered from its feature."""
    mean = torch.tensor([1.0, 3.0, 3.0]).view(1, 1, 1, 3)
    var = torch.tensor([0.5, 1.5, 0.0]).view(1, 1, 1, 3)
    d = noise_distances(mean, var, 3)  # (1, 9, 1, 3); offset 4 is the pixel itself
    assert torch.equal(d[0, 4], torch.zeros(1, 3))
    # pixel 0's right neighbour (offset 5) and pixel 1's left one (offset 3): 4 / (0.5 + 1.5)
    assert float(d[0, 5, 0, 0]) == pytest.approx(2.0) == float(d[0, 3, 0, 1])
    assert float(d[0, 5, 0, 1]) == 0.0  # equal means: no step, whatever the noise
    # a step between noise-free pixels is certain: clamped, not infinite
    clean = noise_distances(mean, torch.zeros_like(var), 3)
    assert float(clean[0, 5, 0, 0]) == NOISE_DISTANCE_MAX
    assert NOISE_FLOOR < 1e-6 and torch.isfinite(clean).all()
    color = torch.full((1, 3, 1, 4), 2.0)
    v = torch.tensor([0.0, 1e-6, 0.3, 40.0]).view(1, 1, 1, 4)
    np.testing.assert_allclose(
        variance_of_feature(color, variance_feature(color, v)), v, rtol=1e-4, atol=1e-12
    )


def test_the_noise_guide_keeps_a_step_the_render_resolves_and_smooths_one_it_does_not():
    """An untrained model (kernel logits near zero) over a radiance step on one material: with
    little variance the noise-normalised term stops the kernel at the step, with much it
    does not, and without the term the step is blurred either way."""
    color = np.ones((32, 32, 3), np.float32)
    color[:, 16:] = 1.3  # a shading step: same albedo and normal on both sides
    albedo, normal = np.full_like(color, 0.5), np.zeros_like(color)
    normal[..., 2] = 1.0

    def blur(noise_guide, variance):
        torch.manual_seed(0)
        model = Denoiser(widths=(8, 12), seed=0, variance=True, noise_guide=noise_guide, scales=1)
        out = denoise_torch(model, color, albedo, normal, variance=np.full((32, 32, 1), variance, np.float32))
        return float(np.abs(out - color).max())

    assert blur(True, 1e-6) < 1e-3  # 0.3 is 300 standard deviations: the kernel stops
    assert blur(True, 1.0) > 0.05 and blur(False, 1e-6) > 0.05


def test_the_noise_guide_needs_the_variance_input():
    with pytest.raises(ValueError, match="noise_guide=True needs variance=True"):
        Denoiser(widths=(8,), noise_guide=True)
    with pytest.raises(ValueError, match="--noise-guide.*needs variance=True"):
        DenoiserConfig(noise_guide=True)
    with pytest.raises(ValueError, match="pooled_inputs=1.5"):
        DenoiserConfig(pooled_inputs=1.5)


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    patch = pytest.MonkeyPatch()
    patch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("cache")))
    spec = DataSpec(name="train", views=3, size=16, input_spp=(2, 8), clean_spp=32)
    yield spec, load_views(spec, progress=False)
    patch.undo()


def test_views_carry_variance_and_emission_aovs_and_old_caches_are_completed(views):
    spec, fresh = views
    v = fresh[0]
    assert v["variance_a_2"].shape == (16, 16, 1) and v["emission"].shape == (16, 16, 3)
    assert (v["variance_a_2"] >= 0).all()
    # 8 spp: about a quarter of the 2-spp variance (the median over lit pixels)
    lit = (v["variance_a_2"] > 0) & (v["variance_a_8"] > 0)
    assert 0.1 < np.median(v["variance_a_8"][lit] / v["variance_a_2"][lit]) < 0.5
    # a view cached before the AOVs: completed by rendering its noisy images again, clean kept
    path = spec.folder() / "view_00001.npz"
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if "variance" not in k and k != "emission"}
    old["clean"] = old["clean"] * 0 + 7.0  # marks the kept target
    np.savez_compressed(path, **old)
    again = load_views(spec, progress=False)[1]
    assert (again["clean"] == 7.0).all()
    np.testing.assert_array_equal(again["variance_b_8"], fresh[1]["variance_b_8"])
    np.testing.assert_array_equal(again["emission"], fresh[1]["emission"])
    with np.load(path) as z:
        assert "variance_a_2" in z.files  # written back
    # a view cached before the reflected-variance AOV alone is completed too
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if not k.startswith("reflected_variance")}
    np.savez_compressed(path, **old)
    again = load_views(spec, progress=False)[1]
    assert (again["clean"] == 7.0).all()
    np.testing.assert_array_equal(again["reflected_variance_a_8"], fresh[1]["reflected_variance_a_8"])
    # the reflected variance is the variance where no light is seen directly
    for v in fresh:
        dark = v["emission"].max(-1) == 0
        np.testing.assert_allclose(v["reflected_variance_a_8"][dark], v["variance_a_8"][dark], rtol=1e-5)


def test_reference_halves_are_two_independent_renders_and_keep_older_folders():
    plain = DataSpec(name="heldout", views=1, size=8, input_spp=(2,), clean_spp=16)
    halves = DataSpec(name="heldout", views=1, size=8, input_spp=(2,), clean_spp=16, reference_halves=True)
    assert plain.folder() != halves.folder()
    # the folder of a set cached before the option is unchanged (the hash of the old fields)
    import hashlib

    old = {k: v for k, v in plain.__dict__.items() if k not in ("views", "reference_halves", "scene_order")}
    digest = hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()[:12]
    assert plain.folder().name == f"heldout-{digest}"


def test_reference_halves_average_to_the_clean_target(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    spec = DataSpec(name="heldout", views=1, size=8, input_spp=(2,), clean_spp=16, reference_halves=True)
    (v,) = load_views(spec, progress=False)
    assert not np.array_equal(v["clean_a"], v["clean_b"])
    np.testing.assert_allclose(v["clean"], (v["clean_a"] + v["clean_b"]) / 2)


def test_training_batches_carry_the_inputs_variance(views):
    _, train = views
    config = DenoiserConfig(steps=1, crop=16, widths=(8, 16), variance=True, augment=False, batch=2)
    feat, _, _ = training_batch(train, config, np.random.default_rng(0))
    assert feat.shape == (2, 10, 16, 16)
    no_variance = [{k: a for k, a in v.items() if not k.startswith("variance")} for v in train]
    with pytest.raises(ValueError, match="needs views with variance AOVs"):
        train_denoiser(no_variance, config, progress=False)


def test_pooled_inputs_are_one_half_pooled_with_its_variance_against_the_other(views):
    """pooled_inputs=1: every crop's input is its half's renders pooled (sum_s s x_s / S), its
    variance sum_s (s / S)^2 var_s, its target the other half pooled, its sqrt weight that of
    S = sum_s s spp."""
    _, train = views
    config = DenoiserConfig(
        steps=1,
        crop=16,
        widths=(8, 16),
        variance=True,
        augment=False,
        batch=4,
        pooled_inputs=1.0,
        spp_weighting="sqrt",
    )
    feat, target, weights = training_batch(train, config, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    view = train[int(rng.integers(len(train)))]
    rng.choice([2, 8]), rng.random()  # the level drawn, then whether the crop is pooled
    mine, other = ("b", "a") if rng.random() < 0.5 else ("a", "b")
    pooled = (2 * view[f"noisy_{mine}_2"] + 8 * view[f"noisy_{mine}_8"]) / 10
    np.testing.assert_allclose(pooled_render(view, mine), pooled, rtol=1e-6)
    np.testing.assert_allclose(
        torch.expm1(feat[0, :3]).permute(1, 2, 0).numpy(), pooled, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(target[0].permute(1, 2, 0).numpy(), pooled_render(view, other), rtol=1e-6)
    var = 0.04 * view[f"variance_{mine}_2"] + 0.64 * view[f"variance_{mine}_8"]
    np.testing.assert_allclose(pooled_variance(view, mine), var, rtol=1e-6)
    expected = variance_feature(
        torch.from_numpy(pooled).permute(2, 0, 1)[None], torch.from_numpy(var).permute(2, 0, 1)[None]
    )
    np.testing.assert_allclose(feat[0, 9], expected[0, 0], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(weights, np.sqrt(10) / np.mean(np.sqrt([2, 8])), rtol=1e-6)
    # pooled_inputs=0 draws no extra number: the batches of runs made before the option
    plain = training_batch(
        train, DenoiserConfig(steps=1, crop=16, widths=(8, 16), batch=4), np.random.default_rng(3)
    )
    again = training_batch(
        train,
        DenoiserConfig(steps=1, crop=16, widths=(8, 16), batch=4, pooled_inputs=0.0),
        np.random.default_rng(3),
    )
    assert all(torch.equal(a, b) for a, b in zip(plain, again))


def test_a_stopped_run_resumes_step_for_step(views, tmp_path, monkeypatch):
    """Ctrl-C after the checkpoint at step 4, then --resume: the same weights and losses as
    the 8 steps run at once (optimizer, schedule and batch generator restored)."""
    _, train = views
    config = DenoiserConfig(steps=8, crop=16, widths=(8, 16), variance=True, checkpoint_every=4, batch=2)
    whole, history = train_denoiser(train, config, tmp_path / "whole", progress=False)

    calls, real = [0], train_module.training_batch

    def stops_after_four(*args):
        calls[0] += 1
        if calls[0] > 5:  # during step 6, after the checkpoint of step 4 (and step 5)
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(train_module, "training_batch", stops_after_four)
    with pytest.raises(KeyboardInterrupt):
        train_denoiser(train, config, tmp_path / "stopped", progress=False)
    monkeypatch.setattr(train_module, "training_batch", real)
    assert torch.load(tmp_path / "stopped" / "checkpoint.pt", weights_only=True)["step"] == 4
    resumed, history2 = train_denoiser(train, config, tmp_path / "stopped", progress=False, resume=True)
    assert history2["losses"] == history["losses"]
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match=r"lr=0.002 \(now 0.001\) differ"):
        train_denoiser(
            train, DenoiserConfig(**{**config.__dict__, "lr": 1e-3}), tmp_path / "stopped", resume=True
        )
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_denoiser(train, config, tmp_path / "none", progress=False, resume=True)


@pytest.mark.slow
def test_train_denoiser_cli_resumes_and_keeps_an_earlier_run(tmp_path, monkeypatch, capsys):
    from rendering.cli import main

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    args = ["train-denoiser", "--views", "1", "--size", "16", "--input-spp", "2", "--clean-spp", "0"]
    args += ["--steps", "3", "--widths", "8,16", "--crop", "16", "--variance", "--no-progress"]
    args += ["--out", str(tmp_path / "run")]
    assert main(args) == 0
    before = (tmp_path / "run" / "checkpoint.pt").read_bytes()
    assert main(args) == 2 and "already holds checkpoint.pt" in capsys.readouterr().err
    assert (tmp_path / "run" / "checkpoint.pt").read_bytes() == before
    assert main([*args, "--resume"]) == 0  # finished: nothing more to train
    assert OnnxDenoiser(tmp_path / "run" / "model.onnx").inputs[-1] == "variance"
    # the trained model denoises a render with its variance AOV, and says it needs one
    render = ["render", "--scene", "cornell-box", "--width", "16", "--height", "16", "--spp", "4"]
    assert main([*render, "--aovs", "--no-progress", "--out", str(tmp_path / "r.exr")]) == 0
    base = ["denoise", "--model", str(tmp_path / "run" / "model.onnx"), "--in", str(tmp_path / "r.exr")]
    base += ["--albedo", str(tmp_path / "r.albedo.exr"), "--normal", str(tmp_path / "r.normal.exr")]
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "d.exr")]) == 2
    assert "give --variance OUT.variance.exr" in capsys.readouterr().err
    assert (
        main([*base, "--variance", str(tmp_path / "r.variance.exr"), "--out", str(tmp_path / "d.exr")]) == 0
    )
    assert "reads color, albedo, normal, variance" in capsys.readouterr().out
    # trained on the reflected variance: with --emission it asks for OUT.reflected-variance.exr
    reflected = [*args[:-1], str(tmp_path / "reflected"), "--emission", "--reflected-variance"]
    assert main(reflected) == 0
    assert OnnxDenoiser(tmp_path / "reflected" / "model.onnx").variance_aov == "reflected"
    base[2] = str(tmp_path / "reflected" / "model.onnx")
    lit = [*base, "--emission", str(tmp_path / "r.emission.exr"), "--out", str(tmp_path / "e.exr")]
    capsys.readouterr()
    assert main(lit) == 2 and "give --variance OUT.reflected-variance.exr" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="give it OUT.reflected-variance.exr"):
        assert main([*lit, "--variance", str(tmp_path / "r.variance.exr")]) == 0
    assert main([*lit, "--variance", str(tmp_path / "r.reflected-variance.exr")]) == 2  # e.exr exists
    assert main([*lit, "--variance", str(tmp_path / "r.reflected-variance.exr"), "--overwrite"]) == 0


def test_spp_weighting_and_emission_kept_out_of_training_batches(views):
    """sqrt weighting gives each crop sqrt(spp) / mean_levels sqrt(spp); with ``emission``
    the input and target are color - emission (clamped at 0), as split_emission makes them."""
    _, views = views
    # an emission AOV in every pixel (these tiny views need not show their light)
    train = [{**v, "emission": np.full_like(v["albedo"], 0.05)} for v in views]
    base = dict(steps=1, crop=16, widths=(8, 16), augment=False, batch=16, noisy_target="pair")
    _, _, uniform = training_batch(train, DenoiserConfig(**base), np.random.default_rng(0))
    assert torch.equal(uniform, torch.ones(16))
    config = DenoiserConfig(**base, spp_weighting="sqrt", emission=True)
    feat, target, weights = training_batch(train, config, np.random.default_rng(0))
    levels = np.sqrt([2, 8])
    drawn = sorted(set(weights.tolist()))  # both levels drawn in 16 crops
    np.testing.assert_allclose(drawn, levels / levels.mean(), rtol=1e-6)
    # replay the generator to find crop 0's view, spp and half
    rng = np.random.default_rng(0)
    view = train[int(rng.integers(len(train)))]
    spp = int(rng.choice([2, 8]))
    mine, other = ("b", "a") if rng.random() < 0.5 else ("a", "b")
    expected = np.maximum(view[f"noisy_{mine}_{spp}"] - view["emission"], 0)
    np.testing.assert_allclose(
        torch.expm1(feat[0, :3]).permute(1, 2, 0).numpy(), expected, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(
        target[0].permute(1, 2, 0).numpy(), np.maximum(view[f"noisy_{other}_{spp}"] - view["emission"], 0)
    )
    assert (expected < view[f"noisy_{mine}_{spp}"]).any()
    with pytest.raises(ValueError, match="spp_weighting='log'"):
        DenoiserConfig(spp_weighting="log")


def test_weighted_relative_l2_weights_each_image():
    from rendering.denoise.train import relative_l2

    pred, target = torch.ones(2, 3, 4, 4), torch.zeros(2, 3, 4, 4)
    target[1] = 0.5
    each = [1 / 1.01**2, 0.25 / 1.01**2]
    assert float(relative_l2(pred, target)) == pytest.approx(sum(each) / 2)
    weights = torch.tensor([0.5, 1.5])
    assert float(relative_l2(pred, target, weights=weights)) == pytest.approx(
        (0.5 * each[0] + 1.5 * each[1]) / 2
    )


def test_the_reflected_variance_is_what_a_model_trained_on_it_reads(views, tmp_path):
    """reflected_variance=True: training crops carry the reflected-variance AOV (of the image less
    the emission seen directly, the input the model filters), checkpoints say so in the
    exported model's metadata, and ``OnnxDenoiser.variance_aov`` reads it back."""
    with pytest.raises(ValueError, match="--reflected-variance.*needs variance=True.*emission=True"):
        DenoiserConfig(reflected_variance=True, variance=True)
    _, train = views
    base = dict(steps=1, crop=16, widths=(8, 16), variance=True, emission=True, augment=False, batch=1)
    config = DenoiserConfig(**base, reflected_variance=True)
    feat, _, _ = training_batch(train, config, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    view = train[int(rng.integers(len(train)))]
    spp = int(rng.choice([2, 8]))
    mine = "b" if rng.random() < 0.5 else "a"
    color = np.maximum(view[f"noisy_{mine}_{spp}"] - view["emission"], 0.0)
    expected = variance_feature(
        torch.from_numpy(color).permute(2, 0, 1)[None],
        torch.from_numpy(view[f"reflected_variance_{mine}_{spp}"]).permute(2, 0, 1)[None],
    )
    np.testing.assert_allclose(feat[0, 9], expected[0, 0], rtol=1e-4, atol=1e-6)
    no_reflected = [{k: a for k, a in v.items() if not k.startswith("reflected")} for v in train]
    with pytest.raises(ValueError, match="needs views with reflected-variance AOVs"):
        train_denoiser(no_reflected, config, progress=False)
    model = Denoiser(widths=(8, 12), seed=0, variance=True)
    tagged = OnnxDenoiser(export_denoiser(model, tmp_path / "r.onnx", {"variance_aov": "reflected"}))
    assert tagged.variance_aov == "reflected"
    assert OnnxDenoiser(export_denoiser(model, tmp_path / "i.onnx")).variance_aov == "image"
    with pytest.raises(ValueError, match="variance_aov='linear', expected 'image' or 'reflected'"):
        OnnxDenoiser(export_denoiser(model, tmp_path / "x.onnx", {"variance_aov": "linear"}))


def test_denoise_render_gives_the_model_the_variance_it_was_trained_on(tmp_path):
    """``denoise_render`` passes a RenderResult's AOVs: the emission kept out, and the reflected
    variance to a model tagged ``variance_aov="reflected"``, the image's variance otherwise."""
    from rendering import RenderSettings, builtin_scene, render

    result = render(builtin_scene("cornell-box"), RenderSettings(width=16, height=16, spp=4))
    assert not torch.equal(result.variance, result.reflected_variance)  # the light is in view
    model = _perturbed(Denoiser(widths=(8, 12), density=0.5, seed=0, variance=True))
    arrays = [x.float().numpy() for x in (result.image, result.albedo, result.normal, result.emission)]
    outputs = []
    for aov, variance in (("reflected", result.reflected_variance), ("image", result.variance)):
        session = OnnxDenoiser(export_denoiser(model, tmp_path / f"{aov}.onnx", {"variance_aov": aov}))
        expected = session(*arrays[:3], emission=arrays[3], variance=variance.float().numpy())
        outputs.append(session.denoise_render(result))
        np.testing.assert_array_equal(outputs[-1], expected)
    assert np.abs(outputs[0] - outputs[1]).max() > 1e-6  # the two variances lead to different images
