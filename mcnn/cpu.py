"""What this CPU offers, from /proc/cpuinfo: its model name and the instruction-set flags
that change int8 speed and correctness (``ISA_FLAGS``).

VNNI (``avx512_vnni`` / ``avx_vnni``) matters twice: ORT's u8 x s8 kernels are about 4x
faster with it, and without it (AVX2 / AVX-512F) they multiply with ``vpmaddubsw``,
which adds two u8 x s8 products into a *saturating* int16: 255 x 127 x 2 = 64770 >
32767, so 8-bit weights against large activations give wrong sums (the reason ORT's own
quantizer has ``reduce_range``: 7-bit weights, 255 x 63 x 2 = 32130 fits).
"""

from __future__ import annotations

import platform
from pathlib import Path

ISA_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_int8")
VNNI_FLAGS = {"avx512_vnni", "avx_vnni"}


def cpu_isa() -> dict:
    """The CPU's model name and which of ``ISA_FLAGS`` it has (``vnni``: either VNNI flag);
    empty where /proc/cpuinfo is missing."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    model = next(
        (line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")), ""
    )
    flags = set(
        next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    )
    return {"cpu_model": model, "isa": [f for f in ISA_FLAGS if f in flags], "vnni": bool(flags & VNNI_FLAGS)}


def int8_saturates() -> bool:
    """Whether ORT's u8 x s8 integer kernels saturate 8-bit weights on this CPU: an x86 CPU
    without VNNI (other architectures' kernels widen before adding)."""
    x86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686", "x86")
    info = cpu_isa()
    return x86 and bool(info) and not info["vnni"]
