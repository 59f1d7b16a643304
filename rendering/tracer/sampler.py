"""Sample generators for the path tracer: u in [0, 1)^k per (pixel, sample, dimension set).

Both are counter-based: a value is a pure function of (seed, pixel, sample index,
dimension set), so images do not depend on chunking and the same seed gives the
same image bit for bit.

* ``IndependentSampler``: hashed uniforms (``mcnn.qmc.uniform_from_hash``).
* ``SobolSampler``: the first four Sobol' dimensions (direction numbers of
  ``torch.quasirandom.SobolEngine``) with hash-based Owen scrambling and padding
  (Burley, "Practical Hash-based Owen Scrambling", JCGT 2020): every dimension set
  (the camera, then each bounce) shuffles the sample index by a nested uniform
  scramble seeded by (seed, pixel, set) and scrambles each dimension by
  (seed, pixel, set, dimension). Within one dimension set the points of a pixel are
  a scrambled (0, 2)-sequence in the first two dimensions.
"""

from __future__ import annotations

import torch

from mcnn.qmc import INV_2_32, MASK32, hash_combine, owen_scramble32, uniform_from_hash

_SOBOL_BITS = 30
_DIRECTIONS = torch.quasirandom.SobolEngine(4).sobolstate.to(torch.int64)  # (4, 30)


def _byte_tables() -> torch.Tensor:
    """(4 dims, 4 bytes, 256) XOR of the direction numbers of the bits set in each byte."""
    tables = torch.zeros(4, 4, 256, dtype=torch.int64)
    values = torch.arange(256)
    for dim in range(4):
        for byte in range(4):
            for bit in range(8):
                b = 8 * byte + bit
                if b < _SOBOL_BITS:
                    tables[dim, byte] ^= torch.where(((values >> bit) & 1).bool(), _DIRECTIONS[dim, b], 0)
    return tables


TABLES = _byte_tables()


def sobol_int32(index: torch.Tensor, dim: int) -> torch.Tensor:
    """The index-th Sobol' point of dimension ``dim`` (< 4) as 32-bit fixed point.

    x = XOR over the set bits b of the index of the direction numbers v_b (base-2
    digital construction), taken a byte at a time from precomputed tables.
    """
    index = index.to(torch.int64) & ((1 << _SOBOL_BITS) - 1)
    t = TABLES[dim]
    value = t[0][index & 255] ^ t[1][(index >> 8) & 255] ^ t[2][(index >> 16) & 255] ^ t[3][index >> 24]
    return (value << (32 - _SOBOL_BITS)) & MASK32


class IndependentSampler:
    name = "independent"

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def get(self, pixel: torch.Tensor, sample: torch.Tensor, dim_set: int, count: int) -> torch.Tensor:
        """(N, count) uniforms for dimension set ``dim_set`` of the given (pixel, sample)."""
        return torch.stack(
            [uniform_from_hash(self.seed, pixel, sample, dim_set, k) for k in range(count)], dim=1
        )


class SobolSampler:
    name = "sobol"

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def get(self, pixel: torch.Tensor, sample: torch.Tensor, dim_set: int, count: int) -> torch.Tensor:
        if count > 4:
            raise ValueError(f"count={count}: a Sobol' dimension set has at most 4 dimensions")
        stream = hash_combine(self.seed, pixel, dim_set)
        index = owen_scramble32(sample.to(torch.int64), stream)  # shuffled sample order (padding)
        cols = []
        for k in range(count):
            x = owen_scramble32(sobol_int32(index, k), hash_combine(stream, k + 1))
            cols.append((x.double() + 0.5) * INV_2_32)  # cell midpoint: never exactly 0 or 1
        return torch.stack(cols, dim=1)


SAMPLERS = {"independent": IndependentSampler, "sobol": SobolSampler}


def make_sampler(name: str, seed: int = 0):
    if name not in SAMPLERS:
        raise ValueError(f"sampler={name!r}: expected one of {', '.join(SAMPLERS)}")
    return SAMPLERS[name](seed)
