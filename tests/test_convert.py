"""mcnn on any nn.Module: sparsify, compress, torch.onnx.export, state_dict with the pattern."""

import copy
import importlib.util
import io
import warnings

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from sklearn.datasets import load_digits
from torch import nn

import mcnn
from mcnn.blocks import BlockPathLinear
from mcnn.convert import linear_chains
from mcnn.quantize import QuantizedLinear


class UserCNN(nn.Module):
    """A model written without mcnn: a conv block, then two linear layers."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(1, 8, 3, padding=1)
        self.fc1 = nn.Linear(8 * 4 * 4, 64)
        self.fc2 = nn.Linear(64, 10)

    def forward(self, x):  # (B, 64) 8x8 digits in [0, 1]
        h = F.max_pool2d(torch.relu(self.conv(x.view(-1, 1, 8, 8))), 2).flatten(1)
        return self.fc2(torch.relu(self.fc1(h)))


@pytest.fixture(scope="module")
def digits():
    data = load_digits()
    x = torch.tensor(data.data / 16.0, dtype=torch.float32)
    return x, torch.tensor(data.target)


def train(model, x, y, epochs=3, batch=32):
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    generator = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(epochs):
        order = torch.randperm(len(x), generator=generator)
        for i in range(0, len(x), batch):
            idx = order[i : i + batch]
            loss = F.cross_entropy(model(x[idx]), y[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
    return losses


def export_and_run(model, x, path, dynamo):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript's deprecation, the exporter's own warnings
        kwargs = (
            dict(dynamic_shapes=({0: torch.export.Dim("batch")},), verbose=False, external_data=False)
            if dynamo
            else dict(dynamic_axes={"x": {0: "batch"}})
        )
        torch.onnx.export(model, (x[:4],), path, input_names=["x"], dynamo=dynamo, **kwargs)
    session = ort.InferenceSession(path)
    return session.run(None, {"x": x.numpy()})[0]


@pytest.mark.slow
def test_sparsify_train_compress_export_user_cnn(digits, tmp_path):
    x, y = digits
    torch.manual_seed(0)
    user = UserCNN()
    before = copy.deepcopy(user.state_dict())
    model = mcnn.sparsify(user, paths_per_input=2, seed=3)
    assert all(torch.equal(before[k], v) for k, v in user.state_dict().items())  # input untouched
    assert isinstance(model.conv, nn.Conv2d)
    assert isinstance(model.fc1, mcnn.PathLinear) and isinstance(model.fc2, mcnn.PathLinear)
    # one walk through 128 -> 64 -> 10: every neuron of the chain is on a path
    assert bool((model.fc1.fan_in() > 0).all()) and bool((model.fc2.fan_in() > 0).all())
    assert set(model.fc1.cols.tolist()) == set(range(128))
    assert set(model.fc2.cols.tolist()) == set(range(64))
    assert model.fc1.nnz < 128 * 64 / 3
    losses = train(model, x, y)
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    model.eval()
    with torch.no_grad():
        trained = float((model(x).argmax(1) == y).float().mean())
    compressed = mcnn.compress(model, paths=4000, calibration=x[:500])
    assert isinstance(compressed.fc1, QuantizedLinear) and compressed.fc1.input_scale is not None
    assert isinstance(compressed.conv, nn.Conv2d)
    with torch.no_grad():
        kept = float((compressed(x).argmax(1) == y).float().mean())
    assert trained > 0.7 and kept > trained - 0.1
    dynamo = [False] + ([True] if importlib.util.find_spec("onnxscript") else [])
    for net, name in ((model, "sparse"), (compressed, "compressed")):
        with torch.no_grad():
            expected = net(x).numpy()
        for d in dynamo:
            got = export_and_run(net, x, tmp_path / f"{name}-{d}.onnx", d)
            np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_exported_path_layer_stores_the_values_not_the_dense_matrix(tmp_path):
    model = mcnn.PathMLP([784, 300, 10], paths_per_input=3, seed=0, kernel="csr")
    x = torch.rand(7, 784)
    got = export_and_run(model, x, tmp_path / "m.onnx", dynamo=False)
    np.testing.assert_allclose(got, model(x).detach().numpy(), rtol=1e-5, atol=1e-5)
    nnz = sum(layer.nnz for layer in model.layers)
    assert (tmp_path / "m.onnx").stat().st_size < 16 * nnz + 20_000  # values + indices; dense is 942 kB


def test_block_and_quantized_layers_export(tmp_path):
    block = mcnn.PathMLP([64, 64, 10], paths_per_input=4, seed=0, block=8)
    sampled = mcnn.compress(mcnn.PathMLP([64, 32, 10], walk="dense", seed=1), fraction=0.4)
    x = torch.rand(33, 64)
    for i, model in enumerate((block, sampled)):
        got = export_and_run(model, x, tmp_path / f"{i}.onnx", dynamo=False)
        np.testing.assert_allclose(got, model(x).detach().numpy(), rtol=1e-5, atol=1e-5)


def test_chains_follow_widths_and_names():
    model = nn.Sequential(nn.Linear(10, 20), nn.ReLU(), nn.Linear(20, 5), nn.Linear(7, 3))
    chains = linear_chains(model)
    assert [[name for name, _ in chain] for chain in chains] == [["0", "2"], ["3"]]
    sparse = mcnn.sparsify(model, num_paths=40, layers=["2", "3"])
    assert isinstance(sparse[0], nn.Linear) and isinstance(sparse[2], mcnn.PathLinear)
    assert isinstance(sparse[3], mcnn.PathLinear) and bool((sparse[3].fan_in() > 0).all())
    with pytest.raises(ValueError, match=r"layers \['fc'\].*its linear layers are: 0, 2, 3"):
        mcnn.sparsify(model, num_paths=40, layers=["fc"])
    with pytest.raises(ValueError, match="no Linear layer"):
        mcnn.sparsify(nn.Sequential(nn.ReLU()), num_paths=4)
    with pytest.raises(ValueError, match="exactly one of num_paths"):
        mcnn.sparsify(model, num_paths=40, paths_per_input=2)
    with pytest.raises(ValueError, match="exactly one of fraction"):
        mcnn.compress(model)


def test_sparsify_blocks_keeps_bias_and_dtype():
    model = nn.Sequential(nn.Linear(30, 17, bias=False), nn.ReLU(), nn.Linear(17, 4)).double()
    sparse = mcnn.sparsify(model, paths_per_input=2, block=4, seed=0)
    assert isinstance(sparse[0], BlockPathLinear) and sparse[0].bias is None and sparse[2].bias is not None
    assert sparse[0].weight.dtype == torch.float64
    y = sparse(torch.rand(5, 30, dtype=torch.float64))
    assert y.shape == (5, 4) and y.dtype == torch.float64
    assert torch.equal(
        mcnn.sparsify(model, paths_per_input=2, block=4, seed=0)[0].weight, sparse[0].weight
    )  # same seed, same layers


def test_compress_calibrates_a_block_net_whose_forward_fuses_its_layers():
    """A block PathMLP's forward runs one fused feature-major chain that never calls its
    layers; calibration hooks make it call them (same logits either way), so compress
    sees every layer's input instead of refusing the batch."""
    torch.manual_seed(0)
    model = mcnn.PathMLP((64, 48, 10), walk="sobol", num_paths=16, block=8).eval()
    x = torch.rand(200, 64)
    assert model._feature_major_chain(200)  # the fused chain this test is about
    rms = mcnn.convert.input_rms(model, list(model.layers), x)
    with torch.no_grad():
        want = model.layers[0](x).clamp(min=0)  # layer 1's input, by hand
    torch.testing.assert_close(rms[1], (want.double() ** 2).mean(0).sqrt(), rtol=1e-4, atol=1e-6)
    compressed = mcnn.compress(model, fraction=0.3, calibration=x)
    assert compressed(x).shape == (200, 10)


def _dense_twin(model: nn.Module) -> nn.Sequential:
    """nn.Linear layers holding a path MLP's dense weights (zeros off its pattern)."""
    layers = []
    for layer in model.layers:
        twin = nn.Linear(layer.in_features, layer.out_features)
        with torch.no_grad():
            twin.weight.copy_(layer.dense_weight())
            twin.bias.copy_(layer.bias)
        layers += [twin, nn.ReLU()]
    return nn.Sequential(*layers[:-1])


@pytest.mark.parametrize("block", [None, 4])
@pytest.mark.parametrize("calibrate", [False, True])
def test_compress_reads_the_stored_weights_only_and_matches_the_dense_twin(block, calibrate, monkeypatch):
    """Sampling an mcnn layer reads its stored entries (a sparse CSR tensor), never its
    dense weight, and draws exactly what sampling its dense form draws."""
    torch.manual_seed(0)
    model = mcnn.PathMLP((30, 22, 5), walk="sobol", num_paths=40, block=block).eval()
    twin = _dense_twin(model)
    x = torch.rand(64, 30)
    calibration = x if calibrate else None
    want = mcnn.compress(twin, paths=3000, calibration=calibration, seed=4)
    for cls in (mcnn.PathLinear, BlockPathLinear):
        if not calibrate:  # (a calibration forward pass of these small layers may use it)
            monkeypatch.setattr(
                cls, "dense_weight", lambda self: pytest.fail("compress built a dense weight")
            )
    got = mcnn.compress(model, paths=3000, calibration=calibration, seed=4)
    monkeypatch.undo()
    for a, b in zip([m for m in want if isinstance(m, QuantizedLinear)], got.layers):
        assert torch.equal(a.rows, b.rows) and torch.equal(a.cols, b.cols)
        assert torch.equal(a.levels, b.levels) and torch.equal(a.scale, b.scale)
    torch.testing.assert_close(got(x), want(x), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_compress_of_a_huge_sparse_layer_runs_in_its_nnz_memory(tmp_path):
    """A 100000 x 100000 PathLinear (200 k weights; its dense weight is 40 GB) compresses
    under a 4 GiB address-space limit (the dense path failed to allocate 40 GB)."""
    script = tmp_path / "huge.py"
    script.write_text(
        "import resource\n"
        "resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))\n"
        "import torch, mcnn\n"
        "from mcnn.topology import EdgeSet\n"
        "n, g = 100_000, torch.Generator().manual_seed(0)\n"
        "flat = torch.unique(torch.randint(0, n * n, (200_000,), generator=g))\n"
        "edges = EdgeSet(n, n, flat // n, flat % n, torch.ones(flat.numel(), dtype=torch.int64))\n"
        "model = torch.nn.Sequential(mcnn.PathLinear(n, n, edges, generator=g))\n"
        "small = mcnn.compress(model, paths=50_000)\n"
        "assert 0 < small[0].nnz <= flat.numel(), small[0].nnz\n"
        "x = torch.zeros(1, n); x[0, :100] = 1\n"
        "print(small[0].nnz, float(small(x).abs().sum()))\n"
    )
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


def test_compress_rejects_calibration_that_skips_layers():
    model = nn.Sequential(nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, 2))
    model.forward = lambda x: model[0](x)  # the last layer never runs
    with pytest.raises(ValueError, match="were not called"):
        mcnn.compress(model, paths=64, calibration=torch.rand(4, 8))


def _round_trip(state):
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


@pytest.mark.parametrize("block", [None, 4])
def test_state_dict_adopts_the_saved_pattern(block):
    saved = mcnn.PathMLP([20, 16, 5], paths_per_input=3, seed=0, block=block)
    other = mcnn.PathMLP([20, 16, 5], paths_per_input=5, seed=9, block=block)
    assert other.layers[0].nnz != saved.layers[0].nnz or block is not None
    other.load_state_dict(_round_trip(saved.state_dict()))
    x = torch.rand(9, 20)
    assert torch.equal(other(x), saved(x))
    for a, b in zip(saved.layers, other.layers):
        assert a.nnz == b.nnz and torch.equal(a.dense_weight(), b.dense_weight())
    # it trains like the saved model: gradients flow through the adopted pattern
    other(x).sum().backward()
    assert other.layers[0].weight.grad.shape == other.layers[0].weight.shape


def test_quantized_state_dict_adopts_levels_and_their_dtype():
    dense = mcnn.PathMLP([12, 8, 3], walk="dense", seed=0)
    with torch.no_grad():
        dense.layers[0].weight[0, 0] = 1e3  # needs levels beyond int8
    big = mcnn.compress(dense, paths=50_000, sampler="stratified")
    assert big.layers[0].levels.dtype != torch.int8
    small = mcnn.compress(
        mcnn.PathMLP([12, 8, 3], walk="dense", seed=4), paths=16, calibration=torch.rand(3, 12)
    )
    small.load_state_dict(_round_trip(big.state_dict()))
    assert small.layers[0].levels.dtype == big.layers[0].levels.dtype
    assert torch.equal(small.layers[0].levels, big.layers[0].levels)
    assert small.layers[0].input_scale is None  # adopted absence too
    x = torch.rand(4, 12)
    assert torch.equal(small(x), big(x))


def test_state_dict_that_cannot_fit_says_why():
    saved = mcnn.PathMLP([20, 16, 5], paths_per_input=3, seed=0)
    with pytest.raises(RuntimeError, match="out_features=12: build it with the saved widths"):
        mcnn.PathMLP([20, 12, 5], paths_per_input=3).load_state_dict(saved.state_dict())
    with pytest.raises(RuntimeError, match="in_features=10"):
        mcnn.PathMLP([10, 16, 5], paths_per_input=3).load_state_dict(saved.state_dict())
    state = saved.state_dict()
    state["layers.0.cols"] = state["layers.0.cols"].flip(0)
    with pytest.raises(RuntimeError, match="not sorted and unique"):
        mcnn.PathMLP([20, 16, 5], paths_per_input=3).load_state_dict(state)
    blocks = mcnn.PathMLP([20, 16, 5], paths_per_input=3, block=4)
    with pytest.raises(RuntimeError, match="block=2: build it with the saved block size"):
        mcnn.PathMLP([20, 16, 5], paths_per_input=3, block=2).load_state_dict(blocks.state_dict())


@pytest.mark.slow
def test_torch_compile_matches_eager():
    model = mcnn.PathMLP([64, 32, 10], paths_per_input=2, seed=0, kernel="csr")
    compiled = torch.compile(model)
    x = torch.rand(16, 64)
    y_eager, y_compiled = model(x), compiled(x)
    torch.testing.assert_close(y_compiled, y_eager)
    (g_eager,) = torch.autograd.grad(y_eager.square().sum(), model.layers[0].weight)
    (g_compiled,) = torch.autograd.grad(y_compiled.square().sum(), model.layers[0].weight)
    torch.testing.assert_close(g_compiled, g_eager)


def test_attention_out_projections_are_left_alone():
    """nn.MultiheadAttention reads out_proj.weight itself: sparsify and compress keep it an
    nn.Linear and change the feed-forward layers around it, and the model still runs."""
    torch.manual_seed(0)
    model = nn.Sequential(
        nn.TransformerEncoderLayer(32, 4, 64, batch_first=True), nn.Flatten(), nn.Linear(160, 10)
    )
    x = torch.rand(3, 5, 32)
    sparse = mcnn.sparsify(model, paths_per_input=2)
    assert type(sparse[0].self_attn.out_proj) is type(model[0].self_attn.out_proj)
    assert isinstance(sparse[0].linear1, mcnn.PathLinear) and sparse(x).shape == (3, 10)
    small = mcnn.compress(model, fraction=0.3, calibration=x)
    assert isinstance(small[0].linear1, QuantizedLinear) and small(x).shape == (3, 10)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_sparsify_and_compress_keep_the_model_dtype(dtype):
    """fp16 / bf16 path layers train through the dense kernel (MKL's CSR runs float32 and
    float64 only); compress returns layers of the model's own dtype."""
    model = nn.Sequential(nn.Linear(16, 8), nn.ReLU(), nn.Linear(8, 4)).to(dtype)
    x = torch.rand(5, 16, dtype=dtype, requires_grad=True)
    sparse = mcnn.sparsify(model, paths_per_input=2, kernel="csr")
    sparse(x).float().sum().backward()
    assert x.grad.dtype == dtype and sparse[0].weight.grad.dtype == dtype
    small = mcnn.compress(model, fraction=0.5)
    assert small(x.detach()).dtype == dtype and small[0].scale.dtype == dtype


def test_a_layer_used_twice_stays_one_layer_and_tied_weights_are_refused():
    class Twice(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc, self.out = nn.Linear(8, 8), nn.Linear(8, 3)
            self.again = self.fc  # the same layer, applied twice

        def forward(self, x):
            return self.out(torch.relu(self.again(torch.relu(self.fc(x)))))

    model = Twice()
    for new in (mcnn.sparsify(model, paths_per_input=2), mcnn.compress(model, fraction=0.5)):
        assert new.fc is new.again and not isinstance(new.again, nn.Linear)
        assert new(torch.rand(2, 8)).shape == (2, 3)

    class Tied(nn.Module):
        def __init__(self):
            super().__init__()
            self.emb, self.head = nn.Embedding(10, 8), nn.Linear(8, 10, bias=False)
            self.head.weight = self.emb.weight  # an output head tied to the embedding

    for convert in (lambda m: mcnn.sparsify(m, paths_per_input=2), lambda m: mcnn.compress(m, fraction=0.5)):
        with pytest.raises(ValueError, match="layer 'head': its weight is tied to 'emb'"):
            convert(Tied())


@pytest.mark.parametrize(
    "batch, message",
    [
        (torch.zeros(0, 64), "is empty"),
        (torch.zeros(8, 64), "every input of layer 0 is zero"),
        (torch.rand(8, 63), "forward pass failed on the calibration batch \\[\\(8, 63\\)\\]"),
        (torch.rand(8, 64, device="meta"), "meta device"),
    ],
)
def test_compress_names_what_is_wrong_with_a_calibration_batch(batch, message):
    model = mcnn.PathMLP((64, 32, 10), walk="dense")
    with pytest.raises(ValueError, match=message):
        mcnn.compress(model, fraction=0.3, calibration=batch)
