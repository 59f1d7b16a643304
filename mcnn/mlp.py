"""Multilayer perceptrons: ``Normalize``, the ``MLP`` container and ``PathMLP``, whose layers
are drawn as paths (``path_layers``, which ``mcnn.convert.sparsify`` also builds from).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from .blocks import BlockPathLinear, block_widths
from .layers import PathLinear, layer_nnz, uniform_init_
from .paths import Paths, generate_paths, resolve_num_paths
from .topology import edges_from_paths


def path_layers(
    sizes: Sequence[int],
    walk: str = "sobol",
    paths_per_input: float | None = None,
    num_paths: int | None = None,
    seed: int = 0,
    kernel: str = "auto",
    init: str = "uniform",
    block: int | None = None,
    bias: Sequence[bool] | bool = True,
    dtype: torch.dtype | None = None,
) -> tuple[Paths, list[nn.Module]]:
    """(paths, one layer per transition of ``sizes``) for a walk drawn with ``seed``.

    Give one of ``paths_per_input`` (k: P = k n_0 paths; with ``block=B``, P = k n_0 / B
    block paths through the widths ceil(n / B)) and ``num_paths``. Layers are
    ``PathLinear`` (or ``BlockPathLinear`` with ``block``), initialised in order from one
    generator seeded with ``seed``; ``bias`` per layer (or one for all), ``dtype`` of the
    parameters."""
    sizes = tuple(int(s) for s in sizes)
    if block is not None and max(sizes) <= block:
        raise ValueError(
            f"block={block}: every width of {sizes} fits in one block, so the net would be dense; "
            f"give a block smaller than the widest layer ({max(sizes)}) or walk='dense'"
        )
    biases = [bias] * (len(sizes) - 1) if isinstance(bias, bool) else list(bias)
    if len(biases) != len(sizes) - 1:
        raise ValueError(f"bias={bias!r}: expected one flag per layer ({len(sizes) - 1})")
    generator = torch.Generator().manual_seed(seed)
    if block is None:
        paths = generate_paths(sizes, num_paths, paths_per_input=paths_per_input, walk=walk, seed=seed)
        layers = [
            PathLinear(a, b, e, has_bias, kernel, init=init, generator=generator, dtype=dtype)
            for a, b, e, has_bias in zip(sizes[:-1], sizes[1:], edges_from_paths(paths), biases)
        ]
        return paths, layers
    if init != "uniform":
        raise ValueError(f"init={init!r}: block path layers support init='uniform' only")
    per_block = None if paths_per_input is None else paths_per_input / block
    paths = generate_paths(
        block_widths(sizes, block), resolve_num_paths(sizes, num_paths, per_block), walk=walk, seed=seed
    )
    layer_kernel = "auto" if kernel in ("auto", "csr") else kernel
    layers = [
        BlockPathLinear(a, b, block, e, has_bias, layer_kernel, generator=generator, dtype=dtype)
        for a, b, e, has_bias in zip(sizes[:-1], sizes[1:], edges_from_paths(paths), biases)
    ]
    return paths, layers


class Normalize(nn.Module):
    """(x - mean) / std with constants kept in the graph, so models take raw [0, 1] pixels."""

    def __init__(self, mean: float = 0.0, std: float = 1.0):
        super().__init__()
        if not (math.isfinite(std) and std > 0 and math.isfinite(mean)):
            raise ValueError(f"Normalize(mean={mean}, std={std}): need finite mean and std > 0")
        self.register_buffer("mean", torch.tensor(float(mean)))
        self.register_buffer("std", torch.tensor(float(std)))

    def forward(self, x):
        return (x - self.mean) / self.std


class MLP(nn.Module):
    """Normalize, then linear layers with ReLU between them; logits out.

    The container shared by path networks, dense baselines and sampled
    (quantized) networks, so training, evaluation and export treat them alike.
    """

    def __init__(
        self,
        sizes: Sequence[int],
        layers: Sequence[nn.Module],
        input_mean: float = 0.0,
        input_std: float = 1.0,
    ):
        super().__init__()
        self.sizes = tuple(int(s) for s in sizes)
        self.normalize = Normalize(input_mean, input_std)
        self.layers = nn.ModuleList(layers)

    @property
    def nnz(self) -> int:
        return sum(layer_nnz(l) for l in self.layers)

    @property
    def dense_nnz(self) -> int:
        return sum(a * b for a, b in zip(self.sizes[:-1], self.sizes[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.normalize(x)
        if getattr(self.layers[0], "feature_major", False) and self._feature_major_chain(
            h.numel() // h.shape[-1]
        ):
            return self._forward_feature_major(h)
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = torch.relu(h)
        return h

    def _feature_major_chain(self, batch: int) -> bool:
        """Whether every layer is a block layer of one block size running its block kernel
        and none has forward hooks (the fused chain never calls the layers, so hooks such
        as ``mcnn.compress``'s calibration would not see their inputs)."""
        layers = list(self.layers)
        return (
            not any(l._forward_pre_hooks or l._forward_hooks for l in layers)
            and all(getattr(l, "feature_major", False) for l in layers)
            and len({l.block for l in layers}) == 1
            and all(l.call_kernel(batch) == "block" for l in layers)
            and batch > 0
        )

    def _forward_feature_major(self, h: torch.Tensor) -> torch.Tensor:
        """Block layers in turn on (features, batch) activations: one transpose in, one out."""
        lead = h.shape[:-1]
        layers = list(self.layers)
        ht = layers[0].to_feature_major(h.reshape(-1, h.shape[-1]))
        for i, layer in enumerate(layers):
            ht = layer.forward_feature_major(ht)
            if i < len(layers) - 1:
                ht = torch.relu(ht)
        return layers[-1].from_feature_major(ht).reshape(*lead, self.sizes[-1])


class PathMLP(MLP):
    """An MLP whose layers are PathLinear over paths drawn through ``sizes``.

    ``walk="dense"`` gives the fully connected baseline (nn.Linear layers) in the same
    class. ``block=B``: paths run through blocks of B neurons (widths ceil(n / B)) and
    every path edge is a dense B x B block (``mcnn.blocks.BlockPathLinear``);
    ``num_paths`` then counts block paths and ``paths_per_input`` k gives P = k n_0 / B.
    ``input_mean``/``input_std`` normalise inside the model.
    """

    def __init__(
        self,
        sizes: Sequence[int],
        walk: str = "sobol",
        paths_per_input: float | None = None,
        num_paths: int | None = None,
        seed: int = 0,
        kernel: str = "auto",
        init: str = "uniform",
        input_mean: float = 0.0,
        input_std: float = 1.0,
        block: int | None = None,
    ):
        sizes = tuple(int(s) for s in sizes)
        if walk == "dense" and block is not None:
            raise ValueError(
                f"walk='dense' with block={block}: a dense net has no blocks; drop the block or walk paths"
            )
        if walk == "dense":
            paths = None
            generator = torch.Generator().manual_seed(seed)
            layers = [nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:])]
            for layer in layers:
                _init_linear(layer, generator)
        else:
            paths, layers = path_layers(sizes, walk, paths_per_input, num_paths, seed, kernel, init, block)
        super().__init__(sizes, layers, input_mean, input_std)
        self.walk = walk
        self.paths = paths
        self.block = block if walk != "dense" else None


def _init_linear(layer: nn.Linear, generator: torch.Generator) -> None:
    """nn.Linear's default U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn from ``generator``."""
    bound = 1.0 / math.sqrt(layer.in_features)
    uniform_init_(layer.weight, bound, generator)
    uniform_init_(layer.bias, bound, generator)
