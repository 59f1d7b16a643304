"""The sampler's numbers for the compiled core: ``mcnn.qmc``'s counter-based hashes and
Owen scrambling and ``rendering.tracer.sampler``'s padded Sobol' dimension sets, in numba.

Every function is the scalar twin of the torch formula it names, in the same int64
arithmetic (the low 32 bits kept), so the compiled core draws the torch core's sample
values bit for bit (tested in tests/test_kernel.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .sampler import TABLES as SOBOL_TABLES

MASK32 = 0xFFFFFFFF
INV_2_32 = 1.0 / 4294967296.0
GOLDEN = 0x9E3779B9
SOBOL, INDEPENDENT = 0, 1  # the sampler codes of dimension_set


def _reversed_tables(tables: np.ndarray) -> np.ndarray:
    """reverse32(t << 2) of every entry: bit reversal distributes over XOR, so the XOR of
    these entries is the bit-reversed, 2-shifted Sobol' integer that Owen scrambling
    starts from, one reversal per point fewer (reverse32(x << 2) = reverse32(x) >> 2
    for x < 2^30; the sample values are unchanged, tested against the torch sampler)."""
    x = (tables.astype(np.uint64) << 2) & MASK32
    out = np.zeros_like(x)
    for bit in range(32):
        out |= ((x >> bit) & 1) << (31 - bit)
    return np.ascontiguousarray(out.astype(np.int64))


TABLES = _reversed_tables(SOBOL_TABLES.numpy())  # (4 dims, 4 bytes, 256) bit-reversed byte tables


@njit(cache=True, error_model="numpy")
def _hash32(x):
    x = x & MASK32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & MASK32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & MASK32
    return x ^ (x >> 16)


@njit(cache=True, error_model="numpy")
def hash_combine(h, k):
    return _hash32(h ^ (k + GOLDEN + (h << 6) + (h >> 2)))


@njit(cache=True, error_model="numpy")
def _reverse32(x):
    x = x & MASK32
    x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
    x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
    x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
    x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
    return ((x >> 16) | (x << 16)) & MASK32


@njit(cache=True, error_model="numpy")
def _owen(x, seed):
    return _owen_reversed(_reverse32(x), seed)


@njit(cache=True, error_model="numpy", inline="always")
def _owen_reversed(x, seed):
    """Laine-Karras / Burley Owen scrambling of the bit-reversed integer x, returned in
    natural bit order."""
    x = (x + (seed & MASK32)) & MASK32
    x = x ^ ((x * 0x6C50B47C) & MASK32)
    x = x ^ ((x * 0xB82F1E52) & MASK32)
    x = x ^ ((x * 0xC7AFE638) & MASK32)
    x = x ^ ((x * 0x8D22F6E6) & MASK32)
    return _reverse32(x)


@njit(cache=True, error_model="numpy", inline="always")
def _sobol(tables, k, index, base):
    """Dimension k's Owen-scrambled point of ``index``; ``base`` = hash_combine(GOLDEN,
    stream), shared by the dimensions of one set; ``tables``: ``_reversed_tables``."""
    x = (
        tables[k, 0, index & 255]
        ^ tables[k, 1, (index >> 8) & 255]
        ^ tables[k, 2, (index >> 16) & 255]
        ^ tables[k, 3, index >> 24]
    )
    return (_owen_reversed(x, hash_combine(base, k + 1)) + 0.5) * INV_2_32


@njit(cache=True, error_model="numpy")
def pixel_key(seed, pixel):
    """hash_combine(hash_combine(GOLDEN, seed), pixel): the part of every sample number's
    hash that a pixel's paths share (computed once per pixel by the path loop)."""
    return hash_combine(hash_combine(GOLDEN, seed), pixel)


@njit(cache=True, error_model="numpy")
def dimension_set(sampler, seed, pixel, sample, dim_set, count, tables):
    """The first ``count`` (2 or 4) values of (pixel, sample, dim_set), as rendering.tracer.sampler
    (a 4-tuple; unused entries 0). Sobol': the sample index shuffled by an Owen scramble
    of (seed, pixel, dim_set) (padding), then each dimension's point Owen-scrambled."""
    return pixel_dimension_set(sampler, pixel_key(seed, pixel), sample, dim_set, count, tables)


@njit(cache=True, error_model="numpy")
def pixel_dimension_set(sampler, key, sample, dim_set, count, tables):
    """``dimension_set`` from the pixel's ``pixel_key``."""
    if sampler == INDEPENDENT:  # independent: uniform_from_hash(seed, pixel, sample, dim_set, k)
        base = hash_combine(hash_combine(key, sample), dim_set)
        u0, u1 = hash_combine(base, 0) * INV_2_32, hash_combine(base, 1) * INV_2_32
        if count == 2:
            return u0, u1, 0.0, 0.0
        return u0, u1, hash_combine(base, 2) * INV_2_32, hash_combine(base, 3) * INV_2_32
    stream = hash_combine(key, dim_set)
    index = _owen(sample, stream) & ((1 << 30) - 1)
    base = hash_combine(GOLDEN, stream)
    u0, u1 = _sobol(tables, 0, index, base), _sobol(tables, 1, index, base)
    if count == 2:
        return u0, u1, 0.0, 0.0
    return u0, u1, _sobol(tables, 2, index, base), _sobol(tables, 3, index, base)


@njit(cache=True, error_model="numpy")
def path_hash(key, salt, depth):
    """The 32-bit hash of a path vertex's number of its own stream ``salt`` at ``depth``, from
    the path's key hash_combine(pixel_key(seed, pixel), sample) (``mcnn.qmc.uniform_from_hash``
    of (seed, pixel, sample, salt, depth), times 2^32)."""
    return hash_combine(hash_combine(key, salt), depth)
