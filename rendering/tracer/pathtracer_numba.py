"""The tracer's compiled core: one camera path per (pixel, sample), in numba (LLVM).

The same estimator as ``rendering.tracer.pathtracer.trace`` (which stays the reference):
emission weighted by the power heuristic, next-event estimation with a shadow ray,
cosine-weighted BSDF sampling or a guide's mixture beta p_guide + (1 - beta) cos / pi,
Russian roulette, and the same sample values: the Owen-scrambled Sobol' points with
per-bounce padding and the hashed roulette numbers are recomputed here bit for bit from
``mcnn.qmc``'s integer formulas (``sampler_numba``, tested against the torch sampler).
Rays are traced through the scene's BVH in float64 (``intersect_numba``). Pixels run in
parallel (``prange``); each thread adds into its own pixels' sums, so the image does not
depend on the number of threads.

The path loop takes a few grouped arguments (tuples of arrays, unpacked once): the view,
the scene (``rendering.scene.packed.CompiledScene``), the settings, the guide's tables,
the outputs and the guide's records. It is compiled once per guide kind
(``path_loop(kind)``: the kind is a compile-time constant, so an unguided render never
compiles guide code), on the first call of that kind, and cached beside this file
(``cache=True``); ``warm_up`` makes that call before a render's clock starts and
``compile_seconds`` reports it. numba's cache checks only the source file of the
function it compiled; ``cache_is_stale`` compares every compiled module of the tracer
with the cache and ``rendering.tracer.numba_cache`` clears a stale one.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

from ..guiding import qlearning_numba as qk
from ..guiding import sdtree_numba as sk
from ..guiding.options import GUIDE_NONE, GUIDE_Q_LEARNING, GUIDE_SD_TREE
from ..salts import SALT_GUIDE_PATCH, SALT_ROULETTE
from . import microfacet_numba as mk
from . import numba_cache
from .directions_numba import cosine_local, local_to_world, orthonormal_basis
from .intersect_numba import intersect, occluded
from .sampler_numba import (
    INDEPENDENT,
    INV_2_32,
    SOBOL,
    TABLES,
    hash_combine,
    path_hash,
    pixel_dimension_set,
    pixel_key,
)

STRATEGY_MIS, STRATEGY_NEE, STRATEGY_BSDF = 0, 1, 2
STRATEGY_CODES = {"mis": STRATEGY_MIS, "nee": STRATEGY_NEE, "bsdf": STRATEGY_BSDF}
SAMPLER_CODES = {"sobol": SOBOL, "independent": INDEPENDENT}
# pixels a thread takes at a time (numba's dynamic chunks; 0, its default, splits the
# pixels into one static range per thread): a thread that is slowed down (a shared
# machine, a scene whose halves differ in cost) takes fewer chunks
PIXELS_PER_CHUNK = 64
_compile_seconds: dict = {}  # guide kind -> seconds of its first call in this process


def _make_path_loop(guide_kind: int):
    """The path loop specialised for one guide kind (a closure constant: numba prunes the
    branches of the other kinds before compiling)."""

    @njit(cache=True, parallel=True, error_model="numpy")
    def render_pixels(pixels, samples, view, scene, settings, guide, out, records):
        """Trace every sample of ``samples`` at every pixel of ``pixels``; add each path's
        radiance, first-hit albedo, normal and emission into row i of the outputs (pixel pixels[i]).

        view: (camera (13,), width, height); scene: ``CompiledScene``'s (shapes, bvh,
        materials, lights); settings: (max_depth, rr_depth, strategy, sampler, seed, eps,
        tables); guide: (learning, the Q-guide's tables, the SD-tree's tables);
        out: (L, L2, albedo, normal, zero, segments, emission, R, R2); records: (key, cell, patch,
        target, sd).

        A guide samples directions from beta p_guide + (1 - beta) cos / pi (``QGuide.tables``,
        ``SDTreeGuide.tables``), that pdf divides the estimate, and both MIS weights take
        the mixture's cosine part (1 - beta) cos / pi for the BSDF side, as
        ``pathtracer.trace`` (which says why); an SD-tree leaf without data has beta = 0
        (cosine sampling). While a guide learns, segment j of path i * len(samples) + s records in
        records[...][path, j] (key -1: no record): the Q-guide's (x's cell key, its slot in
        the guide the call samples from or -1, patch, target), the SD-tree's (x's tree; the
        direction's square point u, v, L(x, w), cos, the mixture's pdf and the tree's pdf
        of w, the vertex x and its normal class: ``sdtree_numba``'s record layout; L holds the
        emitter hit through w in full with ``direct`` or the ``bsdf`` strategy). ``L2`` sums
        the square of each path's mean-of-RGB radiance (the variance of an iteration); ``R`` and
        ``R2`` the mean-of-RGB of its reflected radiance (its radiance less the emission seen
        directly, what the denoiser filters) and its square."""
        camera, width, height = view
        (quads, n_quads, spheres), bvh, materials, lights = scene
        quad_normal, prim_material, reflectance, emission, alpha_of = materials
        emitters, emitter_cdf, quad_p0, quad_u, quad_v, emitter_area = lights
        max_depth, rr_depth, strategy, sampler, seed, eps, tables = settings
        learning, q_tables, sd_tables = guide
        g_keys, g_slots, g_grid, g_grid_box, g_cdf, g_irradiance, g_rows, g_cols, g_cell_size, g_beta = (
            q_tables
        )
        s_child, s_axis, s_dtree, s_box, d_child, d_energy, d_start, d_beta, _, sd_direct = sd_tables
        out_L, out_L2, out_albedo, out_normal, out_zero, out_segments, out_emission, out_R, out_R2 = out
        rec_key, rec_cell, rec_patch, rec_target, rec_sd = records
        n_emitters = emitters.shape[0]
        n_cells = g_irradiance.shape[0]
        aspect = width / height
        scale = eps * 1e4
        for i in prange(pixels.shape[0]):
            pixel = pixels[i]
            col, row = pixel % width, pixel // width
            key_pixel = pixel_key(seed, pixel)  # the hash prefix of every number of this pixel
            stack = np.empty(128, dtype=np.int64)
            # the SD-tree's records of one path: vertex j's tree, direction (u, v) and pdf; the
            # radiance sum and throughput sum on arrival at vertex j (after its emission)
            v_tree = np.empty(max_depth + 1, dtype=np.int64)
            # u, v, cos, the mixture's pdf, the tree's pdf, the vertex and its normal class
            v_sd = np.empty((max_depth + 1, 9))
            v_L, v_b = np.empty(max_depth + 2), np.empty(max_depth + 2)
            v_q = np.empty(max_depth + 1)  # the roulette's survival probability after vertex j
            for si in range(samples.shape[0]):
                sample = samples[si]
                path = i * samples.shape[0] + si
                key_path = hash_combine(key_pixel, sample)  # of this path's own streams
                pending_key, pending_cell, pending_patch = -1, -1, 0  # the Q entry the last segment updates
                # -- the camera ray through a jittered point of the pixel
                c0, c1, _, _ = pixel_dimension_set(sampler, key_pixel, sample, 0, 2, tables)
                x = (2 * (col + c0) / width - 1) * camera[12] * aspect
                y = (1 - 2 * (row + c1) / height) * camera[12]
                ox, oy, oz = camera[0], camera[1], camera[2]
                dx = camera[3] + x * camera[6] + y * camera[9]
                dy = camera[4] + x * camera[7] + y * camera[10]
                dz = camera[5] + x * camera[8] + y * camera[11]
                norm = math.sqrt(dx * dx + dy * dy + dz * dz)
                dx, dy, dz = dx / norm, dy / norm, dz / norm
                b0, b1, b2 = 1.0, 1.0, 1.0  # throughput beta
                g_weight = 1.0  # product of the guide's cos / (pi p_mix): beta / g_weight is unguided
                L0, L1, L2 = 0.0, 0.0, 0.0  # radiance gathered so far
                seen = 0.0  # the mean-of-RGB emission seen directly (weight 1 at the camera's hit)
                pdf_bsdf = 1.0  # solid-angle pdf of the direction that reached this vertex
                sampled = 0  # vertices whose next direction was drawn (and traced, unless it ended)
                escaped = False
                for depth in range(max_depth + 1):
                    # -- the nearest hit
                    t, prim = intersect(
                        ox, oy, oz, dx, dy, dz, 0.0, np.inf, False, bvh, quads, n_quads, spheres, stack
                    )
                    if prim < 0:
                        if guide_kind == GUIDE_Q_LEARNING and learning and depth > 0:  # leaves: target 0
                            rec_key[path, depth - 1], rec_patch[path, depth - 1] = pending_key, pending_patch
                            rec_cell[path, depth - 1], rec_target[path, depth - 1] = pending_cell, 0.0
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
                        nx, ny, nz = (
                            (px - spheres[k, 0]) / r,
                            (py - spheres[k, 1]) / r,
                            (pz - spheres[k, 2]) / r,
                        )
                    cos_in = -(dx * nx + dy * ny + dz * nz)
                    if cos_in <= 0:  # the shading normal on the ray's side
                        nx, ny, nz = -nx, -ny, -nz
                    mat = prim_material[prim]
                    r0, r1, r2 = reflectance[mat, 0], reflectance[mat, 1], reflectance[mat, 2]
                    alpha = alpha_of[mat]  # > 0: a rough conductor (sampled by its lobe, unguided)
                    # -- emission, MIS-weighted against NEE (power heuristic)
                    if cos_in > 0:
                        if depth == 0 or strategy == STRATEGY_BSDF:
                            w = 1.0
                        elif strategy == STRATEGY_NEE:
                            w = 0.0
                        else:
                            p_light = t * t / (max(abs(cos_in), 1e-12) * emitter_area)
                            w = pdf_bsdf * pdf_bsdf / (pdf_bsdf * pdf_bsdf + p_light * p_light)
                        L0 += b0 * emission[mat, 0] * w
                        L1 += b1 * emission[mat, 1] * w
                        L2 += b2 * emission[mat, 2] * w
                    if guide_kind == GUIDE_SD_TREE and learning:  # on arrival; an emitter hit through
                        v_L[depth], v_b[depth] = L0 + L1 + L2, b0 + b1 + b2  # the last direction is left
                        if (strategy == STRATEGY_BSDF or sd_direct) and cos_in > 0 and depth > 0:  # out with
                            v_L[depth] -= (
                                b0 * emission[mat, 0] + b1 * emission[mat, 1] + b2 * emission[mat, 2]
                            )
                    if depth == 0:
                        if cos_in > 0:  # the emission seen directly (the denoiser keeps it apart)
                            out_emission[i, 0] += emission[mat, 0]
                            out_emission[i, 1] += emission[mat, 1]
                            out_emission[i, 2] += emission[mat, 2]
                            seen = (emission[mat, 0] + emission[mat, 1] + emission[mat, 2]) / 3
                        out_albedo[i, 0] += r0
                        out_albedo[i, 1] += r1
                        out_albedo[i, 2] += r2
                        out_normal[i, 0] += nx
                        out_normal[i, 1] += ny
                        out_normal[i, 2] += nz
                    # -- the guide at x: its cell (Q) or tree (SD), its share of the mixture
                    key, cell, target = -1, -1, 0.0
                    root, g_share, has_data, sd_pg = 0, 0.0, False, 0.0
                    if guide_kind == GUIDE_Q_LEARNING:
                        key = qk.cell_key(px, py, pz, nx, ny, nz, g_cell_size)
                        cell = qk.grid_slot(g_grid, g_grid_box, g_keys, g_slots, key)
                        # Q learns what NEE does not find: reflected light, or all of it for "bsdf"
                        if learning:
                            irradiance = g_irradiance[cell] if cell >= 0 else 0.0
                            target = (r0 + r1 + r2) / 3 / math.pi * irradiance
                            if strategy == STRATEGY_BSDF and cos_in > 0:
                                target += (emission[mat, 0] + emission[mat, 1] + emission[mat, 2]) / 3
                    if guide_kind == GUIDE_SD_TREE:
                        n_class = sk.normal_class(nx, ny, nz)
                        tree = s_dtree[sk.spatial_leaf(s_child, s_axis, s_box, px, py, pz, n_class)]
                        root = d_start[tree]
                        has_data = sk.tree_energy(d_energy, root) > 0
                        g_share = d_beta[tree] if has_data and alpha == 0 else 0.0
                        v_tree[depth] = tree
                        if learning:  # where the record is splatted (the spatial filter jitters it)
                            v_sd[depth, 5], v_sd[depth, 6], v_sd[depth, 7] = px, py, pz
                            v_sd[depth, 8] = n_class
                    if depth == max_depth:  # y's NEE is not traced: no target for the last segment
                        break
                    u0, u1, u2, u3 = pixel_dimension_set(sampler, key_pixel, sample, depth + 1, 4, tables)
                    qx, qy, qz = px + eps * nx, py + eps * ny, pz + eps * nz  # the origin off the surface
                    t0, t1, t2, s0, s1, s2 = orthonormal_basis(nx, ny, nz)
                    # wi, towards the previous vertex, in the local frame (t, s, n)
                    ix, iy, iz = -(dx * t0 + dy * t1 + dz * t2), -(dx * s0 + dy * s1 + dz * s2), abs(cos_in)
                    # -- next-event estimation: a point on the emitters, chosen by area
                    if strategy != STRATEGY_BSDF and n_emitters > 0:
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
                            blocked = occluded(
                                qx, qy, qz, wx, wy, wz, dist - eps, bvh, quads, n_quads, spheres, stack
                            )
                            if not blocked:
                                if alpha > 0:  # f cos_x / rho: D G1(wi) G1(wl) / (4 cos_i)
                                    lx, ly = wx * t0 + wy * t1 + wz * t2, wx * s0 + wy * s1 + wz * s2
                                    p_b = mk.conductor_pdf(ix, iy, iz, lx, ly, cos_x, alpha)
                                    f_cos = p_b * mk.smith_g1(lx, ly, cos_x, alpha)
                                else:
                                    p_b, f_cos = cos_x / math.pi, cos_x / math.pi
                                g = f_cos * cos_y / (dist * dist) * emitter_area
                                lm = prim_material[q]
                                # the Q-target's (rho / pi) E_direct, mean of RGB
                                if guide_kind == GUIDE_Q_LEARNING and learning:
                                    target += (
                                        (r0 * emission[lm, 0] + r1 * emission[lm, 1] + r2 * emission[lm, 2])
                                        / 3
                                        * g
                                    )
                                if strategy == STRATEGY_MIS:
                                    p_light = dist * dist / (max(abs(cos_y), 1e-12) * emitter_area)
                                    if guide_kind == GUIDE_Q_LEARNING and alpha == 0:  # the weight's pdf:
                                        p_b = (1 - g_beta) * p_b  # the mixture's cosine part
                                    if guide_kind == GUIDE_SD_TREE and g_share > 0:
                                        p_b = (1 - g_share) * p_b
                                    g *= p_light * p_light / (p_light * p_light + p_b * p_b)
                                L0 += b0 * r0 * emission[lm, 0] * g
                                L1 += b1 * r1 * emission[lm, 1] * g
                                L2 += b2 * r2 * emission[lm, 2] * g
                    if guide_kind == GUIDE_Q_LEARNING and learning and depth > 0:  # the segment that
                        rec_key[path, depth - 1], rec_patch[path, depth - 1] = pending_key, pending_patch
                        rec_cell[path, depth - 1] = pending_cell
                        rec_target[path, depth - 1] = target  # arrived here: its target is known
                    # -- the next direction: the conductor's lobe, cosine about n, or the guide mixture
                    if alpha > 0:  # visible normals; no guide (a Q record of this segment is dropped)
                        cx, cy, z, pdf, weight = mk.conductor_sample(ix, iy, iz, alpha, u0, u1)
                        b0, b1, b2 = b0 * r0 * weight, b1 * r1 * weight, b2 * r2 * weight
                        pending_key, pending_cell, pending_patch = -1, -1, 0
                        dx, dy, dz = local_to_world(cx, cy, z, t0, t1, t2, s0, s1, s2, nx, ny, nz)
                    elif guide_kind == GUIDE_Q_LEARNING:  # pathtracer._sample_guided
                        h = path_hash(key_path, SALT_GUIDE_PATCH, depth)
                        cx, cy, z, patch, pdf = qk.mixture_direction(
                            g_cdf, n_cells, g_rows, g_cols, g_beta, cell, u0, u1, h * INV_2_32
                        )
                        weight = z / math.pi / max(pdf, 1e-300)
                        b0, b1, b2 = b0 * r0 * weight, b1 * r1 * weight, b2 * r2 * weight
                        g_weight *= weight
                        pending_key, pending_cell, pending_patch = key, cell, patch
                        dx, dy, dz = local_to_world(cx, cy, z, t0, t1, t2, s0, s1, s2, nx, ny, nz)
                    elif guide_kind == GUIDE_SD_TREE and g_share > 0:  # beta p_tree + (1 - beta) cos / pi
                        if u0 < g_share:  # the tree's share
                            su, sv, p_g = sk.dtree_sample(
                                d_child, d_energy, root, min(u0 / g_share, sk.ONE_BELOW), u1
                            )
                            dx, dy, dz = sk.square_to_direction(su, sv)
                            z = dx * nx + dy * ny + dz * nz
                            p_g /= 4 * math.pi
                        else:
                            cx, cy, z = cosine_local(
                                min(max((u0 - g_share) / (1 - g_share), 0.0), 1 - 1e-12), u1
                            )
                            dx, dy, dz = local_to_world(cx, cy, z, t0, t1, t2, s0, s1, s2, nx, ny, nz)
                            p_g = sk.guide_direction_pdf(d_child, d_energy, root, dx, dy, dz)
                        pdf = g_share * p_g + (1 - g_share) * max(z, 0.0) / math.pi
                        weight = max(z, 0.0) / math.pi / max(pdf, 1e-300)
                        sd_pg = p_g
                        b0, b1, b2 = b0 * r0 * weight, b1 * r1 * weight, b2 * r2 * weight
                        g_weight *= weight
                    else:  # cosine-weighted: the weight cos / (pi pdf) is 1
                        cx, cy, z = cosine_local(u0, u1)
                        pdf = z / math.pi
                        b0, b1, b2 = b0 * r0, b1 * r1, b2 * r2
                        dx, dy, dz = local_to_world(cx, cy, z, t0, t1, t2, s0, s1, s2, nx, ny, nz)
                    if guide_kind == GUIDE_SD_TREE and learning:  # the direction, its cos and pdfs
                        su, sv = sk.direction_to_square(dx, dy, dz)  # (the tree's: 0 where it has no data)
                        if g_share <= 0:
                            sd_pg = (
                                sk.dtree_pdf(d_child, d_energy, root, su, sv) / (4 * math.pi)
                                if has_data
                                else 0.0
                            )
                        v_sd[depth, 0], v_sd[depth, 1] = su, sv
                        v_sd[depth, 2], v_sd[depth, 3], v_sd[depth, 4] = z, pdf, sd_pg
                    ox, oy, oz = qx, qy, qz
                    if pdf <= 0:
                        break
                    # -- Russian roulette from the unguided throughput (the guide's weights divided
                    # out, as Cycles does: the paths the guide sends to the light are not killed)
                    if guide_kind == GUIDE_SD_TREE and learning:
                        v_q[depth] = 1.0
                    if depth + 1 >= rr_depth:
                        qrr = min(max(b0, b1, b2) / g_weight, 0.95) if g_weight > 0 else 0.0
                        if not path_hash(key_path, SALT_ROULETTE, depth) * INV_2_32 < qrr:
                            break
                        qrr = max(qrr, 1e-12)
                        b0, b1, b2 = b0 / qrr, b1 / qrr, b2 / qrr
                        if guide_kind == GUIDE_SD_TREE and learning:
                            v_q[depth] = qrr
                    if max(b0, b1, b2) <= 0:
                        break
                    pdf_bsdf = pdf  # the MIS weight's pdf: a guide mixture's cosine part
                    if alpha == 0 and guide_kind == GUIDE_Q_LEARNING:
                        pdf_bsdf = (1 - g_beta) * z / math.pi
                    elif alpha == 0 and guide_kind == GUIDE_SD_TREE and g_share > 0:
                        pdf_bsdf = (1 - g_share) * max(z, 0.0) / math.pi
                    sampled = depth + 1
                if guide_kind == GUIDE_SD_TREE and learning:  # L(x_j, w_j): gathered after reaching x_j+1
                    total = L0 + L1 + L2
                    for j in range(sampled):  # segment j was traced: it left the scene or reached x_j+1
                        if j == sampled - 1 and escaped:
                            value = 0.0
                        elif j + 1 < max_depth and v_b[j + 1] > 0:  # x_j+1's NEE was traced; / q_j:
                            value = max((total - v_L[j + 1]) / v_b[j + 1], 0.0) / v_q[j]  # RR-unbiased
                        else:
                            continue
                        rec_key[path, j] = v_tree[j]
                        rec_sd[path, j, 0], rec_sd[path, j, 1], rec_sd[path, j, 2] = (
                            v_sd[j, 0],
                            v_sd[j, 1],
                            value,
                        )
                        for c in range(2, 9):  # cos, p, p_tree, the vertex, its normal class
                            rec_sd[path, j, c + 1] = v_sd[j, c]
                out_L[i, 0] += L0
                out_L[i, 1] += L1
                out_L[i, 2] += L2
                out_L2[i] += ((L0 + L1 + L2) / 3) ** 2
                reflected = (L0 + L1 + L2) / 3 - seen
                out_R[i] += reflected
                out_R2[i] += reflected * reflected
                if max(L0, L1, L2) <= 0:
                    out_zero[i] += 1

    return render_pixels


_PATH_LOOPS: dict = {}
_cache_checked = False


def path_loop(guide_kind: int, fresh: bool = False):
    """The compiled path loop of one guide kind (``GUIDE_NONE``, ``GUIDE_Q_LEARNING``,
    ``GUIDE_SD_TREE``), compiled (or loaded from numba's cache) on its first call; the
    cache is first cleared if any compiled module changed (``numba_cache.refresh``).
    ``fresh``: a new dispatcher (after a damaged cache was cleared)."""
    global _cache_checked
    if guide_kind not in (GUIDE_NONE, GUIDE_Q_LEARNING, GUIDE_SD_TREE):
        raise ValueError(
            f"guide kind {guide_kind!r}: expected one of {GUIDE_NONE}, {GUIDE_Q_LEARNING}, {GUIDE_SD_TREE}"
        )
    if fresh or guide_kind not in _PATH_LOOPS:
        _PATH_LOOPS[guide_kind] = _make_path_loop(guide_kind)
    loop = _PATH_LOOPS[guide_kind]
    if not _cache_checked:
        _cache_checked = True
        if numba_cache.refresh(cache_dir(loop)):
            _PATH_LOOPS.clear()  # dispatchers made before the clear may hold the old index
            _PATH_LOOPS[guide_kind] = loop = _make_path_loop(guide_kind)
    return loop


def cache_dir(loop=None) -> Path:
    """numba's cache folder of the path loop (``__pycache__`` beside this file when writable)."""
    loop = loop or _PATH_LOOPS.get(GUIDE_NONE) or _make_path_loop(GUIDE_NONE)
    try:
        return Path(loop._cache._cache_path)
    except AttributeError:  # numba's private cache API changed
        return Path(__file__).resolve().parent / "__pycache__"


NO_Q_TABLES = (
    np.zeros(0, dtype=np.int64),
    np.zeros(0, dtype=np.int64),
    np.zeros(0, dtype=np.int32),
    np.zeros(6, dtype=np.int64),
    np.zeros(0, dtype=np.float32),
    np.zeros(0),
    1,
    1,
    1.0,
    0.0,
)
# one spatial leaf per normal class holding a tree without data
NO_SD_TABLES = (
    np.full((6, 2), -1, dtype=np.int64),
    np.zeros(6, dtype=np.int64),
    np.zeros(6, dtype=np.int64),
    np.array([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]),
    np.full((1, 4), -1, dtype=np.int64),
    np.zeros((1, 4)),
    np.array([0, 1], dtype=np.int64),
    np.zeros(1),
    False,
    False,
)


@njit(cache=True, parallel=True, error_model="numpy")
def _record_offsets(rec_key):
    """Where each path's records (rec_key[path, j] >= 0) start in the compacted arrays,
    and one past the last: (paths + 1,) (each path's records counted in parallel)."""
    paths, slots = rec_key.shape
    counts = np.zeros(paths + 1, dtype=np.int64)
    for i in prange(paths):
        c = 0
        for j in range(slots):
            c += rec_key[i, j] >= 0
        counts[i + 1] = c
    return np.cumsum(counts)


@njit(cache=True, parallel=True, error_model="numpy")
def _compact_q(rec_key, rec_cell, rec_patch, rec_target):
    """The Q-guide's records (rec_key >= 0) as (keys, slots, patches, targets) (N,), in
    path order (copied to ``_record_offsets`` in parallel)."""
    paths, slots = rec_key.shape
    offsets = _record_offsets(rec_key)
    n = offsets[paths]
    keys, cells = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    patches, targets = np.empty(n, dtype=np.int64), np.empty(n)
    for i in prange(paths):
        k = offsets[i]
        for j in range(slots):
            if rec_key[i, j] >= 0:
                keys[k], cells[k], patches[k] = rec_key[i, j], rec_cell[i, j], rec_patch[i, j]
                targets[k] = rec_target[i, j]
                k += 1
    return keys, cells, patches, targets


@njit(cache=True, parallel=True, error_model="numpy")
def _compact(rec_key, rec_sd):
    """The SD-tree's records (rec_key >= 0) as (trees (N,), (N, RECORD_COLUMNS)), in path
    order (copied to ``_record_offsets`` in parallel)."""
    paths, slots = rec_key.shape
    offsets = _record_offsets(rec_key)
    n = offsets[paths]
    trees, sd = np.empty(n, dtype=np.int64), np.empty((n, sk.RECORD_COLUMNS))
    for i in prange(paths):
        k = offsets[i]
        for j in range(slots):
            if rec_key[i, j] >= 0:
                trees[k] = rec_key[i, j]
                for c in range(sk.RECORD_COLUMNS):
                    sd[k, c] = rec_sd[i, j, c]
                k += 1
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
    compiled, settings, pixels: np.ndarray, samples: np.ndarray, guide: dict | None = None
) -> dict:
    """Sums over ``samples`` of every path at each of ``pixels`` of a ``CompiledScene``: L,
    albedo, normal, emission (the emission seen directly) (P, 3) float64, L2 (the squared
    mean-of-RGB radiance), R and R2 (the mean-of-RGB reflected radiance, L less the emission
    seen directly, and its square) (P,) float64, zero-contribution paths and segments (P,) int64. ``guide``: a
    guide's ``tables()`` (``QGuide``, ``SDTreeGuide``); while it learns, ``records`` holds
    the kernel's records for the guide's ``record``: (keys, their slots or -1, patches,
    targets) of a Q-guide, (trees, (N, RECORD_COLUMNS) ``sdtree_numba``'s record layout) of
    an SD-tree."""
    n = pixels.shape[0]
    kind = GUIDE_NONE if guide is None else int(guide["kind"])
    learning = kind != GUIDE_NONE and bool(guide["learning"])
    shape = (n * samples.shape[0], settings.max_depth) if learning else (0, 0)
    q_shape = shape if kind == GUIDE_Q_LEARNING else (0, 0)
    sd_shape = shape if kind == GUIDE_SD_TREE else (0, 0)
    out = {
        "L": np.zeros((n, 3)),
        "L2": np.zeros(n),
        "albedo": np.zeros((n, 3)),
        "normal": np.zeros((n, 3)),
        "emission": np.zeros((n, 3)),
        "R": np.zeros(n),
        "R2": np.zeros(n),
        "zero": np.zeros(n, dtype=np.int64),
        "segments": np.zeros(n, dtype=np.int64),
    }
    records = (
        # every other buffer is read only where the key is >= 0 (written there by the loop)
        _record_buffer("key", shape, np.int64, fill=-1),
        _record_buffer("cell", q_shape, np.int64),  # the key's slot in the guide the call sampled (-1: none)
        _record_buffer("patch", q_shape, np.int64),
        _record_buffer("target", q_shape, np.float64),
        _record_buffer("sd", (*sd_shape, sk.RECORD_COLUMNS), np.float64),
    )
    scale = compiled.scale
    view = (compiled.camera, int(settings.width), int(settings.height))
    loop_settings = (
        int(settings.max_depth),
        int(settings.rr_depth),
        STRATEGY_CODES[settings.strategy],
        SAMPLER_CODES[settings.sampler],
        int(settings.seed),
        1e-4 * scale,
        TABLES,
    )
    tables = (
        learning,
        guide["q"] if kind == GUIDE_Q_LEARNING else NO_Q_TABLES,
        guide["sd"] if kind == GUIDE_SD_TREE else NO_SD_TABLES,
    )
    scene = (compiled.shapes, compiled.bvh, compiled.materials, compiled.lights)
    outs = tuple(out[k] for k in ("L", "L2", "albedo", "normal", "zero", "segments", "emission", "R", "R2"))
    t0 = time.perf_counter()
    with numba.parallel_chunksize(PIXELS_PER_CHUNK):
        numba_cache.call(
            lambda fresh=False: path_loop(kind, fresh),
            cache_dir(path_loop(kind)),
            np.ascontiguousarray(pixels, dtype=np.int64),
            np.ascontiguousarray(samples, dtype=np.int64),
            view,
            scene,
            loop_settings,
            tables,
            outs,
            records,
        )
    _compile_seconds.setdefault(kind, time.perf_counter() - t0)
    if learning:
        if kind == GUIDE_Q_LEARNING:
            out["records"] = _compact_q(*records[:4])
        else:
            out["records"] = _compact(records[0], records[4])
    return out


def warm_up(compiled, settings, guide: dict | None = None) -> None:
    """Compile (or load from numba's cache) the path loop a render with ``guide``'s tables
    will call, once per process and kind, outside any timed render: one path of one pixel
    into throwaway sums (a learning guide's records are dropped)."""
    kind = GUIDE_NONE if guide is None else int(guide["kind"])
    if kind not in _compile_seconds:
        trace_pixels(compiled, settings, np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), guide)
        if guide is not None and guide["learning"]:
            _compact(np.full((1, 1), -1, dtype=np.int64), np.zeros((1, 1, sk.RECORD_COLUMNS)))


def will_compile(guide_kind: int = GUIDE_NONE) -> bool:
    """Whether this process's first call of ``guide_kind``'s loop will compile it (numba's
    cache holds no machine code for this kind's closure). Best effort through numba's
    cache internals: False when they cannot tell."""
    if guide_kind in _compile_seconds:
        return False
    try:
        import hashlib

        from numba.core.serialize import dumps

        loop = path_loop(guide_kind)
        func = loop.py_func
        wanted = (
            hashlib.sha256(func.__code__.co_code).hexdigest(),
            hashlib.sha256(dumps(tuple(c.cell_contents for c in func.__closure__))).hexdigest(),
        )
        return not any(key[2] == wanted for key in loop._cache._cache_file._load_index())
    except Exception:  # numba's private cache API changed: say nothing rather than fail
        return False


# seconds of a fresh installation's first render of each kind (the path loop, and for a guide
# its own kernels), measured on the project's 2-core machines: `NUMBA_CACHE_DIR=$(mktemp -d)`,
# one 8 x 8 render of the Cornell box per kind in a new process (``compile_notice`` quotes them)
FIRST_COMPILE_SECONDS = {
    "avx512": (
        "AMD EPYC, AVX-512, 2026-12-25",
        {GUIDE_NONE: 42.5, GUIDE_Q_LEARNING: 33.9, GUIDE_SD_TREE: 52.5},
    ),
    "avx2": ("AMD EPYC, AVX2 only, 2026-12-19 (the unguided loop alone)", {GUIDE_NONE: 46.0}),
}


def compile_notice(guide_kind: int = GUIDE_NONE, what: str = "the tracer's path loop") -> str | None:
    """The line to show before a render compiles ``guide_kind``'s path loop (None when numba's
    cache already holds it): what compiles and the measured time on a CPU of this kind."""
    if not will_compile(guide_kind):
        return None
    from mcnn.cpu import cpu_isa

    kind = "avx512" if "avx512f" in cpu_isa().get("isa", []) else "avx2"
    machine, seconds = FIRST_COMPILE_SECONDS[kind]
    known = seconds.get(guide_kind)
    when = f"about {known:.0f} s ({machine})" if known else f"tens of seconds (not measured on {machine})"
    return f"compiling {what} (numba, once per installation; {when}; later runs load it in under a second)"


def compile_seconds(guide_kind: int | None = None) -> float | None:
    """Seconds of this process's first call of a path loop (compile or cache load included):
    of ``guide_kind``'s, or the sum over every kind called so far."""
    if guide_kind is None:
        return sum(_compile_seconds.values()) if _compile_seconds else None
    return _compile_seconds.get(guide_kind)
