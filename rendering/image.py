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


def write_exr(path, image, alpha=None) -> Path:
    """Linear float32 RGB (or RGBA with ``alpha`` (H, W)) as a ZIP-compressed EXR, atomically.

    Refuses non-finite pixels (NaN, or values past float32's range such as 1e39), so
    no file ever holds a pixel a viewer or a denoiser cannot use.
    """
    import OpenEXR

    rgb = _array(image)
    with np.errstate(over="ignore"):  # values past float32's range become inf: reported below
        bad = ~np.isfinite(rgb.astype(np.float32)).all(axis=-1)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{path}: {int(bad.sum())} pixel(s) are not finite in float32 (first at row {row}, "
            f"column {col}); EXR files hold float32: check the scene's emission (at most 3.4e38) "
            "or the input"
        )
    pixels = np.ascontiguousarray(rgb, dtype=np.float32)
    if alpha is not None:
        pixels = np.ascontiguousarray(np.concatenate([pixels, np.asarray(alpha, np.float32)[..., None]], -1))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path = Path(path)
    with (
        atomic_open(path, "wb") as f,
        OpenEXR.File(header, {"RGBA" if alpha is not None else "RGB": pixels}) as exr,
    ):
        exr.write(f)  # OpenEXR writes to any seekable binary stream
    return path


def read_exr(path, with_alpha: bool = False, finite: bool = True):
    """(H, W, 3) float32 RGB of an RGB or RGBA EXR; with ``with_alpha``, (rgb, alpha or None).

    A single-channel (Y) or otherwise non-RGB file is a clear error naming its channels.
    ``finite``: a NaN or Inf value is an error naming how many and the first pixel (the
    renderer never writes them; a damaged file or another program's may); False reads
    them as they are (the denoiser repairs such pixels itself).
    """
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such EXR file")
    try:
        with OpenEXR.File(str(path)) as exr:
            channels = {k: np.asarray(v.pixels, dtype=np.float32) for k, v in exr.channels().items()}
    except Exception as err:  # OpenEXR raises RuntimeError / KeyError for bad files
        raise ValueError(f"{path}: not a readable EXR file ({err})") from err
    alpha = None
    if "RGBA" in channels:
        rgb, alpha = channels["RGBA"][..., :3], channels["RGBA"][..., 3]
    elif "RGB" in channels:
        rgb = channels["RGB"]
    elif all(c in channels for c in "RGB"):
        rgb, alpha = np.stack([channels[c] for c in "RGB"], axis=-1), channels.get("A")
    else:
        raise ValueError(
            f"{path}: an EXR with channels {', '.join(sorted(channels))}, not RGB; "
            "a single-channel (Y) image has no colour to denoise: convert it to RGB"
        )
    rgb = np.ascontiguousarray(rgb)
    if finite:
        for name, values in (("RGB", rgb), ("alpha", alpha)):
            bad = None if values is None else ~np.isfinite(values)
            if bad is not None and bad.any():
                row, col = np.argwhere(bad)[0][:2]
                raise ValueError(f"{path}: {int(bad.sum())} NaN/Inf {name} values, the first at row {row}, "
                                 f"column {col}; read it with finite=False to keep them")  # fmt: skip
    return (rgb, alpha) if with_alpha else rgb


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
