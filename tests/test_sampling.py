import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from mcnn.sampling import DEFAULT_CHUNK, SAMPLERS, sample_counts, sample_layer, sample_network


def W_small():
    return torch.tensor(
        [
            [0.5, -0.25, 0.0, 1.0, -2.0, 0.25],
            [3.0, 0.1, -0.1, 0.0, 0.0, 0.05],
            [-1.0, 1.0, -1.0, 1.0, -1.0, 1.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 7.0],
        ]
    )


@pytest.mark.slow
@pytest.mark.parametrize("sampler", SAMPLERS)
def test_estimate_is_unbiased(sampler):
    W = W_small()
    budget = torch.tensor([5, 3, 4, 2])
    draws = torch.stack([sample_layer(W, budget, sampler, seed=s).estimate() for s in range(3000)])
    mean, sd = draws.mean(0), draws.std(0)
    stderr = sd / np.sqrt(draws.shape[0])
    assert ((mean - W.double()).abs() <= 5 * stderr + 1e-12).all()
    # a single layer's expected output equals the dense output
    x = torch.randn(7, 6, dtype=torch.float64)
    torch.testing.assert_close(
        (x @ draws.transpose(1, 2)).mean(0),
        x @ W.double().T,
        atol=float(5 * (x.abs() @ stderr.T).max()),
        rtol=0,
    )


def test_chi_square_of_indices_against_partition():
    w = torch.tensor([[0.3, -1.2, 0.05, 2.0, -0.45, 0.0, 0.9]])
    n = 40000
    counts = sample_counts(w, torch.tensor([n]), "uniform", seed=11)[0].double()
    p = (w.double().abs() / w.double().abs().sum())[0]
    keep = p > 0
    assert counts[~keep].sum() == 0  # zero weights are never picked
    chi2 = stats.chisquare(counts[keep].numpy(), (n * p[keep]).numpy())
    assert chi2.pvalue > 1e-3


@settings(max_examples=30, deadline=None)
@given(rows=st.integers(1, 6), cols=st.integers(1, 30), n=st.integers(1, 200), seed=st.integers(0, 10**6))
def test_stratified_counts_are_floor_or_ceil(rows, cols, n, seed):
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(rows, cols, generator=g)
    counts = sample_counts(W, torch.full((rows,), n), "stratified", seed=seed)
    expected = n * W.abs().double() / W.abs().double().sum(1, keepdim=True)
    assert (counts.sum(1) == n).all()
    assert ((counts >= torch.floor(expected) - 1e-9) & (counts <= torch.ceil(expected) + 1e-9)).all()
    assert (counts[W.abs().double() >= W.abs().double().sum(1, keepdim=True) / n] > 0).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), sampler=st.sampled_from(SAMPLERS), n=st.integers(1, 60))
def test_levels_are_integer_and_ternary_rows_take_three_values(seed, sampler, n):
    W = torch.randn(5, 40, generator=torch.Generator().manual_seed(seed))
    s = sample_layer(W, torch.full((5,), n), sampler, seed=seed)
    assert s.levels.dtype == torch.int64 and (s.levels != 0).all()  # only kept weights stored
    est, levels = s.estimate(), s.dense_levels()
    for j in range(5):
        # the row's L1 mass is preserved exactly: sum |w^| = (sum m / N) ||w||_1
        assert torch.isclose(est[j].abs().sum(), W[j].abs().double().sum(), rtol=1e-9)
        if levels[j].abs().max() <= 1:
            assert set(est[j].unique().tolist()) <= {-float(s.scale[j]), 0.0, float(s.scale[j])}
        assert (torch.sign(levels[j]) * torch.sign(W[j]).long() >= 0).all()  # signs kept


def test_deterministic_and_chunk_invariant():
    W = torch.randn(30, 50, generator=torch.Generator().manual_seed(0))
    b = torch.full((30,), 37)
    for sampler in SAMPLERS:
        a = sample_counts(W, b, sampler, seed=5)
        assert torch.equal(a, sample_counts(W, b, sampler, seed=5))
        assert torch.equal(a, sample_counts(W, b, sampler, seed=5, chunk_size=17))
        assert not torch.equal(a, sample_counts(W, b, sampler, seed=6))


def test_zero_row_has_no_partition_and_no_nan():
    W = W_small()
    W[2] = 0.0
    s = sample_layer(W, torch.full((4,), 10), "sobol")
    assert s.dense_levels()[2].abs().sum() == 0 and s.scale[2] == 0 and s.budget[2] == 0
    assert torch.isfinite(s.estimate()).all()


def test_extreme_dynamic_range_in_one_row():
    w = torch.tensor([[1e-30, -1e30, 1e-30, 3e29, -1.0]])
    s = sample_layer(w, torch.tensor([1000]), "stratified")
    est = s.estimate()
    assert torch.isfinite(est).all()
    assert torch.isclose(est.abs().sum(), w.double().abs().sum(), rtol=1e-12)  # no lost mass
    levels = s.dense_levels()
    assert levels[0, 1] < 0 and levels[0, 3] > 0  # both big weights kept, signs right
    assert levels[0, 0] == 0 and levels[0, 2] == 0  # 1e-60 shares get no samples


def test_subnormal_weights():
    tiny = torch.tensor([[1e-40, -3e-41, 2e-40, 0.0]], dtype=torch.float32)
    assert tiny[0, 0] != 0 and tiny[0, 0].abs() < torch.finfo(torch.float32).tiny  # subnormal
    s = sample_layer(tiny, torch.tensor([64]), "stratified")
    assert (s.scale > 0).all() and torch.isfinite(s.estimate()).all()
    assert torch.isclose(s.estimate().abs().sum(), tiny.double().abs().sum(), rtol=1e-9)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_weight_names_layer_and_index(bad):
    weights = [torch.randn(8, 5), torch.randn(3, 8)]
    weights[1][2, 6] = bad
    with pytest.raises(ValueError, match=r"layer 1 weight\[2, 6\]"):
        sample_network(weights, 100)


def test_zero_paths_and_bad_method():
    with pytest.raises(ValueError, match="num_paths=0"):
        sample_network([torch.randn(3, 4)], 0)
    with pytest.raises(ValueError, match="method='forward'"):
        sample_network([torch.randn(3, 4)], 5, method="forward")
    with pytest.raises(ValueError, match="sampler='halton'"):
        sample_network([torch.randn(3, 4)], 5, sampler="halton")


def test_walk_budgets_flow_from_outputs():
    weights = [torch.randn(20, 30), torch.randn(10, 20), torch.randn(4, 10)]
    sampled = sample_network(weights, 1000, "walk", "stratified")
    assert sampled[-1].budget.tolist() == [250] * 4
    for lower, upper in zip(sampled[:-1], sampled[1:]):
        # every path that reached neuron i of a layer continues below it
        assert torch.equal(lower.budget, upper.dense_levels().abs().sum(0))
    assert int(sampled[0].levels.abs().sum()) == 1000


def test_huge_path_count_in_bounded_chunks():
    weights = [torch.randn(16, 32), torch.randn(4, 16)]
    n = 3_000_000
    small = sample_network(weights, n, "walk", "uniform", chunk_size=1 << 12)
    large = sample_network(weights, n, "walk", "uniform", chunk_size=1 << 22)
    for a, b in zip(small, large):
        assert torch.equal(a.dense_levels(), b.dense_levels())
    assert int(small[0].levels.abs().sum()) == n


def test_per_neuron_budgets_are_equal_and_unbiased():
    weights = [torch.randn(20, 30, generator=torch.Generator().manual_seed(1)), torch.randn(4, 20)]
    sampled = sample_network(weights, 64, "per-neuron", "stratified")
    for layer, w in zip(sampled, weights):
        assert layer.budget.tolist() == [64] * w.shape[0]
        assert layer.dense_levels().abs().sum(1).tolist() == [64] * w.shape[0]
    # unbiased: the mean over seeds of w^_ji is within 5 standard errors of w_ji, where
    # var(w^_ji) = ||w_j||_1^2 p (1 - p) / N for p = |w_ji| / ||w_j||_1 (uniform points)
    w, n, seeds = weights[0].double(), 64, 200
    mean = (
        sum(sample_network([w], n, "per-neuron", "uniform", seed=s)[0].estimate() for s in range(seeds))
        / seeds
    )
    norm = w.abs().sum(1, keepdim=True)
    p = w.abs() / norm
    sigma = norm * torch.sqrt(p * (1 - p) / n / seeds)
    assert ((mean - w).abs() <= 5 * sigma + 1e-12).all()


def _ragged_weight():
    """Rows of different lengths: empty, one entry, 1e30 beside 1e-30, a stored zero."""
    g = torch.Generator().manual_seed(2)
    W = torch.randn(9, 40, generator=g) * (torch.rand(9, 40, generator=g) < 0.3)
    W[0] = 0.0  # an empty row
    W[1, :] = 0.0
    W[1, 7] = -2.0  # a single entry
    W[2, :5] = torch.tensor([1e30, -1e-30, 3e29, 1e-30, -1.0])
    W[3] = W[3] * 1e-30  # a row of tiny weights after a row of huge ones
    return W


@pytest.mark.parametrize("layout", ["csr", "coo"])
@pytest.mark.parametrize("sampler", SAMPLERS)
def test_sparse_weight_draws_exactly_what_its_dense_form_draws(sampler, layout):
    W = _ragged_weight()
    S = W.to_sparse_csr() if layout == "csr" else W.to_sparse()
    budget = torch.tensor([5, 7, 1000, 64, 3, 17, 0, 9, 31])
    for chunk in (DEFAULT_CHUNK, 7):
        dense = sample_layer(W, budget, sampler, seed=8, layer=2, chunk_size=chunk)
        sparse = sample_layer(S, budget, sampler, seed=8, layer=2, chunk_size=chunk)
        for name in ("rows", "cols", "levels", "scale", "budget"):
            assert torch.equal(getattr(dense, name), getattr(sparse, name)), name
        counts = sample_counts(S, budget, sampler, seed=8, layer=2, chunk_size=chunk)
        assert counts.layout == torch.sparse_csr
        assert torch.equal(counts.to_dense(), sample_counts(W, budget, sampler, seed=8, layer=2))
    # a stored zero is never drawn, an explicitly stored row of zeros has no partition
    Z = torch.sparse_csr_tensor(
        torch.tensor([0, 2, 4]), torch.tensor([0, 3, 1, 2]), torch.tensor([0.0, 1.0, 0, 0]), (2, 4)
    )
    z = sample_layer(Z, torch.tensor([10, 10]), sampler)
    assert z.rows.tolist() == [0] * 1 and z.cols.tolist() == [3] and z.levels.tolist() == [10]
    assert z.budget.tolist() == [10, 0] and z.scale[1] == 0


def test_sparse_network_walk_equals_the_dense_walk():
    g = torch.Generator().manual_seed(5)
    weights = [
        torch.randn(20, 30, generator=g) * (torch.rand(20, 30, generator=g) < 0.2),
        torch.randn(4, 20, generator=g),
    ]
    dense = sample_network(weights, 5000, "walk", "sobol", seed=1)
    sparse = sample_network([w.to_sparse_csr() for w in weights], 5000, "walk", "sobol", seed=1)
    for a, b in zip(dense, sparse):
        assert torch.equal(a.dense_levels(), b.dense_levels()) and torch.equal(a.scale, b.scale)


def test_non_finite_stored_entry_is_named_by_row_and_column():
    W = torch.zeros(4, 9)
    W[1, 2], W[3, 8] = 1.0, float("nan")
    with pytest.raises(ValueError, match=r"weight\[3, 8\] = nan"):
        sample_layer(W.to_sparse_csr(), torch.full((4,), 3))
