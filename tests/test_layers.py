import pytest
import torch
from torch import nn

from mcnn.layers import PathLinear, auto_kernel
from mcnn.mlp import PathMLP
from mcnn.topology import EdgeSet


def random_edges(n_in, n_out, nnz, seed=0, repeats=True):
    g = torch.Generator().manual_seed(seed)
    return EdgeSet.from_pairs(
        torch.randint(0, n_out, (nnz,), generator=g), torch.randint(0, n_in, (nnz,), generator=g), n_in, n_out
    )


def dense_reference(layer: PathLinear) -> nn.Linear:
    ref = nn.Linear(layer.in_features, layer.out_features, dtype=layer.weight.dtype)
    with torch.no_grad():
        ref.weight.copy_(layer.dense_weight())
        ref.bias.copy_(layer.bias)
    return ref


@pytest.mark.parametrize("kernel", ["csr", "dense"])
def test_matches_dense_linear_values_and_gradients(kernel):
    layer = PathLinear(13, 9, random_edges(13, 9, 40), kernel=kernel, dtype=torch.float64)
    ref = dense_reference(layer)
    x = torch.randn(6, 13, dtype=torch.float64, requires_grad=True)
    x_ref = x.detach().clone().requires_grad_()
    y, y_ref = layer(x), ref(x_ref)
    torch.testing.assert_close(y, y_ref)
    g = torch.randn_like(y)
    y.backward(g)
    y_ref.backward(g)
    torch.testing.assert_close(x.grad, x_ref.grad)
    torch.testing.assert_close(layer.bias.grad, ref.bias.grad)
    torch.testing.assert_close(layer.weight.grad, ref.weight.grad[layer.rows, layer.cols])


@pytest.mark.parametrize("kernel", ["csr", "dense"])
def test_gradcheck(kernel):
    layer = PathLinear(5, 7, random_edges(5, 7, 20, seed=2), kernel=kernel, dtype=torch.float64)
    x = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, b: layer(x), (x, layer.weight, layer.bias))


def test_batch_dimensions_and_empty_batch():
    layer = PathLinear(8, 4, random_edges(8, 4, 12), kernel="csr")
    assert layer(torch.randn(2, 3, 8)).shape == (2, 3, 4)
    assert layer(torch.randn(0, 8)).shape == (0, 4)
    with pytest.raises(ValueError, match="7 features"):
        layer(torch.randn(2, 7))


def test_repeated_edges_merge_into_one_weight():
    e = EdgeSet.from_pairs([0, 0, 0, 1], [2, 2, 1, 0], 3, 2)
    assert e.nnz == 3 and e.multiplicity.tolist() == [1, 2, 1]
    assert PathLinear(3, 2, e).weight.numel() == 3


def test_memory_is_nnz():
    """Parameters plus Adam state grow with nnz, not with in * out."""
    layer = PathLinear(2000, 1500, random_edges(2000, 1500, 5000))
    opt = torch.optim.Adam(layer.parameters())
    layer(torch.randn(4, 2000)).sum().backward()
    opt.step()
    params = sum(p.numel() for p in layer.parameters())
    state = sum(t.numel() for s in opt.state.values() for t in s.values() if t.dim() > 0)
    assert params == layer.nnz + 1500
    assert state == 2 * params  # exp_avg and exp_avg_sq
    assert params + state < 0.02 * 2000 * 1500


def test_fan_in_scaled_init_and_constant_init():
    e = random_edges(100, 50, 600, seed=5)
    layer = PathLinear(100, 50, e, generator=torch.Generator().manual_seed(0))
    bound = 1 / layer.fan_in().clamp(min=1).double().sqrt()
    assert (layer.weight.abs().double() <= bound[layer.rows] + 1e-7).all()
    const = PathLinear(100, 50, e, init="constant")
    torch.testing.assert_close(const.weight.abs().double(), bound[const.rows], rtol=1e-6, atol=0)
    again = PathLinear(100, 50, e, init="constant")
    assert torch.equal(const.weight, again.weight)


def test_nan_in_one_sample_does_not_leak():
    layer = PathLinear(10, 6, random_edges(10, 6, 30), kernel="csr")
    x = torch.randn(3, 10)
    x[1, 4] = float("nan")
    x[2, 0] = float("inf")
    y = layer(x)
    assert torch.isfinite(y[0]).all()
    torch.testing.assert_close(y[0], dense_reference(layer)(x[:1])[0])


def test_auto_kernel_follows_measured_crossover():
    assert auto_kernel(random_edges(784, 300, 10000)) == "csr"
    assert auto_kernel(EdgeSet.dense(300, 10)) == "dense"


def test_mismatched_edges_and_bad_options():
    e = random_edges(5, 4, 6)
    with pytest.raises(ValueError, match=r"\(4, 5\) weight"):
        PathLinear(4, 5, e)
    with pytest.raises(ValueError, match="kernel='fast'"):
        PathLinear(5, 4, e, kernel="fast")
    with pytest.raises(ValueError, match="outside"):
        EdgeSet(5, 4, torch.tensor([4]), torch.tensor([0]), torch.tensor([1]))


def test_pathmlp_sparse_and_dense():
    m = PathMLP((64, 32, 10), walk="sobol", paths_per_input=2, seed=0)
    assert m(torch.rand(5, 64)).shape == (5, 10)
    assert m.nnz < m.dense_nnz
    d = PathMLP((64, 32, 10), walk="dense")
    assert d.nnz == d.dense_nnz == 64 * 32 + 32 * 10
    again = PathMLP((64, 32, 10), walk="sobol", paths_per_input=2, seed=0)
    for a, b in zip(m.state_dict().values(), again.state_dict().values()):
        assert torch.equal(a, b)


def test_pathmlp_equals_stack_of_dense_layers():
    m = PathMLP((20, 16, 5), walk="uniform", num_paths=40, seed=1, input_mean=0.5, input_std=0.25)
    x = torch.rand(4, 20)
    h = (x - 0.5) / 0.25
    for i, layer in enumerate(m.layers):
        h = h @ layer.dense_weight().T + layer.bias
        h = torch.relu(h) if i == 0 else h
    torch.testing.assert_close(m(x), h)


def test_inference_cache_follows_parameter_updates():
    layer = PathLinear(6, 4, random_edges(6, 4, 20), kernel="dense")
    x = torch.randn(3, 6)
    with torch.no_grad():
        a = layer(x)
        layer.weight.mul_(2.0)  # an in-place update bumps the version: the cache is rebuilt
        b = layer(x)
    torch.testing.assert_close(b - layer.bias, 2 * (a - layer.bias))
    layer.load_state_dict(
        {k: v * 0 for k, v in layer.state_dict().items() if k in ("weight", "bias")}, strict=False
    )
    with torch.no_grad():
        assert layer(x).abs().max() == 0


@pytest.mark.slow
def test_inference_rule_and_kernel_benchmark(tmp_path):
    from mcnn.bench.kernels import kernel_crossover
    from mcnn.layers import inference_kernel

    # the measured rule: small layers take the dense cache at small batches or when narrow
    assert inference_kernel(784, 300, 0.05, 1) == "dense"
    assert inference_kernel(784, 300, 0.03, 64) == "csr"
    assert inference_kernel(784, 300, 0.067, 64) == "dense"  # the Xeon's crossover is lower
    assert inference_kernel(784, 300, 0.067, 256) == "csr"
    assert inference_kernel(300, 10, 0.05, 256) == "dense"
    assert inference_kernel(4096, 4096, 0.01, 1) == "csr"
    assert inference_kernel(4096, 4096, 0.3, 64) == "dense"
    result = kernel_crossover(
        shapes=((64, 48),),
        densities=(0.1, 0.5),
        inference_batches=(1, 8),
        repeats=2,
        out_dir=tmp_path,
        progress=False,
    )
    row = result["rows"][0]
    assert {"csr_ms", "dense_ms", "block16_ms", "csr_infer_ms_batch8", "rule_pick_batch8"} <= set(row)
    assert result["inference_rule_regret"]["max"] >= 1.0
    assert (tmp_path / "kernels.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda sd: {"layers.0.weight": sd["layers.0.weight"][:1]}, r"weight: shape \(1,\), expected"),
        (lambda sd: {"layers.0.weight": sd["layers.0.weight"][None]}, r"weight: shape \(1, \d+\), expected"),
        (
            lambda sd: {"layers.0.cols": sd["layers.0.cols"].float()},
            "cols: dtype torch.float32, expected an integer",
        ),
        (
            lambda sd: {"layers.0.multiplicity": sd["layers.0.multiplicity"][:2]},
            r"multiplicity: shape \(2,\)",
        ),
        (
            lambda sd: {"layers.0.weight": sd["layers.0.weight"].long()},
            "weight: dtype torch.int64, expected a float",
        ),
        (lambda sd: {"layers.0.cols": sd["layers.0.cols"] - 100}, "cols: holds the negative column -"),
    ],
)
def test_load_state_dict_checks_every_per_edge_tensor(change, message):
    """A state dict whose per-edge tensors do not match its pattern is refused, naming the
    key (the CSR kernel would otherwise read past the buffer)."""
    sd = PathMLP((8, 6, 3), paths_per_input=2, kernel="csr").state_dict()
    model = PathMLP((8, 6, 3), paths_per_input=3, kernel="csr")
    with pytest.raises(RuntimeError, match=message):
        model.load_state_dict({**sd, **change(sd)})


def test_levels_of_a_quantized_layer_are_checked_and_whole_models_pickle(tmp_path):
    from mcnn.quantize import sample_model

    q = sample_model(PathMLP((8, 6, 3), walk="dense"), 20)
    sd = q.state_dict()
    with pytest.raises(RuntimeError, match=r"levels: shape \(1,\), expected"):
        q.load_state_dict({**sd, "layers.0.levels": sd["layers.0.levels"][:1]})
    x = torch.rand(5, 8)
    for model in (q, PathMLP((8, 6, 3), paths_per_input=2), PathMLP((8, 6, 3), num_paths=4, block=2)):
        torch.save(model, tmp_path / "m.pt")  # whole-model save, as for any torch module
        back = torch.load(tmp_path / "m.pt", weights_only=False)
        assert torch.equal(back(x), model(x))


def test_a_complete_pattern_is_its_dense_weight_as_a_view_and_trains_like_nn_linear():
    """Every weight stored (a walk's narrow last layer): W is the values in CSR order."""
    rows = torch.arange(4).repeat_interleave(6)
    cols = torch.arange(6).repeat(4)
    layer = PathLinear(6, 4, EdgeSet(6, 4, rows, cols, torch.ones(24, dtype=torch.int64)), kernel="dense")
    reference = nn.Linear(6, 4)
    with torch.no_grad():
        reference.weight.copy_(layer.weight.view(4, 6))
        reference.bias.copy_(layer.bias)
    x = torch.randn(5, 6)
    layer(x).square().sum().backward()
    reference(x).square().sum().backward()
    assert torch.allclose(layer.weight.grad.view(4, 6), reference.weight.grad)
    with torch.no_grad():
        w = layer.dense_weight()
        w.zero_()  # a caller writing into it under no_grad does not touch the parameter
    assert torch.equal(layer.weight.view(4, 6), reference.weight)
