import json

import pytest
import torch

from mcnn.baselines import magnitude_prune, ternarize_twn
from mcnn.cli import main
from mcnn.data import ArrayDataset, load_dataset
from mcnn.mlp import PathMLP
from mcnn.models import LeNet5
from mcnn.quantize import (
    QuantizedLinear,
    QuantizedMLP,
    fc_density,
    freeze_all_but_scales,
    paths_for_fraction,
    quantization_stats,
    sample_model,
)
from mcnn.train import TrainConfig, evaluate, load_checkpoint, train


@pytest.fixture(scope="module")
def trained():
    """A dense 64/48/10 MLP trained on digits (a few seconds)."""
    train_set, test_set = load_dataset("digits")
    model = PathMLP((64, 48, 10), walk="dense", input_mean=0.3, input_std=0.4)
    train(model, train_set, test_set, TrainConfig(epochs=6, lr=1e-2, batch_size=64))
    return model, train_set, test_set


def test_sampled_model_is_integer_and_close_to_dense(trained):
    model, _, test_set = trained
    dense_acc = evaluate(model, test_set)["accuracy"]
    sampled = sample_model(model, 20000, "walk", "stratified", seed=0)
    assert isinstance(sampled, QuantizedMLP)
    for layer in sampled.layers:
        assert not layer.levels.dtype.is_floating_point
        assert (layer.levels != 0).all()  # only nonzero levels are stored
    assert evaluate(sampled, test_set)["accuracy"] > dense_acc - 0.03
    stats = quantization_stats(sampled)
    assert 0 <= stats["ternary_fraction"] <= 1 and stats["bits_per_weight"] >= 2


def test_ternary_rows_output_three_values(trained):
    model, _, _ = trained
    sampled = sample_model(model, 300, "walk", "sobol", seed=1)
    layer = sampled.layers[0]
    W = layer.dense_weight().detach()
    for j in torch.nonzero(layer.ternary_rows()).flatten().tolist():
        s = float(layer.scale.detach()[j])
        assert set(W[j].unique().tolist()) <= {-s, 0.0, s}
    assert layer.ternary_rows().any()


def test_fraction_search(trained):
    model, _, _ = trained
    paths = paths_for_fraction(model, 0.3, "walk", "stratified")
    density = fc_density(sample_model(model, paths, "walk", "stratified"))
    assert 0.3 <= density < 0.33
    with pytest.raises(ValueError, match="fraction=1.5"):
        paths_for_fraction(model, 1.5)


def test_baselines_at_equal_nnz(trained):
    model, _, _ = trained
    sampled = sample_model(model, 2000, "walk", "stratified")
    nnz = [l.nnz for l in sampled.layers]
    pruned = magnitude_prune(model, nnz)
    assert [l.nnz for l in pruned.layers] == nnz
    w0 = model.layers[0].weight.detach().abs()
    kept = pruned.layers[0].dense_weight().detach() != 0
    assert w0[kept].min() >= w0[~kept].max()  # the largest magnitudes are kept
    twn = ternarize_twn(model, nnz)
    assert [l.nnz for l in twn.layers] == nnz
    for layer in twn.layers:
        assert set(layer.levels.unique().tolist()) <= {-1, 1}
        assert torch.allclose(layer.scale, layer.scale[0].expand_as(layer.scale))  # one alpha per layer
    classic = ternarize_twn(model)  # delta = 0.7 mean |W|
    a = model.layers[0].weight.detach().abs()
    assert classic.layers[0].nnz == int((a > 0.7 * a.mean()).sum())
    torch.testing.assert_close(classic.layers[0].scale[0], a[a > 0.7 * a.mean()].mean())


def test_scale_finetune_trains_only_scales(trained):
    model, train_set, test_set = trained
    sampled = sample_model(model, 600, "walk", "stratified")
    before = {k: v.clone() for k, v in sampled.state_dict().items()}
    scales = freeze_all_but_scales(sampled)
    assert len(scales) == len(sampled.layers)
    train(sampled, train_set, test_set, TrainConfig(epochs=1))
    after = sampled.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.endswith(".scale") for k in changed)


def test_zero_neuron_keeps_bias_and_round_trips(trained, tmp_path):
    model, _, test_set = trained
    with torch.no_grad():
        model_copy = PathMLP((64, 48, 10), walk="dense", input_mean=0.3, input_std=0.4)
        model_copy.load_state_dict(model.state_dict())
        model_copy.layers[0].weight[5] = 0.0
    sampled = sample_model(model_copy, 5000)
    h = sampled.layers[0](torch.rand(3, 64))
    torch.testing.assert_close(h[:, 5], model_copy.layers[0].bias[5].expand(3))
    assert torch.isfinite(sampled(test_set.images)).all()


def test_sample_cli_checkpoint_round_trip(trained, tmp_path):
    model, train_set, test_set = trained
    src = tmp_path / "dense"
    cfg = {"sizes": [64, 48, 10], "walk": "dense", "seed": 0, "input_mean": 0.3, "input_std": 0.4}
    dense = PathMLP(**cfg)
    train(dense, train_set, test_set, TrainConfig(epochs=2), out_dir=src, model_config=cfg, dataset="digits")
    out = tmp_path / "sampled"
    assert (
        main(
            [
                "sample",
                "--checkpoint",
                str(src / "checkpoint.pt"),
                "--fraction",
                "0.3",
                "--sampler",
                "sobol",
                "--seed",
                "0",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "test_accuracy",
        "nnz",
        "dense_nnz",
        "density",
        "ternary_fraction",
        "bits_per_weight",
        "paths",
        "sampler",
        "size_bytes",
    ):
        assert key in metrics
    assert metrics["sampler"] == "sobol" and 0.3 <= metrics["density"] < 0.34
    loaded, _ = load_checkpoint(out / "checkpoint.pt")
    assert isinstance(loaded, QuantizedMLP)
    assert evaluate(loaded, test_set)["accuracy"] == pytest.approx(metrics["test_accuracy"])
    # a sampled model trains like any other (here: its scales and biases)
    train(loaded, train_set, test_set, TrainConfig(epochs=1))
    assert main(["sample", "--checkpoint", str(src / "checkpoint.pt"), "--out", str(out)]) == 2
    # an existing result is not replaced silently; a path count that would run for hours is refused
    again = ["sample", "--checkpoint", str(src / "checkpoint.pt"), "--paths", "100", "--out", str(out)]
    assert main([*again, "--no-progress"]) == 2
    assert main([*again, "--no-progress", "--overwrite"]) == 0
    assert json.loads((out / "metrics.json").read_text())["calibration_images"] == 1000  # the default
    assert main([*again, "--no-progress", "--overwrite", "--calibrate", "0"]) == 0
    plain = json.loads((out / "metrics.json").read_text())
    assert plain["calibration_images"] == 0 and plain["paths"] == 100
    assert main([*again, "--no-progress", "--overwrite", "--calibrate", "-1"]) == 2
    huge = [
        "sample",
        "--checkpoint",
        str(src / "checkpoint.pt"),
        "--paths",
        str(2**63 - 1),
        "--out",
        str(out),
    ]
    assert main([*huge, "--overwrite", "--no-progress"]) == 2


def test_lenet5_classifier_is_sampled_conv_kept():
    torch.manual_seed(0)
    x = torch.rand(40, 784)
    y = torch.randint(0, 10, (40,))
    data = ArrayDataset(x, y, 10, "toy")
    net = LeNet5(PathMLP((400, 120, 84, 10), walk="dense"))
    train(net, data, data, TrainConfig(epochs=1, batch_size=20))
    sampled = sample_model(net, 4000)
    assert isinstance(sampled.classifier, QuantizedMLP)
    assert torch.equal(sampled.features[0].weight, net.features[0].weight)
    assert sampled(x).shape == (40, 10)
    assert all(isinstance(l, QuantizedLinear) for l in sampled.layers)


@pytest.mark.slow
def test_sampling_benchmark_writes_outputs(tmp_path):
    from mcnn.bench.sampling import sampling_benchmark

    g = torch.Generator().manual_seed(0)
    x = torch.rand(300, 784, generator=g)
    y = (x[:, :392].sum(1) > x[:, 392:].sum(1)).long()  # a learnable toy rule
    data = ArrayDataset(x, y, 10, "toy")
    result = sampling_benchmark(
        data,
        data,
        dataset="toy",
        architectures=("lenet-300-100", "lenet5"),
        fractions=(0.3,),
        samplers=("stratified", "sobol"),
        calibrated_samplers=("stratified",),
        seeds=(0, 1),
        epochs=1,
        out_dir=tmp_path,
        progress=False,
    )
    methods = {(r["architecture"], r["method"], r["finetuned"]) for r in result["rows"]}
    assert ("lenet5", "sampling-sobol", True) in methods
    assert ("lenet5", "sampling-stratified-calibrated", False) in methods
    for baseline in ("magnitude-prune", "magnitude-prune-int8", "activation-prune", "twn"):
        assert ("lenet-300-100", baseline, False) in methods
    assert ("lenet-300-100", "twn-delta-0.7", False) in methods
    rows = result["rows"]
    assert {r["seed"] for r in rows if r["method"] == "sampling-sobol"} == {0, 1}
    # equal nnz: every baseline keeps the nnz of the first sampled variant at seed 0
    first = next(
        r for r in rows if r["architecture"] == "lenet-300-100" and r["method"] == "sampling-stratified"
    )
    for r in rows:
        if r["architecture"] == "lenet-300-100" and r["method"] in (
            "magnitude-prune",
            "twn",
            "activation-prune",
        ):
            assert r["nnz"] == first["nnz"]
    # equal bytes: pruning + int8 fits in the sampled model's bytes, so keeps fewer weights
    equal = next(
        r for r in rows if r["architecture"] == "lenet-300-100" and r["method"].endswith("equal-bytes")
    )
    assert equal["bytes"] <= first["bytes"] and equal["nnz"] < first["nnz"]
    summary = result["summary"]["lenet-300-100"]["0.3"]
    assert summary["best_sampling"].startswith("sampling-") and "twn_accuracy" in summary
    assert all(0 < r["seconds"] < 60 for r in result["rows"])  # measured, per method
    assert (tmp_path / "sampling.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "sampling.csv").read_text().startswith("architecture,method")


def test_fraction_search_ends_with_a_clear_error_when_the_share_is_out_of_reach():
    """Keeping every weight of a row holding 1e-9 next to ones needs ~1e9 samples: the
    search stops at its bound (64 paths per weight) within seconds instead of hours."""
    import time

    model = PathMLP((30, 20, 10), walk="dense")
    with torch.no_grad():
        model.layers[0].weight.fill_(1.0)
        model.layers[0].weight[3, 4] = 1e-9
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"fraction=1.0: .* paths \(64 per dense weight\) keep only 0.99"):
        paths_for_fraction(model, 1.0)
    assert time.perf_counter() - t0 < 30
