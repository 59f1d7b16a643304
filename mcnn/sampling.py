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
O(nnz + chunk_size) for any number of paths, where nnz is out * in for a dense
weight and the stored entries of a sparse one (a torch COO / CSR tensor; mcnn's
layers give theirs by ``SparseLinear.sparse_weight``). Partitions are accumulated in
float64; a row of zeros has no partition and its neuron gets no samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .qmc import SALT_STRATIFIED_SHIFT, hash_combine, sobol_1d, uniform_from_hash

SAMPLERS = ("sobol", "stratified", "uniform")
METHODS = ("walk", "per-neuron")
DEFAULT_CHUNK = 1 << 20


def _stored(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """(crow (out+1,), cols (nnz,) or None for a dense weight, values (nnz,)) in CSR order.

    A dense (out, in) weight is every entry in row-major order; a sparse one (COO or
    CSR layout) is its stored entries only, so nothing of size out * in is allocated.
    """
    out, n_in = weight.shape
    if weight.layout == torch.strided:
        crow = torch.arange(out + 1, dtype=torch.int64) * n_in
        return crow, None, weight.detach().reshape(-1)
    csr = weight.detach().coalesce().to_sparse_csr() if weight.layout == torch.sparse_coo else weight.detach()
    if csr.layout != torch.sparse_csr:
        raise ValueError(f"weight: layout {weight.layout}, expected strided, sparse_coo or sparse_csr")
    return csr.crow_indices().long(), csr.col_indices().long(), csr.values()


def stored_values(weight: torch.Tensor) -> torch.Tensor:
    """The stored values of a dense or sparse weight, flat (every entry of a dense one)."""
    return _stored(weight)[2]


def scale_inputs(weight: torch.Tensor, factors: torch.Tensor) -> torch.Tensor:
    """W diag(factors), dense or sparse (CSR: the stored entries scaled, the pattern kept)."""
    if weight.layout == torch.strided:
        return weight * factors[None, :]
    crow, cols, values = _stored(weight)
    return torch.sparse_csr_tensor(
        crow, cols, values * factors[cols], tuple(weight.shape), check_invariants=False
    )


def check_weight(weight: torch.Tensor, name: str = "weight") -> torch.Tensor:
    """Validate a (out, in) weight matrix, dense or sparse: 2-d and finite (NaN/Inf named
    by index)."""
    if weight.ndim != 2:
        raise ValueError(f"{name}: expected a 2-d (out, in) weight, got shape {tuple(weight.shape)}")
    crow, cols, values = _stored(weight)
    bad = ~torch.isfinite(values)
    if bad.any():
        e = int(torch.nonzero(bad)[0])
        j = int(torch.searchsorted(crow, torch.tensor(e), right=True)) - 1
        i = e - int(crow[j]) if cols is None else int(cols[e])
        raise ValueError(
            f"{name}[{j}, {i}] = {float(values[e])}: weights must be finite to define "
            f"a sampling partition ({int(bad.sum())} non-finite entries)"
        )
    return weight


def row_partitions(values: torch.Tensor, crow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(flat CDF (nnz,) float64 offset by row, row L1 norms (out,) float64) of the stored
    values of a CSR weight (``crow`` its row pointer).

    Row j's inclusive cumulative probabilities c_ji lie in [j, j + 1], its last
    entry is exactly j + 1; all-zero rows are left flat (never sampled). Each row is
    summed in order on its own (rows padded to the longest one, a bounded number of
    rows at a time), so a row of 1e-30 weights beside one of 1e30 keeps its partition,
    and the stored entries of a sparse weight get the very partition that its dense
    form (zeros between them) gets.
    """
    a = values.abs().double()
    lengths = crow.diff()
    out = lengths.numel()
    longest = int(lengths.max()) if out else 0
    if longest and bool((lengths == longest).all()):  # dense, or every row equally full
        cdf = torch.cumsum(a.view(out, longest), dim=1)
        norms = cdf[:, -1].clone()
        cdf /= torch.where(norms > 0, norms, 1.0)[:, None]
        cdf[:, -1] = (norms > 0).double()
        return (cdf + torch.arange(out, dtype=torch.float64)[:, None]).flatten(), norms
    cdf = torch.empty_like(a)
    norms = torch.zeros(out, dtype=torch.float64)
    step = max(1, DEFAULT_CHUNK // max(longest, 1))
    for r0 in range(0, out if longest else 0, step):
        r1 = min(r0 + step, out)
        e0, e1 = int(crow[r0]), int(crow[r1])
        local = torch.repeat_interleave(torch.arange(r1 - r0), lengths[r0:r1])
        pos = torch.arange(e0, e1) - crow[r0:r1][local]
        padded = a.new_zeros(r1 - r0, longest)
        padded[local, pos] = a[e0:e1]
        padded = torch.cumsum(padded, dim=1)
        norms[r0:r1] = padded[:, -1]
        safe = torch.where(norms[r0:r1] > 0, norms[r0:r1], 1.0)
        cdf[e0:e1] = padded[local, pos] / safe[local] + (local + r0).double()
    full = lengths > 0
    cdf[crow[1:][full] - 1] = torch.arange(out, dtype=torch.float64)[full] + (norms[full] > 0).double()
    return cdf, norms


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


def _stored_counts(
    values: torch.Tensor,
    crow: torch.Tensor,
    budget: torch.Tensor,
    sampler: str,
    seed: int,
    layer: int,
    chunk_size: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """((nnz,) int64 counts of N_j = budget[j] draws per row over the stored ``values``,
    (out,) float64 row L1 norms)."""
    out = crow.numel() - 1
    cdf, norms = row_partitions(values, crow)
    budget = torch.where(norms > 0, budget, torch.zeros_like(budget))  # zero rows: no partition
    ends = torch.cumsum(budget, 0)
    starts = ends - budget
    total = int(ends[-1]) if out else 0
    counts = torch.zeros(values.numel(), dtype=torch.int64)
    for a in range(0, total, chunk_size):
        g = torch.arange(a, min(a + chunk_size, total), dtype=torch.int64)  # global sample ids
        rows = torch.searchsorted(ends, g, right=True)
        k = g - starts[rows]
        u = unit_points(sampler, seed, layer, rows, k, budget[rows])
        idx = torch.searchsorted(cdf, rows.double() + u, right=True)
        idx = torch.minimum(torch.maximum(idx, crow[rows]), crow[rows + 1] - 1)
        counts += torch.bincount(idx, minlength=values.numel())
    return counts, norms


def _draw(weight, budget, sampler, seed, layer, chunk_size):
    """The checked weight's CSR parts and the draws over them: (crow, cols or None,
    values, counts (nnz,), row norms (out,))."""
    check_weight(weight)
    out = weight.shape[0]
    budget = torch.as_tensor(budget, dtype=torch.int64).flatten()
    if budget.shape != (out,) or (budget < 0).any():
        raise ValueError(f"budget: expected {out} non-negative sample counts, got {tuple(budget.shape)}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size}: need at least 1")
    crow, cols, values = _stored(weight)
    counts, norms = _stored_counts(values, crow, budget, sampler, seed, layer, chunk_size)
    return crow, cols, values, counts, norms


def sample_counts(
    weight: torch.Tensor,
    budget: torch.Tensor,
    sampler: str = "sobol",
    seed: int = 0,
    layer: int = 0,
    chunk_size: int = DEFAULT_CHUNK,
) -> torch.Tensor:
    """Counts m_ji of N_j = budget[j] weight-proportional draws per row, in the weight's
    layout: (out, in) int64 for a dense weight, a sparse CSR tensor on the stored
    entries for a sparse one (the same counts as its dense form's)."""
    crow, cols, _, counts, _ = _draw(weight, budget, sampler, seed, layer, chunk_size)
    if cols is None:
        return counts.view(weight.shape)
    return torch.sparse_csr_tensor(crow, cols, counts, tuple(weight.shape), check_invariants=False)


@dataclass
class SampledLayer:
    """One sampled layer, sparse: w^[rows[e], cols[e]] = levels[e] * scale[rows[e]] on the
    kept weights (levels[e] = sign(w) * m != 0), in CSR order."""

    rows: torch.Tensor  # (kept,) int64
    cols: torch.Tensor  # (kept,) int64
    levels: torch.Tensor  # (kept,) int64 signed counts sign(w_ji) * m_ji
    scale: torch.Tensor  # (out,) float64 ||w_j||_1 / N_j (0 where N_j = 0)
    budget: torch.Tensor  # (out,) int64 N_j
    in_features: int

    @property
    def out_features(self) -> int:
        return self.scale.numel()

    @property
    def nnz(self) -> int:
        return self.levels.numel()

    def dense_levels(self) -> torch.Tensor:
        """(out, in) int64 signed counts (zeros where nothing was drawn)."""
        dense = torch.zeros(self.out_features, self.in_features, dtype=torch.int64)
        dense[self.rows, self.cols] = self.levels
        return dense

    def estimate(self) -> torch.Tensor:
        """(out, in) float64 w^."""
        return self.dense_levels().double() * self.scale[:, None]

    def input_paths(self) -> torch.Tensor:
        """(in,) int64 draws that picked each input neuron: the paths that reach it."""
        paths = torch.zeros(self.in_features, dtype=torch.int64)
        return paths.index_add_(0, self.cols, self.levels.abs())


def sample_layer(
    weight: torch.Tensor,
    budget: torch.Tensor,
    sampler: str = "sobol",
    seed: int = 0,
    layer: int = 0,
    chunk_size: int = DEFAULT_CHUNK,
) -> SampledLayer:
    """Sample one (out, in) weight, dense or sparse (COO / CSR: only its stored entries
    are read, so the cost is O(nnz + draws), never O(out * in))."""
    out, n_in = weight.shape
    crow, cols, values, counts, norms = _draw(weight, budget, sampler, seed, layer, chunk_size)
    kept = torch.nonzero(counts).flatten()
    row = torch.searchsorted(crow, kept, right=True) - 1
    used = torch.zeros(out, dtype=torch.int64).index_add_(0, row, counts[kept])  # = budget but zero rows
    scale = torch.where(used > 0, norms / used.clamp(min=1).double(), torch.zeros_like(norms))
    col = kept % n_in if cols is None else cols[kept]
    levels = counts[kept] * torch.sign(values[kept]).long()
    return SampledLayer(row, col, levels, scale, used, n_in)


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
        budget = sampled[l].input_paths()
    return sampled
