"""ONNX export of mcnn models and ONNX Runtime sessions that check their input.

The graph is written with ``onnx.helper`` (opset ``mcnn.onnx_graph.OPSET``), one node group per
layer, so each format says exactly which kernels ONNX Runtime runs:

* ``fp32``: MatMul + Add with dense float weights, the baseline every ONNX user has.
* ``int8``: every FC layer but the last computes u8 x s8 -> s32 in ORT's integer
  kernels against int8 weights with one float scale per neuron. Sampled
  integer/ternary levels are stored exactly when every |level| <= 127; float
  weights (and larger levels) get a symmetric per-neuron scale max|w_j| / 127.
  ``int8_weight_bits=7`` halves that range (|level| <= 63, scale max|w_j| / 63): on
  x86 CPUs without VNNI, ORT's u8 x s8 kernels add two products in a saturating int16
  (``mcnn.cpu``), which 8-bit weights overflow against large activations; 7-bit
  weights cannot (ORT's ``reduce_range``). ``"auto"`` (default) takes 7 bits when the
  exporting CPU is such a CPU, and a session on one warns about an 8-bit file.
  Activations (all non-negative: raw [0, 1] pixels, with the normalisation folded
  into the first layer's weights and bias, then ReLU outputs) are quantized to uint8:
  - ``static`` (pixels only): QuantizeLinear with the fixed scale 1/255 (exact for
    8-bit images; it saturates at 0 and 255, so values are clipped to the documented
    [0, 1]), then ONNX Runtime's fused ``com.microsoft.MatMulIntegerToFloat`` (u8 x s8
    with the activation scale and the bias applied in the kernel), then a Mul by the
    per-neuron weight scales; no statistic of the batch enters, so one bad image cannot
    change its neighbours' logits;
  - ``calibrated`` (hidden layers): the same graph with each layer's range [0, a]
    measured on calibration images (``calibration=``; a = the largest activation the
    layer's input reached there, ORT ``quantize_static``'s MinMax rule), quantized
    with the constant scale a / 255 (so clipped to [0, a]; ORT folds the ReLU before
    it); batch-independent;
  Both use ORT's contrib operator domain, so these files run in ONNX Runtime (the
  runtime mcnn targets), not in runtimes without it; ``per-sample`` and ``per-tensor``
  use ONNX's own operators only:
  - ``per-tensor``: DynamicQuantizeLinear (one scale per batch), a pattern ORT fuses
    into one DynamicQuantizeMatMul kernel; a sample's result depends on its batch;
  - ``per-sample``: one scale per sample (max / 255) by ReduceMax/Mul/Round/Cast,
    then MatMulInteger; a sample's logits never depend on its batch;
  - ``auto`` (default): static for the pixels; calibrated hidden layers when
    calibration images are given, per-sample ones otherwise.
  The logits layer (about 1 % of the weights) stays fp32: quantizing it flipped
  0.1 % of the test set's argmaxes. ``integer_kernels`` lists the integer ops that
  ORT's optimised graph runs.
* ``block-int8``: a block net (every FC layer a ``BlockPathLinear``) on 8-bit
  activations with calibrated constant scales, the logits layer included: the
  ``block`` form's Gather of input blocks, then one batched ``MatMulIntegerToFloat``
  per layer with u8 weight levels (per-neuron scales) on the left
  (``mcnn.onnx_feature_major.block_int8_mlp``). Activations are s8 (zero point -128)
  where this CPU has VNNI, else u8 (``block_int8_activations``; metadata
  ``int8_block_activations``; a session on a CPU without VNNI warns about an s8 file).
  Needs calibration images; batch-independent like ``int8``.
* ``sparse``: the weights as nnz float values and int32 flat indices (8 bytes per
  nonzero, so the file grows with nnz), computed either
  - ``densify``: ScatterElements into a zero tensor; ORT constant-folds this at
    session start, so it runs a dense MatMul (ORT also densifies sparse
    initializers at load); or
  - ``gather``: the layer as Gather + Mul + ReduceSum over a padded fixed fan-in,
    time ~ batch * out * max fan-in, which wins only for very sparse, wide layers.

The classifier takes what users have: ``images`` float32 (batch, in_features) in
[0, 1]; the input normalisation is inside the graph; ``logits`` out.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper
from torch import nn

from .blocks import BlockPathLinear
from .cpu import int8_saturates
from .layers import dense_weight_of
from .mlp import MLP
from .models import LeNet5
from .onnx_feature_major import block_int8_mlp, feature_major_mlp, symmetric_levels
from .onnx_graph import ORT_DOMAIN, GraphBuilder, finish_model, open_session, run_session, save_model
from .quantize import QuantizedLinear, fc_layers

INPUT_NAME = "images"
OUTPUT_NAME = "logits"
FORMATS = ("fp32", "int8", "sparse", "block", "block-int8", "auto")
BLOCK_INT8_ACTIVATIONS = ("auto", "s8", "u8")
SPARSE_COMPUTE = ("densify", "gather")
INT8_ACTIVATIONS = ("auto", "static", "calibrated", "per-sample", "per-tensor")
# ``auto`` takes the block form when it saves this many dense multiply-adds per sample
# over this many dense weights (measured crossover, see resolve_format)
BLOCK_MIN_SPEEDUP = 10.0
BLOCK_MIN_WEIGHTS = 1 << 20
# ``auto`` keeps int8 only where it agrees with torch's argmax on at least this share of
# the calibration images (measured at export time in ONNX Runtime); else it exports fp32
AUTO_INT8_MIN_AGREEMENT = 0.999
# ``auto`` takes block-int8 over block from this expected batch on: block-int8 ran 1.0-1.4x
# block's speed at batch 16-32 and 0.5-0.9x below 16, 1.1-1.9x at 64 (w = 1024-8192, B = 16,
# Xeon with AVX-512 VNNI, 2 cores); ORT's integer kernel pays per block product, and at small
# batches there are too few columns to pay for it
BLOCK_INT8_MIN_BATCH = 32
AUTO_RULE = (
    "int8 for sampled or dense-compute models; block when the block form saves >= "
    f"{BLOCK_MIN_SPEEDUP:g}x the dense multiply-adds over >= {BLOCK_MIN_WEIGHTS} weights, "
    f"block-int8 instead for an expected batch >= {BLOCK_INT8_MIN_BATCH} (block layers only); "
    f"block (block nets) or fp32 where an integer form agrees with torch's argmax on < "
    f"{100 * AUTO_INT8_MIN_AGREEMENT:g} % of the calibration images"
)


class ExportError(ValueError):
    """The model cannot be exported as asked."""


def _fc_layers(model: nn.Module) -> list[nn.Module]:
    if not isinstance(model, (MLP, LeNet5)):
        raise ExportError(
            f"cannot export a {type(model).__name__}: expected an mcnn MLP (PathMLP, QuantizedMLP) or "
            "LeNet5; a model of your own (what mcnn.sparsify or mcnn.compress return) exports with "
            "torch.onnx.export (float levels)"
        )
    try:
        return fc_layers(model)
    except TypeError as err:
        raise ExportError(f"{err}: the exporter knows no other layer") from None


def _bias(layer: nn.Module, g: GraphBuilder, h: str) -> str:
    if layer.bias is None:
        return h
    return g.op("Add", [h, g.const("bias", layer.bias.detach().float().numpy())])


def resolve_weight_bits(bits) -> int:
    """``"auto"``: 7 on an x86 CPU without VNNI (where ORT's u8 x s8 kernels saturate
    8-bit weights, ``mcnn.cpu``), else 8; or the 7 / 8 given."""
    if bits == "auto":
        return 7 if int8_saturates() else 8
    if bits not in (7, 8, "7", "8"):
        raise ExportError(f"int8_weight_bits={bits!r}: expected 7, 8 or 'auto'")
    return int(bits)


def int8_weights(layer: nn.Module, bits: int = 8) -> tuple[np.ndarray, np.ndarray, bool]:
    """(levels (out, in) int8 within +-(2^(bits-1) - 1), per-neuron scale (out,) float32,
    exact?) of a layer: sampled levels as they are when they fit, else a symmetric
    per-neuron scale max|w_j| / (2^(bits-1) - 1)."""
    limit = 2 ** (bits - 1) - 1
    if isinstance(layer, QuantizedLinear) and layer.input_scale is None:
        levels = torch.zeros(layer.out_features, layer.in_features, dtype=torch.int64)
        levels[layer.rows, layer.cols.long()] = layer.levels.long()
        if layer.nnz == 0 or int(layer.levels.abs().max()) <= limit:
            return levels.to(torch.int8).numpy(), layer.scale.detach().float().numpy(), True
    q, scale = symmetric_levels(dense_weight_of(layer).astype(np.float64), bits)
    return q.astype(np.int8), scale.astype(np.float32), False


def _linear(
    layer,
    g: GraphBuilder,
    h: str,
    fmt: str,
    sparse_compute: str,
    int8_activations: str = "per-sample",
    a_max: float = 1.0,
    weight_bits: int = 8,
    input_scale: np.ndarray | None = None,
    defer_scale: list | None = None,
) -> str:
    """One FC layer; ``input_scale`` (fp32): per-input factors folded into the weights'
    columns (a previous layer's deferred weight scales); ``defer_scale``: see
    ``_matmul_int8``."""
    if fmt == "fp32":
        w = dense_weight_of(layer).T  # (in, out)
        if input_scale is not None:
            w = w * input_scale.astype(np.float32)[:, None]
        return _bias(layer, g, g.op("MatMul", [h, g.const("weight", w)]))
    if fmt == "int8":
        bias = None if layer.bias is None else layer.bias.detach().double().numpy()
        q, w_scale = int8_weights(layer, weight_bits)[:2]
        return _matmul_int8(g, h, q, w_scale, int8_activations, a_max, bias, defer_scale)
    w = dense_weight_of(layer)  # (out, in)
    rows, cols = np.nonzero(w)
    if sparse_compute == "densify":
        flat = (cols * w.shape[0] + rows).astype(np.int32)  # index into W^T (in, out), flattened
        zeros = g.op(
            "ConstantOfShape",
            [g.const("size", np.array([w.size], np.int64))],
            value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0]),
        )
        dense = g.op(
            "ScatterElements",
            [zeros, g.const("index", flat), g.const("value", w[rows, cols].astype(np.float32))],
        )
        wt = g.op("Reshape", [dense, g.const("shape", np.array([w.shape[1], w.shape[0]], np.int64))])
        return _bias(layer, g, g.op("MatMul", [h, wt]))
    raise ExportError(f"sparse_compute={sparse_compute!r} is built feature-major, not per layer")


def _quantize_rows(g: GraphBuilder, h: str) -> tuple[str, str]:
    """Per-sample uint8 quantization of a non-negative (B, K) tensor.

    s_b = max_k h_bk / 255 and q_bk = round(h_bk / s_b): every sample gets its own
    scale, so a sample's result never depends on the rest of the batch.
    """
    peak = g.op(
        "Max", [g.op("ReduceMax", [h], axes=[1], keepdims=1), g.const("tiny", np.array(1e-30, np.float32))]
    )  # (B, 1)
    inverse = g.op("Div", [g.const("levels", np.array(255.0, np.float32)), peak])
    scale = g.op("Div", [peak, g.const("levels", np.array(255.0, np.float32))])
    q = g.op("Cast", [g.op("Round", [g.op("Mul", [h, inverse])])], to=TensorProto.UINT8)
    return q, scale


def _matmul_int8(
    g: GraphBuilder,
    h: str,
    q: np.ndarray,
    w_scale: np.ndarray,
    activations: str = "per-sample",
    a_max: float = 1.0,
    bias: np.ndarray | None = None,
    defer_scale: list | None = None,
) -> str:
    """(B, K) non-negative floats times int8 levels q (out, K) with per-neuron scales, plus
    ``bias`` (out,); ``a_max``: the fixed range [0, a_max] of ``static`` / ``calibrated``
    activations. ``defer_scale``: a list for a layer whose ReLU output feeds an fp32
    layer: ReLU(w_j z_j + b_j) = w_j ReLU(z_j + b_j / w_j) for w_j > 0, so where the bias
    folds into the kernel the Mul by the scales w is left out and w is appended to the
    list, for the next layer's weight columns (exact up to float rounding)."""
    if activations in ("static", "calibrated"):
        # a fixed range [0, a_max] (pixels: the documented [0, 1], 1/255 exact for 8-bit
        # images; hidden layers: calibrated), one constant scale; QuantizeLinear saturates
        # at 0 and 255, which clips to the range (a Clip node before it cost 25 % at batch
        # 64); no statistic of the batch enters, so samples never affect each other
        hq = g.op(
            "QuantizeLinear",
            [
                h,
                g.const("input_scale", np.array(a_max / 255, np.float32)),
                g.const("input_zp", np.array(0, np.uint8)),
            ],
        )
        # ORT's fused kernel, written directly: its MatMulIntegerToFloatFusion (MatMulInteger
        # + Cast + Mul(a_scale, b_scale) + Add) never fires on constant scales, which are
        # folded first, and the unfused chain was 1.8x slower (4096 x 4096, batch 64, 2
        # threads). The per-neuron scales follow in a Mul: inside the kernel they made ORT
        # 1.32 run batch 1 on one thread (0.19 against 0.11 ms at 4096 x 4096). So
        # y = (acc a_s + b / w_s) w_s, the bias inside unless b / w_s overflows (zero or
        # tiny scales: then a separate Add)
        w_scale = w_scale.astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inner_bias = None if bias is None else (bias / w_scale).astype(np.float32)
        folded = inner_bias is not None and bool(np.isfinite(inner_bias).all())
        inputs = [
            hq,
            g.const("weight_q", np.ascontiguousarray(q.T)),
            g.const("input_scale", np.array(a_max / 255, np.float32)),
            g.const("unit_scale", np.array(1.0, np.float32)),
            g.const("input_zp", np.array(0, np.uint8)),
            g.const("weight_zp", np.array(0, np.int8)),
        ]
        if folded:
            inputs.append(g.const("bias", inner_bias))
        acc = g.op("MatMulIntegerToFloat", inputs, domain=ORT_DOMAIN)
        if defer_scale is not None and (folded or bias is None):
            defer_scale.append(w_scale)  # 4 % of batch 1 at 4096 x 4096
            return acc
        y = g.op("Mul", [acc, g.const("weight_scale", w_scale.astype(np.float32))])
        return y if folded else _add_bias(g, y, bias)
    if activations == "per-tensor":
        # DynamicQuantizeLinear -> MatMulInteger -> Cast -> Mul(a_scale * b_scale): the
        # pattern ORT fuses into one DynamicQuantizeMatMul kernel
        hq, hs, hzp = g.op("DynamicQuantizeLinear", [h], "quant", outputs=3)
        acc = g.op(
            "MatMulInteger",
            [
                hq,
                g.const("weight_q", np.ascontiguousarray(q.T)),
                hzp,
                g.const("weight_zp", np.array(0, np.int8)),
            ],
        )
        scale = g.op("Mul", [hs, g.const("weight_scale", w_scale.astype(np.float32))])
        return _add_bias(g, g.op("Mul", [g.op("Cast", [acc], to=TensorProto.FLOAT), scale]), bias)
    hq, hs = _quantize_rows(g, h)
    acc = g.op(
        "MatMulInteger",
        [
            hq,
            g.const("weight_q", np.ascontiguousarray(q.T)),
            g.const("input_zp", np.array(0, np.uint8)),
            g.const("weight_zp", np.array(0, np.int8)),
        ],
    )
    # per-neuron weight scale first, the per-sample scale last: ORT 1.32 fuses
    # Cast+Mul(a_scale * b_scale) into MatMulIntegerToFloat and then mishandles an a_scale
    # of shape (B, 1) (measured: argmax agreement fell to 97 %), so keep that Mul apart
    y = g.op(
        "Mul",
        [g.op("Cast", [acc], to=TensorProto.FLOAT), g.const("weight_scale", w_scale.astype(np.float32))],
    )
    return _add_bias(g, g.op("Mul", [y, hs]), bias)  # (B, out)


def _add_bias(g: GraphBuilder, h: str, bias: np.ndarray | None) -> str:
    return h if bias is None else g.op("Add", [h, g.const("bias", bias.astype(np.float32))])


def _first_layer_int8(
    layer, g: GraphBuilder, x: str, mean: float, std: float, int8_activations: str = "per-sample",
    weight_bits: int = 8, defer_scale: list | None = None,
) -> str:  # fmt: skip
    """The first FC layer on raw [0, 1] pixels with the normalisation folded in:

    W ((x - mean) / std) + b = (W / std) x + (b - (mean / std) W 1),
    so its uint8 input is exact for 8-bit images (x = k / 255).
    """
    q, w_scale, _ = int8_weights(layer, weight_bits)
    bias = -(mean / std) * dense_weight_of(layer).astype(np.float64).sum(axis=1)
    if layer.bias is not None:
        bias = bias + layer.bias.detach().double().numpy()
    return _matmul_int8(g, x, q, w_scale / std, int8_activations, bias=bias, defer_scale=defer_scale)


def _features(model: LeNet5, g: GraphBuilder, h: str) -> str:
    h = g.op("Reshape", [h, g.const("shape", np.array([-1, 1, 28, 28], np.int64))])
    for module in model.features:
        if isinstance(module, nn.Conv2d):
            h = g.op(
                "Conv",
                [
                    h,
                    g.const("conv_w", module.weight.detach().numpy()),
                    g.const("conv_b", module.bias.detach().numpy()),
                ],
                pads=[module.padding[0]] * 4,
                kernel_shape=list(module.kernel_size),
            )
        elif isinstance(module, nn.ReLU):
            h = g.op("Relu", [h])
        elif isinstance(module, nn.MaxPool2d):
            k = module.kernel_size
            h = g.op("MaxPool", [h], kernel_shape=[k, k], strides=[k, k])
        elif isinstance(module, nn.Flatten):
            h = g.op("Flatten", [h], axis=1)
        else:
            raise ExportError(f"LeNet5 feature module {type(module).__name__} is not exportable")
    return h


def _check_finite(model: nn.Module) -> None:
    """Refuse a model with NaN/Inf weights, naming the tensor and the first bad index."""
    for name, t in list(model.named_parameters()) + list(model.named_buffers()):
        if t.is_floating_point() and not torch.isfinite(t).all():
            index = int(torch.nonzero(~torch.isfinite(t.detach().flatten()))[0])
            raise ExportError(
                f"{name} holds NaN/Inf (flat index {index}): the exported model would output NaN; "
                "export the last good checkpoint, or retrain with a lower --lr"
            )


def block_speedup(layers: list[nn.Module]) -> float:
    """Dense multiply-adds per sample over those of the block form (padded blocks counted)."""
    dense = sum(l.in_features * l.out_features for l in layers)
    block = sum(
        l.nb_out * l.fan_width * l.block**2
        if isinstance(l, BlockPathLinear)
        else l.in_features * l.out_features
        for l in layers
    )
    return dense / block


def resolve_format(model: nn.Module, fmt: str, batch: int = 1) -> str:
    """``auto``: the format measured fastest in ONNX Runtime for this model at the expected
    ``batch`` (``AUTO_RULE``).

    Sampled integer models take ``int8`` (exact levels on integer kernels). Models with
    block path layers take ``block`` when it saves at least ``BLOCK_MIN_SPEEDUP`` times
    the dense multiply-adds over at least ``BLOCK_MIN_WEIGHTS`` dense weights: ORT's
    batched MatMul over B x B blocks costs about that many times more per multiply-add
    than its dense int8 kernel (``mcnn bench inference``/``scaling``, 2 cores). Every
    other model takes ``int8``, the fastest dense form at every width measured (neuron
    path nets included: no sparse form of theirs beats ORT's dense integer kernels). A
    net of block layers only takes ``block-int8`` instead of ``block`` when it will run at
    batches of at least ``BLOCK_INT8_MIN_BATCH``.
    """
    if fmt not in FORMATS:
        raise ExportError(f"format={fmt!r}: expected one of {', '.join(FORMATS)}")
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ExportError(f"batch={batch!r}: expected the batch size the model will run at, an int >= 1")
    layers = _fc_layers(model)
    if fmt == "block" and not any(isinstance(l, BlockPathLinear) for l in layers):
        raise ExportError("format='block' needs block path layers: train with --block B (PathMLP(block=B))")
    if fmt == "block-int8" and (
        isinstance(model, LeNet5) or not all(isinstance(l, BlockPathLinear) for l in layers)
    ):
        kinds = ", ".join(sorted({type(l).__name__ for l in layers}))
        raise ExportError(
            f"format='block-int8' needs an MLP of block path layers only (this model has {kinds}): "
            "train with --block B (PathMLP(block=B)), or export it as int8"
        )
    if fmt != "auto":
        return fmt
    if all(isinstance(l, QuantizedLinear) for l in layers):
        return "int8"
    dense_weights = sum(l.in_features * l.out_features for l in layers)
    if (
        any(isinstance(l, BlockPathLinear) for l in layers)
        and not isinstance(model, LeNet5)
        and dense_weights >= BLOCK_MIN_WEIGHTS
        and block_speedup(layers) >= BLOCK_MIN_SPEEDUP
    ):
        only_blocks = all(isinstance(l, BlockPathLinear) for l in layers)
        return "block-int8" if only_blocks and batch >= BLOCK_INT8_MIN_BATCH else "block"
    return "int8"


def build_onnx(
    model: nn.Module,
    fmt: str = "fp32",
    sparse_compute: str = "densify",
    metadata: dict | None = None,
    int8_activations: str = "auto",
    calibration=None,
    int8_weight_bits="auto",
    *,
    block_int8_activations: str = "auto",
    batch: int = 1,
) -> onnx.ModelProto:
    """The checked ONNX model of an mcnn classifier. ``calibration``: (N, in_features)
    images in [0, 1] that fix the int8 hidden layers' activation ranges
    (``activation_ranges``; needed by ``int8_activations="calibrated"``, used by ``auto``).
    ``int8_weight_bits``: 8, or 7 for CPUs whose integer kernels saturate 8-bit weights
    (``"auto"``: 7 when this CPU is one of them, ``resolve_weight_bits``; 8 for
    ``block-int8``, whose kernels never saturate). ``block_int8_activations``: ``s8``,
    ``u8`` or ``auto`` (s8 where this CPU has VNNI, else u8). ``batch``: the batch size
    the model is expected to run at, for ``fmt="auto"`` (``resolve_format``).

    ``fmt="auto"`` with calibration images: when the rule picks int8 or block-int8, the
    integer model is run in ONNX Runtime on the calibration images and kept only if its
    argmax agrees with torch's on at least ``AUTO_INT8_MIN_AGREEMENT`` of them; else the
    export takes an exact form, ``block`` for a block net and ``fp32`` otherwise (a block
    net's int8 agreed on 99.81 % of the Fashion-MNIST test set). The metadata records the
    measured ``auto_int8_agreement``. Without calibration images block-int8 becomes block."""
    if fmt == "auto" and calibration is None and resolve_format(model, fmt, batch) == "block-int8":
        fmt = "block"  # its activation ranges need calibration images: the exact form instead
        metadata = {"requested_format": "auto", **(metadata or {})}
    proto = _build_onnx(
        model, fmt, sparse_compute, metadata, int8_activations, calibration, int8_weight_bits,
        block_int8_activations, batch,
    )  # fmt: skip
    if fmt != "auto" or calibration is None or _meta(proto)["format"] not in ("int8", "block-int8"):
        return proto
    agreement = f"{int8_agreement(model, proto, calibration):.6f}"
    if float(agreement) >= AUTO_INT8_MIN_AGREEMENT:
        entry = proto.metadata_props.add()
        entry.key, entry.value = "auto_int8_agreement", agreement
        return proto
    # an exact form instead: a block net's own (faster than dense fp32: 0.38 against 0.50 ms,
    # batch 64, examples/export_onnx.py --small on the AVX2 machine), else fp32
    exact = "block" if any(isinstance(l, BlockPathLinear) for l in _fc_layers(model)) else "fp32"
    fallback = {"auto_int8_agreement": agreement, "requested_format": "auto", **(metadata or {})}
    return _build_onnx(model, exact, sparse_compute, fallback, "auto", None, "auto", "auto", batch)


def _meta(proto: onnx.ModelProto) -> dict:
    return {p.key: p.value for p in proto.metadata_props}


def int8_agreement(model: nn.Module, proto: onnx.ModelProto, images) -> float:
    """Share of ``images`` on which the model ``proto`` (run in ONNX Runtime) and ``model``
    (torch) pick the same class."""
    import onnxruntime as ort

    x = np.ascontiguousarray(
        np.asarray(images.detach().cpu() if torch.is_tensor(images) else images, np.float32)
    )
    options = ort.SessionOptions()
    options.log_severity_level = 3
    session = ort.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])
    got = session.run(None, {INPUT_NAME: x})[0].argmax(1)
    was_training = model.training
    try:
        with torch.no_grad():
            want = model.eval()(torch.from_numpy(x)).argmax(1).numpy()
    finally:
        model.train(was_training)
    return float((got == want).mean())


def _build_onnx(
    model: nn.Module,
    fmt: str,
    sparse_compute: str,
    metadata: dict | None,
    int8_activations: str,
    calibration,
    int8_weight_bits,
    block_int8_activations: str = "auto",
    batch: int = 1,
) -> onnx.ModelProto:
    requested, fmt = fmt, resolve_format(model, fmt, batch)
    if fmt == "block-int8" and int8_weight_bits == "auto":
        int8_weight_bits = 8  # u8 weights against s8 (VNNI) or u8 activations: no saturating kernel
    weight_bits = resolve_weight_bits(int8_weight_bits)
    if block_int8_activations not in BLOCK_INT8_ACTIVATIONS:
        raise ExportError(
            f"block_int8_activations={block_int8_activations!r}: expected one of "
            f"{', '.join(BLOCK_INT8_ACTIVATIONS)}"
        )
    if fmt == "block-int8" and calibration is None:
        raise ExportError(
            "format='block-int8' needs calibration images for its activation ranges (calibration=, "
            "or `mcnn export --calibration-images N`, N >= 1); or export the exact 'block' form"
        )
    # s8 activations where this CPU's u8 x s8 kernels do not saturate (read only for block-int8)
    signed = fmt == "block-int8" and (
        block_int8_activations == "s8" or (block_int8_activations == "auto" and not int8_saturates())
    )
    if signed and int8_saturates():  # wanted for a VNNI machine, perhaps; wrong logits on this one
        warnings.warn(
            "block_int8_activations='s8' on a CPU without VNNI: ONNX Runtime's u8 x s8 kernels saturate "
            "here, so this model gives wrong logits on this machine (about a third of the argmax agree); "
            "run it only on a CPU with VNNI, or export with 'u8' (or 'auto') for this one",
            stacklevel=3,
        )
    _check_finite(model)
    if int8_activations not in INT8_ACTIVATIONS:
        raise ExportError(
            f"int8_activations={int8_activations!r}: expected one of {', '.join(INT8_ACTIVATIONS)}"
        )
    if int8_activations == "calibrated" and calibration is None:
        raise ExportError(
            "int8_activations='calibrated' needs calibration images (calibration=, or "
            "`mcnn export --calibration-images N`); or choose 'per-sample'"
        )
    if sparse_compute not in SPARSE_COMPUTE:
        raise ExportError(f"sparse_compute={sparse_compute!r}: expected one of {', '.join(SPARSE_COMPUTE)}")
    layers = _fc_layers(model)
    in_features = 784 if isinstance(model, LeNet5) else layers[0].in_features
    g = GraphBuilder()
    mean, std = float(model.normalize.mean), float(model.normalize.std)
    # int8 MLPs take raw pixels (the normalisation folded into the first layer)
    fold = fmt in ("int8", "block-int8") and not isinstance(model, LeNet5)
    h = INPUT_NAME
    if not fold:
        h = g.op("Sub", [INPUT_NAME, g.const("mean", np.array(mean, np.float32))])
        h = g.op("Div", [h, g.const("std", np.array(std, np.float32))])
    if isinstance(model, LeNet5):
        h = _features(model, g, h)
    hidden_activations = int8_activations
    if int8_activations == "auto":
        hidden_activations = "per-sample" if calibration is None else "calibrated"
    ranges = [1.0] * len(layers)
    if (fmt == "int8" and hidden_activations == "calibrated") or fmt == "block-int8":
        ranges = activation_ranges(model, calibration)
    feature_major = fmt == "block" or (fmt == "sparse" and sparse_compute == "gather")
    if feature_major:
        h = feature_major_mlp(g, layers, h, "gather" if fmt == "sparse" else "dense")
    if fmt == "block-int8":
        h = block_int8_mlp(g, layers, h, ranges, mean, std, weight_bits, signed)
    deferred = []  # the last int8 layer's weight scales, left to the fp32 logits layer
    for i, layer in enumerate([] if feature_major or fmt == "block-int8" else layers):
        defer = deferred if fmt == "int8" and i == len(layers) - 2 else None
        if fold and i == 0:  # raw pixels in [0, 1]: a static 1/255 scale is exact for 8-bit images
            first = "static" if int8_activations in ("auto", "calibrated") else int8_activations
            h = _first_layer_int8(layer, g, h, mean, std, first, weight_bits, defer)
        elif fmt == "int8" and i == len(layers) - 1:  # the logits layer stays fp32
            h = _linear(layer, g, h, "fp32", sparse_compute, input_scale=deferred[0] if deferred else None)
        else:
            h = _linear(
                layer,
                g,
                h,
                fmt,
                sparse_compute,
                hidden_activations,
                ranges[i],
                weight_bits,
                defer_scale=defer,
            )
        if i < len(layers) - 1:
            h = g.op("Relu", [h])
    meta = {
        "kind": "classifier",
        "format": fmt,
        "input_name": INPUT_NAME,
        "input_shape": json.dumps(["batch", in_features]),
        "input_range": "[0, 1] float32, normalisation inside the graph",
        "output_name": OUTPUT_NAME,
        "nnz": str(sum(int((dense_weight_of(l) != 0).sum()) for l in layers)),
    }
    meta["requested_format"] = requested
    if requested == "auto" or (metadata or {}).get("requested_format") == "auto":
        meta["auto_rule"] = AUTO_RULE
        meta["auto_batch"] = str(batch)
    if fmt == "sparse":
        meta["sparse_compute"] = sparse_compute
    if fmt in ("block", "block-int8"):
        meta["blocks"] = json.dumps([getattr(l, "block", None) for l in layers])
    if fmt == "block-int8":
        meta["int8_block_activations"] = "s8" if signed else "u8"
        meta["int8_activation_ranges"] = json.dumps([float(f"{r:.6g}") for r in ranges])
        meta["int8_calibration_images"] = str(len(calibration))
        meta["int8_weight_bits"] = str(weight_bits)
    if fmt == "int8":
        meta["int8_activations"] = int8_activations
        meta["int8_hidden_activations"] = hidden_activations
        if hidden_activations == "calibrated":
            meta["int8_activation_ranges"] = json.dumps([float(f"{r:.6g}") for r in ranges])
            meta["int8_calibration_images"] = str(len(calibration))
        meta["int8_exact"] = json.dumps([int8_weights(l, weight_bits)[2] for l in layers])
        meta["int8_weight_bits"] = str(weight_bits)
    meta.update(metadata or {})
    proto = finish_model(
        g,
        "mcnn_classifier",
        {INPUT_NAME: ["batch", in_features]},
        {OUTPUT_NAME: (h, ["batch", layers[-1].out_features])},
        meta,
    )
    return proto


def export_onnx(
    model: nn.Module,
    path,
    fmt: str = "fp32",
    sparse_compute: str = "densify",
    metadata: dict | None = None,
    int8_activations: str = "auto",
    calibration=None,
    int8_weight_bits="auto",
    *,
    block_int8_activations: str = "auto",
    batch: int = 1,
) -> Path:
    """Write the model as ONNX to ``path`` atomically (``build_onnx``); returns the path."""
    proto = build_onnx(
        model, fmt, sparse_compute, metadata, int8_activations, calibration, int8_weight_bits,
        block_int8_activations=block_int8_activations, batch=batch,
    )  # fmt: skip
    return save_model(proto, path)


def activation_ranges(model: nn.Module, images) -> list[float]:
    """The largest value each FC layer's input takes over calibration ``images``
    ((N, in_features) in [0, 1]): the range [0, a] its int8 activations are clipped to
    (ORT ``quantize_static``'s MinMax calibration; inputs are non-negative: pixels, then
    ReLU outputs). A layer whose input was 0 throughout gets a = 1 (nothing to resolve)."""
    if torch.is_tensor(images) and images.is_meta:
        raise ExportError("calibration images are on the meta device (shapes without data): pass real images")
    images = images.detach().cpu() if torch.is_tensor(images) else images
    images = torch.as_tensor(np.asarray(images, dtype=np.float32))
    layers = _fc_layers(model)
    in_features = 784 if isinstance(model, LeNet5) else layers[0].in_features
    if images.ndim != 2 or images.shape[0] == 0 or images.shape[1] != in_features:
        raise ExportError(
            f"calibration images of shape {tuple(images.shape)}: expected (N >= 1, {in_features}), "
            "images of the model's input"
        )
    if not torch.isfinite(images).all() or images.min() < 0 or images.max() > 1:
        raise ExportError(
            "calibration images must be finite and in [0, 1] (as the exported model's input); "
            "divide 8-bit images by 255"
        )
    peaks = [0.0] * len(layers)

    def hook(i):
        def record(_module, args):
            peaks[i] = max(peaks[i], float(args[0].detach().max()))

        return record

    # hooked layers are called one by one (MLP turns its fused block chain off for them)
    handles = [layer.register_forward_pre_hook(hook(i)) for i, layer in enumerate(layers)]
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for chunk in images.split(4096):
                model(chunk)
    finally:
        for handle in handles:
            handle.remove()
        model.train(was_training)
    return [p if p > 0 and math.isfinite(p) else 1.0 for p in peaks]


class OnnxClassifier:
    """An ONNX Runtime session over an mcnn .onnx file that validates its input.

    ``threads`` sets intra-op threads; by default ORT's one per core, except int8 files
    whose hidden layers quantize per sample or per tensor (unfused ``MatMulInteger``),
    which get one thread (measured on 2 cores at batch 64: 0.075 ms with one thread,
    0.117 ms with two); calibrated int8 runs ORT's fused kernel, which uses both cores
    (784-4096-4096-10, batch 64: 1.86 ms on two threads, 3.70 ms on one).
    Graph optimisations
    are fully enabled (that is what folds ``sparse``/densify and fuses ``int8``).
    """

    def __init__(self, path, threads: int | None = None, optimized_model_path=None):
        if threads is None:  # one thread for unfused int8, ORT's default otherwise

            def threads(meta):
                unfused = meta.get("int8_hidden_activations", "per-sample") != "calibrated"
                return 1 if meta.get("format") == "int8" and unfused else None

        self.path, self.hint = path, "export one with `mcnn export`"
        self.session, self.metadata = open_session(
            path, "classifier", self.hint, threads, optimized_model_path
        )
        meta = self.metadata
        if (
            meta.get("format") == "block-int8"
            and meta.get("int8_block_activations") == "s8"
            and int8_saturates()
        ):
            logging.getLogger(__name__).warning(
                "%s: s8 block-int8 activations on a CPU without VNNI, where ONNX Runtime's u8 x s8 "
                "kernels saturate (wrong logits); re-export it here with `mcnn export --format "
                "block-int8` (u8 activations on this CPU)",
                path,
            )
        if meta.get("format") == "int8" and meta.get("int8_weight_bits", "8") == "8" and int8_saturates():
            logging.getLogger(__name__).warning(
                "%s: 8-bit int8 weights on a CPU without VNNI, where ONNX Runtime's u8 x s8 kernels "
                "saturate (wrong logits for large activations); re-export it here with "
                "`mcnn export --int8-weight-bits auto` (7-bit weights)",
                path,
            )
        inp = self.session.get_inputs()[0]
        self.input_name, self.in_features = inp.name, inp.shape[1]

    def __call__(self, images) -> np.ndarray:
        """(batch, in_features) float32 images in [0, 1] -> (batch, classes) logits."""
        if isinstance(images, torch.Tensor):
            images = images.detach().cpu().numpy()
        if not isinstance(images, np.ndarray) or images.dtype != np.float32:
            raise TypeError(
                f"{self.input_name}: expected a float32 array, got "
                f"{getattr(images, 'dtype', type(images).__name__)}; "
                "convert with images.astype(np.float32)"
            )
        if images.ndim != 2 or images.shape[1] != self.in_features:
            raise ValueError(
                f"{self.input_name}: expected shape (batch, {self.in_features}), got "
                f"{images.shape}; flatten images to {self.in_features} values each"
            )
        bad = ~np.isfinite(images).all(axis=1)
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{self.input_name}: {int(bad.sum())} image(s) hold NaN/Inf values (first: row {first}); "
                "clean or drop them before inference"
            )
        if images.size and (images.min() < 0 or images.max() > 1):
            rows = np.flatnonzero((images < 0).any(axis=1) | (images > 1).any(axis=1))
            raise ValueError(
                f"{self.input_name}: values must lie in [0, 1] (found {float(images.min()):.4g} .. "
                f"{float(images.max()):.4g}, first bad row {int(rows[0])}); divide 8-bit images by 255"
            )
        return run_session(
            self.session, {self.input_name: np.ascontiguousarray(images)}, self.path, self.hint
        )[0]


def integer_kernels(path) -> list[str]:
    """Op types of ORT's optimised graph for ``path`` that compute in integers."""
    with tempfile.TemporaryDirectory() as tmp:
        optimized = Path(tmp) / "optimized.onnx"
        OnnxClassifier(path, optimized_model_path=optimized)
        ops = [n.op_type for n in onnx.load(str(optimized)).graph.node]
    integer = {"MatMulInteger", "MatMulIntegerToFloat", "DynamicQuantizeMatMul", "QLinearMatMul"}
    return [op for op in ops if op in integer]


def optimized_ops(path) -> list[str]:
    """All op types of ORT's optimised graph for ``path``, in order."""
    with tempfile.TemporaryDirectory() as tmp:
        optimized = Path(tmp) / "optimized.onnx"
        OnnxClassifier(path, optimized_model_path=optimized)
        return [n.op_type for n in onnx.load(str(optimized)).graph.node]
