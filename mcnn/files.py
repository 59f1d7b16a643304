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


def _creatable_dir(path: Path) -> None:
    """Refuse a directory that cannot be made: a file on its way, or an unwritable ancestor."""
    ancestor = path
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputDirError(f"--out {path}: {ancestor} is a file, not a directory; choose a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise OutputDirError(
            f"--out {path}: cannot create the directory ({ancestor} is not writable); choose another"
        )


def check_output_dir(path, product: str, *, resume: bool = False, overwrite: bool = False) -> Path:
    """Validate ``path`` as an output directory before any work starts.

    Refuses a path that is a file or lies under one, a directory that cannot be
    created, and one that already holds ``product`` from an earlier run unless the
    caller resumes it or asked to overwrite it. Creates nothing: ``locked_output_dir``
    makes the directory when the work starts (and removes it again if the run leaves
    it empty), so a refused command leaves no empty folder behind.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputDirError(f"--out {path}: is a file, not a directory; choose a directory")
    _creatable_dir(path)
    if (path / product).exists() and not (resume or overwrite):
        raise OutputDirError(
            f"--out {path} already holds {product} from an earlier run; pass --resume to continue "
            "it, --overwrite to replace it, or choose another --out"
        )
    return path


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def check_output_files(paths, *, overwrite: bool = False, inputs: dict | None = None) -> list[Path]:
    """Validate every file a command will write, before any work starts.

    ``paths``: the files (an ``--out`` and its companions: ``.png``, ``.json``, AOVs).
    Any that exists is refused unless ``overwrite``; any that names one of ``inputs``
    (flag -> path, e.g. ``{"--in": "noisy.exr"}``) is refused always, since writing it
    would destroy what the command reads. Returns the paths.
    """
    paths = [Path(p) for p in paths]
    for flag, given in (inputs or {}).items():
        for path in paths if given is not None else ():
            if _same_file(path, Path(given)):
                raise OutputDirError(
                    f"--out writes {path}, which is the input {flag} {given}: the command would destroy "
                    "what it reads; choose another --out"
                )
    existing = [str(p) for p in paths if p.exists()]
    if existing and not overwrite:
        raise OutputDirError(
            f"--out: {', '.join(existing)} already exist{'s' if len(existing) == 1 else ''} (from an earlier "
            "run); pass --overwrite to replace, or choose another --out"
        )
    return paths


@contextmanager
def _exclusive_lock(lock_path: Path, busy: str):
    """``flock`` on ``lock_path`` for the block, the file removed again when it ends.

    The file is unlinked while still locked, and a lock taken on a file that was
    unlinked meanwhile (by the run that held it) is taken again on the new file, so two
    runs never both hold a lock. ``busy``: the error when another run holds it.
    """
    while True:
        lock = open(lock_path, "a")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            raise OutputDirError(busy) from None
        try:
            same = os.path.samestat(os.fstat(lock.fileno()), os.stat(lock_path))
        except FileNotFoundError:
            same = False
        if same:
            break
        lock.close()  # the holder removed it between our open and our lock: take the new one
    try:
        yield
    finally:
        try:
            os.unlink(lock_path)
        except FileNotFoundError:
            pass
        lock.close()  # closing releases the flock


@contextmanager
def locked_output_dir(path):
    """Hold an exclusive lock on an output directory while a run writes into it.

    A second run on the same directory fails at once with a clear error instead of
    both exiting 0 with one result lost. The lock (``flock`` on ``.mcnn.lock``) is
    released and its file removed when the block ends, however it ends, and by the OS
    if the process dies (a stale file left by a killed run is no lock). The directory
    is made here if needed, and removed again if the run leaves it empty.
    """
    path = Path(path)
    created = not path.exists()
    path.mkdir(parents=True, exist_ok=True)
    busy = (
        f"--out {path} is in use by another mcnn run (lock {path / LOCK_NAME}); "
        "wait for it to finish or choose another --out"
    )
    try:
        with _exclusive_lock(path / LOCK_NAME, busy):
            yield path
    finally:
        if created:
            try:
                path.rmdir()  # only if empty: a refused or failed run leaves no empty folder
            except OSError:
                pass


@contextmanager
def locked_output_file(path, overwrite: bool = False):
    """Hold an exclusive lock on an output file's name while a run writes it and its
    companions (``.png``, ``.json``, ...): an existing file is refused unless ``overwrite``,
    and a second run on the same name fails at once (``flock`` on ``.NAME.lock`` beside
    it, removed when the block ends), instead of both exiting 0 with one result lost."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputDirError(f"--out {path}: exists; pass --overwrite to replace it, or choose another --out")
    path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = path.with_name(f".{path.name}.lock")
    busy = (
        f"--out {path} is being written by another run (lock {lock_path}); wait for it to finish "
        "or choose another --out"
    )
    with _exclusive_lock(lock_path, busy):
        yield path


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
