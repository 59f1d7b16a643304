"""ONNX export of the denoiser and its ONNX Runtime session.

An ONNX graph (opset 17, written with mcnn.onnx_graph's GraphBuilder): inputs
``color``, ``albedo``, ``normal`` (N, 3, H, W) float32 and, for a model that reads it,
``variance`` (N, 1, H, W), output ``denoised``; the
1x1 layers become 1x1 Conv nodes with their dense (mostly zero for path-sparse
layers) weights. ``OnnxDenoiser`` wraps an ONNX Runtime session that validates the
images, pads them to the stride and crops the result.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from torch import nn

from mcnn.layers import dense_weight_of
from mcnn.onnx_graph import GraphBuilder, finish_model, open_session, run_session, save_model
from mcnn.quantize import QuantizedLinear

from .model import (
    DEMODULATE_EPS,
    INPUTS,
    LOG_MAX,
    MAX_RADIANCE,
    MAX_VARIANCE,
    NOISE_DISTANCE_MAX,
    NOISE_FLOOR,
    OUTPUT,
    VARIANCE,
    VARIANCE_FLOOR,
    Denoiser,
    SeparableBlock,
    check_images,
    check_variance,
    default_model_path,
    sanitize,
    split_emission,
    split_fireflies,
)


def _conv(
    g: GraphBuilder, x: str, weight: np.ndarray, bias: np.ndarray | None, group: int = 1, pad: int = 0
) -> str:
    inputs = [x, g.const("w", weight.astype(np.float32))]
    if bias is not None:
        inputs.append(g.const("b", bias.astype(np.float32)))
    return g.op("Conv", inputs, kernel_shape=list(weight.shape[2:]), group=group, pads=[pad] * 4)


def _pointwise_onnx(g: GraphBuilder, x: str, layer: nn.Module) -> str:
    w = dense_weight_of(layer)  # (out, in)
    b = layer.bias.detach().float().numpy() if layer.bias is not None else None
    return _conv(g, x, w[:, :, None, None], b)


def _block_onnx(g: GraphBuilder, x: str, block: SeparableBlock) -> str:
    dw = block.depthwise
    x = _conv(g, x, dw.weight.detach().numpy(), dw.bias.detach().numpy(), group=dw.groups, pad=1)
    x = _pointwise_onnx(g, x, block.pointwise.layer)
    return g.op("Relu", [x]) if block.relu else x


def _shifts(g: GraphBuilder, k: int, x: str) -> list[str]:
    """x shifted by every offset of the k x k window, edges replicated (model's unfold)."""
    r = k // 2
    pads = g.const("pads", np.array([0, 0, r, r, 0, 0, r, r], np.int64))
    padded = g.op("Pad", [x, pads], mode="edge")
    axes = g.const("axes", np.array([2, 3], np.int64))
    big = np.iinfo(np.int64).max
    out = []
    for i in range(k * k):
        dy, dx = divmod(i, k)
        starts = g.const("starts", np.array([dy, dx], np.int64))
        ends = g.const(
            "ends", np.array([dy - 2 * r if dy < 2 * r else big, dx - 2 * r if dx < 2 * r else big], np.int64)
        )
        out.append(g.op("Slice", [padded, starts, ends, axes]))
    return out


def _apply_kernel_onnx(g: GraphBuilder, k: int, logits: str, base: str) -> str:
    """sum_i softmax(logits)_i * shift_i(base) over the k x k window (model.apply_kernel)."""
    weights = g.op("Softmax", [logits], axis=1)
    terms = [
        g.op("Mul", [shifted, _channels(g, weights, i, i + 1)])
        for i, shifted in enumerate(_shifts(g, k, base))
    ]
    return g.op("Sum", terms)


def _guide_distances_onnx(g: GraphBuilder, k: int, guides: str, weights: np.ndarray) -> str:
    """(N, k^2, H, W) sum_c w_c (G_c - shift_i(G)_c)^2 (model.guide_distances): the weighted
    channel sum is a 1x1 Conv with fixed weights."""
    w = g.const("gw", np.repeat(weights, 3).astype(np.float32).reshape(1, -1, 1, 1))  # per channel
    terms = []
    for shifted in _shifts(g, k, guides):
        diff = g.op("Sub", [shifted, guides])
        terms.append(g.op("Conv", [g.op("Mul", [diff, diff]), w], kernel_shape=[1, 1]))
    return g.op("Concat", terms, axis=1)


def _noise_distances_onnx(g: GraphBuilder, k: int, mean: str, variance: str) -> str:
    """(N, k^2, H, W) min((m - shift_i(m))^2 / (v + shift_i(v) + floor), max) (model.noise_distances)."""
    floor = g.const("nfloor", np.array(NOISE_FLOOR, np.float32))
    top = g.const("nmax", np.array(NOISE_DISTANCE_MAX, np.float32))
    terms = []
    for m, v in zip(_shifts(g, k, mean), _shifts(g, k, variance)):
        diff = g.op("Sub", [m, mean])
        d = g.op("Div", [g.op("Mul", [diff, diff]), g.op("Add", [g.op("Add", [v, variance]), floor])])
        terms.append(g.op("Min", [d, top]))
    return g.op("Concat", terms, axis=1)


def _variance_of_feature_onnx(g: GraphBuilder, m: str, feature: str) -> str:
    """(10^(4 phi) - 1) 1e-4 (m^2 + floor) (model.variance_of_feature), m the mean of the
    color's channels."""
    scale = g.op("Add", [g.op("Mul", [m, m]), g.const("floor", np.array(VARIANCE_FLOOR, np.float32))])
    grown = g.op("Exp", [g.op("Mul", [feature, g.const("l4", np.array(4 * np.log(10.0), np.float32))])])
    r = g.op("Sub", [grown, g.const("one", np.array(1, np.float32))])
    return g.op("Mul", [g.op("Mul", [r, g.const("e-4", np.array(1e-4, np.float32))]), scale])


def _channels(g: GraphBuilder, x: str, start: int, end: int) -> str:
    """x[:, start:end]."""
    return g.op(
        "Slice",
        [
            x,
            g.const("c0", np.array([start], np.int64)),
            g.const("c1", np.array([end], np.int64)),
            g.const("ax1", np.array([1], np.int64)),
        ],
    )


def _reconstruct_onnx(
    g: GraphBuilder,
    model: Denoiser,
    heads: list[str],
    color: str,
    albedo: str,
    feat: str,
    variance_feature: str | None = None,
) -> str:
    """The kernels of every scale applied and composited coarse to fine (Denoiser.radiance)."""
    k, k2 = model.kernel, model.kernel**2
    scale = (
        g.op("Add", [albedo, g.const("eps", np.array(DEMODULATE_EPS, np.float32))])
        if model.demodulate
        else None
    )
    colors, guides = [g.op("Div", [color, scale]) if scale else color], [feat]
    if model.noise_guide:
        means = [g.op("ReduceMean", [color], axes=[1], keepdims=1)]
        noises = [_variance_of_feature_onnx(g, means[0], variance_feature)]
    for _ in range(1, model.scales):
        colors.append(g.op("AveragePool", [colors[-1]], kernel_shape=[2, 2], strides=[2, 2]))
        guides.append(g.op("AveragePool", [guides[-1]], kernel_shape=[2, 2], strides=[2, 2]))
        if model.noise_guide:
            means.append(g.op("AveragePool", [means[-1]], kernel_shape=[2, 2], strides=[2, 2]))
            pooled = g.op("AveragePool", [noises[-1]], kernel_shape=[2, 2], strides=[2, 2])
            noises.append(g.op("Mul", [pooled, g.const("quarter", np.array(0.25, np.float32))]))
    result = None
    for lvl in reversed(range(model.scales)):
        logits = _channels(g, heads[lvl], 0, k2) if lvl < model.scales - 1 else heads[lvl]
        if model.guided:
            weights = model.guide_weights(lvl).detach().numpy()
            logits = g.op("Sub", [logits, _guide_distances_onnx(g, k, guides[lvl], weights[:3])])
            if model.noise_guide:
                d = _noise_distances_onnx(g, k, means[lvl], noises[lvl])
                d = g.op("Mul", [d, g.const("nw", np.array(weights[3], np.float32))])
                logits = g.op("Sub", [logits, d])
        filtered = _apply_kernel_onnx(g, k, logits, colors[lvl])
        if result is not None:  # low + alpha (U o - low) + (1 - beta) (f - low)
            alpha = g.op("Sigmoid", [_channels(g, heads[lvl], k2, k2 + 1)])
            keep = g.op("Sigmoid", [g.op("Neg", [_channels(g, heads[lvl], k2 + 1, k2 + 2)])])  # 1 - beta
            pooled = g.op("AveragePool", [filtered], kernel_shape=[2, 2], strides=[2, 2])
            low = _upsample_onnx(g, pooled)
            coarse = g.op("Mul", [alpha, g.op("Sub", [_upsample_onnx(g, result), low])])
            high = g.op("Mul", [keep, g.op("Sub", [filtered, low])])
            filtered = g.op("Add", [g.op("Add", [low, coarse]), high])
        result = filtered
    out = g.op("Mul", [result, scale]) if scale else result
    if model.scales > 1:
        out = g.op("Max", [out, g.const("zero", np.array(0, np.float32))])
    return out


def _upsample_onnx(g: GraphBuilder, x: str) -> str:
    """Bilinear 2x (model.upsample: half-pixel centres, edges clamped)."""
    scales = g.const("scales", np.array([1, 1, 2, 2], np.float32))
    return g.op("Resize", [x, "", scales], mode="linear", coordinate_transformation_mode="half_pixel")


def build_denoiser_onnx(model: Denoiser, metadata: dict | None = None) -> onnx.ModelProto:
    """The checked ONNX graph of a denoiser (inputs color/albedo/normal, output denoised)."""
    g = GraphBuilder()
    zero, one = g.const("zero", np.array(0, np.float32)), g.const("one", np.array(1, np.float32))
    color = g.op("Min", [g.op("Max", [INPUTS[0], zero]), g.const("max", np.array(MAX_RADIANCE, np.float32))])
    log_color = g.op("Log", [g.op("Add", [color, one])])
    albedo = g.op("Min", [g.op("Max", [INPUTS[1], zero]), one])
    normal = g.op("Min", [g.op("Max", [INPUTS[2], g.const("m1", np.array(-1, np.float32))]), one])
    guides = g.op("Concat", [log_color, albedo, normal], axis=1)
    noise_feature = _variance_feature_onnx(g, color) if model.variance else None
    feat = g.op("Concat", [guides, noise_feature], axis=1) if model.variance else guides
    skips, x = [], feat
    for lvl, seq in enumerate(model.encoder):
        if lvl:
            x = g.op("AveragePool", [x], kernel_shape=[2, 2], strides=[2, 2])
        for block in seq:
            x = _block_onnx(g, x, block)
        skips.append(x)
    by_level = {len(model.widths) - 1: x}
    scales = g.const("scales", np.array([1, 1, 2, 2], np.float32))
    for i, seq in enumerate(model.decoder):
        lvl = len(model.widths) - 2 - i
        x = g.op(
            "Resize",
            [x, "", scales],
            mode="nearest",
            nearest_mode="floor",
            coordinate_transformation_mode="asymmetric",
        )
        x = g.op("Concat", [x, skips[lvl]], axis=1)
        for block in seq:
            x = _block_onnx(g, x, block)
        by_level[lvl] = x
    heads = [_pointwise_onnx(g, by_level[lvl], head.layer) for lvl, head in enumerate(model.heads)]
    if model.kernel:
        x = _reconstruct_onnx(g, model, heads, color, albedo, guides, noise_feature)
    else:
        x = g.op("Add", [heads[0], log_color])
        x = g.op("Min", [x, g.const("logmax", np.array(LOG_MAX, np.float32))])
        x = g.op("Max", [g.op("Sub", [g.op("Exp", [x]), one]), zero])
    shape = ["batch", 3, "height", "width"]
    inputs = {n: shape for n in INPUTS}
    if model.variance:
        inputs[VARIANCE] = ["batch", 1, "height", "width"]
    meta = {
        "kind": "denoiser",
        "stride": str(model.stride),
        "config": json.dumps(model.config()),
        "stats": json.dumps(model.stats()),
        "inputs": "color, albedo, normal: (N, 3, H, W) float32 linear radiance / [0,1] / [-1,1]"
        + ("; variance: (N, 1, H, W) the variance AOV" if model.variance else "")
        + "; H and W multiples of the stride",
        "quantized": str(any(isinstance(l, QuantizedLinear) for l in model.pointwise_layers())),
        **(metadata or {}),
    }
    return finish_model(g, "mcnn_denoiser", inputs, {OUTPUT: (x, shape)}, meta)


def _variance_feature_onnx(g: GraphBuilder, color: str) -> str:
    """log10(1 + 1e4 var / (m^2 + floor)) / 4 (model.variance_feature), m the mean of the
    clamped color's channels, var the clamped ``variance`` input."""
    zero = g.const("zero", np.array(0, np.float32))
    var = g.op("Min", [g.op("Max", [VARIANCE, zero]), g.const("vmax", np.array(MAX_VARIANCE, np.float32))])
    m = g.op("ReduceMean", [color], axes=[1], keepdims=1)
    denominator = g.op("Add", [g.op("Mul", [m, m]), g.const("floor", np.array(VARIANCE_FLOOR, np.float32))])
    r = g.op("Mul", [g.op("Div", [var, denominator]), g.const("e4", np.array(1e4, np.float32))])
    log = g.op("Log", [g.op("Add", [r, g.const("one", np.array(1, np.float32))])])
    return g.op("Mul", [log, g.const("inv", np.array(1 / (4 * np.log(10.0)), np.float32))])


def export_denoiser(model: Denoiser, path, metadata: dict | None = None) -> Path:
    """Write the denoiser's ONNX model to ``path`` atomically; returns the path."""
    return save_model(build_denoiser_onnx(model, metadata), path)


# pixels per tile side of OnnxDenoiser (a multiple of any stride up to 128): a 2048 x 2048 image
# peaks at 1.27 GB resident with 384 against 1.74 GB with 512, for 9-13 % more time (2026-12-22)
DEFAULT_TILE = 384
HALO = 96  # margin read around each tile: >= the receptive-field radius (62 px measured for 5 levels)


class OnnxDenoiser:
    """ONNX Runtime session over an exported denoiser; (H, W, 3) arrays in and out."""

    def __init__(self, path=None, threads: int | None = None):
        self.hint = "train one with `mcnn-render train-denoiser`, or omit --model for the shipped one"
        self.path = Path(path) if path else default_model_path()
        self.session, self.metadata = open_session(self.path, "denoiser", self.hint, threads)
        self.stride = int(self.metadata["stride"])
        config = json.loads(self.metadata.get("config", "{}"))
        # the images this model reads (models exported before the variance input: three)
        self.inputs = INPUTS + ((VARIANCE,) if config.get("variance") else ())
        # which variance AOV it was trained on with the emission kept out: "reflected" (the image
        # less the emission seen directly, OUT.reflected-variance.exr) or "image" (OUT.variance.exr)
        self.variance_aov = self.metadata.get("variance_aov", "image")
        if self.variance_aov not in ("image", "reflected"):
            raise ValueError(
                f"{self.path}: metadata variance_aov={self.variance_aov!r}, expected 'image' or 'reflected' "
                f"(a damaged or foreign model; {self.hint})"
            )

    def __call__(
        self, color, albedo, normal, tile: int | None = DEFAULT_TILE, emission=None, variance=None
    ) -> np.ndarray:
        """The denoised (H, W, 3) image. Images larger than ``tile`` x ``tile`` are denoised
        in tiles of that size, each read with a margin of ``HALO`` pixels on every side
        and cropped back, so memory stays that of one tile for any image size; tile
        origins are multiples of the stride, so the pooling grid is the whole image's
        (tiled and whole-image outputs agree to float rounding, tested). ``tile=None``:
        the whole image at once. ``emission``: the render's directly seen emission (the
        ``emission`` AOV), filtered out and added back (``split_emission``: lights do not
        bloom); give it whenever the image shows a light. ``variance``: the render's variance
        AOV, needed by a model that reads it (``self.inputs``), unused by one that does not:
        the variance of what is filtered, so with ``emission`` the reflected variance
        (``RenderResult.reflected_variance``) for a model whose ``variance_aov`` is "reflected"."""
        arrays = [sanitize(a, name) for name, a in zip(INPUTS, check_images(color, albedo, normal))]
        var = check_variance(variance, self.inputs, arrays[0].shape)
        arrays[0], emitted = split_emission(arrays[0], emission)
        arrays[0], fireflies = split_fireflies(arrays[0], arrays[1], var)  # outliers stay local
        emitted = emitted + fireflies
        if var is not None:
            arrays.append(var)
        h, w = arrays[0].shape[:2]
        if tile is None or (h <= tile and w <= tile):
            return self._run(arrays) + emitted
        if tile < self.stride or tile % self.stride:
            raise ValueError(f"tile={tile}: expected a positive multiple of the model's stride {self.stride}")
        halo = -(-HALO // self.stride) * self.stride
        out = np.empty((h, w, 3), dtype=np.float32)
        for y0 in range(0, h, tile):
            for x0 in range(0, w, tile):
                ya, xa = max(y0 - halo, 0), max(x0 - halo, 0)  # multiples of the stride
                yb, xb = min(y0 + tile + halo, h), min(x0 + tile + halo, w)
                part = self._run([a[ya:yb, xa:xb] for a in arrays])
                y1, x1 = min(y0 + tile, h), min(x0 + tile, w)
                out[y0:y1, x0:x1] = part[y0 - ya : y1 - ya, x0 - xa : x1 - xa]
        return out + emitted

    def denoise_render(self, result, tile: int | None = DEFAULT_TILE) -> np.ndarray:
        """The denoised (H, W, 3) image of a ``RenderResult``, given the AOVs as this model
        wants them: albedo, normal, the emission kept out, and the variance AOV it was
        trained on (``variance_aov``: the reflected variance or the image's)."""
        reflected = self.variance_aov == "reflected" and result.reflected_variance is not None
        variance = result.reflected_variance if reflected else result.variance
        return self(
            *(x.float().numpy() for x in (result.image, result.albedo, result.normal)),
            tile=tile,
            emission=None if result.emission is None else result.emission.float().numpy(),
            variance=None if variance is None else variance.float().numpy(),
        )

    def _run(self, arrays) -> np.ndarray:
        """One session call on sanitized (h, w, 3) arrays, padded to the stride and cropped."""
        h, w = arrays[0].shape[:2]
        ph, pw = (-h) % self.stride, (-w) % self.stride
        feeds = {}
        for name, a in zip(self.inputs, arrays):
            if ph or pw:
                mode = "reflect" if ph < h and pw < w else "edge"
                a = np.pad(a, ((0, ph), (0, pw), (0, 0)), mode=mode)
            feeds[name] = np.ascontiguousarray(a.transpose(2, 0, 1)[None])
        out = run_session(self.session, feeds, self.path, self.hint)[0]
        return out[0, :, :h, :w].transpose(1, 2, 0)
