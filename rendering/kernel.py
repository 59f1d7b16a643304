"""The tracer's compiled core: one camera path per (pixel, sample), in numba (LLVM).

The same estimator as ``rendering.wavefront.trace`` (which stays the reference):
emission weighted by the power heuristic, next-event estimation with a shadow ray,
cosine-weighted BSDF sampling or the Q-guide mixture (``rendering.guide_kernel``),
Russian roulette, and the same sample values: the Owen-scrambled Sobol' points with per-bounce padding and the
hashed roulette numbers are recomputed here bit for bit from ``mcnn.qmc``'s integer
formulas (tested against the torch sampler). Rays are traced through a BVH
(``rendering.bvh``) in float64. Pixels run in parallel (``prange``); each thread adds
into its own pixels' sums, so the image does not depend on the number of threads.

numba compiles the kernel on its first call (69-99 s measured on 2 cores: the ray
intersection is inlined twice into the parallel loop, which costs compile time and
buys ~20 % of tracing speed) and caches the machine code beside this file
(``cache=True``; later processes load it in 0.3-0.6 s);
``warm_up`` makes that call before a render's clock starts, ``compile_seconds``
reports it and ``will_compile`` tells beforehand whether it will compile. numba checks
only this file's timestamp against its cache: after editing ``sampler_kernel``,
``geometry_kernel`` or ``guide_kernel``, delete ``rendering/__pycache__/kernel.*.nb*``.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit, prange

from mcnn.qmc import SALT_GUIDE_PATCH, SALT_ROULETTE

from . import guide_kernel as gk
from . import sdtree_kernel as sk
from .bvh import build_bvh
from .geometry import quad_duals
from .geometry_kernel import _basis, _intersect
from .sampler_kernel import GOLDEN, INV_2_32, TABLES, _combine, _dimension_set

STRATEGY_CODES = {"mis": 0, "nee": 1, "bsdf": 2}
SAMPLER_CODES = {"sobol": 0, "independent": 1}
_compile_seconds = None


# -- the path -------------------------------------------------------------------------------
@njit(cache=True, parallel=True, error_model="numpy")
def render_pixels(
    pixels, samples, width, height, camera, quads, n_quads, spheres, quad_normal, prim_material,
    reflectance, emission, emitters, emitter_cdf, quad_p0, quad_u, quad_v, emitter_area,
    bvh_lo, bvh_hi, second, start, count, order,
    max_depth, rr_depth, strategy, sampler, seed, eps, scale, tables, salt_roulette,
    out_L, out_L2, out_albedo, out_normal, out_zero, out_segments,
    guide_kind, learning, g_keys, g_slots, g_cdf, g_P, g_irradiance, g_rows, g_cols, g_cell_size, g_beta,
    salt_patch, s_child, s_axis, s_dtree, s_box, d_child, d_energy, d_start, d_beta, sd_product, sd_direct,
    rec_key, rec_patch, rec_target, rec_sd,
):  # fmt: skip
    """Trace every sample of ``samples`` at every pixel of ``pixels``; add each path's
    radiance, first-hit albedo and normal into row i of the outputs (pixel pixels[i]).

    ``guide_kind`` 1 (Q-guide) or 2 (SD-tree): directions from
    beta p_guide + (1 - beta) cos / pi with the guide's tables (``QGuide.tables``,
    ``SDTreeGuide.tables``), that pdf in the estimator and both MIS weights, as
    ``wavefront.trace``; an SD-tree leaf without data has beta = 0 (cosine sampling).
    ``learning``: segment j of path i * len(samples) + s records in rec_*[path, j]
    (key -1: no record): the Q-guide's (x's cell key, patch, target), the SD-tree's
    (x's tree; the direction's square point u, v, L(x, w), cos, the mixture's pdf and
    the tree's pdf of w; L holds the emitter hit through w, in full, with ``sd_direct``
    or the ``bsdf`` strategy); an SD-tree's share beta is per tree, ``d_beta``. ``out_L2`` sums the
    square of each path's mean-of-RGB radiance (the variance of an iteration)."""
    has_lights = emitters.shape[0] > 0
    n_emitters = emitters.shape[0]
    n_cells = g_irradiance.shape[0]
    guided = guide_kind == 1  # the Q-guide
    sd_guided = guide_kind == 2
    sd_learning = learning and sd_guided
    for i in prange(pixels.shape[0]):
        pixel = pixels[i]
        col, row = pixel % width, pixel // width
        stack = np.empty(128, dtype=np.int64)
        # the SD-tree's records of one path: vertex j's tree, direction (u, v) and pdf; the
        # radiance sum and throughput sum on arrival at vertex j (after its emission)
        v_tree = np.empty(max_depth + 1, dtype=np.int64)
        v_sd = np.empty((max_depth + 1, 5))  # u, v, cos, the mixture's pdf, the tree's pdf
        v_L, v_b = np.empty(max_depth + 2), np.empty(max_depth + 2)
        for si in range(samples.shape[0]):
            sample = samples[si]
            path = i * samples.shape[0] + si
            pending_key, pending_patch = -1, 0  # the guide entry the last segment updates
            c0, c1, _, _ = _dimension_set(sampler, seed, pixel, sample, 0, 2, tables)
            x = (2 * (col + c0) / width - 1) * camera[12] * camera[13]
            y = (1 - 2 * (row + c1) / height) * camera[12]
            ox, oy, oz = camera[0], camera[1], camera[2]
            dx = camera[3] + x * camera[6] + y * camera[9]
            dy = camera[4] + x * camera[7] + y * camera[10]
            dz = camera[5] + x * camera[8] + y * camera[11]
            norm = math.sqrt(dx * dx + dy * dy + dz * dz)
            dx, dy, dz = dx / norm, dy / norm, dz / norm
            b0, b1, b2 = 1.0, 1.0, 1.0
            L0, L1, L2 = 0.0, 0.0, 0.0
            pdf_bsdf = 1.0
            sampled = 0  # vertices whose next direction was drawn (and traced, unless it ended)
            escaped = False
            for depth in range(max_depth + 1):
                t, prim = _intersect(
                    ox, oy, oz, dx, dy, dz, 0.0, np.inf, False, bvh_lo, bvh_hi, second, start, count, order,
                    quads, n_quads, spheres, stack,
                )  # fmt: skip
                if prim < 0:
                    if guided and learning and depth > 0:  # a segment that leaves the scene: target 0
                        rec_key[path, depth - 1], rec_patch[path, depth - 1] = pending_key, pending_patch
                        rec_target[path, depth - 1] = 0.0
                    escaped = depth > 0
                    break
                if depth > 0:
                    out_segments[i] += 1
                px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
                if prim < n_quads:
                    nx, ny, nz = quad_normal[prim, 0], quad_normal[prim, 1], quad_normal[prim, 2]
                else:
                    k = prim - n_quads
                    r = spheres[k, 3]
                    nx, ny, nz = (px - spheres[k, 0]) / r, (py - spheres[k, 1]) / r, (pz - spheres[k, 2]) / r
                cos_in = -(dx * nx + dy * ny + dz * nz)
                if cos_in <= 0:  # the shading normal on the ray's side
                    nx, ny, nz = -nx, -ny, -nz
                mat = prim_material[prim]
                r0, r1, r2 = reflectance[mat, 0], reflectance[mat, 1], reflectance[mat, 2]
                key, cell, target, w = -1, -1, 0.0, 1.0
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
                if sd_learning:  # on arrival; an emitter hit through the last direction is
                    v_L[depth], v_b[depth] = L0 + L1 + L2, b0 + b1 + b2  # left out with NEE on,
                    if (strategy == 2 or sd_direct) and cos_in > 0 and depth > 0:  # unless sd_direct
                        v_L[depth] -= b0 * emission[mat, 0] + b1 * emission[mat, 1] + b2 * emission[mat, 2]
                if depth == 0:
                    out_albedo[i, 0] += r0
                    out_albedo[i, 1] += r1
                    out_albedo[i, 2] += r2
                    out_normal[i, 0] += nx
                    out_normal[i, 1] += ny
                    out_normal[i, 2] += nz
                if guided:
                    key = gk.cell_key(px, py, pz, nx, ny, nz, g_cell_size)
                    cell = gk.cell_slot(g_keys, g_slots, key)
                    # Q learns what NEE does not find: reflected light, or all of it for "bsdf"
                    irradiance = g_irradiance[cell] if cell >= 0 else 0.0
                    target = (r0 + r1 + r2) / 3 / math.pi * irradiance
                    if strategy == 2 and cos_in > 0:
                        target += (emission[mat, 0] + emission[mat, 1] + emission[mat, 2]) / 3
                root, g_share, has_data, sd_pg = 0, 0.0, False, 0.0  # x's SD-tree, its share (0: no data)
                if sd_guided:
                    tree = s_dtree[
                        sk.spatial_leaf(s_child, s_axis, s_box, px, py, pz, sk.normal_class(nx, ny, nz))
                    ]
                    root = d_start[tree]
                    has_data = sk.tree_energy(d_energy, root) > 0
                    g_share = d_beta[tree] if has_data else 0.0
                    v_tree[depth] = tree
                if depth == max_depth:  # y's NEE is not traced: no target for the last segment
                    break
                u0, u1, u2, u3 = _dimension_set(sampler, seed, pixel, sample, depth + 1, 4, tables)
                qx, qy, qz = px + eps * nx, py + eps * ny, pz + eps * nz  # the origin off the surface
                # -- next-event estimation: a point on the emitters, chosen by area
                if strategy != 2 and has_lights:
                    pick = 0  # the emitter whose interval of the area CDF holds u2 (searchsorted, right)
                    while pick < n_emitters - 1 and emitter_cdf[pick] <= u2:
                        pick += 1
                    lo = emitter_cdf[pick - 1] if pick > 0 else 0.0
                    v = min(max((u2 - lo) / (emitter_cdf[pick] - lo), 0.0), 1.0)
                    q = emitters[pick]
                    wx = quad_p0[q, 0] + v * quad_u[q, 0] + u3 * quad_v[q, 0] - qx
                    wy = quad_p0[q, 1] + v * quad_u[q, 1] + u3 * quad_v[q, 1] - qy
                    wz = quad_p0[q, 2] + v * quad_u[q, 2] + u3 * quad_v[q, 2] - qz
                    dist = max(math.sqrt(wx * wx + wy * wy + wz * wz), 1e-30 * scale)
                    wx, wy, wz = wx / dist, wy / dist, wz / dist
                    cos_x = wx * nx + wy * ny + wz * nz
                    cos_y = -(wx * quad_normal[q, 0] + wy * quad_normal[q, 1] + wz * quad_normal[q, 2])
                    if cos_x > 0 and cos_y > 0:
                        _, blocker = _intersect(
                            qx, qy, qz, wx, wy, wz, 0.0, dist - eps, True, bvh_lo, bvh_hi, second, start,
                            count, order, quads, n_quads, spheres, stack,
                        )  # fmt: skip
                        if blocker < 0:
                            p_area = 1.0 / emitter_area
                            g = cos_x * cos_y / (dist * dist) / p_area / math.pi
                            lm = prim_material[q]
                            if guided:  # (rho / pi) E_direct, mean of RGB, into y's target
                                le_mean = (
                                    r0 * emission[lm, 0] + r1 * emission[lm, 1] + r2 * emission[lm, 2]
                                ) / 3
                                target += le_mean * g
                            if strategy == 0:
                                p_light = dist * dist / (max(abs(cos_y), 1e-12) * emitter_area)
                                p_b = cos_x / math.pi
                                if guided:
                                    t0, t1, t2, s0, s1, s2 = _basis(nx, ny, nz)
                                    p_g = gk.direction_pdf(
                                        g_P, n_cells, g_rows, g_cols, cell, wx * t0 + wy * t1 + wz * t2,
                                        wx * s0 + wy * s1 + wz * s2, cos_x,
                                    )  # fmt: skip
                                    p_b = g_beta * p_g + (1 - g_beta) * p_b
                                elif g_share > 0:
                                    p_g = sk.guide_direction_pdf(d_child, d_energy, root, wx, wy, wz)
                                    p_b = g_share * p_g + (1 - g_share) * p_b
                                g *= p_light * p_light / (p_light * p_light + p_b * p_b)
                            L0 += b0 * r0 * emission[lm, 0] * g
                            L1 += b1 * r1 * emission[lm, 1] * g
                            L2 += b2 * r2 * emission[lm, 2] * g
                if guided and learning and depth > 0:  # the segment that arrived here: its target is known
                    rec_key[path, depth - 1], rec_patch[path, depth - 1] = pending_key, pending_patch
                    rec_target[path, depth - 1] = target
                # -- the next direction: cosine-weighted about n, or the guide mixture
                t0, t1, t2, s0, s1, s2 = _basis(nx, ny, nz)
                world = False  # the direction came as (dx, dy, dz), not local (cx, cy, z)
                if g_share > 0 and u0 < g_share:  # the SD-tree's share of the mixture
                    su, sv, p_g = sk.dtree_sample(
                        d_child, d_energy, root, min(u0 / g_share, sk.ONE_BELOW), u1
                    )
                    wx, wy, wz = sk.square_to_direction(su, sv)
                    z = wx * nx + wy * ny + wz * nz
                    p_g /= 4 * math.pi
                    world = True
                if g_share > 0:  # beta p_guide + (1 - beta) cos / pi
                    if not world:
                        u0c = min(max((u0 - g_share) / (1 - g_share), 0.0), 1 - 1e-12)
                        rr, phi = math.sqrt(u0c), 2 * math.pi * u1
                        z = math.sqrt(max(1 - u0c, 0.0))
                        cx, cy = rr * math.cos(phi), rr * math.sin(phi)
                        wx, wy, wz = (
                            cx * t0 + cy * s0 + z * nx,
                            cx * t1 + cy * s1 + z * ny,
                            cx * t2 + cy * s2 + z * nz,
                        )
                        p_g = sk.guide_direction_pdf(d_child, d_energy, root, wx, wy, wz)
                        world = True
                    pdf = g_share * p_g + (1 - g_share) * max(z, 0.0) / math.pi
                    weight = max(z, 0.0) / math.pi / max(pdf, 1e-300)
                    sd_pg = p_g
                    b0, b1, b2 = b0 * r0 * weight, b1 * r1 * weight, b2 * r2 * weight
                    dx, dy, dz = wx, wy, wz
                elif not guided:
                    rr, phi = math.sqrt(u0), 2 * math.pi * u1
                    z = math.sqrt(max(1 - u0, 0.0))
                    cx, cy = rr * math.cos(phi), rr * math.sin(phi)
                    pdf = z / math.pi
                    b0, b1, b2 = b0 * r0, b1 * r1, b2 * r2
                else:  # wavefront._sample_guided
                    h = _combine(
                        _combine(_combine(_combine(_combine(GOLDEN, seed), pixel), sample), salt_patch), depth
                    )
                    cx, cy, z, patch, pdf = gk.mixture_direction(
                        g_cdf, g_P, n_cells, g_rows, g_cols, g_beta, cell, u0, u1, h * INV_2_32
                    )
                    weight = z / math.pi / max(pdf, 1e-300)
                    b0, b1, b2 = b0 * r0 * weight, b1 * r1 * weight, b2 * r2 * weight
                    pending_key, pending_patch = key, patch
                if not world:
                    dx, dy, dz = (
                        cx * t0 + cy * s0 + z * nx,
                        cx * t1 + cy * s1 + z * ny,
                        cx * t2 + cy * s2 + z * nz,
                    )
                if sd_learning:  # the direction, its cos and pdfs (the tree's: 0 where it has no data)
                    su, sv = sk.direction_to_square(dx, dy, dz)
                    if g_share <= 0:
                        sd_pg = (
                            sk.dtree_pdf(d_child, d_energy, root, su, sv) / (4 * math.pi) if has_data else 0.0
                        )
                    v_sd[depth, 0], v_sd[depth, 1] = su, sv
                    v_sd[depth, 2], v_sd[depth, 3], v_sd[depth, 4] = z, pdf, sd_pg
                ox, oy, oz = qx, qy, qz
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
                sampled = depth + 1
            if sd_learning:  # L(x_j, w_j): what the path gathered after arriving at x_j+1
                total = L0 + L1 + L2
                for j in range(sampled):  # segment j was traced: it left the scene or reached x_j+1
                    if j == sampled - 1 and escaped:
                        value = 0.0
                    elif j + 1 < max_depth and v_b[j + 1] > 0:  # x_j+1's NEE was traced
                        value = max((total - v_L[j + 1]) / v_b[j + 1], 0.0)
                    else:
                        continue
                    rec_key[path, j] = v_tree[j]
                    rec_sd[path, j, 0], rec_sd[path, j, 1], rec_sd[path, j, 2] = v_sd[j, 0], v_sd[j, 1], value
                    rec_sd[path, j, 3], rec_sd[path, j, 4], rec_sd[path, j, 5] = (
                        v_sd[j, 2],
                        v_sd[j, 3],
                        v_sd[j, 4],
                    )
            out_L[i, 0] += L0
            out_L[i, 1] += L1
            out_L[i, 2] += L2
            out_L2[i] += ((L0 + L1 + L2) / 3) ** 2
            if max(L0, L1, L2) <= 0:
                out_zero[i] += 1


@njit(cache=True, parallel=True, error_model="numpy")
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
        o, d = origins[i], directions[i]
        out_t[i], out_prim[i] = _intersect(
            o[0], o[1], o[2], d[0], d[1], d[2], 0.0, t_max[i], any_hit, bvh_lo, bvh_hi, second, start, count,
            order, quads, n_quads, spheres, stack,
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
    ustar, vstar = quad_duals(packed)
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
    origin, forward, right, up, half = scene.camera.frame(packed.get("origin_offset"))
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


NO_GUIDE = {
    "kind": 0,
    "learning": False,
    "beta": 0.0,
    # the Q-guide's tables (QGuide.tables)
    "keys": np.zeros(0, dtype=np.int64),
    "slots": np.zeros(0, dtype=np.int64),
    "cdf": np.zeros(0),
    "P": np.zeros(0),
    "irradiance": np.zeros(0),
    "rows": 1,
    "cols": 1,
    "cell_size": 1.0,
    # the SD-tree's (SDTreeGuide.tables): one leaf holding a tree without data
    "s_child": np.full((6, 2), -1, dtype=np.int64),
    "s_axis": np.zeros(6, dtype=np.int64),
    "s_dtree": np.zeros(6, dtype=np.int64),
    "box": np.array([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]),
    "d_child": np.full((1, 4), -1, dtype=np.int64),
    "d_energy": np.zeros((1, 4)),
    "d_start": np.array([0, 1], dtype=np.int64),
    "d_beta": np.zeros(1),
    "product": False,
    "direct": False,
}


@njit(cache=True, error_model="numpy")
def _compact(rec_key, rec_sd):
    """The SD-tree's records (rec_key >= 0) as (trees (N,), (N, 6)), in path order."""
    keys = rec_key.ravel()
    n = 0
    for k in keys:
        n += k >= 0
    trees, sd = np.empty(n, dtype=np.int64), np.empty((n, 6))
    flat = rec_sd.reshape(keys.shape[0], 6)
    j = 0
    for i in range(keys.shape[0]):
        if keys[i] >= 0:
            trees[j] = keys[i]
            sd[j] = flat[i]
            j += 1
    return trees, sd


_RECORD_BUFFERS: dict = {}  # reused across calls: fresh pages of ~100 MB cost more than the copy


def _record_buffer(name: str, shape: tuple, dtype, fill=None) -> np.ndarray:
    size = int(np.prod(shape))
    buf = _RECORD_BUFFERS.get((name, np.dtype(dtype).str))
    if buf is None or buf.size < size:
        buf = np.empty(max(size, 1), dtype=dtype)
        _RECORD_BUFFERS[(name, np.dtype(dtype).str)] = buf
    out = buf[:size].reshape(shape)
    if fill is not None:
        out.fill(fill)
    return out


def trace_pixels(
    compiled: dict, settings, pixels: np.ndarray, samples: np.ndarray, guide: dict | None = None
) -> dict:
    """Sums over ``samples`` of every path at each of ``pixels``: L, albedo, normal (P, 3)
    float64, L2 (the squared mean-of-RGB radiance), zero-contribution paths and segments
    (P,) int64. ``guide``: a guide's ``tables()`` (``QGuide``, ``SDTreeGuide``); while it
    learns, ``records`` holds the kernel's records for the guide's ``record``: (keys,
    patches, targets) of a Q-guide, (trees, (N, 6) u, v, L, cos, pdf, tree pdf) of an
    SD-tree."""
    global _compile_seconds
    n = pixels.shape[0]
    g = NO_GUIDE if guide is None else {**NO_GUIDE, **guide}
    learning = bool(g["learning"]) and g["kind"] > 0
    shape = (n * samples.shape[0], settings.max_depth) if learning else (0, 0)
    sd_shape = shape if g["kind"] == 2 else (0, 0)
    out = {
        "L": np.zeros((n, 3)),
        "L2": np.zeros(n),
        "albedo": np.zeros((n, 3)),
        "normal": np.zeros((n, 3)),
        "zero": np.zeros(n, dtype=np.int64),
        "segments": np.zeros(n, dtype=np.int64),
        "rec_key": _record_buffer("key", shape, np.int64, fill=-1),
        "rec_patch": np.zeros(shape if g["kind"] == 1 else (0, 0), dtype=np.int64),
        "rec_target": np.zeros(shape if g["kind"] == 1 else (0, 0)),
        "rec_sd": _record_buffer("sd", (*sd_shape, 6), np.float64),  # read only where rec_key >= 0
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
        out["L"], out["L2"], out["albedo"], out["normal"], out["zero"], out["segments"],
        int(g["kind"]), learning, g["keys"], g["slots"], g["cdf"], g["P"], g["irradiance"],
        int(g["rows"]), int(g["cols"]), float(g["cell_size"]), float(g["beta"]), SALT_GUIDE_PATCH,
        g["s_child"], g["s_axis"], g["s_dtree"], g["box"], g["d_child"], g["d_energy"], g["d_start"],
        g["d_beta"], bool(g["product"]), bool(g["direct"]),
        out["rec_key"], out["rec_patch"], out["rec_target"], out["rec_sd"],
    )  # fmt: skip
    if _compile_seconds is None:
        _compile_seconds = time.perf_counter() - t0
    if learning:
        if g["kind"] == 1:
            keep = out["rec_key"] >= 0
            out["records"] = (out["rec_key"][keep], out["rec_patch"][keep], out["rec_target"][keep])
        else:
            out["records"] = _compact(out["rec_key"], out["rec_sd"])
    return out


def warm_up(compiled: dict, settings) -> None:
    """Compile (or load from numba's cache) ``render_pixels`` once per process, outside any
    timed render: one path of one pixel into throwaway sums."""
    if _compile_seconds is None:
        trace_pixels(compiled, settings, np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64))


def will_compile() -> bool:
    """Whether this process's first call will compile the kernel (numba's cache beside this
    file holds no machine code for the current source). Best effort through numba's cache
    internals: False when they cannot tell."""
    if _compile_seconds is not None:
        return False
    try:
        return not render_pixels._cache._cache_file._load_index()
    except Exception:  # numba's private cache API changed: say nothing rather than fail
        return False


def compile_seconds() -> float | None:
    """Seconds of this process's first ``render_pixels`` call (compile or cache load included)."""
    return _compile_seconds
