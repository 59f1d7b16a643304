"""Where mcnn keeps files and how it writes them.

Every write is atomic: a temp file beside the target, fsync, then a rename over it,
so a reader (or a crash) sees either the old file or the new one, never half of one.
Files get the usual permissions (0666 less the umask), not mkstemp's 0600.
"""

from __future__ import annotations

import csv
import fcntl
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

LOCK_NAME = ".mcnn.lock"


class OutputDirError(ValueError):
    """An output directory that cannot be used as asked (exists, is a file, is busy)."""


def check_output_dir(path, product: str, *, resume: bool = False, overwrite: bool = False) -> Path:
    """Validate ``path`` as an output directory before any work starts; create it.

    Refuses a path that is a file or lies under one, a directory that cannot be
    created, and one that already holds ``product`` from an earlier run unless the
    caller resumes it or asked to overwrite it.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputDirError(f"--out {path}: is a file, not a directory; choose a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputDirError(
            f"--out {path}: cannot create the directory ({err.strerror}); choose another"
        ) from None
    if (path / product).exists() and not (resume or overwrite):
        raise OutputDirError(
            f"--out {path} already holds {product} from an earlier run; pass --resume to continue "
            "it, --overwrite to replace it, or choose another --out"
        )
    return path


@contextmanager
def locked_output_dir(path):
    """Hold an exclusive lock on an output directory while a run writes into it.

    A second run on the same directory fails at once with a clear error instead of
    both exiting 0 with one result lost. The lock (``flock`` on ``.mcnn.lock``) is
    released when the block ends, however it ends, and by the OS if the process dies.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    with open(path / LOCK_NAME, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputDirError(
                f"--out {path} is in use by another mcnn run (lock {path / LOCK_NAME}); "
                "wait for it to finish or choose another --out"
            ) from None
        try:
            yield path
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@contextmanager
def locked_output_file(path, overwrite: bool = False):
    """Hold an exclusive lock on an output file's name while a run writes it and its
    companions (``.png``, ``.json``, ...): an existing file is refused unless ``overwrite``,
    and a second run on the same name fails at once (``flock`` on ``.NAME.lock`` beside
    it), instead of both exiting 0 with one result lost."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputDirError(f"--out {path}: exists; pass --overwrite to replace it, or choose another --out")
    path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = path.with_name(f".{path.name}.lock")
    with open(lock_path, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputDirError(
                f"--out {path} is being written by another run (lock {lock_path}); wait for it to finish "
                "or choose another --out"
            ) from None
        try:
            yield path
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def load_torch_file(path, what: str, hint: str = ""):
    """``torch.load(path, weights_only=True)``: tensors and plain containers only, so a file
    cannot run code. A damaged or foreign file is a ValueError naming it and the error's
    kind, never torch's own message (which advises ``weights_only=False``, i.e. running
    whatever the file holds)."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for a damaged file
        raise ValueError(
            f"{path}: not a readable {what} ({type(err).__name__}: a damaged file, or not one of mcnn's)"
            + (f"; {hint}" if hint else "")
        ) from None


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/mcnn`` or ``~/.cache/mcnn``: datasets and the clients' caches."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mcnn"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_open(path, mode: str = "wb"):
    """``with atomic_open(path) as f: ...`` writes ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_save(obj, path) -> None:
    """``torch.save(obj)`` to ``path``, atomically."""
    import torch

    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def atomic_write_json(obj, path) -> None:
    """``obj`` as indented, key-sorted JSON at ``path``, atomically."""
    with atomic_open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")


def atomic_write_csv(rows: list[dict], path) -> None:
    """Rows of equal keys as CSV with a header line, atomically."""
    if not rows:
        raise ValueError(f"{path}: no rows to write")
    with atomic_open(path, "w") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def atomic_save_figure(fig, path) -> None:
    """A matplotlib figure in the format of ``path``'s suffix (png, pdf, svg), atomically."""
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format=Path(path).suffix.lstrip("."), dpi=120, bbox_inches="tight")
