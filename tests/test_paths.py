import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mcnn.paths import WALKS, generate_paths
from mcnn.topology import edges_from_paths, fan_statistics


@pytest.mark.parametrize("walk", WALKS)
def test_deterministic_per_seed(walk):
    a = generate_paths((50, 30, 10), 200, walk=walk, seed=3)
    b = generate_paths((50, 30, 10), 200, walk=walk, seed=3)
    c = generate_paths((50, 30, 10), 200, walk=walk, seed=4)
    assert torch.equal(a.indices, b.indices)
    assert not torch.equal(a.indices, c.indices)


@settings(max_examples=40, deadline=None)
@given(
    widths=st.lists(st.integers(1, 40), min_size=2, max_size=5),
    extra=st.integers(0, 60),
    walk=st.sampled_from(WALKS),
    seed=st.integers(0, 2**16),
)
def test_coverage_and_connectivity(widths, extra, walk, seed):
    """P >= max width covers every neuron; every edge lies on a full path."""
    p = generate_paths(widths, max(widths) + extra, walk=walk, seed=seed)
    assert p.coverage() == [1.0] * len(widths)
    assert p.indices.shape == (max(widths) + extra + p.num_repaired, len(widths))
    for l, n in enumerate(widths):
        assert 0 <= int(p.indices[:, l].min()) and int(p.indices[:, l].max()) < n
    # connectivity: each edge of layer l is one path's step, so its input neuron has an
    # incoming edge (unless l = 0) and its output neuron an outgoing edge (unless last)
    edges = edges_from_paths(p)
    for l, e in enumerate(edges):
        assert int(e.multiplicity.sum()) == p.num_paths
        if l + 1 < len(edges):
            assert (edges[l + 1].fan_out()[e.rows] > 0).all()
        if l > 0:
            assert (edges[l - 1].fan_in()[e.cols] > 0).all()


@pytest.mark.parametrize("m,k", [(3, 1), (5, 4), (8, 3)])
def test_sobol_power_of_two_blocks_are_permutations(m, k):
    """Each aligned block of 2^m Sobol' paths visits every neuron once: equal fan-in."""
    n = 2**m
    p = generate_paths((n, n, n, n), k * n, walk="sobol", seed=7)
    assert p.num_repaired == 0
    for b in range(k):
        block = p.indices[b * n : (b + 1) * n]
        for l in range(4):
            assert torch.equal(block[:, l].sort().values, torch.arange(n))
    for e in edges_from_paths(p):
        stats = fan_statistics(e)
        assert stats["path_fan_in"]["min"] == stats["path_fan_in"]["max"] == k


def test_sobol_mixed_power_of_two_widths_equal_path_fan_in():
    p = generate_paths((64, 16, 128, 8), 512, walk="sobol", seed=1)
    assert p.num_repaired == 0
    for e in edges_from_paths(p):
        counts = e.path_fan_in()
        assert (counts == 512 // e.out_features).all()


def test_non_power_of_two_widths_report_spread():
    p = generate_paths((784, 300, 300, 10), paths_per_input=10, walk="sobol")
    assert p.coverage() == [1.0] * 4
    stats = fan_statistics(edges_from_paths(p)[1])
    # P = sum of 2^m blocks (binary digits of P); in each block every interval of
    # length 1/n holds floor(2^m/n) - 1 .. ceil(2^m/n) + 1 points of a (0,1)-sequence
    spread = stats["path_fan_in"]["max"] - stats["path_fan_in"]["min"]
    assert spread <= 2 * bin(p.num_paths).count("1")
    fan_in = torch.bincount(edges_from_paths(p)[1].rows, minlength=300).double()
    assert stats["fan_in"]["std"] == pytest.approx(float(fan_in.std(unbiased=False)))
    assert stats["fan_in"]["std"] > 0  # 300 is not a power of two: fan-in is not equal


def test_sobol_spreads_paths_more_evenly_than_uniform():
    widths = (784, 300, 300, 10)
    sobol = fan_statistics(edges_from_paths(generate_paths(widths, paths_per_input=20))[1])
    unif = fan_statistics(edges_from_paths(generate_paths(widths, paths_per_input=20, walk="uniform"))[1])
    assert sobol["path_fan_in"]["std"] < unif["path_fan_in"]["std"]


def test_widths_of_one():
    p = generate_paths((1, 1, 1), 5)
    assert p.indices.eq(0).all()
    p = generate_paths((1, 7, 1), 7, walk="uniform")
    assert p.coverage() == [1.0, 1.0, 1.0]


def test_paths_per_input():
    p = generate_paths((10, 20, 3), paths_per_input=2.0)
    assert p.num_paths - p.num_repaired == 20


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (
            dict(widths=(784, 300, 10), num_paths=299),
            "cannot cover layer 1 of width 784|cannot cover layer 0",
        ),
        (dict(widths=(10, 5), num_paths=0), "num_paths=0"),
        (dict(widths=(10, 5), paths_per_input=0), "paths_per_input=0"),
        (dict(widths=(10,), num_paths=10), "at least two layers"),
        (dict(widths=(10, 0, 3), num_paths=10), r"widths\[1\]=0"),
        (dict(widths=(10, 5), num_paths=10, walk="levy"), "walk='levy'"),
        (dict(widths=(10, 5), num_paths=10, paths_per_input=1), "exactly one"),
    ],
)
def test_bad_input(kwargs, match):
    widths = kwargs.pop("widths")
    with pytest.raises(ValueError, match=match):
        generate_paths(widths, **kwargs)


def test_too_few_paths_opt_out():
    p = generate_paths((100, 50, 10), 30, allow_uncovered=True, walk="uniform")
    assert p.num_paths == 30 and p.coverage()[0] < 1.0


def test_padded_walk_keeps_the_sobol_neurons_per_layer_and_pairs_them_at_random():
    widths = (784, 300, 300, 10)
    sobol = generate_paths(widths, paths_per_input=10, walk="sobol", seed=5)
    padded = generate_paths(widths, paths_per_input=10, walk="padded", seed=5)
    assert padded.num_repaired == sobol.num_repaired == 0
    assert torch.equal(padded.indices[:, 0], sobol.indices[:, 0])
    for l in range(len(widths)):  # each layer: the same multiset of neurons (coverage, path fan-in)
        assert torch.equal(padded.indices[:, l].sort().values, sobol.indices[:, l].sort().values)
    # consecutive layers paired at random: the 300 -> 300 edges the two walks share are
    # about as many as chance gives (the padded layer's density), 8.3 % against 8.4 % here
    mine, theirs = (set(map(tuple, p.indices[:, 1:3].tolist())) for p in (padded, sobol))
    assert len(mine & theirs) / len(theirs) < 1.3 * len(mine) / (300 * 300)
