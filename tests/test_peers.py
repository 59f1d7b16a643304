"""The peer libraries' rows (mcnn.bench.peers) and the training loop's sparse_step hook.

The peers are optional extras (pip install -e '.[peers]'): tests that train them are
skipped where they are not installed; the hook and the skipping are tested always."""

import json

import pytest
import torch

import mcnn.bench.peers as peers
from mcnn.cli import main
from mcnn.data import ArrayDataset
from mcnn.mlp import PathMLP
from mcnn.train import TrainConfig, train


def _toy_data(n=256, features=16, classes=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, features, generator=g)
    y = (x[:, :classes].argmax(dim=1)).long()
    return ArrayDataset(x, y, classes, "toy"), ArrayDataset(x[:64], y[:64], classes, "toy")


def test_train_takes_the_sparse_step_in_place_of_the_optimizer_step():
    train_set, test_set = _toy_data()
    model = PathMLP((16, 8, 4), walk="sobol", paths_per_input=2)
    calls = []

    def sparse_step(optimizer, total_steps):
        calls.append(("built", total_steps))
        return lambda: calls.append("step") or optimizer.step()

    before = [p.detach().clone() for p in model.parameters()]
    train(model, train_set, test_set, TrainConfig(epochs=2, batch_size=64), sparse_step=sparse_step)
    assert calls[0] == ("built", 2 * 4) and calls.count("step") == 8
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))


def test_a_missing_peer_is_skipped_with_one_line_and_an_unknown_one_is_an_error(monkeypatch):
    monkeypatch.setitem(peers.PACKAGES, "sparselab", "mcnn_no_such_peer_module")
    rows, skipped = peers.available_peers(["sparselab"])
    assert rows == [] and len(skipped) == 1
    assert "sparselab skipped" in skipped[0] and "pip install -e '.[peers]'" in skipped[0]
    with pytest.raises(ValueError, match="expected one of sparselab, rigl"):
        peers.available_peers(["rigl-torch-typo"])


@pytest.mark.slow
def test_bench_paths_without_the_peer_says_so_and_runs_the_rest(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(peers.PACKAGES, "rigl", "mcnn_no_such_peer_module")
    argv = ["bench", "paths", "--dataset", "digits", "--sizes", "64,16,10", "--paths-per-input", "2"]
    argv += ["--walk", "sobol", "--seeds", "1", "--epochs", "1", "--peers", "rigl", "--out", str(tmp_path)]
    assert main([*argv, "--no-progress"]) == 0
    result = json.loads((tmp_path / "accuracy_vs_paths.json").read_text())
    assert [r["walk"] for r in result["runs"]] == ["sobol"] and len(result["peers_skipped"]) == 1
    assert "peer rigl skipped" in capsys.readouterr().out


def _layer_nnz(sizes=(64, 32, 32, 10), k=4, seed=0):
    return [layer.nnz for layer in PathMLP(sizes, walk="sobol", paths_per_input=k, seed=seed).layers]


@pytest.mark.parametrize("peer", list(peers.PEERS))
def test_a_peer_holds_the_path_nets_weights_per_layer_and_is_seeded(peer):
    pytest.importorskip(peers.PACKAGES[peers.PEERS[peer][0]].split(".")[0])
    sizes, nnz = (64, 32, 32, 10), _layer_nnz()
    model = peers.peer_model(peer, sizes, nnz, seed=3, input_mean=0.0, input_std=1.0)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.sparse_step(optimizer, total_steps=10)  # rigl-torch draws its masks here
    live = model.layer_live_weights()
    for got, want, (a, b) in zip(live, nnz, zip(sizes[:-1], sizes[1:])):
        if peer == "rigl-torch":
            assert abs(got - want) <= 1  # it rounds the sparsity to whole weights
        else:  # Bernoulli masks: within 5 sigma of the asked count
            p = want / (a * b)
            assert abs(got - want) <= 5 * (a * b * p * (1 - p)) ** 0.5 + 1
    twin = peers.peer_model(peer, sizes, nnz, seed=3, input_mean=0.0, input_std=1.0)
    twin.sparse_step(torch.optim.Adam(twin.parameters(), lr=1e-3), total_steps=10)
    x = torch.rand(5, 64)
    assert torch.equal(model(x), twin(x))  # same seed, same masks and weights


@pytest.mark.parametrize("peer", ["sparselab-set", "sparselab-rigl", "rigl-torch"])
def test_a_dynamic_peer_rewires_and_keeps_its_weight_count(peer):
    pytest.importorskip(peers.PACKAGES[peers.PEERS[peer][0]].split(".")[0])
    sizes, nnz = (16, 12, 4), [60, 24]
    train_set, test_set = _toy_data(n=2048)
    model = peers.peer_model(peer, sizes, nnz, seed=0, input_mean=0.0, input_std=1.0)
    first = []

    def sparse_step(optimizer, total_steps):
        step = model.sparse_step(optimizer, total_steps)
        first.append(_pattern(model, 0))  # rigl-torch draws its masks when it is built
        return step

    # 2048 / 16 = 128 steps an epoch, 2 epochs: past both libraries' first update (step 100)
    cfg = TrainConfig(epochs=2, batch_size=16, lr=1e-2)
    metrics = train(model, train_set, test_set, cfg, sparse_step=sparse_step)
    after = _pattern(model, 0)
    assert not torch.equal(first[0], after)  # the topology changed
    assert int(after.sum()) == model.layer_live_weights()[0]
    assert sum(model.layer_live_weights()) == metrics["nnz"]  # as many weights as it started with


def _pattern(model, l):
    """The live-weight mask of layer ``l`` (a dense bool matrix)."""
    if model.peer == "rigl-torch":
        return model.algorithm.backward_masks[l].clone()
    csr = model.layers[l]._csr
    dense = torch.zeros(csr.nrows, csr.ncols, dtype=torch.bool)
    starts, counts, cols = (list(csr.row_start), list(csr.row_nnz), list(csr.col_indices))
    for i in range(csr.nrows):
        for c in cols[starts[i] : starts[i] + counts[i]]:
            dense[i, c] = True
    return dense


@pytest.mark.slow
def test_training_rss_is_measured_in_a_fresh_process():
    from mcnn.bench.scaling import training_rss

    small = training_rss(("path", 64, (32, 16, 4, 0.0, 1.0)), 32)
    assert small["train_peak_rss_bytes"] > small["rss_before_model_bytes"] > 10 * 2**20
    assert small["train_rss_bytes"] == small["train_peak_rss_bytes"] - small["rss_before_model_bytes"]


@pytest.mark.slow
def test_bench_scaling_times_the_peer_beside_the_path_net(tmp_path):
    from mcnn.bench.scaling import scaling_benchmark

    result = scaling_benchmark(
        widths=(64,), repeats=2, out_dir=tmp_path, progress=False, peers=("sparselab",), training_memory=False
    )
    rows = {r["kind"]: r for r in result["rows"]}
    table = (tmp_path / "scaling.md").read_text()
    try:
        import sparselab  # noqa: F401
    except ImportError:
        assert result["peers_skipped"] and "sparselab-static" not in rows
        return
    path = rows["path"]
    for peer in ("sparselab-static", "sparselab-set", "sparselab-rigl"):
        assert abs(rows[peer]["nnz"] - path["nnz"]) < 0.1 * path["nnz"]  # Bernoulli masks at its nnz
        assert rows[peer]["train_step_amortized_ms"] >= rows[peer]["train_step_ms"] > 0
        assert f"| 64 | {peer} |" in table
        assert result["path_over_peer"][f"64/{peer}"]["train_step_ratio"] > 0
    assert "update_ms" in rows["sparselab-rigl"] and "update_ms" not in rows["sparselab-static"]
