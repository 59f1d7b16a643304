"""Feature-major ONNX graphs of MLP layers: time in ONNX Runtime ~ batch * nnz.

Activations run transposed, h^T (features, batch), from the first layer to the last
(one Transpose in, one out), so gathering an input feature or an input block copies
one contiguous row. Per layer, by kind:

* ``BlockPathLinear`` (``block``): h^T viewed as (nb_in, B, batch); one ``Gather``
  (axis 0) of the (nb_out F,) input blocks of every output block, and one batched
  ``MatMul`` of the (nb_out, B, F B) row-of-blocks weights with the gathered
  (nb_out, F B, batch): y_J = [W_J1 ... W_JF] [x_I1; ...; x_IF];
* ``EdgeLinear`` (``gather``): out neuron j's inputs padded to the largest fan-in F;
  ``Gather`` (axis 0) of a (F, n_out) index table -> (F, n_out, batch), ``Mul`` by the
  (F, n_out, 1) weights, ``ReduceSum`` over F;
* ``nn.Linear`` and dense-enough layers: ``MatMul`` of W (out, in) with h^T.

Padding points at an all-zero row or block appended to the input with ``Pad``, so it
contributes nothing. Only standard ONNX ops (opset 17): a stock onnxruntime runs it.
"""

from __future__ import annotations

import numpy as np
from torch import nn

from .blocks import BlockPathLinear
from .layers import EdgeLinear, dense_weight_of
from .onnx_graph import GraphBuilder


def _bias_column(layer: nn.Module, rows: int) -> np.ndarray:
    b = np.zeros((rows, 1), np.float32)
    if layer.bias is not None:
        b[: layer.out_features, 0] = layer.bias.detach().float().numpy()
    return b


def _append_zero_rows(g: GraphBuilder, x: str, rank: int) -> str:
    """x with one zero slice appended along axis 0 (rank-``rank`` tensor)."""
    pads = np.zeros(2 * rank, np.int64)
    pads[rank] = 1
    return g.op("Pad", [x, g.const("pads", pads)], mode="constant")


def block_layer(g: GraphBuilder, layer: BlockPathLinear, ht: str, rows: int) -> tuple[str, int]:
    """(nb_in B, batch) -> (nb_out B, batch) by one Gather and one batched MatMul."""
    b = layer.block
    if rows != layer.nb_in * b:
        raise ValueError(f"block layer expects {layer.nb_in * b} feature rows, the graph has {rows}")
    xb = g.op("Reshape", [ht, g.const("shape", np.array([layer.nb_in, b, -1], np.int64))])
    if layer.padded:
        xb = _append_zero_rows(g, xb, 3)
    picked = g.op("Gather", [xb, g.const("blocks", layer.table.numpy().astype(np.int64))], axis=0)
    width = layer.fan_width * b
    picked = g.op("Reshape", [picked, g.const("shape", np.array([layer.nb_out, width, -1], np.int64))])
    weight = layer.padded_weight().detach().float().numpy()  # (nb_out, B, F B)
    y = g.op("MatMul", [g.const("block_weight", weight), picked])  # (nb_out, B, batch)
    y = g.op("Reshape", [y, g.const("shape", np.array([layer.nb_out * b, -1], np.int64))])
    y = g.op("Add", [y, g.const("bias", _bias_column(layer, layer.nb_out * b))])
    return y, layer.nb_out * b


def gather_layer(g: GraphBuilder, layer: nn.Module, ht: str, rows: int) -> tuple[str, int]:
    """(rows, batch) -> (out, batch) by Gather of a (F, out) table, Mul, ReduceSum."""
    w = dense_weight_of(layer)  # (out, in)
    out_rows, in_cols = np.nonzero(w)
    fan = np.bincount(out_rows, minlength=w.shape[0])
    width = max(int(fan.max(initial=0)), 1)
    slot = np.arange(len(out_rows)) - (np.cumsum(fan) - fan)[out_rows]
    idx = np.full((width, w.shape[0]), rows, np.int64)  # padding -> the appended zero row
    val = np.zeros((width, w.shape[0], 1), np.float32)
    idx[slot, out_rows], val[slot, out_rows, 0] = in_cols, w[out_rows, in_cols]
    x = _append_zero_rows(g, ht, 2)
    picked = g.op("Gather", [x, g.const("index", idx)], axis=0)  # (F, out, batch)
    y = g.op(
        "ReduceSum",
        [g.op("Mul", [picked, g.const("value", val)]), g.const("axes", np.array([0], np.int64))],
        keepdims=0,
    )
    y = g.op("Add", [y, g.const("bias", _bias_column(layer, w.shape[0]))])
    return y, w.shape[0]


def dense_layer(g: GraphBuilder, layer: nn.Module, ht: str, rows: int) -> tuple[str, int]:
    """(rows, batch) -> (out, batch) by MatMul with W, zero columns for padded rows."""
    w = dense_weight_of(layer)
    if rows > w.shape[1]:
        w = np.pad(w, ((0, 0), (0, rows - w.shape[1])))
    y = g.op("MatMul", [g.const("weight", np.ascontiguousarray(w)), ht])
    return g.op("Add", [y, g.const("bias", _bias_column(layer, w.shape[0]))]), w.shape[0]


def layer_kind(layer: nn.Module, compute: str) -> str:
    """``block`` for block layers, ``gather`` for edge layers when asked, else ``dense``."""
    if isinstance(layer, BlockPathLinear):
        return "block"
    if compute == "gather" and isinstance(layer, EdgeLinear):
        return "gather"
    return "dense"


def feature_major_mlp(g: GraphBuilder, layers: list[nn.Module], h: str, compute: str) -> str:
    """Batch-major (batch, in) h through ``layers`` (ReLU between) -> (batch, out) logits."""
    first = layers[0]
    rows = first.in_features
    ht = g.op("Transpose", [h], perm=[1, 0])  # (in, batch)
    if isinstance(first, BlockPathLinear) and first.nb_in * first.block > rows:
        pads = np.array([0, 0, first.nb_in * first.block - rows, 0], np.int64)
        ht = g.op("Pad", [ht, g.const("pads", pads)], mode="constant")
        rows = first.nb_in * first.block
    build = {"block": block_layer, "gather": gather_layer, "dense": dense_layer}
    for i, layer in enumerate(layers):
        ht, rows = build[layer_kind(layer, compute)](g, layer, ht, rows)
        if i < len(layers) - 1:
            ht = g.op("Relu", [ht])
    out = layers[-1].out_features
    if rows > out:
        ht = g.op(
            "Slice",
            [
                ht,
                g.const("start", np.array([0], np.int64)),
                g.const("end", np.array([out], np.int64)),
                g.const("axis", np.array([0], np.int64)),
            ],
        )
    return g.op("Transpose", [ht], perm=[1, 0])
