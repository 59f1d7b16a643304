"""From paths to per-layer edge sets: unique edges, their multiplicity, fan-in/fan-out.

Layer l of a path network joins layer l (inputs, n_l neurons) to layer l+1
(outputs, n_{l+1} neurons). Each path adds the edge (i_{l+1} <- i_l); repeated
edges merge into one weight whose multiplicity m_e counts the paths through it.
Edges are stored sorted by (row = output neuron, col = input neuron), the order of
a CSR matrix of shape (out_features, in_features).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .paths import Paths


@dataclass(frozen=True)
class EdgeSet:
    """The sparsity pattern of one layer: W[rows[e], cols[e]] for e < nnz."""

    in_features: int
    out_features: int
    rows: torch.Tensor  # (nnz,) int64 output neuron ids, sorted
    cols: torch.Tensor  # (nnz,) int64 input neuron ids, sorted within a row
    multiplicity: torch.Tensor  # (nnz,) int64 paths through each edge

    def __post_init__(self):
        if self.rows.shape != self.cols.shape or self.rows.ndim != 1:
            raise ValueError(
                f"rows {tuple(self.rows.shape)} and cols {tuple(self.cols.shape)} "
                "must be 1-d tensors of equal length"
            )
        if self.rows.numel():
            bad_row = (self.rows < 0) | (self.rows >= self.out_features)
            bad_col = (self.cols < 0) | (self.cols >= self.in_features)
            if bad_row.any() or bad_col.any():
                e = int(torch.nonzero(bad_row | bad_col)[0])
                raise ValueError(
                    f"edge {e} = ({int(self.rows[e])}, {int(self.cols[e])}) lies outside "
                    f"a ({self.out_features}, {self.in_features}) weight matrix"
                )

    @property
    def nnz(self) -> int:
        return int(self.rows.numel())

    @property
    def density(self) -> float:
        return self.nnz / (self.in_features * self.out_features)

    def fan_in(self) -> torch.Tensor:
        """(out_features,) number of distinct incoming edges per output neuron."""
        return torch.bincount(self.rows, minlength=self.out_features)

    def fan_out(self) -> torch.Tensor:
        """(in_features,) number of distinct outgoing edges per input neuron."""
        return torch.bincount(self.cols, minlength=self.in_features)

    def path_fan_in(self) -> torch.Tensor:
        """(out_features,) paths entering each output neuron (edges counted with multiplicity)."""
        return torch.bincount(
            self.rows, weights=self.multiplicity.double(), minlength=self.out_features
        ).long()

    @classmethod
    def from_pairs(cls, rows, cols, in_features: int, out_features: int) -> EdgeSet:
        """Merge (row, col) pairs, repeated pairs counted, into a sorted edge set."""
        rows = torch.as_tensor(rows, dtype=torch.int64).flatten()
        cols = torch.as_tensor(cols, dtype=torch.int64).flatten()
        if rows.shape != cols.shape:
            raise ValueError(f"rows ({rows.numel()}) and cols ({cols.numel()}) differ in length")
        for name, idx, bound in (("rows", rows, out_features), ("cols", cols, in_features)):
            if idx.numel() and (idx.min() < 0 or idx.max() >= bound):
                raise ValueError(f"{name} must lie in [0, {bound}); got [{int(idx.min())}, {int(idx.max())}]")
        key = rows * in_features + cols
        unique, counts = torch.unique(key, sorted=True, return_counts=True)
        return cls(in_features, out_features, unique // in_features, unique % in_features, counts)

    @classmethod
    def dense(cls, in_features: int, out_features: int) -> EdgeSet:
        rows = torch.arange(out_features).repeat_interleave(in_features)
        cols = torch.arange(in_features).repeat(out_features)
        return cls(in_features, out_features, rows, cols, torch.ones_like(rows))


def edges_from_paths(paths: Paths) -> list[EdgeSet]:
    """One EdgeSet per layer transition l -> l+1."""
    idx = paths.indices
    return [
        EdgeSet.from_pairs(idx[:, l + 1], idx[:, l], paths.widths[l], paths.widths[l + 1])
        for l in range(len(paths.widths) - 1)
    ]


def _summary(counts: torch.Tensor) -> dict:
    c = counts.double()
    return {
        "min": int(c.min()),
        "max": int(c.max()),
        "mean": float(c.mean()),
        "std": float(c.std(unbiased=False)),
    }


def fan_statistics(edges: EdgeSet) -> dict:
    """Fan-in/fan-out spread of a layer: distinct edges and paths per neuron."""
    return {
        "in_features": edges.in_features,
        "out_features": edges.out_features,
        "nnz": edges.nnz,
        "density": edges.density,
        "fan_in": _summary(edges.fan_in()),
        "fan_out": _summary(edges.fan_out()),
        "path_fan_in": _summary(edges.path_fan_in()),
        "max_multiplicity": int(edges.multiplicity.max()) if edges.nnz else 0,
    }
