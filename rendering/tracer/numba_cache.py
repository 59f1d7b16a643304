"""Keeping numba's on-disk cache of the compiled core true to the source.

numba caches each compiled function beside its source file and checks only that file's
timestamp: the path loop's machine code also holds the functions it inlines or calls
from the other compiled modules (``COMPILED_MODULES``), so editing one of them would
leave a stale path loop in the cache. ``refresh`` compares a fingerprint of all of their
sources with the one stored beside the cache and, when they differ, deletes the path
loop's cache files first. A truncated or garbled cache file (numba raises while loading
it) is also deleted, and the loop compiled afresh (``call``), saying so in one line.
"""

from __future__ import annotations

import hashlib
import logging
import pickle
from pathlib import Path

log = logging.getLogger(__name__)

_HERE = Path(__file__).resolve().parent
# every module whose numba code (or constants) the compiled path loop is built from
COMPILED_MODULES = (
    _HERE / "pathtracer_numba.py",
    _HERE / "intersect_numba.py",
    _HERE / "sampler_numba.py",
    _HERE / "sampler.py",  # the Sobol' tables
    _HERE / "directions_numba.py",
    _HERE / "microfacet_numba.py",
    _HERE.parent / "guiding" / "options.py",  # the guide kinds
    _HERE.parent / "guiding" / "qlearning_numba.py",
    _HERE.parent / "guiding" / "sdtree_numba.py",
    _HERE.parent / "salts.py",
)
STEM = "pathtracer_numba"


def fingerprint() -> str:
    """SHA-256 over the sources of ``COMPILED_MODULES``."""
    h = hashlib.sha256()
    for path in COMPILED_MODULES:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def cache_files(cache_dir: Path) -> list[Path]:
    """The path loop's index and machine-code files in numba's cache folder."""
    return sorted(p for p in Path(cache_dir).glob(f"{STEM}.*") if p.suffix in (".nbi", ".nbc"))


def clear(cache_dir: Path) -> int:
    """Delete the path loop's cache files; returns how many there were."""
    files = cache_files(cache_dir)
    for p in files:
        p.unlink(missing_ok=True)
    return len(files)


def refresh(cache_dir: Path) -> bool:
    """Delete the path loop's cache when any compiled module changed since it was written;
    returns whether it did. The fingerprint file is written atomically (temp + rename)."""
    cache_dir = Path(cache_dir)
    stamp = cache_dir / f"{STEM}.fingerprint"
    current = fingerprint()
    try:
        stored = stamp.read_text().strip()
    except OSError:
        stored = None
    if stored == current:
        return False
    cleared = clear(cache_dir) if cache_dir.is_dir() else 0
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = stamp.with_suffix(".tmp")
        tmp.write_text(current + "\n")
        tmp.replace(stamp)
    except OSError:  # a read-only installation: numba caches elsewhere or not at all
        pass
    return cleared > 0


# what numba raises while loading a damaged cache file
DAMAGED_CACHE_ERRORS = (pickle.UnpicklingError, EOFError, ValueError, TypeError, OSError, AttributeError)


def call(make, cache_dir, *args):
    """``make()(*args)``; if loading the cache fails (a truncated or garbled file), clear the
    cache, say so in one line, and compile afresh with a new ``make()``."""
    try:
        return make()(*args)
    except DAMAGED_CACHE_ERRORS as err:
        if not cache_files(cache_dir):
            raise
        clear(cache_dir)
        log.warning(
            "the tracer's numba cache in %s was damaged (%s); recompiling", cache_dir, type(err).__name__
        )
        return make(fresh=True)(*args)
