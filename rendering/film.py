"""Images in and out, tonemapping, and error metrics, in one place.

* HDR images are linear RGB float32 EXR files (OpenEXR; one "RGB" channel group),
  (height, width, 3) arrays, row 0 the top of the picture.
* PNG previews are sRGB-encoded (IEC 61966-2-1 transfer function) after clamping
  the linear values to [0, 1] times ``exposure``.
* Metrics: RMSE, relMSE = mean((x - ref)^2 / (ref^2 + 0.01)) (Rousselle et al. 2011),
  and PSNR/SSIM of the tonemapped images via scikit-image.
Files are written atomically (mcnn.files).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcnn.files import atomic_open


def _array(image) -> np.ndarray:
    a = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"expected an (height, width, 3) RGB image, got shape {a.shape}")
    return a


def write_exr(path, image) -> Path:
    import OpenEXR

    rgb = np.ascontiguousarray(_array(image), dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path = Path(path)
    with atomic_open(path, "wb") as f, OpenEXR.File(header, {"RGB": rgb}) as exr:
        exr.write(f)  # OpenEXR writes to any seekable binary stream
    return path


def read_exr(path) -> np.ndarray:
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such EXR file")
    try:
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            if "RGB" in channels:
                return np.asarray(channels["RGB"].pixels, dtype=np.float32)
            return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], axis=-1)
    except Exception as err:  # OpenEXR raises RuntimeError / KeyError for bad files
        raise ValueError(f"{path}: not a readable RGB EXR file ({err})") from err


def srgb(linear: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """sRGB-encoded values in [0, 1] of linear radiance (clamped); IEC 61966-2-1's curve."""
    x = np.clip(np.nan_to_num(linear * exposure, nan=0.0, posinf=1.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def linear_from_srgb(encoded: np.ndarray) -> np.ndarray:
    """The inverse of ``srgb`` on [0, 1] (exposure 1): linear values of sRGB-encoded ones."""
    x = np.clip(encoded, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def write_png(path, image, exposure: float = 1.0) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rgb8 = np.round(255 * srgb(_array(image), exposure)).astype(np.uint8)
    path = Path(path)
    with atomic_open(path, "wb") as f:
        plt.imsave(f, rgb8, format="png")
    return path


def rmse(image, reference) -> float:
    a, b = _array(image).astype(np.float64), _array(reference).astype(np.float64)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def rel_mse(image, reference) -> float:
    a, b = _array(image).astype(np.float64), _array(reference).astype(np.float64)
    return float(np.mean((a - b) ** 2 / (b**2 + 0.01)))


def psnr(image, reference) -> float:
    from skimage.metrics import peak_signal_noise_ratio

    return float(peak_signal_noise_ratio(srgb(_array(reference)), srgb(_array(image)), data_range=1.0))


def ssim(image, reference) -> float:
    from skimage.metrics import structural_similarity

    return float(
        structural_similarity(srgb(_array(reference)), srgb(_array(image)), channel_axis=2, data_range=1.0)
    )
