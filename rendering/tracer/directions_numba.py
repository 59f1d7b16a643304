"""Direction helpers of the compiled core on scalars: the twins of ``rendering.tracer.directions``.

Each function is the numba twin of the torch function its docstring names (same
formulas, float64), written once and called wherever the path loop needs it.
"""

from __future__ import annotations

import math

from numba import njit

JIT = {"cache": True, "error_model": "numpy"}


@njit(**JIT)
def orthonormal_basis(nx, ny, nz):
    """Tangents (t, b) with (t, b, n) orthonormal (Duff et al., JCGT 2017), as 6 scalars
    (``directions.orthonormal_basis``)."""
    sign = 1.0 if nz >= 0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return 1.0 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny


@njit(**JIT)
def cosine_local(u0, u1):
    """A cosine-weighted direction (x, y, z) about +z, pdf z / pi: Malley's method, the
    unit disk point (sqrt(u0) cos 2 pi u1, sqrt(u0) sin 2 pi u1) lifted to the hemisphere
    (``directions.cosine_local``)."""
    r, phi = math.sqrt(u0), 2 * math.pi * u1
    return r * math.cos(phi), r * math.sin(phi), math.sqrt(max(1 - u0, 0.0))


@njit(**JIT)
def local_to_world(x, y, z, t0, t1, t2, s0, s1, s2, nx, ny, nz):
    """x t + y s + z n (``directions.to_world``)."""
    return x * t0 + y * s0 + z * nx, x * t1 + y * s1 + z * ny, x * t2 + y * s2 + z * nz
