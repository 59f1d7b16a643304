"""The baselines sampling is measured against, at equal nnz or equal bytes.

* ``magnitude_prune``: keep the largest |w| per layer (torch.nn.utils.prune.l1_unstructured);
* ``prune_int8``: magnitude pruning, then int8 levels with one symmetric scale per neuron;
* ``activation_prune``: Wanda (Sun et al. 2023), the largest |w_ji| ||x_i|| per row;
* ``ternarize_twn``: TWN (Li & Liu, "Ternary Weight Networks", 2016: delta = 0.7 mean
  |W|, or the threshold that keeps a given nnz; per-layer scale alpha = mean |w| over the
  kept weights);
* ``packed_bytes``: the bytes a model's FC layers take packed, the unit compression is paid in.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.utils import prune

from .layers import PathLinear
from .layers import layer_nnz as layer_nnz_of
from .quantize import QuantizedLinear, dense_weights, fc_layers, with_fc_layers
from .topology import EdgeSet


def magnitude_prune(model: nn.Module, layer_nnz: list[int]) -> nn.Module:
    """Keep the ``layer_nnz[l]`` largest |w| of each FC layer (torch.nn.utils.prune)."""
    weights, biases = dense_weights(model)
    layers = []
    for w, b, keep in zip(weights, biases, layer_nnz):
        linear = nn.Linear(w.shape[1], w.shape[0], bias=b is not None)
        with torch.no_grad():
            linear.weight.copy_(w)
            if b is not None:
                linear.bias.copy_(b)
        prune.l1_unstructured(linear, "weight", amount=int(w.numel() - keep))
        prune.remove(linear, "weight")
        layers.append(PathLinear.from_dense(linear.weight.detach(), linear.bias))
    return with_fc_layers(model, layers)


def prune_int8(model: nn.Module, layer_nnz: list[int]) -> nn.Module:
    """Magnitude pruning to ``layer_nnz``, then int8 levels with one symmetric scale per
    neuron (s_j = max |w_j| / 127, level = round(w / s_j)): what a user of torch's pruning
    and quantization tools would ship. Returned as QuantizedLinear layers, so the same
    scale-only fine-tune applies."""
    pruned = magnitude_prune(model, layer_nnz)
    layers = []
    for layer, b in zip(fc_layers(pruned), dense_weights(model)[1]):
        w = layer.weight.detach().double()
        peak = torch.zeros(layer.out_features, dtype=torch.float64).scatter_reduce_(
            0, layer.rows, w.abs(), reduce="amax"
        )
        scale = torch.where(peak > 0, peak / 127.0, torch.ones_like(peak))
        levels = torch.round(w / scale[layer.rows]).long().clamp(-127, 127)
        layers.append(
            QuantizedLinear(layer.in_features, layer.out_features, layer.edge_set(), levels, scale, b)
        )
    return with_fc_layers(model, layers)


def activation_prune(model: nn.Module, layer_nnz: list[int], input_rms: list[torch.Tensor]) -> nn.Module:
    """Activation-aware pruning (Sun et al. 2023, "Wanda"): keep the weights of largest
    |w_ji| ||x_i|| in every output row (the same count per row, ``layer_nnz[l]`` in all),
    values unchanged; ``input_rms[l]`` (in,) is the RMS of layer l's inputs over a
    calibration batch (``mcnn.convert.input_rms``)."""
    weights, biases = dense_weights(model)
    layers = []
    for w, b, keep, r in zip(weights, biases, layer_nnz, input_rms):
        out, n_in = w.shape
        per_row = torch.full((out,), keep // out, dtype=torch.int64) + (torch.arange(out) < keep % out).long()
        order = torch.argsort((w.abs().double() * r.double()[None, :]), dim=1, descending=True)
        mask = torch.arange(n_in)[None, :] < per_row[:, None]  # the top per_row[j] of row j
        kept = torch.zeros_like(w, dtype=torch.bool).scatter_(1, order, mask)
        layers.append(PathLinear.from_dense(torch.where(kept, w, torch.zeros_like(w)), b))
    return with_fc_layers(model, layers)


def packed_bytes(model: nn.Module) -> int:
    """Bytes of the fully connected layers stored packed, the unit compression is paid in.

    Per layer: a CSR pattern (ceil(log2 in) bits per nonzero column index and a 32-bit
    row pointer per row; none for a dense layer), the values (32 bits each for float
    weights; for integer levels ceil(log2(2 max |m_j| + 1)) bits each, row j's width, plus
    a 32-bit scale per row and per input where there is one), and 32-bit biases.
    """
    total_bits = 0
    for layer in fc_layers(model):
        n_in, n_out = layer.in_features, layer.out_features
        bias_bits = 0 if layer.bias is None else 32 * n_out
        if isinstance(layer, QuantizedLinear):
            value_bits = float(layer.value_bits()[layer.rows].sum()) + 32 * n_out
            value_bits += 0 if layer.input_scale is None else 32 * n_in
        else:
            value_bits = 32 * layer_nnz_of(layer)
        dense = layer_nnz_of(layer) == n_in * n_out and not isinstance(layer, QuantizedLinear)
        index_bits = (
            0 if dense else layer_nnz_of(layer) * max(1, math.ceil(math.log2(n_in))) + 32 * (n_out + 1)
        )
        total_bits += value_bits + index_bits + bias_bits
    return int(math.ceil(total_bits / 8))


def ternarize_twn(
    model: nn.Module, layer_nnz: list[int] | None = None, delta_factor: float = 0.7
) -> nn.Module:
    """TWN: w_t = alpha * sign(w) where |w| > delta, else 0; one alpha per layer.

    delta = delta_factor * mean |W| (the paper's rule), or, with ``layer_nnz``, the
    threshold that keeps exactly that many weights (ties broken by position).
    """
    weights, biases = dense_weights(model)
    layers = []
    for l, (w, b) in enumerate(zip(weights, biases)):
        a = w.abs().flatten()
        if layer_nnz is None:
            keep = a > delta_factor * a.mean()
        else:
            keep = torch.zeros_like(a, dtype=torch.bool)
            keep[torch.topk(a, int(layer_nnz[l])).indices] = True
        alpha = float(a[keep].double().mean()) if keep.any() else 0.0
        keep = keep.view_as(w)
        rows, cols = torch.nonzero(keep, as_tuple=True)
        edges = EdgeSet(w.shape[1], w.shape[0], rows, cols, torch.ones_like(rows))
        levels = torch.sign(w[rows, cols]).long()
        layers.append(
            QuantizedLinear(w.shape[1], w.shape[0], edges, levels, torch.full((w.shape[0],), alpha), b)
        )
    return with_fc_layers(model, layers)
