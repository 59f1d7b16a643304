"""Datasets: an IDX reader, a registry, local look-up, and a checksummed download.

IDX (LeCun et al., the MNIST file format): two zero bytes, a dtype code, the number
of dimensions d, d big-endian uint32 sizes, then the data in C order, big-endian.
Files may be gzip-compressed (detected by the gzip magic, not the name).

Look-up order for a dataset's files: ``data_dir`` (e.g. ``--data-dir``), the
``MCNN_DATA`` directory, the user cache (``$XDG_CACHE_HOME/mcnn`` or
``~/.cache/mcnn``), and Debian's dataset folder ``/usr/share/datasets``; in each,
``<dir>/<name>/<file>`` and then ``<dir>/<file>``, gzipped or not. When no
complete copy is found and ``download=True``, the files are fetched from the
dataset's mirrors into the cache, verified by SHA-256 while streaming, and moved
into place only when the digest matches (temp file, then rename).
"""

from __future__ import annotations

import gzip
import hashlib
import math
import os
import urllib.error
import urllib.request
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .files import atomic_open, cache_dir

IDX_DTYPES = {
    0x08: np.dtype(">u1"),
    0x09: np.dtype(">i1"),
    0x0B: np.dtype(">i2"),
    0x0C: np.dtype(">i4"),
    0x0D: np.dtype(">f4"),
    0x0E: np.dtype(">f8"),
}
DEBIAN_DATASETS = Path("/usr/share/datasets")


class DatasetError(ValueError):
    """A dataset file is missing, corrupt, or inconsistent."""


def read_idx(path) -> np.ndarray:
    """Read an IDX file (raw or gzip) into an array; validate header and length."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
    except (OSError, EOFError, gzip.BadGzipFile, zlib.error) as err:
        raise DatasetError(f"{path}: cannot read as IDX ({err}); delete it and fetch it again") from err
    if len(raw) < 4 or raw[0] != 0 or raw[1] != 0:
        raise DatasetError(
            f"{path}: not an IDX file (magic {raw[:4].hex() or 'empty'}; expected 0000 followed "
            "by a dtype code and the number of dimensions)"
        )
    code, ndim = raw[2], raw[3]
    if code not in IDX_DTYPES:
        raise DatasetError(
            f"{path}: unknown IDX dtype code 0x{code:02x}; expected one of "
            + ", ".join(f"0x{c:02x}" for c in IDX_DTYPES)
        )
    if ndim == 0:
        raise DatasetError(f"{path}: IDX header declares 0 dimensions")
    header = 4 + 4 * ndim
    if len(raw) < header:
        raise DatasetError(f"{path}: truncated IDX header ({len(raw)} bytes, need {header})")
    dims = tuple(int.from_bytes(raw[4 + 4 * i : 8 + 4 * i], "big") for i in range(ndim))
    dtype = IDX_DTYPES[code]
    expected = math.prod(dims) * dtype.itemsize  # Python ints: no int64 overflow
    found = len(raw) - header
    if found != expected:
        what = "truncated" if found < expected else "trailing bytes"
        raise DatasetError(
            f"{path}: IDX header declares shape {dims} ({expected} data bytes) but the file "
            f"holds {found} ({what}); delete it and fetch it again"
        )
    return np.frombuffer(raw, dtype=dtype, offset=header).reshape(dims).astype(dtype.newbyteorder("="))


@dataclass(frozen=True)
class ArrayDataset:
    """A classification split: images flattened to (N, D) float32 in [0, 1], labels (N,)."""

    images: torch.Tensor  # (N, D) float32
    labels: torch.Tensor  # (N,) int64
    num_classes: int
    name: str
    # the files it was read from, {path: SHA-256} (both splits' files; empty when not from files)
    files: dict = field(default_factory=dict, compare=False)

    def __len__(self) -> int:
        return int(self.labels.shape[0])


@dataclass(frozen=True)
class IDXDatasetSpec:
    """An IDX dataset: file names per split, mirrors and SHA-256 of the published files."""

    name: str
    files: dict  # split -> (images file, labels file)
    mirrors: tuple = ()
    sha256: dict = field(default_factory=dict)  # published (gzipped) file -> hex digest
    num_classes: int = 10


_IDX_FILES = {
    "train": ("train-images-idx3-ubyte.gz", "train-labels-idx1-ubyte.gz"),
    "test": ("t10k-images-idx3-ubyte.gz", "t10k-labels-idx1-ubyte.gz"),
}

REGISTRY = {
    "fashion-mnist": IDXDatasetSpec(
        name="fashion-mnist",
        files=_IDX_FILES,
        mirrors=("http://fashion-mnist.s3-website.eu-central-1.amazonaws.com/",),
        sha256={
            "train-images-idx3-ubyte.gz": "08dc20ab1689590a0bcd66e874647b6ee8464e2d501b5a3f1f78831db19a3fdc",
            "train-labels-idx1-ubyte.gz": "b0197879cbda89f3dc7b894f9fd52b858e68ea4182b6947c9d8c2b67e5f18dcc",
            "t10k-images-idx3-ubyte.gz": "78dcbbfb5a27efaf1b6c1d616caca68560be8766c5bffcb2791df9273a534229",
            "t10k-labels-idx1-ubyte.gz": "42bd18137a62d5998cdeae52bf3a0676ac6b706f5cf8439b47bb5b151ae3dccf",
        },
    ),
    "mnist": IDXDatasetSpec(
        name="mnist",
        files=_IDX_FILES,
        mirrors=(
            "https://ossci-datasets.s3.amazonaws.com/mnist/",
            "https://storage.googleapis.com/cvdf-datasets/mnist/",
        ),
        sha256={
            "train-images-idx3-ubyte.gz": "440fcabf73cc546fa21475e81ea370265605f56be210a4024d2ca8f203523609",
            "train-labels-idx1-ubyte.gz": "3552534a0a558bbed6aed32b30c495cca23d567ec52cac8be1a0730e8010255c",
            "t10k-images-idx3-ubyte.gz": "8d422c7b0a1c1c79245a5bcf07fe86e33eeafee792b84584aec276f5a2dbc4e6",
            "t10k-labels-idx1-ubyte.gz": "f7ae60f92e00ec6debd23a6088c31dbd2371eca3ffa0defaefb259924204aec6",
        },
    ),
}
DATASETS = tuple(REGISTRY) + ("digits",)


def search_dirs(data_dir=None) -> list[Path]:
    """Directories searched for dataset files, in order."""
    if data_dir and not Path(data_dir).is_dir():
        raise DatasetError(
            f"--data-dir {data_dir}: no such directory; give the folder that holds the IDX files, "
            "or leave --data-dir out to search " + ", ".join(str(d) for d in search_dirs())
        )
    dirs = [Path(data_dir)] if data_dir else []
    if os.environ.get("MCNN_DATA"):
        dirs.append(Path(os.environ["MCNN_DATA"]))
    return dirs + [cache_dir(), DEBIAN_DATASETS]


def _find_file(directory: Path, name: str, filename: str) -> Path | None:
    stem = filename[:-3] if filename.endswith(".gz") else filename
    for folder in (directory / name, directory):
        for candidate in (filename, stem):
            if (folder / candidate).is_file():
                return folder / candidate
    return None


def locate(spec: IDXDatasetSpec, data_dir=None) -> dict | None:
    """{published file name: local path} from the first directory holding all files."""
    wanted = [f for pair in spec.files.values() for f in pair]
    for directory in search_dirs(data_dir):
        found = {f: _find_file(directory, spec.name, f) for f in wanted}
        if all(found.values()):
            return found
    return None


def sha256_of(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def download_file(url: str, dest: Path, sha256: str, timeout: float = 30.0) -> Path:
    """Stream ``url`` into ``dest`` atomically; raise DatasetError unless the SHA-256 matches."""
    digest = hashlib.sha256()
    with atomic_open(dest, "wb") as out, urllib.request.urlopen(url, timeout=timeout) as response:
        for block in iter(lambda: response.read(1 << 20), b""):
            digest.update(block)
            out.write(block)
        if digest.hexdigest() != sha256:  # raised inside: the temp file is discarded
            raise DatasetError(
                f"{url}: SHA-256 {digest.hexdigest()} does not match the expected {sha256}; "
                "the download is corrupt or the mirror serves another file"
            )
    return dest


def download(spec: IDXDatasetSpec, directory: Path | None = None, timeout: float = 30.0) -> dict:
    """Fetch every file of ``spec`` from the first mirror that serves it intact."""
    directory = (directory or cache_dir()) / spec.name
    paths, errors = {}, []
    for filename in (f for pair in spec.files.values() for f in pair):
        dest = directory / filename
        if dest.is_file() and sha256_of(dest) == spec.sha256[filename]:
            paths[filename] = dest
            continue
        for mirror in spec.mirrors:
            try:
                paths[filename] = download_file(mirror + filename, dest, spec.sha256[filename], timeout)
                break
            except (OSError, urllib.error.URLError, DatasetError) as err:
                errors.append(f"{mirror}{filename}: {err}")
        else:
            raise DatasetError(f"could not download {spec.name} file {filename}:\n  " + "\n  ".join(errors))
    return paths


def _load_split(spec: IDXDatasetSpec, files: dict, split: str, digests: dict) -> ArrayDataset:
    image_file, label_file = (files[f] for f in spec.files[split])
    images, labels = read_idx(image_file), read_idx(label_file)
    if images.ndim < 2 or labels.ndim != 1:
        raise DatasetError(
            f"{image_file} has shape {images.shape} and {label_file} shape {labels.shape}; "
            "expected images (N, rows, cols) and labels (N,)"
        )
    if images.shape[0] != labels.shape[0]:
        raise DatasetError(
            f"{image_file} holds {images.shape[0]} images but {label_file} holds "
            f"{labels.shape[0]} labels; the two files must come from the same split"
        )
    if labels.size and (labels.min() < 0 or labels.max() >= spec.num_classes):
        raise DatasetError(
            f"{label_file}: labels span [{labels.min()}, {labels.max()}], expected [0, {spec.num_classes})"
        )
    if images.shape[0] == 0:
        raise DatasetError(f"{image_file}: the {split} split holds no images")
    flat = images.reshape(images.shape[0], -1)
    if np.issubdtype(flat.dtype, np.integer):  # 8-bit (or wider) pixels: scale by the uint8 range
        if flat.min() < 0 or flat.max() > 255:
            raise DatasetError(
                f"{image_file}: integer pixels span [{flat.min()}, {flat.max()}], expected [0, 255]"
            )
        x = torch.from_numpy(flat.astype(np.float32) / 255.0)
    else:  # float images are taken as they are, in [0, 1]
        bad = ~np.isfinite(flat).all(axis=1)
        if bad.any():
            raise DatasetError(
                f"{image_file}: {int(bad.sum())} image(s) hold NaN/Inf "
                f"(first at index {int(np.flatnonzero(bad)[0])})"
            )
        if flat.min() < 0 or flat.max() > 1:
            raise DatasetError(
                f"{image_file}: float pixels span [{flat.min():.4g}, {flat.max():.4g}]; expected [0, 1] "
                "(store 8-bit images as ubyte IDX)"
            )
        x = torch.from_numpy(flat.astype(np.float32))
    y = torch.from_numpy(labels.astype(np.int64))
    return ArrayDataset(x, y, spec.num_classes, spec.name, digests)


def load_idx_dataset(spec: IDXDatasetSpec, data_dir=None, download_missing: bool = True):
    """(train, test) ArrayDatasets of an IDX dataset, looked up locally or downloaded."""
    files = locate(spec, data_dir)
    if files is None:
        if not download_missing:
            raise DatasetError(
                f"{spec.name} not found in "
                + ", ".join(str(d) for d in search_dirs(data_dir))
                + "; pass --data-dir, set MCNN_DATA, or allow the download"
                + (" (Debian: apt-get install dataset-fashion-mnist)" if spec.name == "fashion-mnist" else "")
            )
        files = download(spec, Path(data_dir) if data_dir else None)
    digests = {str(Path(path).resolve()): sha256_of(path) for path in files.values()}  # what was read
    return _load_split(spec, files, "train", digests), _load_split(spec, files, "test", digests)


def load_digits_dataset(test_fraction: float = 0.2, seed: int = 0):
    """scikit-learn's 8x8 digits (1797 images, values 0..16) split train/test by a fixed seed."""
    import sklearn
    from sklearn.datasets import load_digits

    bunch = load_digits()
    x = torch.from_numpy(bunch.data.astype(np.float32) / 16.0)
    y = torch.from_numpy(bunch.target.astype(np.int64))
    perm = torch.randperm(len(y), generator=torch.Generator().manual_seed(seed))
    n_test = int(round(test_fraction * len(y)))
    test, train = perm[:n_test], perm[n_test:]
    files = {"sklearn.datasets.load_digits": "scikit-learn " + sklearn.__version__}
    return (
        ArrayDataset(x[train], y[train], 10, "digits", files),
        ArrayDataset(x[test], y[test], 10, "digits", files),
    )


def load_dataset(name: str, data_dir=None, download_missing: bool = True):
    """(train, test) for ``fashion-mnist``, ``mnist`` or ``digits``."""
    if name == "digits":
        return load_digits_dataset()
    if name not in REGISTRY:
        raise ValueError(f"dataset={name!r}: expected one of {', '.join(DATASETS)}")
    return load_idx_dataset(REGISTRY[name], data_dir, download_missing)
