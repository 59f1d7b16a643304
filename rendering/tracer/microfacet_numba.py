"""The rough conductor of the compiled core on scalars: the twin of
``rendering.tracer.microfacet`` (same formulas, float64, local frame with n = +z)."""

from __future__ import annotations

import math

from numba import njit

JIT = {"cache": True, "error_model": "numpy"}


@njit(**JIT)
def ggx_d(hx, hy, hz, alpha):
    """D(h) (``microfacet.ggx_d``)."""
    if hz <= 0:
        return 0.0
    a2 = alpha * alpha
    s = (hx * hx + hy * hy) / a2 + hz * hz
    return 1.0 / (math.pi * a2 * s * s)


@njit(**JIT)
def smith_g1(wx, wy, wz, alpha):
    """G1(w) (``microfacet.smith_g1``)."""
    if wz <= 0:
        return 0.0
    tan2 = (wx * wx + wy * wy) / max(wz * wz, 1e-300)
    return 2.0 / (1.0 + math.sqrt(1.0 + alpha * alpha * tan2))


@njit(**JIT)
def conductor_pdf(ix, iy, iz, ox, oy, oz, alpha):
    """p(wo | wi) = D(h) G1(wi) / (4 wi_z) (``microfacet.conductor_pdf``)."""
    if iz <= 0 or oz <= 0:
        return 0.0
    hx, hy, hz = ix + ox, iy + oy, iz + oz
    norm = max(math.sqrt(hx * hx + hy * hy + hz * hz), 1e-300)
    return ggx_d(hx / norm, hy / norm, hz / norm, alpha) * smith_g1(ix, iy, iz, alpha) / (4 * iz)


@njit(**JIT)
def conductor_sample(ix, iy, iz, alpha, u0, u1):
    """(wo_x, wo_y, wo_z, pdf, weight G1(wo)) by sampling wi's visible normals
    (``microfacet.conductor_sample``; Heitz 2018, listing 1)."""
    vx, vy, vz = alpha * ix, alpha * iy, iz
    norm = math.sqrt(vx * vx + vy * vy + vz * vz)
    vx, vy, vz = vx / norm, vy / norm, vz / norm
    lensq = vx * vx + vy * vy
    if lensq > 0:
        inv = 1.0 / math.sqrt(lensq)
        t1x, t1y, t1z = -vy * inv, vx * inv, 0.0
    else:
        t1x, t1y, t1z = 1.0, 0.0, 0.0
    t2x, t2y, t2z = vy * t1z - vz * t1y, vz * t1x - vx * t1z, vx * t1y - vy * t1x  # v x t1
    r, phi = math.sqrt(u0), 2 * math.pi * u1
    p1, p2 = r * math.cos(phi), r * math.sin(phi)
    s = 0.5 * (1 + vz)
    p2 = (1 - s) * math.sqrt(max(1 - p1 * p1, 0.0)) + s * p2
    p3 = math.sqrt(max(1 - p1 * p1 - p2 * p2, 0.0))
    hx = alpha * (p1 * t1x + p2 * t2x + p3 * vx)
    hy = alpha * (p1 * t1y + p2 * t2y + p3 * vy)
    hz = max(p1 * t1z + p2 * t2z + p3 * vz, 0.0)
    norm = math.sqrt(hx * hx + hy * hy + hz * hz)
    hx, hy, hz = hx / norm, hy / norm, hz / norm
    d = 2 * (ix * hx + iy * hy + iz * hz)
    ox, oy, oz = d * hx - ix, d * hy - iy, d * hz - iz
    return ox, oy, oz, conductor_pdf(ix, iy, iz, ox, oy, oz, alpha), smith_g1(ox, oy, oz, alpha)
