"""The tracer's compiled core: one camera path per (pixel, sample), in numba (LLVM).

The same estimator as ``rendering.integrator.trace`` (which stays the reference, and
the core of guided tracing): emission weighted by the power heuristic, next-event
estimation with a shadow ray, cosine-weighted BSDF sampling, Russian roulette, and the
same sample values: the Owen-scrambled Sobol' points with per-bounce padding and the
hashed roulette numbers are recomputed here bit for bit from ``mcnn.qmc``'s integer
formulas (tested against the torch sampler). Rays are traced through a BVH
(``rendering.bvh``) in float64. Pixels run in parallel (``prange``); each thread adds
into its own pixels' sums, so the image does not depend on the number of threads.

numba compiles the kernel on its first call (about 10-20 s) and caches the machine
code beside this file (``cache=True``); ``compile_seconds`` reports the first call.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit, prange

from mcnn.qmc import SALT_ROULETTE

from .bvh import build_bvh
from .sampler import _TABLES

MASK32 = 0xFFFFFFFF
INV_2_32 = 1.0 / 4294967296.0
GOLDEN = 0x9E3779B9
STRATEGY_CODES = {"mis": 0, "nee": 1, "bsdf": 2}
SAMPLER_CODES = {"sobol": 0, "independent": 1}
TABLES = np.ascontiguousarray(_TABLES.numpy())  # (4 dims, 4 bytes, 256) Sobol' byte tables
_compile_seconds = None


# -- counter-based numbers, as mcnn.qmc (int64 arithmetic, low 32 bits kept) -------------
@njit(cache=True)
def _hash32(x):
    x = x & MASK32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & MASK32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & MASK32
    return x ^ (x >> 16)


@njit(cache=True)
def _combine(h, k):
    return _hash32(h ^ (k + GOLDEN + (h << 6) + (h >> 2)))


@njit(cache=True)
def _reverse32(x):
    x = x & MASK32
    x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
    x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
    x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
    x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
    return ((x >> 16) | (x << 16)) & MASK32


@njit(cache=True)
def _owen(x, seed):
    x = (_reverse32(x) + (seed & MASK32)) & MASK32
    x = x ^ ((x * 0x6C50B47C) & MASK32)
    x = x ^ ((x * 0xB82F1E52) & MASK32)
    x = x ^ ((x * 0xC7AFE638) & MASK32)
    x = x ^ ((x * 0x8D22F6E6) & MASK32)
    return _reverse32(x)


@njit(cache=True)
def _dimension_set(u, sampler, seed, pixel, sample, dim_set, count, tables):
    """u[:count] <- the sampler's values of (pixel, sample, dim_set), as rendering.sampler."""
    if sampler == 1:  # independent: uniform_from_hash(seed, pixel, sample, dim_set, k)
        base = _combine(_combine(_combine(_combine(GOLDEN, seed), pixel), sample), dim_set)
        for k in range(count):
            u[k] = _combine(base, k) * INV_2_32
        return
    stream = _combine(_combine(_combine(GOLDEN, seed), pixel), dim_set)
    index = _owen(sample, stream) & ((1 << 30) - 1)
    for k in range(count):
        t = tables[k]
        x = t[0, index & 255] ^ t[1, (index >> 8) & 255] ^ t[2, (index >> 16) & 255] ^ t[3, index >> 24]
        x = (x << 2) & MASK32
        u[k] = (_owen(x, _combine(_combine(GOLDEN, stream), k + 1)) + 0.5) * INV_2_32


# -- geometry --------------------------------------------------------------------------------
@njit(cache=True)
def _slab(lo, hi, o, inv, t0, t1):
    """(t0, t1) narrowed to the slab [lo, hi] along one axis."""
    near, far = (lo - o) * inv, (hi - o) * inv
    if near > far:
        near, far = far, near
    if near != near:  # 0 * inf: the ray lies in the slab's plane
        near = -np.inf
    if far != far:
        far = np.inf
    return max(t0, near), min(t1, far)


@njit(cache=True)
def _box_entry(lo, hi, node, o, ix, iy, iz, t_max):
    """Entry distance of the ray into the node's box, or inf (slab test)."""
    t0, t1 = _slab(lo[node, 0], hi[node, 0], o[0], ix, 0.0, t_max)
    t0, t1 = _slab(lo[node, 1], hi[node, 1], o[1], iy, t0, t1)
    t0, t1 = _slab(lo[node, 2], hi[node, 2], o[2], iz, t0, t1)
    return t0 if t0 <= t1 else np.inf


@njit(cache=True)
def _inverse(x):
    if x != 0.0:
        return 1.0 / x
    return np.inf if math.copysign(1.0, x) > 0 else -np.inf


@njit(cache=True)
def _prim_t(prim, o, d, t_min, t_max, quads, n_quads, spheres):
    """Hit distance of primitive ``prim`` in (t_min, t_max), else inf."""
    if prim < n_quads:  # quads[q] = p0 (3), n (3), u* (3), v* (3)
        q = quads[prim]
        dn = d[0] * q[3] + d[1] * q[4] + d[2] * q[5]
        if dn == 0.0:
            return np.inf
        t = ((q[0] - o[0]) * q[3] + (q[1] - o[1]) * q[4] + (q[2] - o[2]) * q[5]) / dn
        if not (t > t_min and t < t_max):
            return np.inf
        px, py, pz = o[0] + t * d[0] - q[0], o[1] + t * d[1] - q[1], o[2] + t * d[2] - q[2]
        a = px * q[6] + py * q[7] + pz * q[8]
        b = px * q[9] + py * q[10] + pz * q[11]
        if a < 0.0 or a > 1.0 or b < 0.0 or b > 1.0:
            return np.inf
        return t
    s = spheres[prim - n_quads]  # center (3), radius
    ox, oy, oz = o[0] - s[0], o[1] - s[1], o[2] - s[2]
    b = ox * d[0] + oy * d[1] + oz * d[2]
    c = ox * ox + oy * oy + oz * oz - s[3] * s[3]
    disc = b * b - c
    if disc < 0:
        return np.inf
    qq = -(b + math.copysign(math.sqrt(disc), b))
    r0 = c / qq if qq != 0 else -b
    lo_t, hi_t = min(r0, qq), max(r0, qq)
    if lo_t > t_min and lo_t < t_max:
        return lo_t
    if hi_t > t_min and hi_t < t_max:
        return hi_t
    return np.inf


@njit(cache=True)
def _intersect(
    o, d, t_min, t_max, any_hit, bvh_lo, bvh_hi, second, start, count, order, quads, n_quads, spheres, stack
):
    """(t, primitive) of the nearest hit in (t_min, t_max), or (inf, -1); ``any_hit``: stop at
    the first hit (shadow rays)."""
    ix, iy, iz = _inverse(d[0]), _inverse(d[1]), _inverse(d[2])
    best, prim_best = t_max, -1
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if _box_entry(bvh_lo, bvh_hi, node, o, ix, iy, iz, best) == np.inf:
            continue
        if second[node] < 0:
            for e in range(start[node], start[node] + count[node]):
                prim = order[e]
                t = _prim_t(prim, o, d, t_min, best, quads, n_quads, spheres)
                if t < best:
                    best, prim_best = t, prim
                    if any_hit:
                        return best, prim_best
            continue
        a, b = node + 1, second[node]
        ta = _box_entry(bvh_lo, bvh_hi, a, o, ix, iy, iz, best)
        tb = _box_entry(bvh_lo, bvh_hi, b, o, ix, iy, iz, best)
        if ta > tb:  # visit the nearer child first: push it last
            a, b, ta, tb = b, a, tb, ta
        if tb != np.inf:
            stack[top] = b
            top += 1
        if ta != np.inf:
            stack[top] = a
            top += 1
    if prim_best < 0:
        return np.inf, -1
    return best, prim_best


@njit(cache=True)
def _basis(n):
    """Tangents (t, b) with (t, b, n) orthonormal (Duff et al., JCGT 2017)."""
    sign = 1.0 if n[2] >= 0 else -1.0
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    return 1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0], b, sign + n[1] * n[1] * a, -n[1]


# -- the path -------------------------------------------------------------------------------
@njit(cache=True, parallel=True)
def render_pixels(
    pixels, samples, width, height, camera, quads, n_quads, spheres, quad_normal, prim_material,
    reflectance, emission, emitters, emitter_cdf, quad_p0, quad_u, quad_v, emitter_area,
    bvh_lo, bvh_hi, second, start, count, order,
    max_depth, rr_depth, strategy, sampler, seed, eps, scale, tables, salt_roulette,
    out_L, out_albedo, out_normal, out_zero, out_segments,
):  # fmt: skip
    """Trace every sample of ``samples`` at every pixel of ``pixels``; add each path's
    radiance, first-hit albedo and normal into row i of the outputs (pixel pixels[i])."""
    has_lights = emitters.shape[0] > 0
    for i in prange(pixels.shape[0]):
        pixel = pixels[i]
        col, row = pixel % width, pixel // width
        u = np.empty(4)
        stack = np.empty(128, dtype=np.int64)
        o, d, p, origin = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
        ns, wl = np.empty(3), np.empty(3)
        for sample in samples:
            _dimension_set(u, sampler, seed, pixel, sample, 0, 2, tables)
            x = (2 * (col + u[0]) / width - 1) * camera[12] * camera[13]
            y = (1 - 2 * (row + u[1]) / height) * camera[12]
            norm = 0.0
            for a in range(3):
                o[a] = camera[a]
                d[a] = camera[3 + a] + x * camera[6 + a] + y * camera[9 + a]
                norm += d[a] * d[a]
            norm = math.sqrt(norm)
            for a in range(3):
                d[a] /= norm
            b0, b1, b2 = 1.0, 1.0, 1.0
            L0, L1, L2 = 0.0, 0.0, 0.0
            pdf_bsdf = 1.0
            for depth in range(max_depth + 1):
                t, prim = _intersect(
                    o,
                    d,
                    0.0,
                    np.inf,
                    False,
                    bvh_lo,
                    bvh_hi,
                    second,
                    start,
                    count,
                    order,
                    quads,
                    n_quads,
                    spheres,
                    stack,
                )
                if prim < 0:
                    break
                if depth > 0:
                    out_segments[i] += 1
                for a in range(3):
                    p[a] = o[a] + t * d[a]
                if prim < n_quads:
                    for a in range(3):
                        ns[a] = quad_normal[prim, a]
                else:
                    sp = spheres[prim - n_quads]
                    for a in range(3):
                        ns[a] = (p[a] - sp[a]) / sp[3]
                cos_in = -(d[0] * ns[0] + d[1] * ns[1] + d[2] * ns[2])
                if cos_in <= 0:
                    for a in range(3):
                        ns[a] = -ns[a]
                mat = prim_material[prim]
                r0, r1, r2 = reflectance[mat, 0], reflectance[mat, 1], reflectance[mat, 2]
                if cos_in > 0:
                    if depth == 0 or strategy == 2:
                        w = 1.0
                    elif strategy == 1:
                        w = 0.0
                    else:
                        p_light = t * t / (max(abs(cos_in), 1e-12) * emitter_area)
                        w = pdf_bsdf * pdf_bsdf / (pdf_bsdf * pdf_bsdf + p_light * p_light)
                    L0 += b0 * emission[mat, 0] * w
                    L1 += b1 * emission[mat, 1] * w
                    L2 += b2 * emission[mat, 2] * w
                if depth == 0:
                    out_albedo[i, 0] += r0
                    out_albedo[i, 1] += r1
                    out_albedo[i, 2] += r2
                    for a in range(3):
                        out_normal[i, a] += ns[a]
                if depth == max_depth:
                    break
                _dimension_set(u, sampler, seed, pixel, sample, depth + 1, 4, tables)
                for a in range(3):
                    origin[a] = p[a] + eps * ns[a]
                # -- next-event estimation: a point on the emitters, chosen by area
                if strategy != 2 and has_lights:
                    pick = np.searchsorted(emitter_cdf, u[2], side="right")
                    pick = min(pick, emitters.shape[0] - 1)
                    lo = emitter_cdf[pick - 1] if pick > 0 else 0.0
                    v = min(max((u[2] - lo) / (emitter_cdf[pick] - lo), 0.0), 1.0)
                    q = emitters[pick]
                    dist = 0.0
                    for a in range(3):
                        wl[a] = quad_p0[q, a] + v * quad_u[q, a] + u[3] * quad_v[q, a] - origin[a]
                        dist += wl[a] * wl[a]
                    dist = max(math.sqrt(dist), 1e-30 * scale)
                    for a in range(3):
                        wl[a] /= dist
                    cos_x = wl[0] * ns[0] + wl[1] * ns[1] + wl[2] * ns[2]
                    cos_y = -(
                        wl[0] * quad_normal[q, 0] + wl[1] * quad_normal[q, 1] + wl[2] * quad_normal[q, 2]
                    )
                    if cos_x > 0 and cos_y > 0:
                        _, blocker = _intersect(
                            origin, wl, 0.0, dist - eps, True, bvh_lo, bvh_hi, second, start, count, order,
                            quads, n_quads, spheres, stack,
                        )  # fmt: skip
                        if blocker < 0:
                            p_area = 1.0 / emitter_area
                            g = cos_x * cos_y / (dist * dist) / p_area / math.pi
                            if strategy == 0:
                                p_light = p_area * dist * dist / cos_y
                                p_b = cos_x / math.pi
                                g *= p_light * p_light / (p_light * p_light + p_b * p_b)
                            lm = prim_material[q]
                            L0 += b0 * r0 * emission[lm, 0] * g
                            L1 += b1 * r1 * emission[lm, 1] * g
                            L2 += b2 * r2 * emission[lm, 2] * g
                # -- the next direction: cosine-weighted about ns
                rr, phi = math.sqrt(u[0]), 2 * math.pi * u[1]
                z = math.sqrt(max(1 - u[0], 0.0))
                t0, t1, t2, s0, s1, s2 = _basis(ns)
                cx, cy = rr * math.cos(phi), rr * math.sin(phi)
                d[0] = cx * t0 + cy * s0 + z * ns[0]
                d[1] = cx * t1 + cy * s1 + z * ns[1]
                d[2] = cx * t2 + cy * s2 + z * ns[2]
                for a in range(3):
                    o[a] = origin[a]
                pdf = z / math.pi
                b0, b1, b2 = b0 * r0, b1 * r1, b2 * r2
                if pdf <= 0:
                    break
                if depth + 1 >= rr_depth:
                    qrr = min(max(b0, b1, b2), 0.95)
                    h = _combine(
                        _combine(_combine(_combine(_combine(GOLDEN, seed), pixel), sample), salt_roulette),
                        depth,
                    )
                    if not h * INV_2_32 < qrr:
                        break
                    qrr = max(qrr, 1e-12)
                    b0, b1, b2 = b0 / qrr, b1 / qrr, b2 / qrr
                if max(b0, b1, b2) <= 0:
                    break
                pdf_bsdf = pdf
            out_L[i, 0] += L0
            out_L[i, 1] += L1
            out_L[i, 2] += L2
            if max(L0, L1, L2) <= 0:
                out_zero[i] += 1


@njit(cache=True, parallel=True)
def _hits(
    origins,
    directions,
    t_max,
    any_hit,
    bvh_lo,
    bvh_hi,
    second,
    start,
    count,
    order,
    quads,
    n_quads,
    spheres,
    out_t,
    out_prim,
):  # noqa: E501
    for i in prange(origins.shape[0]):
        stack = np.empty(128, dtype=np.int64)
        out_t[i], out_prim[i] = _intersect(
            origins[i], directions[i], 0.0, t_max[i], any_hit, bvh_lo, bvh_hi, second, start, count, order,
            quads, n_quads, spheres, stack,
        )  # fmt: skip


def nearest_hits(compiled: dict, origins: np.ndarray, directions: np.ndarray, t_max=None, any_hit=False):
    """(t (N,), primitive (N,)) of rays through the BVH: nearest hits in (0, t_max) (inf, -1 on a
    miss); ``any_hit``: some hit (shadow rays). The BVH's answer to ``geometry.intersect``."""
    n = origins.shape[0]
    t_max = np.full(n, np.inf) if t_max is None else np.ascontiguousarray(t_max, dtype=np.float64)
    out_t, out_prim = np.empty(n), np.empty(n, dtype=np.int64)
    bvh = compiled["bvh"]
    _hits(
        np.ascontiguousarray(origins, dtype=np.float64), np.ascontiguousarray(directions, dtype=np.float64),
        t_max, any_hit, bvh.lo, bvh.hi, bvh.second, bvh.start, bvh.count, bvh.order,
        compiled["quads"], compiled["n_quads"], compiled["spheres"], out_t, out_prim,
    )  # fmt: skip
    return out_t, out_prim


def compiled_scene(scene, packed: dict) -> dict:
    """The numpy arrays ``render_pixels`` takes for a packed scene (built once per render)."""
    import torch

    p0 = packed["quad_p0"].double()
    n = packed["quad_n"].double()
    u, v = packed["quad_u"].double(), packed["quad_v"].double()
    vn, nu = torch.linalg.cross(v, n), torch.linalg.cross(n, u)
    ustar = vn / (u * vn).sum(-1, keepdim=True)
    vstar = nu / (v * nu).sum(-1, keepdim=True)
    quads = torch.cat([p0, n, ustar, vstar], dim=1).numpy().reshape(-1, 12)
    spheres = (
        torch.cat([packed["sphere_center"].double(), packed["sphere_radius"].double()[:, None]], dim=1)
        .numpy()
        .reshape(-1, 4)
    )
    em = packed["emitters"]
    area = packed["quad_area"].double()[em]
    cdf = (torch.cumsum(area, 0) / area.sum()).numpy() if em.numel() else np.zeros(0)
    bvh = build_bvh(packed)
    cam = scene.camera
    origin = torch.tensor(cam.origin, dtype=torch.float64)
    forward = torch.tensor(cam.target, dtype=torch.float64) - origin
    offset = packed.get("origin_offset")
    if offset is not None:
        origin = origin - offset
    forward = forward / torch.linalg.norm(forward)
    right = torch.linalg.cross(forward, torch.tensor(cam.up, dtype=torch.float64))
    right = right / torch.linalg.norm(right)
    up = torch.linalg.cross(right, forward)
    half = math.tan(math.radians(cam.vfov_degrees) / 2)
    return {
        "camera_frame": torch.cat([origin, forward, right, up, torch.tensor([half])]).numpy(),
        "quads": np.ascontiguousarray(quads),
        "n_quads": int(p0.shape[0]),
        "spheres": np.ascontiguousarray(spheres),
        "quad_normal": np.ascontiguousarray(n.numpy().reshape(-1, 3)),
        "prim_material": np.concatenate(
            [packed["quad_material"].numpy(), packed["sphere_material"].numpy()]
        ).astype(np.int64),
        "reflectance": packed["reflectance"].double().numpy().reshape(-1, 3),
        "emission": packed["emission"].double().numpy().reshape(-1, 3),
        "emitters": em.numpy().astype(np.int64),
        "emitter_cdf": np.ascontiguousarray(cdf, dtype=np.float64),
        "quad_p0": np.ascontiguousarray(p0.numpy().reshape(-1, 3)),
        "quad_u": np.ascontiguousarray(u.numpy().reshape(-1, 3)),
        "quad_v": np.ascontiguousarray(v.numpy().reshape(-1, 3)),
        "emitter_area": float(packed["emitter_area"]),
        "bvh": bvh,
        "scale": float(packed["scale"]),
    }


def trace_pixels(compiled: dict, settings, pixels: np.ndarray, samples: np.ndarray) -> dict:
    """Sums over ``samples`` of every path at each of ``pixels``: L, albedo, normal (P, 3)
    float64, zero-contribution paths and segments (P,) int64."""
    global _compile_seconds
    n = pixels.shape[0]
    out = {
        "L": np.zeros((n, 3)),
        "albedo": np.zeros((n, 3)),
        "normal": np.zeros((n, 3)),
        "zero": np.zeros(n, dtype=np.int64),
        "segments": np.zeros(n, dtype=np.int64),
    }
    c, bvh = compiled, compiled["bvh"]
    camera = np.concatenate([c["camera_frame"], [settings.width / settings.height]])
    t0 = time.perf_counter()
    render_pixels(
        np.ascontiguousarray(pixels, dtype=np.int64), np.ascontiguousarray(samples, dtype=np.int64),
        settings.width, settings.height, camera, c["quads"], c["n_quads"], c["spheres"], c["quad_normal"],
        c["prim_material"], c["reflectance"], c["emission"], c["emitters"], c["emitter_cdf"],
        c["quad_p0"], c["quad_u"], c["quad_v"], c["emitter_area"] or 1.0,
        bvh.lo, bvh.hi, bvh.second, bvh.start, bvh.count, bvh.order,
        settings.max_depth, settings.rr_depth, STRATEGY_CODES[settings.strategy],
        SAMPLER_CODES[settings.sampler], int(settings.seed), 1e-4 * c["scale"], c["scale"], TABLES,
        SALT_ROULETTE,
        out["L"], out["albedo"], out["normal"], out["zero"], out["segments"],
    )  # fmt: skip
    if _compile_seconds is None:
        _compile_seconds = time.perf_counter() - t0
    return out


def compile_seconds() -> float | None:
    """Seconds of this process's first ``render_pixels`` call (compile or cache load included)."""
    return _compile_seconds
