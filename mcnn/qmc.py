"""Counter-based random numbers and Owen-scrambled 1-D Sobol' points on int64 tensors.

Every value is a pure function of (seed, stream, index), so results do not depend
on how work is chunked or ordered.

* ``hash32``: Chris Wellons' "lowbias32" integer finaliser, a bijection on 32 bits.
* ``owen_scramble32``: Burley's hash-based nested uniform (Owen) scramble of a
  32-bit fixed-point value ("Practical Hash-based Owen Scrambling", JCGT 2020,
  after Laine & Karras 2011): bit-reverse, apply a hash whose every output bit
  depends only on lower input bits, bit-reverse back. Owen scrambling keeps a
  (0,1)-sequence a (0,1)-sequence and makes every point uniform on [0, 1).
* ``sobol_1d``: the first Sobol' dimension (the base-2 van der Corput sequence),
  Owen-scrambled per stream.
"""

from __future__ import annotations

import torch

MASK32 = 0xFFFFFFFF
INV_2_32 = 1.0 / 4294967296.0

# Salts: one named stream key per use of the hash, so no two uses draw the same numbers.
SALT_STRATIFIED_SHIFT = 0x5EED  # sampling: the per-row shift of systematic sampling
SALT_EPOCH_SHUFFLE = 0x5F1E  # train: the order of the training set in each epoch
SALT_PEER_MASK = 0x9EE5  # bench.peers: a peer library's masks and topology updates


def hash32(x: torch.Tensor) -> torch.Tensor:
    """lowbias32 on the low 32 bits of an int64 tensor; returns values in [0, 2^32)."""
    x = x & MASK32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & MASK32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & MASK32
    return x ^ (x >> 16)


def hash_combine(*keys) -> torch.Tensor:
    """Hash several int64 tensors (or ints) into one 32-bit stream key."""
    h = torch.as_tensor(0x9E3779B9, dtype=torch.int64)
    for k in keys:
        h = hash32(h ^ (torch.as_tensor(k, dtype=torch.int64) + 0x9E3779B9 + (h << 6) + (h >> 2)))
    return h


def reverse_bits32(x: torch.Tensor) -> torch.Tensor:
    x = x & MASK32
    x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
    x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
    x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
    x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
    return ((x >> 16) | (x << 16)) & MASK32


def _laine_karras(x: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    """Burley's permutation: output bit b depends on input bits <= b (bit-reversed domain)."""
    x = (x + seed) & MASK32
    x = x ^ ((x * 0x6C50B47C) & MASK32)
    x = x ^ ((x * 0xB82F1E52) & MASK32)
    x = x ^ ((x * 0xC7AFE638) & MASK32)
    x = x ^ ((x * 0x8D22F6E6) & MASK32)
    return x


def owen_scramble32(x: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    """Nested uniform scramble of 32-bit fixed-point values x (x / 2^32 in [0, 1))."""
    return reverse_bits32(_laine_karras(reverse_bits32(x), seed & MASK32))


def derive_seed(*keys) -> int:
    """A 32-bit seed (Python int) from hashed keys: seeds of sub-streams, never ``seed + c``."""
    return int(hash_combine(*keys))


def uniform_from_hash(*keys) -> torch.Tensor:
    """float64 in [0, 1) from hashed keys (independent for distinct keys)."""
    return hash_combine(*keys).double() * INV_2_32


def sobol_1d(index: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    """Owen-scrambled van der Corput point ``index`` of the stream ``seed``; float64 in [0, 1).

    Jittered by a hash of (seed, index) below the 32-bit resolution, so values are
    never exactly repeated and the point stays uniform.
    """
    vdc = reverse_bits32(index)  # radical inverse in base 2, as 32-bit fixed point
    scrambled = owen_scramble32(vdc, hash_combine(seed))
    return (scrambled.double() + uniform_from_hash(seed, index, 7)) * INV_2_32
