"""Integer / ternary networks from weight-proportional sampling.

* ``QuantizedLinear``: W[j, i] = levels[e] * scale[j] on a sparse pattern, with
  integer levels sign(w_ji) * m_ji from sampling and one float scale per neuron;
  a neuron whose levels are all in {-1, 0, +1} is ternary.
* ``sample_model``: a trained model (PathMLP, dense MLP or LeNet-5's classifier) to its
  sampled QuantizedMLP (``mcnn.sampling``); ``paths_for_fraction`` finds the
  number of paths that keeps a given share of the weights.
* The baselines it is measured against are in ``mcnn.baselines``.
* ``freeze_all_but_scales``: for the scale-only fine-tune.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from .layers import EdgeLinear, SparseLinear
from .mlp import MLP
from .sampling import DEFAULT_CHUNK, SampledLayer, sample_network, stored_values
from .topology import EdgeSet


def _level_dtype(max_level: int) -> torch.dtype:
    for dtype in (torch.int8, torch.int16, torch.int32):
        if max_level <= torch.iinfo(dtype).max:
            return dtype
    return torch.int64


class QuantizedLinear(EdgeLinear):
    """y = x W^T + b with W[rows[e], cols[e]] = levels[e] * scale[rows[e]] (* input_scale[cols[e]]).

    ``levels`` is an integer buffer (int8 when every |level| <= 127), ``scale`` a
    learnable (out,) parameter, so a scale-only fine-tune changes nothing else.
    ``input_scale`` (in,), optional, is a fixed per-input factor: sampling with
    data-aware importance |w_ji| r_i estimates W diag(r), so W = L diag(s) ... diag(1/r)
    keeps integer levels with one scale per neuron and one per input.
    """

    _edge_tensors = ("cols", "levels")

    def __init__(
        self,
        in_features: int,
        out_features: int,
        edges: EdgeSet,
        levels: torch.Tensor,
        scale: torch.Tensor,
        bias: torch.Tensor | None,
        kernel: str = "auto",
        input_scale: torch.Tensor | None = None,
    ):
        super().__init__(in_features, out_features, edges, kernel)
        levels = torch.as_tensor(levels).flatten()
        if levels.shape != (self.nnz,):
            raise ValueError(f"levels: expected {self.nnz} values (one per edge), got {tuple(levels.shape)}")
        max_level = int(levels.abs().max()) if levels.numel() else 0
        self.register_buffer("levels", levels.to(_level_dtype(max_level)))
        self.scale = nn.Parameter(torch.as_tensor(scale, dtype=torch.float32).clone())  # (out,)
        self.bias = nn.Parameter(bias.detach().float().clone()) if bias is not None else None
        if input_scale is not None:
            input_scale = torch.as_tensor(input_scale, dtype=torch.float32).flatten().clone()
            if input_scale.shape != (in_features,) or not bool(torch.isfinite(input_scale).all()):
                raise ValueError(
                    f"input_scale: expected {in_features} finite values, got {tuple(input_scale.shape)}"
                )
        self.register_buffer("input_scale", input_scale)

    def edge_values(self) -> torch.Tensor:
        values = self.levels.to(self.scale.dtype) * self.scale[self.rows]
        return values if self.input_scale is None else values * self.input_scale[self.cols.long()]

    def _check_saved_pattern(self, state_dict: dict, prefix: str) -> None:
        super()._check_saved_pattern(state_dict, prefix)
        saved = state_dict.get(prefix + "input_scale")  # optional: adopt its presence too
        self.input_scale = None if saved is None else torch.empty(self.in_features)

    def edge_multiplicity(self) -> torch.Tensor:
        return self.levels.long().abs()

    @classmethod
    def from_sampled(
        cls,
        sampled: SampledLayer,
        bias: torch.Tensor | None,
        kernel: str = "auto",
        input_scale: torch.Tensor | None = None,
    ):
        rows, cols = sampled.rows, sampled.cols
        edges = EdgeSet(sampled.in_features, sampled.out_features, rows, cols, sampled.levels.abs())
        scale = sampled.scale.clamp(max=torch.finfo(torch.float32).max)
        return cls(
            sampled.in_features, sampled.out_features, edges, sampled.levels, scale, bias, kernel, input_scale
        )

    @classmethod
    def shell(
        cls, in_features: int, out_features: int, nnz: int, level_dtype: str = "int8", kernel: str = "auto"
    ) -> QuantizedLinear:
        """An empty layer of the right sizes, to be filled by ``load_state_dict``."""
        flat = torch.arange(nnz)
        edges = EdgeSet(
            in_features,
            out_features,
            flat // in_features,
            flat % in_features,
            torch.ones(nnz, dtype=torch.int64),
        )
        layer = cls(
            in_features,
            out_features,
            edges,
            torch.zeros(nnz, dtype=torch.int64),
            torch.zeros(out_features),
            torch.zeros(out_features),
            kernel,
        )
        layer.levels = layer.levels.to(getattr(torch, level_dtype))
        return layer

    def ternary_rows(self) -> torch.Tensor:
        """(out,) bool: every level of the neuron in {-1, 0, +1}."""
        big = torch.zeros(self.out_features, dtype=torch.bool)
        big[self.rows[self.levels.abs() > 1]] = True
        return ~big

    def value_bits(self) -> torch.Tensor:
        """(out,) bits per stored level: ceil(log2(2 max|m_j| + 1)); 2 for a ternary row."""
        max_level = torch.zeros(self.out_features, dtype=torch.int64)
        max_level.scatter_reduce_(0, self.rows, self.levels.long().abs(), reduce="amax")
        return torch.ceil(torch.log2(2 * max_level.double() + 1))


class QuantizedMLP(MLP):
    """An MLP of QuantizedLinear layers; built empty from sizes and per-layer nnz."""

    def __init__(
        self,
        sizes,
        layer_nnz,
        level_dtypes=None,
        input_mean: float = 0.0,
        input_std: float = 1.0,
        layers=None,
    ):
        sizes = tuple(int(s) for s in sizes)
        if layers is None:
            level_dtypes = level_dtypes or ["int8"] * len(layer_nnz)
            layers = [
                QuantizedLinear.shell(a, b, n, d)
                for a, b, n, d in zip(sizes[:-1], sizes[1:], layer_nnz, level_dtypes)
            ]
        super().__init__(sizes, layers, input_mean, input_std)

    def config(self) -> dict:
        return {
            "kind": "quantized-mlp",
            "sizes": list(self.sizes),
            "layer_nnz": [l.nnz for l in self.layers],
            "level_dtypes": [str(l.levels.dtype).replace("torch.", "") for l in self.layers],
            "input_mean": float(self.normalize.mean),
            "input_std": float(self.normalize.std),
        }


def fc_stack(model: nn.Module) -> MLP:
    """The MLP holding a model's fully connected layers (the model, or its classifier)."""
    if isinstance(model, MLP):
        return model
    if isinstance(getattr(model, "classifier", None), MLP):
        return model.classifier
    raise TypeError(f"{type(model).__name__} has no MLP of fully connected layers to sample")


def fc_layers(model: nn.Module) -> list[nn.Module]:
    """The fully connected layers of ``model`` in order, each nn.Linear or a SparseLinear."""
    layers = list(fc_stack(model).layers)
    for i, layer in enumerate(layers):
        if not isinstance(layer, (nn.Linear, SparseLinear)):
            raise TypeError(
                f"layer {i} is a {type(layer).__name__}; expected nn.Linear, PathLinear, "
                "BlockPathLinear or QuantizedLinear"
            )
    return layers


def dense_weights(model: nn.Module) -> tuple[list[torch.Tensor], list[torch.Tensor | None]]:
    """(out, in) weights and biases of the fully connected layers, in order."""
    weights, biases = [], []
    for layer in fc_layers(model):
        weights.append((layer.dense_weight() if isinstance(layer, SparseLinear) else layer.weight).detach())
        biases.append(None if layer.bias is None else layer.bias.detach())
    return weights, biases


def stored_weight(layer: nn.Module) -> torch.Tensor:
    """A linear layer's (out, in) weight as sampling reads it, detached: an nn.Linear's
    dense weight, an mcnn layer's stored entries only (``sparse_weight``, CSR)."""
    return (layer.sparse_weight() if isinstance(layer, SparseLinear) else layer.weight).detach()


def with_fc_layers(model: nn.Module, layers: list[nn.Module]) -> nn.Module:
    """A copy of ``model`` whose FC stack is a QuantizedMLP/MLP of ``layers``."""
    stack = fc_stack(model)
    cls = QuantizedMLP if all(isinstance(l, QuantizedLinear) for l in layers) else MLP
    kwargs = dict(input_mean=float(stack.normalize.mean), input_std=float(stack.normalize.std))
    new_stack = (
        QuantizedMLP(stack.sizes, None, layers=layers, **kwargs)
        if cls is QuantizedMLP
        else MLP(stack.sizes, layers, **kwargs)
    )
    if stack is model:
        return new_stack
    new_model = copy.deepcopy(model)
    new_model.classifier = new_stack
    return new_model


def model_config_of(model: nn.Module, base_config: dict | None = None) -> dict:
    """The ``model_config`` dict that rebuilds a sampled model (see mcnn.models)."""
    stack = fc_stack(model)
    if not isinstance(stack, QuantizedMLP):
        raise TypeError("only sampled (QuantizedMLP) models get a generated config")
    if stack is model:
        return stack.config()
    return {**(base_config or {}), "kind": "lenet5", "classifier": stack.config()}


def sample_model(
    model: nn.Module,
    num_paths: int,
    method: str = "walk",
    sampler: str = "sobol",
    seed: int = 0,
    chunk_size: int = DEFAULT_CHUNK,
) -> nn.Module:
    """The sampled integer/ternary version of a trained model (biases kept)."""
    layers = fc_layers(model)
    weights = [stored_weight(layer) for layer in layers]
    biases = [None if layer.bias is None else layer.bias.detach() for layer in layers]
    sampled = sample_network(weights, num_paths, method, sampler, seed, chunk_size)
    layers = [QuantizedLinear.from_sampled(s, b) for s, b in zip(sampled, biases)]
    return with_fc_layers(model, layers)


def fc_density(model: nn.Module) -> float:
    stack = fc_stack(model)
    return stack.nnz / stack.dense_nnz


MAX_PATHS_PER_WEIGHT = 64  # bound of the fraction search and of mcnn sample --paths


def paths_for_fraction(
    model: nn.Module,
    fraction: float,
    method: str = "walk",
    sampler: str = "sobol",
    seed: int = 0,
    tolerance: float = 0.002,
) -> int:
    """Smallest number of paths whose sampled model keeps at least ``fraction`` of the FC weights."""
    return paths_for_weights(
        [stored_weight(l) for l in fc_layers(model)], fraction, method, sampler, seed, tolerance
    )


def paths_for_weights(
    weights: list[torch.Tensor],
    fraction: float,
    method: str = "walk",
    sampler: str = "sobol",
    seed: int = 0,
    tolerance: float = 0.002,
) -> int:
    """Smallest number of paths whose sampling of the chain ``weights`` keeps at least
    ``fraction`` of its weights (doubling, then bisection to ``tolerance`` of the count).
    ``weights`` are dense or sparse (the share is of the dense out * in weights)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction={fraction}: expected a share of the weights in (0, 1]")
    dense = sum(w.shape[0] * w.shape[1] for w in weights)
    nonzero = sum(int((stored_values(w) != 0).sum()) for w in weights)
    if fraction > nonzero / dense:
        raise ValueError(
            f"fraction={fraction}: the model has only {nonzero / dense:.4f} of its "
            "weights nonzero, so sampling cannot keep more"
        )

    def density(paths: int) -> float:
        sampled = sample_network(weights, paths, method, sampler, seed)
        return sum(s.nnz for s in sampled) / dense

    # the search ends: at most MAX_PATHS_PER_WEIGHT paths per dense weight (the cost of
    # one evaluation is ~ paths), since a tiny weight in a row of large ones needs about
    # ||w_j||_1 / |w_ji| samples to be kept at all
    cap = MAX_PATHS_PER_WEIGHT * dense
    lo, hi = 1, max(weights[-1].shape[0], 16)
    while (reached := density(hi)) < fraction:
        if hi >= cap:
            raise ValueError(
                f"fraction={fraction}: {cap} paths ({MAX_PATHS_PER_WEIGHT} per dense weight) keep only "
                f"{reached:.4f} of the weights (their magnitudes span too many orders); ask for at most "
                f"that share, or give the number of paths"
            )
        lo, hi = hi, min(hi * 2, cap)
    while hi - lo > max(1, int(tolerance * hi)):
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if density(mid) < fraction else (lo, mid)
    return hi


def freeze_all_but_scales(model: nn.Module) -> list[nn.Parameter]:
    """Set requires_grad only on QuantizedLinear scales; return them."""
    scales = []
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            p.requires_grad_(isinstance(module, QuantizedLinear) and name == "scale")
            if p.requires_grad:
                scales.append(p)
    return scales


def quantization_stats(model: nn.Module) -> dict:
    """ternary_fraction (of neurons), bits_per_weight (value bits per nonzero), per layer nnz."""
    stack = fc_stack(model)
    quantized = [l for l in stack.layers if isinstance(l, QuantizedLinear)]
    if not quantized:
        return {"ternary_fraction": None, "bits_per_weight": 32.0}
    ternary = sum(int(l.ternary_rows().sum()) for l in quantized)
    neurons = sum(l.out_features for l in quantized)
    bits = sum(float(l.value_bits()[l.rows].sum()) for l in quantized)
    nnz = sum(l.nnz for l in quantized)
    return {
        "ternary_fraction": ternary / neurons,
        "bits_per_weight": bits / max(nnz, 1),
        "max_level": max((int(l.levels.abs().max()) if l.nnz else 0) for l in quantized),
        "layer_nnz": [l.nnz for l in stack.layers],
    }
