"""Weight-proportional sampling of trained layers (Keller, SIGGRAPH 2018).

For output neuron j with incoming weights w_j, the probabilities
p_ji = |w_ji| / ||w_j||_1 partition [0, 1). Drawing N_j points u_k and picking the
index whose interval holds u_k gives counts m_ji, and

    w^_ji = sign(w_ji) * (m_ji / N_j) * ||w_j||_1

is unbiased for w_ji (E[m_ji] = N_j p_ji). m_ji in {0, 1} is a ternary weight, larger
m_ji integer weights, with the per-neuron scale ||w_j||_1 / N_j.

Budgets N_j:

* ``per-neuron``: every neuron of a layer draws the same N_j;
* ``walk``: backward random walks. P paths start at the outputs (P / n_L each);
  a path at neuron j picks its predecessor i with probability p_ji. The paths that
  reach neuron i then form its budget N_i for the layer below, so N_i is the
  importance flow from the outputs: sum_j N_j |w_ji| / ||w_j||_1. A neuron no path
  reaches keeps only its bias.

Point sets for the u_k of a neuron (index k of N_j, stream = (seed, layer, j)):

* ``uniform``: independent uniforms;
* ``stratified``: systematic sampling u_k = (k + v) / N_j with one uniform shift v
  per neuron: the points are 1/N_j apart, so every weight with
  |w_ji| >= ||w_j||_1 / N_j is kept and m_ji is floor or ceil of N_j p_ji;
* ``sobol``: the Owen-scrambled base-2 (0,1)-sequence (``mcnn.qmc.sobol_1d``).

Every u_k is a pure function of (seed, layer, j, k), so counts are identical for
any chunk size; samples are drawn in chunks of ``chunk_size`` so memory stays
O(out * in + chunk_size) for any number of paths. Partitions are accumulated in
float64; a row of zeros has no partition and its neuron gets no samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .qmc import SALT_STRATIFIED_SHIFT, hash_combine, sobol_1d, uniform_from_hash

SAMPLERS = ("sobol", "stratified", "uniform")
METHODS = ("walk", "per-neuron")
DEFAULT_CHUNK = 1 << 20


def check_weight(weight: torch.Tensor, name: str = "weight") -> torch.Tensor:
    """Validate a (out, in) weight matrix: 2-d and finite (NaN/Inf named by index)."""
    if weight.ndim != 2:
        raise ValueError(f"{name}: expected a 2-d (out, in) weight, got shape {tuple(weight.shape)}")
    bad = ~torch.isfinite(weight)
    if bad.any():
        j, i = (int(v) for v in torch.nonzero(bad)[0])
        raise ValueError(
            f"{name}[{j}, {i}] = {float(weight[j, i])}: weights must be finite to define "
            f"a sampling partition ({int(bad.sum())} non-finite entries)"
        )
    return weight


def row_partitions(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(flat CDF (out*in,) float64 offset by row, row L1 norms (out,) float64).

    Row j's inclusive cumulative probabilities c_ji lie in [j, j + 1], its last
    entry is exactly j + 1; all-zero rows are left flat (never sampled).
    """
    a = weight.detach().abs().double()  # (out, in)
    norms = a.sum(dim=1)  # (out,)
    safe = torch.where(norms > 0, norms, torch.ones_like(norms))
    cdf = torch.cumsum(a, dim=1) / safe[:, None]
    cdf[:, -1] = torch.where(norms > 0, 1.0, 0.0)
    out = weight.shape[0]
    return (cdf + torch.arange(out, dtype=torch.float64)[:, None]).flatten(), norms


def unit_points(
    sampler: str, seed: int, layer: int, rows: torch.Tensor, k: torch.Tensor, budget: torch.Tensor
) -> torch.Tensor:
    """u_k in [0, 1) for sample k of the neuron ``rows`` with N_j = ``budget`` (all int64)."""
    if sampler == "uniform":
        return uniform_from_hash(seed, layer, rows, k)
    stream = hash_combine(seed, layer, rows)
    if sampler == "stratified":
        shift = uniform_from_hash(stream, SALT_STRATIFIED_SHIFT)
        return ((k.double() + shift) / budget.double()).clamp(max=1.0 - 2**-53)
    if sampler == "sobol":
        return sobol_1d(k, stream)
    raise ValueError(f"sampler={sampler!r}: expected one of {', '.join(SAMPLERS)}")


def sample_counts(
    weight: torch.Tensor,
    budget: torch.Tensor,
    sampler: str = "sobol",
    seed: int = 0,
    layer: int = 0,
    chunk_size: int = DEFAULT_CHUNK,
) -> torch.Tensor:
    """(out, in) int64 counts m_ji of N_j = budget[j] weight-proportional draws per row."""
    check_weight(weight)
    out, n_in = weight.shape
    budget = torch.as_tensor(budget, dtype=torch.int64).flatten()
    if budget.shape != (out,) or (budget < 0).any():
        raise ValueError(f"budget: expected {out} non-negative sample counts, got {tuple(budget.shape)}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size}: need at least 1")
    cdf, norms = row_partitions(weight)
    budget = torch.where(norms > 0, budget, torch.zeros_like(budget))  # zero rows: no partition
    ends = torch.cumsum(budget, 0)
    starts = ends - budget
    total = int(ends[-1]) if out else 0
    counts = torch.zeros(out * n_in, dtype=torch.int64)
    for a in range(0, total, chunk_size):
        g = torch.arange(a, min(a + chunk_size, total), dtype=torch.int64)  # global sample ids
        rows = torch.searchsorted(ends, g, right=True)
        k = g - starts[rows]
        u = unit_points(sampler, seed, layer, rows, k, budget[rows])
        idx = torch.searchsorted(cdf, rows.double() + u, right=True)
        idx = torch.minimum(torch.maximum(idx, rows * n_in), rows * n_in + n_in - 1)
        counts += torch.bincount(idx, minlength=out * n_in)
    return counts.view(out, n_in)


@dataclass
class SampledLayer:
    """Counts and per-neuron scales of one sampled layer: w^ = sign(w) * counts * scale."""

    levels: torch.Tensor  # (out, in) int64 signed counts sign(w_ji) * m_ji
    scale: torch.Tensor  # (out,) float64 ||w_j||_1 / N_j (0 where N_j = 0)
    budget: torch.Tensor  # (out,) int64 N_j

    def estimate(self) -> torch.Tensor:
        """(out, in) float64 w^."""
        return self.levels.double() * self.scale[:, None]

    @property
    def nnz(self) -> int:
        return int((self.levels != 0).sum())


def sample_layer(
    weight: torch.Tensor,
    budget: torch.Tensor,
    sampler: str = "sobol",
    seed: int = 0,
    layer: int = 0,
    chunk_size: int = DEFAULT_CHUNK,
) -> SampledLayer:
    counts = sample_counts(weight, budget, sampler, seed, layer, chunk_size)
    norms = weight.detach().abs().double().sum(dim=1)
    used = counts.sum(dim=1)  # equals budget except for all-zero rows
    scale = torch.where(used > 0, norms / used.clamp(min=1).double(), torch.zeros_like(norms))
    return SampledLayer(counts * torch.sign(weight.detach()).long(), scale, used)


def sample_network(
    weights: list[torch.Tensor],
    num_paths: int,
    method: str = "walk",
    sampler: str = "sobol",
    seed: int = 0,
    chunk_size: int = DEFAULT_CHUNK,
) -> list[SampledLayer]:
    """Sample every layer of a network (weights[l] is (n_{l+1}, n_l)), outputs first.

    ``walk``: ``num_paths`` backward paths, split evenly over the outputs, then each
    neuron's budget is the number of paths that reached it. ``per-neuron``: every
    neuron of every layer draws ``num_paths`` samples.
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r}: expected one of {', '.join(METHODS)}")
    if isinstance(num_paths, bool) or int(num_paths) != num_paths or num_paths < 1:
        raise ValueError(f"num_paths={num_paths!r}: need an integer number of paths >= 1")
    for l, w in enumerate(weights):
        check_weight(w, f"layer {l} weight")
        if l and w.shape[1] != weights[l - 1].shape[0]:
            raise ValueError(
                f"layer {l} takes {w.shape[1]} inputs but layer {l - 1} has {weights[l - 1].shape[0]} outputs"
            )
    num_paths = int(num_paths)
    sampled = [None] * len(weights)
    n_out = weights[-1].shape[0]
    budget = (
        (
            torch.full((n_out,), num_paths // n_out, dtype=torch.int64)
            + (torch.arange(n_out) < num_paths % n_out).long()
        )
        if method == "walk"
        else None
    )
    for l in reversed(range(len(weights))):
        if method == "per-neuron":
            budget = torch.full((weights[l].shape[0],), num_paths, dtype=torch.int64)
        sampled[l] = sample_layer(weights[l], budget, sampler, seed, l, chunk_size)
        budget = sampled[l].levels.abs().sum(dim=0)  # paths that reached each input neuron
    return sampled
