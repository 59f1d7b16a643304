import gzip
import hashlib
import http.server
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mcnn import data
from mcnn.data import DatasetError, IDXDatasetSpec, load_dataset, load_idx_dataset, read_idx


def idx_bytes(array: np.ndarray, code: int = 0x08) -> bytes:
    header = bytes([0, 0, code, array.ndim]) + b"".join(int(d).to_bytes(4, "big") for d in array.shape)
    return header + array.astype(data.IDX_DTYPES[code]).tobytes()


def write_split(folder: Path, n_train=20, n_test=8, seed=0, gz=True):
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    blobs = {}
    for prefix, n in (("train", n_train), ("t10k", n_test)):
        images = rng.integers(0, 256, (n, 28, 28), dtype=np.uint8)
        labels = rng.integers(0, 10, n, dtype=np.uint8)
        for kind, arr in (("images-idx3", images), ("labels-idx1", labels)):
            raw = idx_bytes(arr)
            name = f"{prefix}-{kind}-ubyte.gz"
            blob = gzip.compress(raw, mtime=0) if gz else raw
            blobs[name] = gzip.compress(raw, mtime=0)
            (folder / (name if gz else name[:-3])).write_bytes(blob)
    return blobs


@pytest.fixture
def isolated(tmp_path, monkeypatch):
    """No real dataset directories: cache and Debian folder point into tmp_path."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("MCNN_DATA", raising=False)
    monkeypatch.setattr(data, "DEBIAN_DATASETS", tmp_path / "debian")
    return tmp_path


def test_read_idx_raw_and_gzip(tmp_path):
    arr = np.arange(24, dtype=np.int32).reshape(2, 3, 4)
    (tmp_path / "a.idx").write_bytes(idx_bytes(arr, 0x0C))
    (tmp_path / "a.idx.gz").write_bytes(gzip.compress(idx_bytes(arr, 0x0C)))
    np.testing.assert_array_equal(read_idx(tmp_path / "a.idx"), arr)
    np.testing.assert_array_equal(read_idx(tmp_path / "a.idx.gz"), arr)
    f = np.array([1.5, -2.0], dtype=np.float32)
    (tmp_path / "f.idx").write_bytes(idx_bytes(f, 0x0D))
    np.testing.assert_array_equal(read_idx(tmp_path / "f.idx"), f)


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda b: b"\x01\x00" + b[2:], "not an IDX file"),
        (lambda b: b[:2] + b"\x07" + b[3:], "unknown IDX dtype code 0x07"),
        (lambda b: b[:-5], "truncated"),
        (lambda b: b + b"\x00", "trailing bytes"),
        (lambda b: b[:6], "truncated IDX header"),
        (lambda b: b"", "not an IDX file"),
    ],
)
def test_corrupt_idx_names_file_and_problem(tmp_path, mutate, match):
    path = tmp_path / "bad-images-idx3-ubyte"
    path.write_bytes(mutate(idx_bytes(np.zeros((3, 4, 4), np.uint8))))
    with pytest.raises(DatasetError, match=match) as err:
        read_idx(path)
    assert str(path) in str(err.value)


def test_corrupt_gzip(tmp_path):
    path = tmp_path / "x.gz"
    path.write_bytes(gzip.compress(idx_bytes(np.zeros(10, np.uint8)))[:-6])
    with pytest.raises(DatasetError, match="cannot read as IDX"):
        read_idx(path)


def test_image_label_count_mismatch(isolated):
    folder = isolated / "d" / "fashion-mnist"
    write_split(folder)
    (folder / "t10k-labels-idx1-ubyte.gz").write_bytes(gzip.compress(idx_bytes(np.zeros(5, np.uint8))))
    with pytest.raises(DatasetError, match="holds 8 images but .* holds 5 labels"):
        load_dataset("fashion-mnist", data_dir=isolated / "d", download_missing=False)


def test_lookup_order_data_dir_then_env(isolated, monkeypatch):
    write_split(isolated / "first" / "mnist", n_train=11)
    write_split(isolated / "second", n_train=13, gz=False)  # flat, uncompressed
    monkeypatch.setenv("MCNN_DATA", str(isolated / "second"))
    train, test = load_dataset("mnist", data_dir=isolated / "first", download_missing=False)
    assert len(train) == 11 and train.images.shape == (11, 784)
    assert 0.0 <= float(train.images.min()) and float(train.images.max()) <= 1.0
    train, _ = load_dataset("mnist", download_missing=False)
    assert len(train) == 13


def test_missing_without_download_is_clear(isolated):
    with pytest.raises(DatasetError, match="fashion-mnist not found in .*dataset-fashion-mnist"):
        load_dataset("fashion-mnist", download_missing=False)
    with pytest.raises(ValueError, match="dataset='cifar'"):
        load_dataset("cifar")


class _Server:
    def __init__(self, root: Path):
        def handler(*a, **k):
            return http.server.SimpleHTTPRequestHandler(*a, directory=str(root), **k)

        http.server.SimpleHTTPRequestHandler.log_message = lambda *a: None
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_download_from_local_server_verifies_sha256(isolated):
    served = isolated / "www"
    blobs = write_split(served)
    spec = IDXDatasetSpec(
        name="toy", files=data._IDX_FILES, sha256={k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()}
    )
    with _Server(served) as server:
        spec = replace(spec, mirrors=(server.url,))
        train, test = load_idx_dataset(spec)
    assert len(train) == 20 and len(test) == 8
    cached = isolated / "cache" / "mcnn" / "toy"
    assert sorted(p.name for p in cached.iterdir()) == sorted(blobs)  # no temp files left


def test_corrupted_download_is_rejected_and_next_mirror_used(isolated):
    good, bad = isolated / "good", isolated / "bad"
    blobs = write_split(good)
    write_split(bad, seed=99)  # same names, other bytes: a corrupt mirror
    spec = IDXDatasetSpec(
        name="toy", files=data._IDX_FILES, sha256={k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()}
    )
    with _Server(bad) as b:
        with pytest.raises(DatasetError, match="SHA-256 .* does not match"):
            data.download(replace(spec, mirrors=(b.url,)))
        cached = isolated / "cache" / "mcnn" / "toy"
        assert not cached.exists() or not any(cached.iterdir())  # nothing half-written
        with _Server(good) as g:
            paths = data.download(replace(spec, mirrors=(b.url, g.url)))
    assert all(hashlib.sha256(Path(p).read_bytes()).hexdigest() == spec.sha256[k] for k, p in paths.items())


def test_unreachable_mirror_is_clear(isolated):
    spec = IDXDatasetSpec(
        name="toy",
        files=data._IDX_FILES,
        mirrors=("http://127.0.0.1:9/",),
        sha256={f: "0" * 64 for pair in data._IDX_FILES.values() for f in pair},
    )
    with pytest.raises(DatasetError, match="could not download toy file train-images"):
        data.download(spec, timeout=2)


def test_digits():
    train, test = load_dataset("digits")
    assert train.images.shape[1] == 64 and len(train) + len(test) == 1797
    assert float(train.images.max()) <= 1.0


@pytest.mark.slow
def test_real_fashion_mnist_if_installed():
    """The Debian package's files (or a user's copy) load with the published shapes."""
    import pytest

    if data.locate(data.REGISTRY["fashion-mnist"]) is None:
        pytest.skip("Fashion-MNIST not installed (apt-get install dataset-fashion-mnist)")
    train, test = load_dataset("fashion-mnist", download_missing=False)
    assert train.images.shape == (60000, 784) and test.images.shape == (10000, 784)
    assert train.labels.bincount().tolist() == [6000] * 10
    assert abs(float(train.images.mean()) - 0.2860) < 1e-3


def _write_images(folder: Path, images: np.ndarray, code: int) -> None:
    """A split with these train images (IDX dtype ``code``) and otherwise valid files."""
    write_split(folder, gz=False)
    (folder / "train-images-idx3-ubyte").write_bytes(idx_bytes(images, code))
    labels = np.zeros(images.shape[0], np.uint8)
    (folder / "train-labels-idx1-ubyte").write_bytes(idx_bytes(labels))


def test_float_idx_images_are_not_divided_again_and_bad_ones_are_named(isolated):
    spec = replace(data.REGISTRY["fashion-mnist"], sha256={})
    folder = isolated / "d"
    images = np.random.default_rng(0).random((5, 28, 28)).astype(np.float32)
    _write_images(folder, images, 0x0D)
    train_set, _ = load_idx_dataset(spec, folder, download_missing=False)
    np.testing.assert_allclose(train_set.images.numpy(), images.reshape(5, -1))  # not / 255 again
    images[2, 3, 4] = np.nan
    _write_images(folder, images, 0x0D)
    with pytest.raises(DatasetError, match=r"1 image\(s\) hold NaN/Inf \(first at index 2\)"):
        load_idx_dataset(spec, folder, download_missing=False)
    _write_images(folder, np.zeros((0, 28, 28), np.uint8), 0x08)
    with pytest.raises(DatasetError, match="holds no images"):
        load_idx_dataset(spec, folder, download_missing=False)


def test_header_dimensions_past_int64_and_corrupt_gzip_body(tmp_path):
    huge = bytes([0, 0, 0x08, 3]) + b"".join((2**31 - 1).to_bytes(4, "big") for _ in range(3)) + b"\x00" * 16
    (tmp_path / "huge.idx").write_bytes(huge)
    with pytest.raises(DatasetError, match="holds 16"):
        read_idx(tmp_path / "huge.idx")
    body = gzip.compress(idx_bytes(np.zeros((2, 2), np.uint8)))
    (tmp_path / "bad.idx.gz").write_bytes(body[:12] + bytes(b ^ 0xFF for b in body[12:]))
    with pytest.raises(DatasetError, match="cannot read as IDX"):
        read_idx(tmp_path / "bad.idx.gz")
