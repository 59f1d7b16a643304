"""A Noise2Noise denoiser built from mcnn layers, exported to and run in ONNX Runtime.

Model: a U-Net of depthwise-separable blocks. Each block is a dense 3x3 depthwise
convolution (spatial mixing, 9 weights per channel) followed by a 1x1 channel-mixing
layer and a ReLU; the 1x1 layers hold almost all weights and are mcnn ``PathLinear``
layers whose connectivity is drawn as Sobol' paths before training ("sparse from
scratch"; ``density`` = paths per dense weight) or plain ``nn.Linear`` (density 1).
Levels are average-pooled by 2 and upsampled (nearest) with skip connections, so
the stride is 2^(levels - 1) and images are padded (reflect) to a multiple of it.

Inputs per pixel: log(1 + radiance) of the noisy render, first-hit albedo and
normal (9 channels), and with ``variance`` a tenth channel that says how noisy the pixel
is: log10(1 + 1e4 r) / 4 of its relative variance r = var / (m^2 + 1e-4), var the
variance AOV of the render (the variance of the pixel's estimate), m the pixel's
mean-of-RGB radiance (``variance_feature``). Output (default, ``kernel=5``): kernel-predicting heads (Bako et
al., SIGGRAPH 2017), one per scale (``scales``, default every level; Vogels et al.,
SIGGRAPH 2018): per pixel, softmax weights over a 5 x 5 neighbourhood, applied to the
noisy radiance demodulated by the albedo, c / (albedo + 0.01), at full resolution
and average-pooled 2x, 4x, ...; a scale compositor blends the filtered scales coarse
to fine (``Denoiser.radiance``) and the albedo is multiplied back, so flat regions
average over up to 80 x 80 pixels while edges keep the fine kernel. Each kernel's logits
are lowered by cross-bilateral distances over the guides (log radiance, albedo, normal;
``guide_distances``) and, with ``noise_guide``, over the radiance in units of its noise,
(m_p - m_q)^2 / (v_p + v_q) from the variance AOV (``noise_distances``), so a kernel
stops at every step the render resolves and narrows as the samples grow. ``kernel=0``
predicts log(1 + radiance) directly, as a residual over the input. Non-finite inputs
are zeroed and radiance is clamped to [0, MAX_RADIANCE] first, so fireflies cannot
produce NaN/Inf. What each choice measured is on the results page (benchmarks/README.md).

Training is in ``rendering.denoise.train``, ONNX export and the ONNX Runtime session
in ``rendering.denoise.export``.
"""

from __future__ import annotations

import math
import warnings
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mcnn.layers import EdgeLinear, PathLinear, dense_weight_of
from mcnn.paths import generate_paths
from mcnn.qmc import derive_seed
from mcnn.quantize import QuantizedLinear
from mcnn.sampling import sample_layer
from mcnn.topology import edges_from_paths

from ..salts import SALT_DENOISER_LAYER

DEMODULATE_EPS = 0.01  # radiance / (albedo + eps) is filtered, then multiplied back
MAX_RADIANCE = 1e6  # inputs are clamped here before log(1 + x)
LOG_MAX = math.log1p(MAX_RADIANCE)
INPUTS = ("color", "albedo", "normal")
VARIANCE = "variance"  # the optional fourth input: the render's variance AOV
VARIANCE_FLOOR = 1e-4  # r = var / (m^2 + floor): a pixel darker than 0.01 counts as 0.01
MAX_VARIANCE = 1e12
GUIDES = ("log radiance", "albedo", "normal")  # the feature groups, in feature order
GUIDE_WEIGHTS = (1.0, 10.0, 4.0)  # their initial cross-bilateral weights (learned)
NOISE_GUIDE_WEIGHT = 0.25  # initial weight of the noise-normalised radiance distance (learned)
NOISE_DISTANCE_MAX = 1e4  # the noise-normalised distance is clamped here (exp(-w d) is 0 beyond)
NOISE_FLOOR = 1e-10  # added to v_p + v_q: noise-free pixels (black, or seen lights) stay finite
INPUT_RANGES = {
    "color": (0.0, MAX_RADIANCE),
    "albedo": (0.0, 1.0),
    "normal": (-1.0, 1.0),
    VARIANCE: (0.0, MAX_VARIANCE),
}
OUTPUT = "denoised"


def default_model_path() -> Path:
    """The small trained model shipped inside the package."""
    return Path(str(resources.files("rendering") / "models" / "denoiser.onnx"))


# -- model ------------------------------------------------------------------------
class Pointwise(nn.Module):
    """A 1x1 convolution as a per-pixel linear layer (nn.Linear, an mcnn EdgeLinear, or any
    layer on the last dimension such as a sampled QuantizedLinear). Measured faster to
    train than a 1x1 ``F.conv2d`` on the dense weight (65 against 95 ms a step, 4 levels,
    16 crops of 48x48, 2 cores), copies included."""

    def __init__(self, layer: nn.Module):
        super().__init__()
        self.layer = layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        y = self.layer(x.permute(0, 2, 3, 1).reshape(-1, c))
        return y.reshape(b, h, w, -1).permute(0, 3, 1, 2)


class SeparableBlock(nn.Module):
    """ReLU(pointwise(depthwise3x3(x)))."""

    def __init__(self, cin: int, cout: int, pointwise: nn.Module, relu: bool = True):
        super().__init__()
        self.depthwise = nn.Conv2d(cin, cin, 3, padding=1, groups=cin)
        self.pointwise = Pointwise(pointwise)
        self.relu = relu

    def forward(self, x):
        y = self.pointwise(self.depthwise(x))
        return F.relu(y) if self.relu else y


def sanitize(x, name: str):
    """``x`` (torch or numpy) made finite and clamped to the range of input ``name``.

    NaN becomes 0 and +-Inf the range's ends (``INPUT_RANGES``): what the network,
    its ONNX graph and its training targets all see in place of non-finite values.
    """
    lo, hi = INPUT_RANGES[name]
    if isinstance(x, torch.Tensor):
        return torch.nan_to_num(x, nan=0.0, posinf=hi, neginf=lo).clamp(lo, hi)
    return np.clip(np.nan_to_num(x, nan=0.0, posinf=hi, neginf=lo), lo, hi)


def features(
    color: torch.Tensor, albedo: torch.Tensor, normal: torch.Tensor, variance: torch.Tensor | None = None
) -> torch.Tensor:
    """(N, 9, H, W) network input: log(1 + clamped radiance), albedo, normal; with
    ``variance`` (N, 1, H, W), (N, 10, H, W): the tenth channel ``variance_feature``."""
    color, albedo, normal = (sanitize(x, n) for x, n in zip((color, albedo, normal), INPUTS))
    groups = [torch.log1p(color), albedo, normal]
    if variance is not None:
        groups.append(variance_feature(color, sanitize(variance, VARIANCE)))
    return torch.cat(groups, dim=1)


def variance_feature(color: torch.Tensor, variance: torch.Tensor) -> torch.Tensor:
    """(N, 1, H, W) log10(1 + 1e4 r) / 4, r = var / (m^2 + 1e-4) the relative variance of the
    pixel's estimate (m its mean-of-RGB radiance): 0.075 at r = 1e-4, 0.5 at r = 0.01,
    1 at r = 1 (a pixel whose noise is its own size); the log spreads the range from a
    256-spp to a 1-spp render, r falling as 1 / spp, over a fixed scale. ``variance``
    (N, 1, H, W) is the variance AOV (``RenderResult.variance``), ``color`` the sanitized
    (N, 3, H, W) radiance it belongs to."""
    m = color.mean(1, keepdim=True)
    r = variance / (m * m + VARIANCE_FLOOR)
    return torch.log1p(1e4 * r) / (4 * math.log(10.0))


class Denoiser(nn.Module):
    """Separable U-Net over (color, albedo, normal); see the module docstring."""

    def __init__(
        self,
        widths=(32, 48, 64, 80),
        density: float = 0.5,
        seed: int = 0,
        kernel: int = 5,
        demodulate: bool = True,
        scales: int = 0,
        guided: bool = True,
        variance: bool = False,
        noise_guide: bool = False,
    ):
        super().__init__()
        self.variance = bool(variance)
        if noise_guide and not (variance and guided and kernel):
            raise ValueError(
                "noise_guide=True needs variance=True, guided=True and a kernel > 0: the "
                "noise-normalised distance is a cross-bilateral term over the variance AOV"
            )
        self.noise_guide = bool(noise_guide)
        if kernel < 0 or kernel % 2 == 0 and kernel != 0:
            raise ValueError(f"kernel={kernel}: expected 0 (direct prediction) or an odd size >= 1")
        self.kernel = int(kernel)
        self.demodulate = bool(demodulate)
        widths = tuple(int(w) for w in widths)
        if len(widths) < 1 or min(widths) < 1:
            raise ValueError(f"widths={widths}: need at least one level of width >= 1")
        scales = int(scales) or (len(widths) if kernel else 1)  # 0: every level
        if not 1 <= scales <= len(widths) or (scales > 1 and not kernel):
            raise ValueError(
                f"scales={scales}: expected 1 to {len(widths)} (the U-Net's levels), and a kernel > 0 "
                "when above 1 (scales combine predicted kernels)"
            )
        self.scales = int(scales)
        self.guided = bool(guided) and self.kernel > 0
        if not 0 < density <= 1:
            raise ValueError(f"density={density}: paths per dense weight must be in (0, 1]")
        self.widths, self.density, self.seed = widths, float(density), int(seed)
        self._made = 0
        enc, dec = [], []
        cin = self.in_channels
        for w in widths:
            enc.append(
                nn.Sequential(
                    SeparableBlock(cin, w, self._pointwise(cin, w)),
                    SeparableBlock(w, w, self._pointwise(w, w)),
                )
            )
            cin = w
        for lvl in reversed(range(len(widths) - 1)):
            a = widths[lvl + 1] + widths[lvl]
            dec.append(
                nn.Sequential(
                    SeparableBlock(a, widths[lvl], self._pointwise(a, widths[lvl])),
                    SeparableBlock(widths[lvl], widths[lvl], self._pointwise(widths[lvl], widths[lvl])),
                )
            )
        self.encoder, self.decoder = nn.ModuleList(enc), nn.ModuleList(dec)
        # one dense head per scale (every output needs every feature): k^2 kernel logits, and
        # below the coarsest scale two more, the logits of the compositor's alpha and beta
        outputs = [
            self.kernel**2 + 2 * (lvl < self.scales - 1) if self.kernel else 3 for lvl in range(self.scales)
        ]
        self.heads = nn.ModuleList(Pointwise(nn.Linear(widths[lvl], n)) for lvl, n in enumerate(outputs))
        with torch.no_grad():
            for head in self.heads:
                head.layer.weight.mul_(0.1)
                head.layer.bias.zero_()
        # log-weights of the cross-bilateral terms per scale, starting at w = 1, 10, 4 for
        # log radiance, albedo, normal (an albedo step of 0.3 or a 60-degree crease: e^-2.7, e^-4)
        # (with ``noise_guide`` a fourth weight, of the noise-normalised radiance distance)
        initial = GUIDE_WEIGHTS + ((NOISE_GUIDE_WEIGHT,) if self.noise_guide else ())
        initial = torch.log(torch.tensor(initial)).repeat(self.scales, 1)
        self.guide_log_weights = nn.Parameter(initial) if self.guided else None

    @property
    def stride(self) -> int:
        return 2 ** (len(self.widths) - 1)

    @property
    def inputs(self) -> tuple[str, ...]:
        """The images the model reads: color, albedo, normal [, variance]."""
        return INPUTS + ((VARIANCE,) if self.variance else ())

    @property
    def in_channels(self) -> int:
        return 9 + self.variance

    def _pointwise(self, cin: int, cout: int) -> nn.Module:
        """nn.Linear at density 1, else a PathLinear over Sobol' paths (seeded per layer)."""
        self._made += 1
        seed = derive_seed(self.seed, SALT_DENOISER_LAYER, self._made)
        generator = torch.Generator().manual_seed(seed)
        if self.density >= 1:
            layer = nn.Linear(cin, cout)
            return layer
        paths = generate_paths(
            (cin, cout),
            max(cin, cout, math.ceil(self.density * cin * cout)),
            walk="sobol",
            seed=seed,
        )
        return PathLinear(cin, cout, edges_from_paths(paths)[0], generator=generator)

    def forward(self, feat: torch.Tensor) -> list[torch.Tensor]:
        """(N, 9 or 10, H, W) features (H, W multiples of the stride) -> the heads' outputs, finest
        scale first: (N, k^2 [+ 2], H / 2^l, W / 2^l) kernel logits [and the compositor's
        alpha and beta logits] per scale l, or for kernel=0 one (N, 3, H, W) log(1 + radiance)."""
        if feat.shape[1] != self.in_channels:
            raise ValueError(
                f"features of {feat.shape[1]} channels; this model reads {self.in_channels} "
                f"({', '.join(self.inputs)})"
            )
        skips, x = [], feat
        for lvl, block in enumerate(self.encoder):
            if lvl:
                x = F.avg_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        by_level = {len(self.widths) - 1: x}
        for i, block in enumerate(self.decoder):
            lvl = len(self.widths) - 2 - i
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            x = block(torch.cat([x, skips[lvl]], dim=1))
            by_level[lvl] = x
        outs = [head(by_level[lvl]) for lvl, head in enumerate(self.heads)]
        if not self.kernel:
            return [outs[0] + feat[:, :3]]
        return outs

    def radiance(self, feat: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) denoised linear radiance from features (H, W multiples of the stride).

        kernel > 0: kernel-predicting outputs (Bako et al., "Kernel-predicting
        convolutional networks for denoising Monte Carlo renderings", SIGGRAPH 2017): per
        pixel, softmax weights over its k x k neighbourhood applied to the noisy radiance
        demodulated by the albedo, c / (albedo + eps), edges replicated. With ``scales`` S > 1
        (after Vogels et al., "Denoising with kernel prediction and asymmetric loss functions",
        SIGGRAPH 2018) the same is done at S resolutions, the demodulated radiance
        average-pooled by 2 per scale, and the filtered images f_l are combined coarse to
        fine by the scale compositor

            o_l = (1 - alpha_l) L f_l + alpha_l U o_{l+1} + (1 - beta_l) H f_l,

        U bilinear 2x upsampling, L = U D the low band (D the 2x2 average), H = 1 - L the
        high band, alpha_l and beta_l per-pixel sigmoids of the head. alpha swaps the fine
        filter's low band for the coarse result (Vogels et al.'s compositor, beta = 0);
        beta drops the fine high band too, so flat regions can average over up to
        k 2^(S-1) pixels while edges keep the fine kernel. The result is multiplied back by
        the albedo (and, being no longer a convex combination when S > 1, clamped at 0).
        kernel = 0: direct prediction of log(1 + radiance)."""
        outs = self(feat)
        if not self.kernel:
            return torch.expm1(outs[0].clamp(max=LOG_MAX)).clamp(min=0)
        albedo = feat[:, 3:6] + DEMODULATE_EPS if self.demodulate else 1.0
        # the clamped, finite input; the cross-bilateral guides are radiance, albedo and normal
        color = torch.expm1(feat[:, :3])
        colors, guides = [color / albedo], [feat[:, :9]]
        if self.noise_guide:  # the mean-of-RGB radiance and its estimate's variance, per scale
            means, noises = [color.mean(1, keepdim=True)], [variance_of_feature(color, feat[:, 9:10])]
        for _ in range(1, self.scales):
            colors.append(F.avg_pool2d(colors[-1], 2))
            guides.append(F.avg_pool2d(guides[-1], 2))
            if self.noise_guide:  # the mean of 4 independent pixels: a quarter of their mean variance
                means.append(F.avg_pool2d(means[-1], 2))
                noises.append(F.avg_pool2d(noises[-1], 2) / 4)
        k2, result = self.kernel**2, None
        for lvl in reversed(range(self.scales)):
            logits = outs[lvl][:, :k2]
            if self.guided:
                weights = self.guide_weights(lvl)
                logits = logits - guide_distances(guides[lvl], weights[: len(GUIDES)], self.kernel)
                if self.noise_guide:
                    logits = logits - weights[len(GUIDES)] * noise_distances(
                        means[lvl], noises[lvl], self.kernel
                    )
            filtered = apply_kernel(colors[lvl], logits, self.kernel)
            if result is not None:
                alpha, beta = torch.sigmoid(outs[lvl][:, k2 : k2 + 1]), torch.sigmoid(outs[lvl][:, k2 + 1 :])
                low = upsample(F.avg_pool2d(filtered, 2))
                filtered = low + alpha * (upsample(result) - low) + (1 - beta) * (filtered - low)
            result = filtered
        out = result * albedo
        return out.clamp(min=0) if self.scales > 1 else out

    def guide_weights(self, lvl: int) -> torch.Tensor:
        """(3,) weights of scale ``lvl``'s cross-bilateral term, one per guide group (``GUIDES``),
        and with ``noise_guide`` a fourth, of the noise-normalised distance (``noise_distances``)."""
        return torch.exp(self.guide_log_weights[lvl])

    def pointwise_layers(self) -> list[nn.Module]:
        return [m.layer for m in self.modules() if isinstance(m, Pointwise)]

    def stats(self) -> dict:
        layers = self.pointwise_layers()
        nnz = sum(int((dense_weight_of(l) != 0).sum()) for l in layers)
        dense = sum(l.in_features * l.out_features for l in layers)
        params = sum(p.numel() for p in self.parameters())
        return {
            "pointwise_nnz": nnz,
            "pointwise_dense": dense,
            "pointwise_density": nnz / dense,
            "parameters": params,
            "stride": self.stride,
        }

    def config(self) -> dict:
        return {
            "widths": list(self.widths),
            "density": self.density,
            "seed": self.seed,
            "kernel": self.kernel,
            "demodulate": self.demodulate,
            "scales": self.scales,
            "guided": self.guided,
            "variance": self.variance,
            "noise_guide": self.noise_guide,
        }


def apply_kernel(color: torch.Tensor, logits: torch.Tensor, k: int) -> torch.Tensor:
    """sum_i softmax(logits)_i * color shifted by offset i of the k x k window (edges
    replicated, which works at any size, down to the 1 x 1 coarsest scale of a tiny image)."""
    (n, _, h, w), r = color.shape, k // 2
    weights = torch.softmax(logits, dim=1)  # (N, k^2, H, W)
    patches = F.unfold(F.pad(color, (r,) * 4, mode="replicate"), k)
    return (patches.view(n, 3, k * k, h, w) * weights[:, None]).sum(2)


def guide_distances(guides: torch.Tensor, weights: torch.Tensor, k: int) -> torch.Tensor:
    """(N, k^2, H, W) d_i(p) = sum_g w_g |G_g(p) - G_g(p + o_i)|^2 over the k x k offsets o_i
    and the guide groups g (``GUIDES``, 3 channels each; edges replicated): the
    cross-bilateral term subtracted from the kernel logits, so a neighbour across a
    radiance, albedo or normal edge gets exp(-d) less weight before the network says
    anything (the joint bilateral filter's range kernel, Eisemann and Durand 2004, with
    learned weights w)."""
    (n, c, h, w), r = guides.shape, k // 2
    with torch.no_grad():  # the guides are inputs: only the weights learn
        shifted = F.unfold(F.pad(guides, (r,) * 4, mode="replicate"), k).view(n, c, k * k, h, w)
        squared = ((shifted - guides[:, :, None]) ** 2).view(n, len(GUIDES), c // len(GUIDES), k * k, h, w)
        per_group = squared.sum(2)  # (N, groups, k^2, H, W)
    return torch.einsum("ngkhw,g->nkhw", per_group, weights)


def variance_of_feature(color: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
    """(N, 1, H, W) the variance AOV back from its feature (``variance_feature`` inverted):
    var = (10^(4 phi) - 1) 1e-4 (m^2 + floor), m the mean of ``color``'s channels."""
    m = color.mean(1, keepdim=True)
    return torch.expm1(feature * (4 * math.log(10.0))) * 1e-4 * (m * m + VARIANCE_FLOOR)


def noise_distances(mean: torch.Tensor, variance: torch.Tensor, k: int) -> torch.Tensor:
    """(N, k^2, H, W) d_i(p) = min((m_p - m_q)^2 / (v_p + v_q + floor), 1e4), q = p + o_i over the
    k x k offsets (edges replicated): the squared difference of two pixels' mean-of-RGB
    radiance in units of its standard deviation (m the pixel's estimate, v its variance,
    the variance AOV), the colour distance of Rousselle, Manzi and Zwicker, "Robust
    denoising using feature and color information" (Pacific Graphics 2013). About 1 where
    two pixels differ by their noise only, so a kernel stops at any step the render
    resolves, the sooner the more samples it has: what lets the filter narrow with spp."""
    (n, _, h, w), r = mean.shape, k // 2
    with torch.no_grad():
        pad = (r,) * 4
        m = F.unfold(F.pad(mean, pad, mode="replicate"), k).view(n, k * k, h, w)
        v = F.unfold(F.pad(variance, pad, mode="replicate"), k).view(n, k * k, h, w)
        d = (m - mean) ** 2 / (v + variance + NOISE_FLOOR)
        return d.clamp(max=NOISE_DISTANCE_MAX)


def upsample(x: torch.Tensor) -> torch.Tensor:
    """Bilinear 2x upsampling (half-pixel centres, edges clamped: ONNX Resize linear)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)


def pad_to_stride(x: torch.Tensor, stride: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """Reflect-pad (N, C, H, W) on the bottom/right to multiples of ``stride``."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % stride, (-w) % stride
    if ph or pw:
        mode = "reflect" if ph < h and pw < w else "replicate"
        x = F.pad(x, (0, pw, 0, ph), mode=mode)
    return x, (h, w)


def repair_nonfinite(a: np.ndarray, name: str) -> np.ndarray:
    """``a`` (H, W, 3) with every pixel that holds a NaN or Inf replaced by the mean of its
    finite 3x3 neighbours (0 where it has none), named in a RuntimeWarning. The repair is
    local: a bad pixel clamped to the input's range instead (an Inf radiance to its
    maximum) would be spread by the kernels into every pixel they reach."""
    bad = ~np.isfinite(a).all(axis=-1)  # (H, W)
    if not bad.any():
        return a
    h, w = bad.shape
    good = (~bad).astype(np.float32)
    clean = np.where(bad[..., None], 0.0, a).astype(np.float32)

    def box(x):  # 3x3 sums, zero outside the image
        pad = np.pad(x, [(1, 1), (1, 1)] + [(0, 0)] * (x.ndim - 2))
        return sum(pad[i : i + h, j : j + w] for i in range(3) for j in range(3))

    total, count = box(clean * good[..., None]), box(good)
    clean[bad] = total[bad] / np.maximum(count[bad], 1.0)[:, None]
    row, col = np.argwhere(bad)[0]
    warnings.warn(
        f"{name}: {int(bad.sum())} NaN/Inf pixels (the first at row {row}, column {col}) replaced by "
        "the mean of their finite neighbours",
        RuntimeWarning,
        stacklevel=3,
    )
    return clean


def check_images(color, albedo, normal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) float32 arrays, or a ValueError naming the mismatch and the fix."""
    arrays = []
    for name, a in zip(INPUTS, (color, albedo, normal)):
        a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
        if a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(
                f"{name}: expected an (height, width, 3) RGB image, got shape {a.shape}; "
                "write the AOVs with `mcnn-render render --aovs`"
            )
        if a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(f"{name}: empty image of shape {a.shape}")
        arrays.append(repair_nonfinite(a.astype(np.float32, copy=False), name))
    shapes = {n: a.shape for n, a in zip(INPUTS, arrays)}
    if len(set(shapes.values())) != 1:
        raise ValueError(
            f"image sizes differ: {shapes}; color, albedo and normal must come from the same render"
        )
    return tuple(arrays)


def split_emission(color: np.ndarray, emission) -> tuple[np.ndarray, np.ndarray]:
    """(color without the emission seen directly, that emission), both (H, W, 3) float32.

    A light seen directly is exact in every sample (no noise to remove) and hundreds of
    times brighter than what it lights: filtered with its neighbours, its radiance
    blooms into them and its own pixels darken (the shipped model made the Cornell box's
    linear RMSE 2.3x worse so, 0.0248 -> 0.0581 at 512x512, 16 spp, the light's 1538
    pixels 0.125 -> 0.736). So the denoiser filters color - emission (the
    ``emission`` AOV of ``mcnn-render render --aovs``) and adds the emission back
    unfiltered, as production renderers keep emission passes out of their denoisers.
    ``emission=None``: zero (the image is filtered whole)."""
    if emission is None:
        return color, np.zeros_like(color)
    e = emission.detach().cpu().numpy() if isinstance(emission, torch.Tensor) else np.asarray(emission)
    if e.shape != color.shape:
        raise ValueError(
            f"emission: shape {e.shape}, expected the color's {color.shape}: the emission AOV of the same "
            "render (mcnn-render render --aovs writes OUT.emission.exr)"
        )
    e = sanitize(repair_nonfinite(e.astype(np.float32, copy=False), "emission"), "color")
    return np.maximum(color - e, 0.0), e


FIREFLY_FACTOR = 1000.0  # a pixel this many times brighter than its neighbourhood stands out
FIREFLY_WINDOW = 5  # the neighbourhood: the pixels of a 5 x 5 window (its median)
FIREFLY_CONFIDENCE = 4.0  # ... and is no noise when its value exceeds this many standard errors


def split_fireflies(color: np.ndarray, albedo: np.ndarray, variance) -> tuple[np.ndarray, np.ndarray]:
    """(color with its outliers cut down, what was cut), both (H, W, 3) float32.

    The filter reads the demodulated radiance d = c / (albedo + eps). A pixel whose d
    exceeds tau = ``FIREFLY_FACTOR`` x max(the median of its ``FIREFLY_WINDOW`` x
    ``FIREFLY_WINDOW`` window, the image's mean with its brightest 1 % clipped) in some channel would
    spread its energy over every pixel whose kernel reaches it, and its size into the
    features that predict the kernels (one pixel set to 1e6 changed 631 of 4096 pixels
    of a 64 x 64 render, by up to 8.2 more than 4 pixels away). Where such a pixel is
    also sure of its own value, its mean of RGB above ``FIREFLY_CONFIDENCE`` standard
    errors (the square root of ``variance``, the variance AOV of what is filtered), it is
    no sampling noise but a feature or an outlier the render did not make (a pixel
    written over, a glint its samples all saw): d is clamped to tau before filtering and
    the excess (d - tau) (albedo + eps) is added back at its own pixel afterwards, as
    ``split_emission`` keeps the lights apart, so it stays where it is and the image's
    sum is kept. A rare path's spike (a standard error as large as the pixel's value)
    is noise and is filtered as before: clamping those cost 1.4 dB on the occluded
    scene at 16 spp. ``variance=None`` (a model without the AOV): nothing is split."""
    none = (color, np.zeros_like(color))
    if variance is None or not color.size:
        return none
    scale = albedo + DEMODULATE_EPS
    d = color / scale
    peak = np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2])  # (H, W); faster than max(axis=2)
    # the floor: the image's mean with its brightest 1 % cut to their threshold (a firefly moves it not)
    floor = float(np.minimum(peak, np.percentile(peak, 99)).mean())
    mean = (color[..., 0] + color[..., 1] + color[..., 2]) / 3
    sure = mean > FIREFLY_CONFIDENCE * np.sqrt(np.maximum(variance[..., 0], 0.0))
    ys, xs = np.nonzero(sure & (peak > FIREFLY_FACTOR * floor))  # tau >= the factor x the floor
    if not ys.size:
        return none
    r = FIREFLY_WINDOW // 2
    padded = np.pad(peak, r, mode="edge")
    offsets = np.arange(FIREFLY_WINDOW)
    windows = padded[ys[:, None, None] + offsets[:, None], xs[:, None, None] + offsets]  # (k, 5, 5)
    tau = FIREFLY_FACTOR * np.maximum(np.median(windows.reshape(ys.size, -1), axis=1), floor)
    excess = np.zeros_like(color)
    excess[ys, xs] = np.maximum(d[ys, xs] - tau[:, None], 0.0) * scale[ys, xs]
    if not excess.any():
        return none
    return (color - excess).astype(np.float32), excess


def check_variance(variance, inputs, shape) -> np.ndarray | None:
    """The variance AOV as an (H, W, 1) float32 array for a model that reads ``inputs``
    (None for one that does not: it is not used), or a ValueError naming the fix. (H, W),
    (H, W, 1) and (H, W, 3) images are taken (three channels averaged: the AOV of
    ``mcnn-render render --aovs`` holds the same value in each)."""
    if VARIANCE not in inputs:
        return None
    if variance is None:
        raise ValueError(
            "this denoiser reads the render's variance AOV (it was trained with it): give "
            "OUT.variance.exr of `mcnn-render render --aovs` (--variance), or use a model without it"
        )
    v = variance.detach().cpu().numpy() if isinstance(variance, torch.Tensor) else np.asarray(variance)
    v = v[..., None] if v.ndim == 2 else v
    if v.ndim != 3 or v.shape[:2] != tuple(shape[:2]) or v.shape[2] not in (1, 3):
        raise ValueError(
            f"variance: shape {v.shape}, expected ({shape[0]}, {shape[1]}) with 1 or 3 channels: the "
            "variance AOV of the same render (mcnn-render render --aovs writes OUT.variance.exr)"
        )
    v = repair_nonfinite(v.astype(np.float32, copy=False), VARIANCE)  # any channel count
    return sanitize(v.mean(-1, keepdims=True), VARIANCE)


@torch.no_grad()
def denoise_torch(model: Denoiser, color, albedo, normal, emission=None, variance=None) -> np.ndarray:
    """Denoise (H, W, 3) images with the torch model (the reference for ONNX parity);
    ``emission``: the directly seen emission, kept out of the filter (``split_emission``);
    ``variance``: the render's variance AOV, for a model that reads it (``check_variance``)."""
    model.eval()
    color, albedo, normal = check_images(color, albedo, normal)
    var = check_variance(variance, model.inputs, color.shape)
    color, emitted = split_emission(sanitize(color, "color"), emission)
    c, a, n = (
        torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1)[None] for x in (color, albedo, normal)
    )
    v = None if var is None else torch.from_numpy(np.ascontiguousarray(var)).permute(2, 0, 1)[None]
    feat, (h, w) = pad_to_stride(features(c, a, n, v), model.stride)
    return model.radiance(feat)[0, :, :h, :w].permute(1, 2, 0).numpy() + emitted


def sample_weights(
    model: Denoiser, samples_per_neuron: int = 0, sampler: str = "stratified", seed: int = 0
) -> Denoiser:
    """A copy whose path-sparse 1x1 layers hold integer weights drawn by weight-proportional
    sampling (mcnn.sampling.sample_layer; one scale per output channel, mcnn
    QuantizedLinear). ``samples_per_neuron`` N per output channel (0: the layer's fan-in).
    A weight drawn once is +-scale (ternary), m times m * scale; with N = fan-in about a
    third of the kept levels are +-1 on the shipped model (``level_stats``)."""
    import copy

    out = copy.deepcopy(model)
    for index, module in enumerate(m for m in out.modules() if isinstance(m, Pointwise)):
        if isinstance(module.layer, EdgeLinear):
            layer = module.layer
            weight = layer.sparse_weight()  # the stored weights only
            n = samples_per_neuron or layer.in_features
            budget = torch.full((weight.shape[0],), int(n), dtype=torch.int64)
            sampled = sample_layer(weight, budget, sampler, seed, index)
            module.layer = QuantizedLinear.from_sampled(sampled, layer.bias)
    return out


def level_stats(model: Denoiser) -> dict:
    """Integer levels of a sampled model: share of +-1 levels, largest |level|, bits."""
    levels = [l.levels.long() for l in model.pointwise_layers() if isinstance(l, QuantizedLinear)]
    if not levels:
        return {}
    lv = torch.cat(levels).abs()
    return {
        "unit_level_fraction": float((lv == 1).float().mean()),
        "max_level": int(lv.max()),
        "bits_per_level": math.ceil(math.log2(2 * int(lv.max()) + 1)),
    }
