"""Block path layers: dense B x B blocks on the edges of a walk over blocks of neurons."""

import numpy as np
import pytest
import torch
from torch import nn

from mcnn import PathMLP
from mcnn.blocks import BlockPathLinear, block_widths
from mcnn.export import OnnxClassifier, export_onnx
from mcnn.paths import generate_paths
from mcnn.topology import edges_from_paths


def block_layer(n_in, n_out, block, paths, walk="uniform", seed=0, dtype=torch.float64):
    widths = block_widths((n_in, n_out), block)
    edges = edges_from_paths(generate_paths(widths, paths, walk=walk, seed=seed))[0]
    return BlockPathLinear(
        n_in, n_out, block, edges, dtype=dtype, generator=torch.Generator().manual_seed(seed)
    )


def dense_twin(layer):
    ref = nn.Linear(layer.in_features, layer.out_features, dtype=layer.weight.dtype)
    with torch.no_grad():
        ref.weight.copy_(layer.dense_weight())
        ref.bias.copy_(layer.bias)
    return ref


@pytest.mark.parametrize(
    "n_in,n_out,block,paths", [(32, 16, 8, 6), (37, 21, 8, 9), (50, 7, 16, 4), (5, 3, 4, 2)]
)
def test_matches_nn_linear_in_values_and_gradients(n_in, n_out, block, paths):
    """Widths that are not multiples of B, padded and unpadded fan-in tables."""
    layer = block_layer(n_in, n_out, block, paths)
    ref = dense_twin(layer)
    x = torch.randn(11, n_in, dtype=torch.float64, requires_grad=True)
    x_ref = x.detach().clone().requires_grad_()
    y, y_ref = layer(x), ref(x_ref)
    torch.testing.assert_close(y, y_ref)
    g = torch.randn_like(y)
    y.backward(g)
    y_ref.backward(g)
    torch.testing.assert_close(x.grad, x_ref.grad)
    torch.testing.assert_close(layer.bias.grad, ref.bias.grad)
    # the block weights' gradient is the dense gradient on the blocks' valid entries
    dense_grad = torch.autograd.grad(layer.dense_weight(), layer.weight, ref.weight.grad)[0]
    torch.testing.assert_close(layer.weight.grad, dense_grad)
    torch.autograd.gradcheck(
        lambda x: layer(x), (torch.randn(3, n_in, dtype=torch.float64, requires_grad=True),)
    )


def test_padding_outside_the_widths_is_structurally_zero():
    layer = block_layer(37, 21, 8, 9)
    W = layer.dense_weight()
    rows, cols = torch.nonzero(W, as_tuple=True)
    edges = layer.edge_set()
    assert layer.nnz == edges.nnz == int((W != 0).sum())  # random values are never exactly 0
    assert set(zip(rows.tolist(), cols.tolist())) == set(zip(edges.rows.tolist(), edges.cols.tolist()))
    torch.testing.assert_close(layer.fan_in(), torch.bincount(edges.rows, minlength=21))
    # weights of the partial blocks' missing rows and columns are zero and stay zero
    x = torch.randn(4, 37, dtype=torch.float64)
    layer(x).sum().backward()
    rows_ok, cols_ok = layer._valid()
    outside = ~(rows_ok[:, :, None] & cols_ok[:, None, :])
    assert outside.any()  # 37 and 21 are not multiples of 8
    assert bool((layer.weight[outside] == 0).all()) and bool((layer.weight.grad[outside] == 0).all())


def test_coverage_and_equal_fan_in_for_power_of_two_blocks():
    model = PathMLP((256, 512, 512, 16), walk="sobol", num_paths=128, block=16)
    assert model.paths.widths == (16, 32, 32, 1)
    for layer in model.layers:
        edges = layer.edge_set()
        assert (torch.bincount(edges.rows, minlength=layer.out_features) > 0).all()  # every neuron fed
        assert (torch.bincount(edges.cols, minlength=layer.in_features) > 0).all()  # every neuron used
    # 128 block paths over 32 blocks: every block of the hidden layers gets exactly 4 paths
    path_fan_in = torch.zeros(32, dtype=torch.int64).index_add_(
        0, model.layers[1].block_rows.long(), model.layers[1].multiplicity.long()
    )
    assert path_fan_in.tolist() == [4] * 32


def test_mlp_feature_major_chain_and_inference_kernels_agree():
    model = PathMLP((100, 64, 48, 10), walk="sobol", num_paths=20, block=8, input_mean=0.2, input_std=0.5)
    x = torch.rand(40, 100)
    h = model.normalize(x)
    for i, layer in enumerate(model.layers):
        h = torch.nn.functional.linear(h, layer.dense_weight(), layer.bias)
        h = torch.relu(h) if i < 2 else h
    assert model._feature_major_chain(40) and model._feature_major_chain(1)  # training: block kernel
    with torch.no_grad():
        assert model._feature_major_chain(40) and not model._feature_major_chain(1)  # batch 1: dense cache
        torch.testing.assert_close(model(x), h, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(model(x[:1]), h[:1], rtol=1e-5, atol=1e-6)


def test_state_dict_round_trip_and_determinism():
    a = PathMLP((64, 40, 10), walk="sobol", num_paths=12, block=8, seed=3)
    b = PathMLP((64, 40, 10), walk="sobol", num_paths=12, block=8, seed=3)
    for pa, pb in zip(a.state_dict().values(), b.state_dict().values()):
        assert torch.equal(pa, pb)  # same seed, same paths and weights
    c = PathMLP((64, 40, 10), walk="sobol", num_paths=12, block=8, seed=3)
    with torch.no_grad():
        for p in a.parameters():
            p.add_(1.0)
    c.load_state_dict(a.state_dict())
    x = torch.rand(5, 64)
    with torch.no_grad():
        torch.testing.assert_close(c(x), a(x))


def test_block_onnx_matches_torch_and_file_grows_with_nnz(tmp_path):
    x = np.random.default_rng(0).random((33, 200), dtype=np.float32)
    sizes = []
    for paths in (20, 80):
        model = PathMLP((200, 96, 96, 10), walk="uniform", num_paths=paths, block=16, input_mean=0.3).eval()
        path = export_onnx(model, tmp_path / f"b{paths}.onnx", "block")
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        got = OnnxClassifier(path)(x)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
        np.testing.assert_allclose(
            OnnxClassifier(path)(x[:1]), want[:1], rtol=1e-5, atol=1e-5 * np.abs(want).max()
        )
        sizes.append((model.nnz, path.stat().st_size))
    (nnz_a, bytes_a), (nnz_b, bytes_b) = sizes
    assert nnz_b > nnz_a and bytes_b > bytes_a
    assert bytes_b < 6 * nnz_b + 20000  # fp32 values (+ padding slots) and a small index table


def test_bad_block_arguments():
    with pytest.raises(ValueError, match="block=0"):
        PathMLP((64, 32, 10), walk="sobol", num_paths=8, block=0)
    with pytest.raises(ValueError, match="init='constant'"):
        PathMLP((64, 32, 10), walk="sobol", num_paths=8, block=8, init="constant")
    with pytest.raises(ValueError, match="exactly one of"):
        PathMLP((64, 32, 10), walk="sobol", block=8)
    with pytest.raises(ValueError, match="cannot cover"):
        PathMLP((64, 32, 10), walk="sobol", num_paths=2, block=8)  # 4 blocks need 4 paths
    edges = edges_from_paths(generate_paths((4, 2), 4))[0]
    with pytest.raises(ValueError, match="needs"):
        BlockPathLinear(32, 32, 8, edges)  # an edge set for (2, 4) blocks, not (4, 4)


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"walk": "dense", "block": 4}, "walk='dense' with block=4: a dense net has no blocks"),
        ({"num_paths": 4, "block": 32}, r"block=32: every width of \(20, 10\) fits in one block"),
    ],
)
def test_a_block_that_would_make_a_dense_net_is_refused(kw, message):
    with pytest.raises(ValueError, match=message):
        PathMLP((20, 10), **kw)
