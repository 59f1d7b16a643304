"""Where mcnn keeps files and how it writes them.

Every write is atomic: a temp file beside the target, fsync, then a rename over it,
so a reader (or a crash) sees either the old file or the new one, never half of one.
Files get the usual permissions (0666 less the umask), not mkstemp's 0600.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/mcnn`` or ``~/.cache/mcnn``: datasets and render caches."""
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
