"""The Noise2Noise denoiser: a U-Net whose 1x1 layers are mcnn path layers.

* ``model``: the network (``Denoiser``), its input features and torch inference;
* ``data``: training views rendered by the tracer (noisy pairs, AOVs, clean targets);
* ``train``: ``DenoiserConfig`` and relative-L2 training, Noise2Noise or clean targets;
* ``export``: the ONNX graph and ``OnnxDenoiser``, an ONNX Runtime session.

The held-out comparison with NL-means and OIDN is ``rendering.bench.denoise``.
"""

from .export import OnnxDenoiser, export_denoiser
from .model import Denoiser, default_model_path, denoise_torch
from .train import DenoiserConfig, train_denoiser

__all__ = [
    "Denoiser",
    "DenoiserConfig",
    "OnnxDenoiser",
    "default_model_path",
    "denoise_torch",
    "export_denoiser",
    "train_denoiser",
]
