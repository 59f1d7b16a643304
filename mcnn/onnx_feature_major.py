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

``block_int8_mlp`` is the integer form of a block net (``block-int8``): the same Gather
of input blocks, on 8-bit activations, and one batched ``MatMulIntegerToFloat`` (ONNX
Runtime's contrib op) per layer with the weights as its *left* operand, u8 levels
W_q + 128 (zero point 128), and the activations as the right one, s8 with zero point
-128 (u8 with zero point 0 on CPUs whose u8 x s8 kernels saturate). That orientation
runs ORT's u8 x s8 VNNI kernel (0.12 against 0.27 ms for fp32 at w = 4096, batch 64);
the other (activations left) needs a Transpose of every gathered block that costs more
than the product, and s8 weights on the left of u8 activations (ORT's s8 x u8 path) took
2.8 ms there, 10x the u8 x s8 kernel.
"""

from __future__ import annotations

import numpy as np
from torch import nn

from .blocks import BlockPathLinear
from .layers import EdgeLinear, dense_weight_of
from .onnx_graph import ORT_DOMAIN, GraphBuilder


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
    return _batch_major(g, ht, rows, layers[-1].out_features)


def _batch_major(g: GraphBuilder, ht: str, rows: int, out: int) -> str:
    """Feature-major (rows, batch) -> (batch, out): the first ``out`` rows, transposed."""
    if rows > out:
        ends = [
            g.const(hint, np.array([v], np.int64)) for hint, v in (("start", 0), ("end", out), ("axis", 0))
        ]
        ht = g.op("Slice", [ht, *ends])
    return g.op("Transpose", [ht], perm=[1, 0])


def symmetric_levels(w: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric per-neuron int levels of (..., K) weights: (levels, scale (...)), scale
    max_k |w_k| / (2^(bits-1) - 1) (1 for an all-zero neuron)."""
    limit = 2 ** (bits - 1) - 1
    peak = np.abs(w).max(axis=-1)
    scale = np.where(peak > 0, peak / limit, 1.0)
    return np.clip(np.rint(w / scale[..., None]), -limit, limit), scale


def block_int8_mlp(
    g: GraphBuilder,
    layers: list[nn.Module],
    images: str,
    ranges: list[float],
    mean: float,
    std: float,
    weight_bits: int = 8,
    signed: bool = True,
) -> str:
    """(batch, in) raw pixels in [0, 1] -> (batch, out) logits through block layers on
    8-bit activations (the ``block-int8`` format).

    Layer l's input x, in [0, r_l] (``ranges``: its calibrated range; pixels: r = 1 and
    the scale 1/255, exact for 8-bit images), is quantized once with the constant scale
    s_l = r_l / 255: q = round(x / s_l) + z, saturating, so no statistic of the batch
    enters and ReLU comes free (a negative pre-activation saturates to the zero point).
    Each out block J then takes

        y_J = w_J * (s_l [W_q,J1 ... W_q,JF] [q_I1 - z; ...; q_IF - z]) + b_J

    (w_J: per-neuron weight scales, ``symmetric_levels``), exact in int32 up to the float scaling.
    The input normalisation is folded into the first layer: W (x - m) / s + b =
    (W / s) x + b - (m / s) W 1. ``signed``: s8 activations with z = -128 (VNNI);
    else u8 with z = 0 (u8 x u8 kernels widen before adding, so nothing saturates).
    """
    zero = np.int8(-128) if signed else np.uint8(0)
    first = layers[0]
    x = g.op("QuantizeLinear", [images, g.const("input_scale", np.float32(1 / 255)), g.const("zp", zero)])
    x = g.op("Transpose", [x], perm=[1, 0])  # (in, batch)
    rows = first.nb_in * first.block
    if rows > first.in_features:  # a partial last block: its missing features have zero weights
        pads = np.array([0, 0, rows - first.in_features, 0], np.int64)
        x = g.op("Pad", [x, g.const("pads", pads), g.const("zp", zero)], mode="constant")
    for i, layer in enumerate(layers):
        if not isinstance(layer, BlockPathLinear):
            raise ValueError(f"block-int8 needs block layers only; layer {i} is a {type(layer).__name__}")
        b, nb_out, width = layer.block, layer.nb_out, layer.fan_width * layer.block
        weight = layer.padded_weight().detach().double().numpy()  # (nb_out, B, F B)
        bias = _bias_column(layer, nb_out * b).astype(np.float64).reshape(nb_out, b, 1)
        if i == 0:
            bias = bias - (mean / std) * weight.sum(axis=2, keepdims=True)
            weight = weight / std
        levels, scale = symmetric_levels(weight, weight_bits)
        xb = g.op("Reshape", [x, g.const("shape", np.array([layer.nb_in, b, -1], np.int64))])
        if layer.padded:
            pads = np.zeros(6, np.int64)
            pads[3] = 1
            xb = g.op("Pad", [xb, g.const("pads", pads), g.const("zp", zero)], mode="constant")
        picked = g.op("Gather", [xb, g.const("blocks", layer.table.numpy().astype(np.int64))], axis=0)
        picked = g.op("Reshape", [picked, g.const("shape", np.array([nb_out, width, -1], np.int64))])
        y = g.op(
            "MatMulIntegerToFloat",
            [
                g.const("block_weight_q", (levels + 128).astype(np.uint8)),
                picked,
                g.const("unit_scale", np.float32(1.0)),
                g.const("input_scale", np.float32(1 / 255 if i == 0 else ranges[i] / 255)),
                g.const("weight_zp", np.uint8(128)),
                g.const("zp", zero),
            ],
            domain=ORT_DOMAIN,
        )  # (nb_out, B, batch)
        y = g.op("Mul", [y, g.const("weight_scale", scale[:, :, None].astype(np.float32))])
        y = g.op("Add", [y, g.const("bias", bias.astype(np.float32))])
        if i < len(layers) - 1:  # quantized before any Reshape: ORT would move a Q/DQ pair ahead of it
            scale_next = np.float32(ranges[i + 1] / 255)
            x = g.op("QuantizeLinear", [y, g.const("input_scale", scale_next), g.const("zp", zero)])
    rows = layers[-1].nb_out * layers[-1].block
    y = g.op("Reshape", [y, g.const("shape", np.array([rows, -1], np.int64))])
    return _batch_major(g, y, rows, layers[-1].out_features)
