"""Ray queries for the compiled core: quad and sphere hits and the BVH walk, in numba.

``intersect`` is ``rendering.tracer.intersect.intersect`` for one ray through the BVH of
``rendering.scene.bvh`` (float64; the torch core tests quads in float32). Rays are passed as
scalars throughout: small arrays passed between compiled functions cost about 40 ns a
call here (measured), 10x a quad test.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, error_model="numpy", inline="always")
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


@njit(cache=True, error_model="numpy", inline="always")
def _box_entry(lo, hi, node, ox, oy, oz, ix, iy, iz, t_max):
    """Entry distance of the ray into the node's box, or inf (slab test). Rays are passed
    as scalars throughout: small arrays passed between compiled functions cost ~40 ns a
    call here (measured), 10x a quad test."""
    t0, t1 = _slab(lo[node, 0], hi[node, 0], ox, ix, 0.0, t_max)
    t0, t1 = _slab(lo[node, 1], hi[node, 1], oy, iy, t0, t1)
    t0, t1 = _slab(lo[node, 2], hi[node, 2], oz, iz, t0, t1)
    return t0 if t0 <= t1 else np.inf


@njit(cache=True, error_model="numpy", inline="always")
def _inverse(x):
    if x != 0.0:
        return 1.0 / x
    return np.inf if math.copysign(1.0, x) > 0 else -np.inf


@njit(cache=True, error_model="numpy", inline="always")
def _quad_hit(quads, q, ox, oy, oz, dx, dy, dz, t_min, t_max):
    """Hit distance of quad q in (t_min, t_max), else inf; quads[:, q] = p0, n, u*, v*
    (3 each). Without a branch: the early exits of a test that returns as soon as one
    condition fails mispredict on most quads a ray passes (flat scenes: see
    ``_quad_distances``; in the BVH's leaves 4-5 % per sample on ``boxes``, measured)."""
    dn = dx * quads[3, q] + dy * quads[4, q] + dz * quads[5, q]
    px, py, pz = quads[0, q] - ox, quads[1, q] - oy, quads[2, q] - oz
    t = (px * quads[3, q] + py * quads[4, q] + pz * quads[5, q]) / dn
    hx, hy, hz = t * dx - px, t * dy - py, t * dz - pz  # hit point - p0
    a = hx * quads[6, q] + hy * quads[7, q] + hz * quads[8, q]
    b = hx * quads[9, q] + hy * quads[10, q] + hz * quads[11, q]
    hit = (t > t_min) & (t < t_max) & (a >= 0.0) & (a <= 1.0) & (b >= 0.0) & (b <= 1.0)
    return t if hit else np.inf  # dn = 0: t is +-inf or NaN, which fails the interval


@njit(cache=True, error_model="numpy", inline="always")
def _quad_distances(quads, n_quads, ox, oy, oz, dx, dy, dz, t_min, t_max, out):
    """out[q] = the hit distance of quad q in (t_min, t_max), else inf, for every quad,
    without a branch. Testing one quad at a time with early exits mispredicted on most
    quads of a flat scene: 251 against 85 ns a ray over the Cornell box's 18 quads
    (random rays, one thread, AVX2 EPYC); keeping the nearest in the same loop (selects
    on a running minimum) measured 230 ns, and 1-d rows that LLVM vectorises 108 ns."""
    for q in range(n_quads):
        out[q] = _quad_hit(quads, q, ox, oy, oz, dx, dy, dz, t_min, t_max)


@njit(cache=True, error_model="numpy", inline="always")
def _sphere_t(spheres, k, ox, oy, oz, dx, dy, dz, t_min, t_max):
    """Nearest hit distance of sphere k in (t_min, t_max), else inf; spheres[k] = centre, radius."""
    cx, cy, cz = ox - spheres[k, 0], oy - spheres[k, 1], oz - spheres[k, 2]
    b = cx * dx + cy * dy + cz * dz
    c = cx * cx + cy * cy + cz * cz - spheres[k, 3] * spheres[k, 3]
    disc = b * b - c
    if disc < 0:
        return np.inf
    qq = -(b + math.copysign(math.sqrt(disc), b))  # cancellation-free roots
    r0 = c / qq if qq != 0 else -b
    lo_t, hi_t = min(r0, qq), max(r0, qq)
    if lo_t > t_min and lo_t < t_max:
        return lo_t
    if hi_t > t_min and hi_t < t_max:
        return hi_t
    return np.inf


@njit(cache=True, error_model="numpy", inline="always")
def intersect(ox, oy, oz, dx, dy, dz, t_min, t_max, any_hit, bvh, quads, n_quads, spheres, stack):
    """(t, primitive) of the nearest hit in (t_min, t_max), or (inf, -1); ``any_hit``: stop at
    the first hit (shadow rays). ``bvh``: (lo, hi, second, start, count, order) of
    ``rendering.scene.bvh.BVH``; ``stack``: int64 scratch of the walk."""
    bvh_lo, bvh_hi, second, start, count, order = bvh
    best, prim_best = t_max, -1
    if second.shape[0] == 1:  # a flat scene (bvh.FLAT_SCENE): every primitive, in two plain loops
        distances = stack.view(np.float64)  # the walk's 128-entry scratch (flat: <= 32 quads)
        _quad_distances(quads, n_quads, ox, oy, oz, dx, dy, dz, t_min, best, distances)
        for q in range(n_quads):
            if distances[q] < best:
                best, prim_best = distances[q], q
        if any_hit and prim_best >= 0:
            return best, prim_best
        for k in range(spheres.shape[0]):
            t = _sphere_t(spheres, k, ox, oy, oz, dx, dy, dz, t_min, best)
            if t < best:
                best, prim_best = t, n_quads + k
                if any_hit:
                    return best, prim_best
        return (best, prim_best) if prim_best >= 0 else (np.inf, -1)
    ix, iy, iz = _inverse(dx), _inverse(dy), _inverse(dz)
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if _box_entry(bvh_lo, bvh_hi, node, ox, oy, oz, ix, iy, iz, best) == np.inf:
            continue
        if second[node] < 0:
            for e in range(start[node], start[node] + count[node]):
                prim = order[e]
                if prim < n_quads:
                    t = _quad_hit(quads, prim, ox, oy, oz, dx, dy, dz, t_min, best)
                else:
                    t = _sphere_t(spheres, prim - n_quads, ox, oy, oz, dx, dy, dz, t_min, best)
                if t < best:
                    best, prim_best = t, prim
                    if any_hit:
                        return best, prim_best
            continue
        a, b = node + 1, second[node]
        ta = _box_entry(bvh_lo, bvh_hi, a, ox, oy, oz, ix, iy, iz, best)
        tb = _box_entry(bvh_lo, bvh_hi, b, ox, oy, oz, ix, iy, iz, best)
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


@njit(cache=True, error_model="numpy")
def occluded(ox, oy, oz, dx, dy, dz, t_max, bvh, quads, n_quads, spheres, stack):
    """Whether something lies on the ray in (0, t_max) (a shadow ray): ``intersect`` with
    ``any_hit``, as a call rather than inlined (a second inlined copy of the BVH walk in
    the path loop doubled its compile time and bought ~3 % of speed, measured)."""
    return intersect(ox, oy, oz, dx, dy, dz, 0.0, t_max, True, bvh, quads, n_quads, spheres, stack)[1] >= 0


RAYS_PER_BLOCK = 256


@njit(cache=True, parallel=True, error_model="numpy")
def _hits(origins, directions, t_max, any_hit, bvh, quads, n_quads, spheres, out_t, out_prim):
    n = origins.shape[0]
    for block in prange((n + RAYS_PER_BLOCK - 1) // RAYS_PER_BLOCK):
        stack = np.empty(128, dtype=np.int64)  # one scratch per block of rays, not per ray
        for i in range(block * RAYS_PER_BLOCK, min((block + 1) * RAYS_PER_BLOCK, n)):
            o, d = origins[i], directions[i]
            out_t[i], out_prim[i] = intersect(
                o[0],
                o[1],
                o[2],
                d[0],
                d[1],
                d[2],
                0.0,
                t_max[i],
                any_hit,
                bvh,
                quads,
                n_quads,
                spheres,
                stack,
            )


def nearest_hits(compiled, origins: np.ndarray, directions: np.ndarray, t_max=None, any_hit=False):
    """(t (N,), primitive (N,)) of rays through a ``CompiledScene``'s BVH: nearest hits in
    (0, t_max) (inf, -1 on a miss); ``any_hit``: some hit (shadow rays). The BVH's answer
    to ``rendering.tracer.intersect.intersect``."""
    n = origins.shape[0]
    t_max = np.full(n, np.inf) if t_max is None else np.ascontiguousarray(t_max, dtype=np.float64)
    out_t, out_prim = np.empty(n), np.empty(n, dtype=np.int64)
    quads, n_quads, spheres = compiled.shapes
    _hits(
        np.ascontiguousarray(origins, dtype=np.float64),
        np.ascontiguousarray(directions, dtype=np.float64),
        t_max,
        any_hit,
        compiled.bvh,
        quads,
        n_quads,
        spheres,
        out_t,
        out_prim,
    )
    return out_t, out_prim
