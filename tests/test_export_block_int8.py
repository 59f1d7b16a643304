"""``block-int8``: block nets on 8-bit activations in ORT's integer kernels."""

import numpy as np
import pytest
import torch

import mcnn.export as export
from mcnn.data import load_dataset
from mcnn.export import ExportError, OnnxClassifier, export_onnx, integer_kernels
from mcnn.mlp import PathMLP
from mcnn.train import TrainConfig, train


def _exact_logits(model, pixels: np.ndarray, ranges: list[float]) -> np.ndarray:
    """The block-int8 graph's arithmetic written out in int64 and float64: pixels k / 255,
    per-neuron symmetric 8-bit levels of the (normalisation-folded) weights, activations
    quantized with round-half-even to [0, 255] steps of r_l / 255 (ReLU by saturation)."""
    mean, std = float(model.normalize.mean), float(model.normalize.std)
    q = pixels.astype(np.int64)  # (batch, in): levels of the input, scale 1 / 255
    step = 1 / 255
    for i, layer in enumerate(model.layers):
        w = layer.dense_weight().detach().double().numpy()  # (out, in)
        b = layer.bias.detach().double().numpy()
        if i == 0:
            b, w = b - (mean / std) * w.sum(axis=1), w / std
        peak = np.abs(w).max(axis=1)
        scale = np.where(peak > 0, peak / 127, 1.0)
        levels = np.clip(np.rint(w / scale[:, None]), -127, 127).astype(np.int64)
        y = (q @ levels.T) * step * scale + b
        if i == len(model.layers) - 1:
            return y
        step = ranges[i + 1] / 255
        q = np.clip(np.rint(y / step), 0, 255).astype(np.int64)


@pytest.mark.parametrize("activations", ["s8", "u8"])
def test_logits_equal_exact_integer_arithmetic(activations, tmp_path):
    """Widths that are not multiples of B (a padded input block, a partial output block),
    a padded fan-in table, weights spanning the whole level range."""
    if activations == "s8" and export.int8_saturates():
        pytest.skip("u8 weights against s8 activations saturate in ORT's kernels on this CPU without VNNI")
    model = PathMLP((60, 40, 10), walk="sobol", num_paths=12, block=8, seed=1, input_mean=0.3, input_std=0.4)
    assert any(layer.padded for layer in model.layers)
    rng = np.random.default_rng(0)
    calibration = rng.integers(0, 256, (64, 60)) / 255.0
    path = export_onnx(
        model, tmp_path / "m.onnx", "block-int8", calibration=calibration, block_int8_activations=activations
    )
    session = OnnxClassifier(path)
    meta = session.metadata
    assert meta["format"] == "block-int8" and meta["int8_block_activations"] == activations
    assert meta["int8_weight_bits"] == "8" and meta["int8_calibration_images"] == "64"
    ranges = export.activation_ranges(model, calibration)
    pixels = rng.integers(0, 256, (200, 60))
    exact = _exact_logits(model, pixels, ranges)
    got = session((pixels / 255.0).astype(np.float32))
    assert np.abs(got - exact).max() <= 1e-4 * np.abs(exact).max()
    # every layer, the logits layer included, runs ORT's integer kernel
    assert integer_kernels(path) == ["MatMulIntegerToFloat"] * len(model.layers)


@pytest.fixture(scope="module")
def trained_block():
    train_set, test_set = load_dataset("digits")
    model = PathMLP((64, 48, 10), walk="sobol", num_paths=16, block=8, input_mean=0.3, input_std=0.4)
    train(model, train_set, test_set, TrainConfig(epochs=5, lr=1e-2, batch_size=64))
    return model.eval(), train_set.images.numpy(), test_set.images.numpy()


def test_batch_independent_and_keeps_torch_argmax(trained_block, tmp_path):
    model, train_x, x = trained_block
    session = OnnxClassifier(export_onnx(model, tmp_path / "b.onnx", "block-int8", calibration=train_x[:200]))
    np.testing.assert_array_equal(session(x[:7])[3], session(x[3:4])[0])  # no statistic of the batch
    with torch.no_grad():
        want = model(torch.from_numpy(x)).argmax(1).numpy()
    assert (session(x).argmax(1) == want).mean() >= 0.99
    # an image driving a layer past its calibrated range is clipped there, not wrapped around
    assert np.isfinite(session(np.ones((1, 64), np.float32))).all()


def test_refusals_name_the_fix(trained_block, tmp_path):
    model, train_x, _ = trained_block
    with pytest.raises(ExportError, match="needs calibration images"):
        export_onnx(model, tmp_path / "b.onnx", "block-int8")
    with pytest.raises(ExportError, match="block path layers only .this model has PathLinear"):
        export_onnx(PathMLP((64, 32, 10), walk="sobol", paths_per_input=4), tmp_path / "b.onnx", "block-int8")
    with pytest.raises(ExportError, match="expected one of auto, s8, u8"):
        export_onnx(
            model, tmp_path / "b.onnx", "block-int8", calibration=train_x[:10], block_int8_activations="s16"
        )
    assert not (tmp_path / "b.onnx").exists()


def test_activations_follow_the_cpu_and_a_saturating_cpu_warns_about_s8_files(
    trained_block, tmp_path, monkeypatch, caplog
):
    model, train_x, _ = trained_block
    for saturates, kind in ((True, "u8"), (False, "s8")):
        monkeypatch.setattr(export, "int8_saturates", lambda s=saturates: s)
        path = export_onnx(model, tmp_path / f"{kind}.onnx", "block-int8", calibration=train_x[:50])
        assert OnnxClassifier(path).metadata["int8_block_activations"] == kind
    monkeypatch.setattr(export, "int8_saturates", lambda: True)
    with caplog.at_level("WARNING", logger="mcnn.export"):
        OnnxClassifier(tmp_path / "s8.onnx")
    assert "s8 block-int8 activations on a CPU without VNNI" in caplog.text


def test_auto_takes_block_int8_for_large_batches_and_block_without_calibration(tmp_path):
    from mcnn.export import BLOCK_INT8_MIN_BATCH, resolve_format

    wide = PathMLP((784, 2048, 2048, 10), walk="sobol", num_paths=512, block=16, seed=0).eval()
    assert resolve_format(wide, "auto") == "block"  # batch 1: fp32 blocks are faster
    assert resolve_format(wide, "auto", BLOCK_INT8_MIN_BATCH - 1) == "block"
    assert resolve_format(wide, "auto", BLOCK_INT8_MIN_BATCH) == "block-int8"
    with pytest.raises(ExportError, match="batch=0: expected the batch size"):
        resolve_format(wide, "auto", 0)
    meta = OnnxClassifier(export_onnx(wide, tmp_path / "nocal.onnx", "auto", batch=64)).metadata
    assert meta["format"] == "block"  # its ranges need calibration images
    assert meta["requested_format"] == "auto" and "auto_rule" in meta
    calibration = np.random.default_rng(0).integers(0, 256, (100, 784)) / 255.0
    meta = OnnxClassifier(
        export_onnx(wide, tmp_path / "a.onnx", "auto", calibration=calibration, batch=64)
    ).metadata
    assert meta["auto_batch"] == "64" and meta["requested_format"] == "auto"
    # kept only where it agrees with torch on the calibration images, else the exact block form
    agreement = float(meta["auto_int8_agreement"])
    assert meta["format"] == ("block-int8" if agreement >= export.AUTO_INT8_MIN_AGREEMENT else "block")


def test_export_cli_writes_block_int8_from_a_block_checkpoint(tmp_path, capsys):
    from mcnn.cli import main

    run = tmp_path / "run"
    train_args = ["train", "--dataset", "digits", "--sizes", "64,32,10", "--walk", "sobol", "--block", "8"]
    assert main([*train_args, "--num-paths", "8", "--epochs", "1", "--out", str(run), "--no-progress"]) == 0
    out = tmp_path / "m.onnx"
    export = ["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(out)]
    assert main([*export, "--format", "block-int8", "--calibration-images", "300"]) == 0
    assert "ORT integer kernels: MatMulIntegerToFloat, MatMulIntegerToFloat" in capsys.readouterr().out
    meta = OnnxClassifier(out).metadata
    assert meta["format"] == "block-int8" and meta["int8_calibration_images"] == "300"
    assert main([*export, "--format", "block-int8", "--calibration-images", "0"]) == 2
    assert "needs calibration images" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*export, "--format", "auto", "--expected-batch", "0"])
    assert "--expected-batch: 0: expected an integer >= 1" in capsys.readouterr().err


def test_scaling_benchmark_scores_a_trained_block_nets_block_int8(trained_block, tmp_path):
    from mcnn.bench.scaling import _block_int8_accuracy

    model, _, _ = trained_block
    train_set, test_set = load_dataset("digits")
    got = _block_int8_accuracy(model, train_set, test_set, tmp_path)
    with torch.no_grad():
        torch_accuracy = float((model(test_set.images).argmax(1) == test_set.labels).float().mean())
    assert got["block_int8_agreement"] >= 0.98
    assert abs(got["block_int8_test_accuracy"] - torch_accuracy) <= 0.02
    assert not list(tmp_path.iterdir())  # its export is removed


@pytest.mark.parametrize("case", ["zero block rows", "tiny weights"])
def test_hard_weights_match_exact_integer_arithmetic(case, tmp_path):
    """An all-zero out block (scale 1, levels 0) and 1e-30 weights (scales near float32's
    normal limit) give the exact integer arithmetic's logits."""
    model = PathMLP((64, 32, 10), walk="sobol", num_paths=12, block=8, seed=2, input_mean=0.3, input_std=0.4)
    with torch.no_grad():
        first = model.layers[0]
        if case == "zero block rows":
            first.weight[first.block_rows == 0] = 0.0  # every weight into out block 0
            first.bias[:8] = -1.0  # its neurons are dead after ReLU
        else:
            first.weight.mul_(1e-30)
            first.bias.mul_(1e-30)
            model.layers[1].weight.mul_(1e30)  # logits of ordinary size again
    calibration = np.random.default_rng(1).integers(0, 256, (32, 64)) / 255.0
    session = OnnxClassifier(export_onnx(model, tmp_path / "h.onnx", "block-int8", calibration=calibration))
    pixels = np.random.default_rng(2).integers(0, 256, (50, 64))
    exact = _exact_logits(model, pixels, export.activation_ranges(model, calibration))
    got = session((pixels / 255.0).astype(np.float32))
    assert np.isfinite(got).all()
    assert np.abs(got - exact).max() <= 1e-4 * np.abs(exact).max()
