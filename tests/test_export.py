import json

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from mcnn.data import load_dataset
from mcnn.export import (
    ExportError,
    OnnxClassifier,
    activation_ranges,
    build_onnx,
    export_onnx,
    integer_kernels,
    optimized_ops,
    resolve_format,
)
from mcnn.mlp import MLP, PathMLP
from mcnn.models import LeNet5
from mcnn.quantize import sample_model
from mcnn.train import TrainConfig, train


@pytest.fixture(scope="module")
def digits():
    return load_dataset("digits")


@pytest.fixture(scope="module")
def models(digits):
    """A trained dense MLP, a Sobol' path MLP, and a sampled integer MLP (digits, 64/48/10)."""
    train_set, test_set = digits
    out = {}
    for walk in ("dense", "sobol"):
        m = PathMLP(
            (64, 48, 10),
            walk=walk,
            paths_per_input=None if walk == "dense" else 6,
            input_mean=0.3,
            input_std=0.4,
        )
        train(m, train_set, test_set, TrainConfig(epochs=5, lr=1e-2, batch_size=64))
        out[walk] = m
    out["block"] = PathMLP((64, 48, 10), walk="sobol", num_paths=16, block=8, input_mean=0.3, input_std=0.4)
    train(out["block"], train_set, test_set, TrainConfig(epochs=5, lr=1e-2, batch_size=64))
    out["sampled"] = sample_model(out["dense"], 4000, "walk", "stratified")
    return out


def torch_logits(model, x):
    with torch.no_grad():
        return model(torch.from_numpy(x)).numpy()


@pytest.mark.parametrize("name", ["dense", "sobol", "sampled", "block"])
@pytest.mark.parametrize(
    "fmt,compute", [("fp32", "densify"), ("sparse", "densify"), ("sparse", "gather"), ("block", "densify")]
)
def test_float_formats_match_torch(models, digits, tmp_path, name, fmt, compute):
    if fmt == "block" and name != "block":
        with pytest.raises(ExportError, match="needs block path layers"):
            export_onnx(models[name], tmp_path / "m.onnx", fmt)
        return
    x = digits[1].images.numpy()
    path = export_onnx(models[name], tmp_path / "m.onnx", fmt, compute, metadata={"walk": name})
    got = OnnxClassifier(path)(x)
    want = torch_logits(models[name], x)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


@pytest.mark.parametrize("name", ["dense", "sampled", "block"])
def test_int8_runs_integer_kernels_and_keeps_argmax(models, digits, tmp_path, name):
    x = digits[1].images.numpy()
    path = export_onnx(models[name], tmp_path / "m.onnx", "int8")
    assert len(integer_kernels(path)) == len(models[name].layers) - 1  # logits layer: fp32
    ops = optimized_ops(path)
    assert sum(op in {"MatMul", "Gemm", "FusedGemm", "FusedMatMul"} for op in ops) == 1  # logits only
    got = OnnxClassifier(path)(x).argmax(1)
    want = torch_logits(models[name], x).argmax(1)
    assert (got == want).mean() >= 0.99
    # per-sample activations: a sample's logits do not depend on the rest of the batch
    sess = OnnxClassifier(
        export_onnx(models[name], tmp_path / "ps.onnx", "int8", int8_activations="per-sample")
    )
    np.testing.assert_array_equal(sess(x[:7])[3], sess(x[3:4])[0])
    assert (sess(x).argmax(1) == want).mean() >= 0.99


@pytest.mark.parametrize("name", ["dense", "sampled", "block"])
def test_calibrated_int8_is_batch_independent_and_keeps_argmax(models, digits, tmp_path, name):
    train_x, x = digits[0].images.numpy(), digits[1].images.numpy()
    path = export_onnx(models[name], tmp_path / "c.onnx", "int8", calibration=train_x[:200])
    meta = OnnxClassifier(path).metadata
    assert meta["int8_hidden_activations"] == "calibrated" and meta["int8_calibration_images"] == "200"
    ranges = json.loads(meta["int8_activation_ranges"])
    model = models[name].eval()
    with torch.no_grad():  # the hidden layer's input, computed by hand: its largest value
        hidden = torch.relu(model.layers[0](model.normalize(torch.from_numpy(train_x[:200]))))
    assert ranges[1] == pytest.approx(float(hidden.max()), rel=1e-5)
    assert len(integer_kernels(path)) == len(models[name].layers) - 1
    sess = OnnxClassifier(path)
    np.testing.assert_array_equal(sess(x[:7])[3], sess(x[3:4])[0])  # no statistic of the batch
    want = torch_logits(models[name], x).argmax(1)
    assert (sess(x).argmax(1) == want).mean() >= 0.99
    # an image driving a hidden layer past its calibrated range is clipped there, not wrapped
    # around uint8: its logits stay finite and close to the in-range ones'
    bright = np.ones((1, x.shape[1]), np.float32)
    assert np.isfinite(sess(bright)).all()


def test_calibration_errors_name_the_fix(models, tmp_path):
    with pytest.raises(ExportError, match="needs calibration images"):
        export_onnx(models["dense"], tmp_path / "c.onnx", "int8", int8_activations="calibrated")
    with pytest.raises(ExportError, match=r"in \[0, 1\]"):
        export_onnx(models["dense"], tmp_path / "c.onnx", "int8", calibration=np.full((4, 64), np.nan))
    with pytest.raises(ExportError, match="expected \\(N >= 1"):
        export_onnx(models["dense"], tmp_path / "c.onnx", "int8", calibration=np.zeros((0, 64)))
    dead = activation_ranges(models["dense"], np.zeros((3, 64), np.float32))
    assert all(r > 0 for r in dead)  # an all-zero layer input still gets a usable scale


def test_sampled_levels_are_stored_exactly(models, tmp_path):
    path = export_onnx(models["sampled"], tmp_path / "m.onnx", "int8")
    meta = OnnxClassifier(path).metadata
    assert meta["format"] == "int8" and meta["int8_exact"] == "[true, true]"
    assert meta["int8_activations"] == "auto"


def test_metadata_input_and_checker(models, tmp_path):
    proto = build_onnx(models["sobol"], "fp32", metadata={"walk": "sobol", "paths": 384, "seed": 0})
    onnx.checker.check_model(proto, full_check=True)
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["walk"] == "sobol" and meta["paths"] == "384" and meta["input_name"] == "images"
    assert meta["opset"] == "17" and "mcnn_version" in meta
    assert proto.graph.input[0].name == "images"
    assert proto.graph.input[0].type.tensor_type.shape.dim[1].dim_value == 64


def test_sparse_file_grows_with_nnz(models, tmp_path):
    dense = export_onnx(models["dense"], tmp_path / "d.onnx", "sparse").stat().st_size
    sparse = export_onnx(models["sobol"], tmp_path / "s.onnx", "sparse").stat().st_size
    nnz_ratio = models["sobol"].nnz / models["dense"].nnz
    assert sparse < 1.2 * nnz_ratio * dense + 2000


def test_auto_format_follows_the_measured_rule(models, tmp_path):
    assert resolve_format(models["sampled"], "auto") == "int8"
    assert resolve_format(models["dense"], "auto") == "int8"  # dense int8 kernels win small nets
    assert resolve_format(models["sobol"], "auto") == "int8"
    assert resolve_format(models["block"], "auto") == "int8"  # below BLOCK_MIN_WEIGHTS
    wide = PathMLP((784, 2048, 2048, 10), walk="sobol", num_paths=512, block=16)
    assert resolve_format(wide, "auto") == "block"  # 1/32 of the dense multiply-adds
    dense_blocks = PathMLP((784, 2048, 2048, 10), walk="sobol", num_paths=16384, block=16)
    assert resolve_format(dense_blocks, "auto") == "int8"  # blocks cover most of W
    path = export_onnx(models["sobol"], tmp_path / "a.onnx", "auto")
    meta = OnnxClassifier(path).metadata
    assert meta["format"] == "int8" and meta["requested_format"] == "auto" and "auto_rule" in meta


@pytest.mark.parametrize("name", ["block", "sobol"])
def test_auto_keeps_int8_only_where_it_agrees_with_torch_on_the_calibration_images(
    models, digits, tmp_path, name
):
    """Issue 32 item 4: `auto` measures int8's argmax agreement with torch on the calibration
    images in ORT at export time, records it, and exports fp32 where it is below 99.9 %."""
    import mcnn.export as export

    images = digits[0].images[:500].numpy()
    path = export_onnx(models[name], tmp_path / "auto.onnx", "auto", calibration=images)
    session = OnnxClassifier(path)
    measured = float(session.metadata["auto_int8_agreement"])
    want = torch_logits(models[name], images).argmax(1)
    int8 = OnnxClassifier(export_onnx(models[name], tmp_path / "int8.onnx", "int8", calibration=images))
    assert measured == pytest.approx(float((int8(images).argmax(1) == want).mean()), abs=1e-6)
    exact = "block" if name == "block" else "fp32"
    assert session.metadata["format"] == ("int8" if measured >= 0.999 else exact)
    # where int8 disagrees more, auto takes an exact form (and says why in the metadata)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(export, "int8_agreement", lambda *args: 0.995)
        fallback = OnnxClassifier(export_onnx(models[name], tmp_path / "fb.onnx", "auto", calibration=images))
    meta = fallback.metadata
    assert meta["format"] == exact and meta["requested_format"] == "auto"
    assert meta["auto_int8_agreement"] == "0.995000" and "auto_rule" in meta
    np.testing.assert_allclose(fallback(images), torch_logits(models[name], images), rtol=1e-4, atol=1e-4)


def test_lenet5_exports(tmp_path):
    net = LeNet5(PathMLP((400, 120, 84, 10), walk="sobol", paths_per_input=2), input_mean=0.3, input_std=0.4)
    x = np.random.default_rng(0).random((5, 784), dtype=np.float32)
    for fmt in ("fp32", "int8"):
        got = OnnxClassifier(export_onnx(net, tmp_path / f"{fmt}.onnx", fmt))(x)
        want = torch_logits(net, x)
        tol = 1e-5 if fmt == "fp32" else 0.05
        np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())


def test_unknown_layer_is_named(tmp_path):
    model = MLP((8, 4, 2), [nn.Linear(8, 4), nn.Conv1d(4, 2, 1)])
    with pytest.raises(ExportError, match="layer 1 is a Conv1d"):
        export_onnx(model, tmp_path / "x.onnx")
    with pytest.raises(ExportError, match="format='int4'"):
        export_onnx(PathMLP((8, 2), walk="dense"), tmp_path / "x.onnx", "int4")


def test_session_validates_input(models, tmp_path):
    sess = OnnxClassifier(export_onnx(models["dense"], tmp_path / "m.onnx"))
    with pytest.raises(ValueError, match=r"expected shape \(batch, 64\), got \(3, 65\)"):
        sess(np.zeros((3, 65), np.float32))
    with pytest.raises(TypeError, match="expected a float32 array, got float64"):
        sess(np.zeros((3, 64)))
    assert sess(torch.zeros(2, 64)).shape == (2, 10)


def test_truncated_or_corrupt_file(models, tmp_path):
    path = export_onnx(models["dense"], tmp_path / "m.onnx")
    raw = path.read_bytes()
    (tmp_path / "cut.onnx").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="cut.onnx: not a valid ONNX model"):
        OnnxClassifier(tmp_path / "cut.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="not a valid ONNX model"):
        OnnxClassifier(tmp_path / "junk.onnx")
    with pytest.raises(FileNotFoundError):
        OnnxClassifier(tmp_path / "missing.onnx")


def test_all_zero_neuron_exports(models, digits, tmp_path):
    dense = PathMLP((64, 48, 10), walk="dense", input_mean=0.3, input_std=0.4)
    dense.load_state_dict(models["dense"].state_dict())
    with torch.no_grad():
        dense.layers[0].weight[7] = 0.0
        dense.layers[1].weight[2] = 0.0
    sampled = sample_model(dense, 3000)
    x = digits[1].images.numpy()
    for fmt in ("fp32", "int8", "sparse"):
        out = OnnxClassifier(export_onnx(sampled, tmp_path / f"{fmt}.onnx", fmt))(x)
        assert np.isfinite(out).all()
        if fmt != "int8":
            np.testing.assert_allclose(out, torch_logits(sampled, x), rtol=1e-5, atol=1e-5)


def test_export_cli(digits, tmp_path, capsys):
    from mcnn.cli import main

    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--dataset",
                "digits",
                "--sizes",
                "64,32,10",
                "--walk",
                "sobol",
                "--paths-per-input",
                "4",
                "--epochs",
                "1",
                "--out",
                str(run),
                "--no-progress",
            ]
        )
        == 0
    )
    out = tmp_path / "model.onnx"
    assert (
        main(["export", "--checkpoint", str(run / "checkpoint.pt"), "--format", "int8", "--out", str(out)])
        == 0
    )
    assert "ORT integer kernels: MatMulIntegerToFloat" in capsys.readouterr().out
    sess = OnnxClassifier(out)
    assert sess.metadata["walk"] == "sobol" and sess.metadata["paths_per_input"] == "4"
    assert sess(digits[1].images.numpy()).shape == (len(digits[1]), 10)
    # the hidden layers' ranges come from the first 1000 training images by default
    assert sess.metadata["int8_hidden_activations"] == "calibrated"
    assert sess.metadata["int8_calibration_images"] == "1000"
    export = ["export", "--checkpoint", str(run / "checkpoint.pt"), "--format", "int8", "--out", str(out)]
    assert main([*export, "--calibration-images", "0"]) == 0
    assert OnnxClassifier(out).metadata["int8_hidden_activations"] == "per-sample"
    assert main([*export, "--calibration-images", "100000"]) == 2
    assert f"digits has {len(digits[0])} training images" in capsys.readouterr().err


@pytest.mark.slow
def test_scaling_benchmark_smoke(tmp_path):
    from mcnn.bench.scaling import scaling_benchmark

    result = scaling_benchmark(
        widths=(64, 128), repeats=2, out_dir=tmp_path, progress=False, training_memory=False
    )
    rows = {(r["width"], r["kind"]): r for r in result["rows"]}
    assert rows[(128, "path")]["nnz"] < rows[(128, "dense")]["nnz"]
    assert rows[(128, "path")]["total_bytes"] < rows[(128, "dense")]["total_bytes"]
    assert rows[(128, "block")]["nnz"] < rows[(128, "dense")]["nnz"]
    assert set(rows[(128, "block")]["ort"]) == {"block", "block-int8", "int8", "auto", "auto-b64"}
    # ORT's own quantizer of the dense net is timed beside mcnn's int8 in the same run
    assert set(rows[(128, "dense")]["ort"]) == {"fp32", "int8", "quantize-dynamic"}
    block = result["dense_over_path"]["128/block"]
    dense_ort = rows[(128, "dense")]["ort"]
    for b, mine in ((64, "ort_inference_ms"), (1, "ort_inference_ms_batch1")):
        faster = min(dense_ort["int8"][f"batch{b}_ms"], dense_ort["quantize-dynamic"][f"batch{b}_ms"])
        assert block[f"ort_speedup_vs_faster_dense_int8_batch{b}"] == faster / rows[(128, "block")][mine]
    assert "ort_speedup_vs_dense_int8_batch64" in block
    assert (tmp_path / "scaling.png").exists() and (tmp_path / "scaling.json").exists()
    assert "| 128 | block |" in (tmp_path / "scaling.md").read_text()


@pytest.mark.slow
def test_inference_benchmark_smoke(tmp_path):
    from mcnn.bench.inference import inference_benchmark
    from mcnn.data import ArrayDataset

    g = torch.Generator().manual_seed(0)
    x = torch.rand(400, 784, generator=g)
    y = (x[:, :392].sum(1) > x[:, 392:].sum(1)).long()
    data = ArrayDataset(x, y, 10, "toy")
    result = inference_benchmark(
        data,
        data,
        dataset="toy",
        epochs=1,
        batches=(2,),
        repeats=2,
        out_dir=tmp_path,
        progress=False,
        wide_epochs=1,
        wide_width=32,
    )
    engines = {(r["network"], r["engine"]) for r in result["rows"]}
    assert ("sampled-30pct", "ort-int8") in engines and ("sobol-20", "torch") in engines
    assert {("dense-wide", "ort-quantize-dynamic"), ("dense", "ort-quantize-static")} <= engines
    assert ("sobol-block16", "ort-block-int8") in engines and ("dense", "ort-block-int8") not in engines
    assert all(r["argmax_agreement"] >= 0.9 for r in result["rows"])
    assert "int8_speedup_vs_quantize_dynamic_batch2" in result["summary"]["dense-wide"]
    assert result["machine"].get("isa") is not None  # the CPU's ISA is recorded
    assert (tmp_path / "inference.png").exists()


def test_a_bad_image_never_changes_its_neighbours_logits(models, digits, tmp_path):
    """In the graph itself (users may call ORT directly): an Inf pixel or an image scaled
    0..255 in row 0 leaves every other row's int8 logits unchanged."""
    import onnxruntime as ort

    x = digits[1].images.numpy()[:64].copy()
    path = export_onnx(models["dense"], tmp_path / "m.onnx", "int8")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    clean = session.run(None, {"images": x})[0]
    for poison in (np.inf, 255.0):
        bad = x.copy()
        bad[0] = bad[0] * poison if poison != np.inf else np.where(bad[0] > 0, np.inf, 0)
        np.testing.assert_array_equal(session.run(None, {"images": bad})[0][1:], clean[1:])


def test_classifier_rejects_non_finite_and_out_of_range_input(models, digits, tmp_path):
    session = OnnxClassifier(export_onnx(models["dense"], tmp_path / "m.onnx", "fp32"))
    x = digits[1].images.numpy()[:8].copy()
    x[3, 5] = np.nan
    with pytest.raises(ValueError, match="NaN/Inf values .first: row 3"):
        session(x)
    with pytest.raises(ValueError, match=r"\[0, 1\].*divide 8-bit images by 255"):
        session(digits[1].images.numpy()[:8] * 255)


def test_classifier_refuses_a_denoiser_file():
    from rendering.denoise import default_model_path

    with pytest.raises(ValueError, match="denoiser model, not a classifier"):
        OnnxClassifier(default_model_path())


def test_export_refuses_non_finite_weights(models, tmp_path):
    import copy

    bad = copy.deepcopy(models["dense"])
    with torch.no_grad():
        bad.layers[1].weight[3, 7] = float("nan")
    with pytest.raises(ExportError, match=r"layers.1.weight holds NaN/Inf \(flat index 151\)"):
        export_onnx(bad, tmp_path / "bad.onnx", "fp32")
    assert not (tmp_path / "bad.onnx").exists()


@pytest.mark.parametrize("bits", [7, 8])
def test_int8_logits_equal_exact_integer_arithmetic_on_full_range_levels(bits, tmp_path):
    """ORT's u8 x s8 kernels against exact int64 arithmetic on the same levels, with weights
    that use the whole +-(2^(bits-1) - 1) range and 8-bit images (no VNNI: 8 bits saturate)."""
    import mcnn.export as export

    if bits == 8 and export.int8_saturates():
        pytest.skip("8-bit weights saturate in ORT's kernels on this CPU without VNNI: what 7 bits are for")
    model = PathMLP((784, 96, 10), walk="dense", seed=0)
    path = export_onnx(model, tmp_path / "m.onnx", "int8", int8_weight_bits=bits)
    session = OnnxClassifier(path)
    assert session.metadata["int8_weight_bits"] == str(bits)
    first, last = model.layers
    q, w_scale, _ = export.int8_weights(first, bits)
    assert int(np.abs(q.astype(np.int64)).max()) == 2 ** (bits - 1) - 1  # the full range is used
    pixels = np.random.default_rng(0).integers(0, 256, (256, 784))
    acc = pixels @ q.astype(np.int64).T  # exact
    h = np.maximum(acc / 255.0 * w_scale.astype(np.float64) + first.bias.detach().double().numpy(), 0.0)
    exact = h @ last.weight.detach().double().numpy().T + last.bias.detach().double().numpy()
    got = session((pixels / 255.0).astype(np.float32))
    assert np.abs(got - exact).max() <= 1e-4 * np.abs(exact).max()


def test_int8_weight_bits_follow_the_cpu_and_a_saturating_cpu_warns_about_8_bit_files(
    tmp_path, monkeypatch, caplog
):
    import mcnn.export as export

    model = PathMLP((64, 32, 10), walk="dense", seed=0)
    for saturates, bits in ((True, "7"), (False, "8")):
        monkeypatch.setattr(export, "int8_saturates", lambda s=saturates: s)
        path = export_onnx(model, tmp_path / f"{bits}.onnx", "int8")
        assert OnnxClassifier(path).metadata["int8_weight_bits"] == bits
    q, _, _ = export.int8_weights(model.layers[0], 7)
    assert int(np.abs(q).max()) == 63
    monkeypatch.setattr(export, "int8_saturates", lambda: True)
    with caplog.at_level("WARNING", logger="mcnn.export"):
        OnnxClassifier(tmp_path / "8.onnx")
    assert "without VNNI" in caplog.text and "--int8-weight-bits auto" in caplog.text
    with pytest.raises(ExportError, match="expected 7, 8 or 'auto'"):
        export_onnx(model, tmp_path / "bad.onnx", "int8", int8_weight_bits=6)


@pytest.mark.parametrize(
    "images, message",
    [
        (torch.zeros(0, 64), "expected \\(N >= 1, 64\\)"),
        (torch.rand(8, 63), "shape \\(8, 63\\): expected \\(N >= 1, 64\\)"),
        (torch.rand(8, 64, device="meta"), "meta device"),
    ],
)
def test_int8_calibration_images_of_the_wrong_kind_are_named(images, message, tmp_path):
    with pytest.raises(ExportError, match=message):
        export_onnx(PathMLP((64, 32, 10), walk="dense"), tmp_path / "m.onnx", "int8", calibration=images)
    assert not (tmp_path / "m.onnx").exists()
