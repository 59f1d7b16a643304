"""The compiled core's cache stays true to its sources: a change to any compiled module
clears it, and a damaged cache file is cleared and recompiled instead of failing."""

import logging
import pickle

import pytest

from rendering.tracer import numba_cache


@pytest.fixture()
def sources(tmp_path, monkeypatch):
    files = [tmp_path / "src" / name for name in ("loop.py", "helper_numba.py")]
    for f in files:
        f.parent.mkdir(exist_ok=True)
        f.write_text(f"# {f.name}\n")
    monkeypatch.setattr(numba_cache, "COMPILED_MODULES", tuple(files))
    return files


def _cache(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir(exist_ok=True)
    for name in ("pathtracer_numba._make_path_loop.locals.render_pixels-60.py311.nbi",
                 "pathtracer_numba._make_path_loop.locals.render_pixels-60.py311.1.nbc",
                 "intersect_numba.intersect-87.py311.nbi"):  # fmt: skip
        (cache / name).write_bytes(b"machine code")
    return cache


def test_a_changed_helper_module_clears_the_path_loop_cache(tmp_path, sources):
    cache = _cache(tmp_path)
    assert numba_cache.refresh(cache)  # no fingerprint yet: cleared, fingerprint written
    assert numba_cache.cache_files(cache) == []
    assert (cache / "intersect_numba.intersect-87.py311.nbi").is_file()  # other functions' files stay
    _cache(tmp_path)
    assert not numba_cache.refresh(cache)  # nothing changed: the cache is kept
    assert len(numba_cache.cache_files(cache)) == 2
    sources[1].write_text("# helper_numba.py, edited\n")  # a module the loop inlines
    assert numba_cache.refresh(cache)
    assert numba_cache.cache_files(cache) == []


def test_a_damaged_cache_file_is_cleared_and_compiled_afresh(tmp_path, caplog):
    cache = _cache(tmp_path)
    calls = []

    def make(fresh=False):
        def loop(x):
            if not fresh:
                raise pickle.UnpicklingError("invalid load key, '\\x00'")
            return 2 * x

        calls.append(fresh)
        return loop

    with caplog.at_level(logging.WARNING):
        assert numba_cache.call(make, cache, 21) == 42
    assert calls == [False, True] and numba_cache.cache_files(cache) == []
    assert "damaged (UnpicklingError); recompiling" in caplog.text
    # with no cache file to blame, the error is the program's own: it propagates
    with pytest.raises(pickle.UnpicklingError):
        numba_cache.call(make, tmp_path / "empty", 1)
