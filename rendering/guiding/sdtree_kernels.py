"""The SD-tree's compiled kernels outside the path loop (``rendering.guiding.sdtree``'s
``SDTreeGuide`` calls them): records splatted into the building quadtrees (``splat``,
with PPG 2019's directional box splat ``splat_box`` and the share's Adam step
``share_step``), the quadtrees refined from their energies (``refine``), and batch
sample / pdf lookups for the guide's numpy API (``sample_many``, ``pdf_many``). The path
loop's own lookups are ``rendering.guiding.sdtree_numba``'s.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import sdtree_numba as sk

SHARE_LEARNING_RATE, SHARE_L2 = 0.01, 0.01  # Adam's step and the L2 pull of theta (PPG 2019's)
# a learnt share stays <= 0.95: cosine sampling keeps 5 % of the directions, so a quadrant
# the tree has no energy in (pdf 0) is still sampled with a bounded weight
SHARE_LOGIT_RANGE = (-20.0, math.log(0.95 / 0.05))


@njit(cache=True, error_model="numpy")
def splat(building, spatial, tree, sd, jitter, counts, gain, share, beta, product, box_splat, share_power):
    """Add each record's energy (L cos / p, or L / p) into every level of a building
    quadtree, the two second moments of ``gain`` and, with ``share_power`` > 0, one Adam
    step of its tree's share (serial: deterministic). ``sd``: records in
    ``sdtree_numba``'s layout (u, v, L, cos, p, p_tree, x, y, z, normal class), from
    draws of the mixture p of the trees ``tree`` (N,); the tree a record trains is that
    one, or, with ``jitter`` (N, 3) uniforms, the leaf at x + (jitter - 1/2) * the box of
    x's leaf (PPG 2019's
    stochastic spatial box filter: the records of a leaf spread over the leaves it
    borders). ``box_splat``: the energy is spread over a square of the side of the
    quadtree's leaf at (u, v), centred there, each node getting the share of the square
    it overlaps (PPG 2019's directional box filter) instead of all of it to that leaf.

    With f = L cos / pi and p_mix = beta p_tree + (1 - beta) cos / pi, the gain sums of
    the tree that sampled the record: gain[t, 0] += f^2 / (p p_mix), the mixture's second
    moment E_mix[(f / p_mix)^2]; gain[t, 1] += f^2 / (p cos / pi), cosine sampling's;
    gain[t, 2] counts the records with p_tree > 0; gain[t, 3] += f / p, their common mean.

    The share (``share`` (T, 6): theta, Adam's two moments, its steps, the sum of f / p
    and the records summed; beta = sigmoid theta) descends a loss of p_mix against f / F,
    F = E_p[f / p] the running mean of the tree's records: with k = ``share_power`` = 1 the
    KL divergence D(f / F || p_mix), with k = 2 the relative variance of f / p_mix. Per
    record dL/dbeta = -(f / (F p_mix))^k (p_tree - cos / pi) / p, times beta (1 - beta),
    plus SHARE_L2 (theta - theta0), theta0 = logit ``beta`` (the configured share is the
    prior; PPG pulls towards 1/2, its start), theta kept in SHARE_LOGIT_RANGE (Mueller,
    "Practical Path Guiding in Production", 2019, and Tom94/practical-path-guiding's
    ``optimizeBsdfSamplingFraction``, with the guide's share in place of the BSDF's;
    divided by F, so that the step does not depend on the scene's brightness, as PPG's
    does)."""
    b_child, b_energy, b_start = building
    s_child, s_axis, s_dtree, box = spatial
    stack_node = np.empty(4 * 32, dtype=np.int64)  # depth-first: <= 3 pending per level + 4
    stack_square = np.empty((4 * 32, 3))
    for i in range(sd.shape[0]):
        t = tree[i]  # the tree that sampled the record (its pdfs are in the record)
        uu, vv, radiance, cos, p, p_tree = sd[i, 0], sd[i, 1], sd[i, 2], sd[i, 3], sd[i, 4], sd[i, 5]
        p = max(p, 1e-300)
        if p_tree > 0 and cos > 0:
            f = radiance * cos / math.pi
            p_cos = cos / math.pi
            gain[t, 0] += f * f / (p * (beta * p_tree + (1 - beta) * p_cos))
            gain[t, 1] += f * f / (p * p_cos)
            gain[t, 2] += 1.0
            gain[t, 3] += f / p
            share[t, 4] += f / p
            share[t, 5] += 1.0
            if share_power > 0 and f > 0:
                share_step(share, t, f, p, p_tree, p_cos, share_power, beta)
        target = t
        if jitter.shape[0] > 0:
            cls = np.int64(sd[i, 9])
            _, ex, ey, ez = sk.spatial_leaf_box(s_child, s_axis, box, sd[i, 6], sd[i, 7], sd[i, 8], cls)
            jx = min(max(sd[i, 6] + ex * (jitter[i, 0] - 0.5), box[0]), box[3])
            jy = min(max(sd[i, 7] + ey * (jitter[i, 1] - 0.5), box[1]), box[4])
            jz = min(max(sd[i, 8] + ez * (jitter[i, 2] - 0.5), box[2]), box[5])
            target = s_dtree[sk.spatial_leaf(s_child, s_axis, box, jx, jy, jz, cls)]
        counts[target] += 1.0
        val = radiance * cos / p if product else radiance / p
        root = b_start[target]
        if not val > 0:
            continue
        if box_splat:
            splat_box(b_child, b_energy, root, uu, vv, val, stack_node, stack_square)
            continue
        node = root
        while True:
            ubit = 1 if uu >= 0.5 else 0
            vbit = 1 if vv >= 0.5 else 0
            uu, vv = 2.0 * uu - ubit, 2.0 * vv - vbit
            q = 2 * vbit + ubit
            b_energy[node, q] += val
            child = b_child[node, q]
            if child < 0:
                break
            node = root + child


@njit(cache=True, error_model="numpy")
def share_step(share, t, f, p, p_tree, p_cos, power, prior):
    """One Adam step (beta1 0.9, beta2 0.999, eps 1e-8) of tree t's share logit, pulled
    towards logit ``prior`` (``splat``)."""
    mean = share[t, 4] / share[t, 5]
    theta = share[t, 0]
    beta = 1.0 / (1.0 + math.exp(-theta))
    ratio = (f / (mean * (beta * p_tree + (1 - beta) * p_cos))) ** power
    prior_logit = math.log(prior / (1 - prior)) if prior < 1 else SHARE_LOGIT_RANGE[1]
    grad = -ratio * (p_tree - p_cos) / p * beta * (1 - beta) + SHARE_L2 * (theta - prior_logit)
    if not math.isfinite(grad):
        return
    share[t, 3] += 1.0
    k = share[t, 3]
    share[t, 1] = 0.9 * share[t, 1] + 0.1 * grad
    share[t, 2] = 0.999 * share[t, 2] + 0.001 * grad * grad
    rate = SHARE_LEARNING_RATE * math.sqrt(1 - 0.999**k) / (1 - 0.9**k)
    theta -= rate * share[t, 1] / (math.sqrt(share[t, 2]) + 1e-8)
    share[t, 0] = min(max(theta, SHARE_LOGIT_RANGE[0]), SHARE_LOGIT_RANGE[1])


@njit(cache=True, error_model="numpy")
def splat_box(b_child, b_energy, root, u, v, val, stack_node, stack_square):
    """``val`` spread uniformly over the square of the side s of the quadtree's leaf at
    (u, v), centred there: each quadrant gets val times the share of the square it
    overlaps, at every level (the part outside [0, 1]^2 is dropped, as PPG does)."""
    node, side = root, 1.0
    uu, vv = u, v
    while True:  # the leaf's side at (u, v)
        ubit = 1 if uu >= 0.5 else 0
        vbit = 1 if vv >= 0.5 else 0
        uu, vv = 2.0 * uu - ubit, 2.0 * vv - vbit
        side *= 0.5
        child = b_child[node, 2 * vbit + ubit]
        if child < 0:
            break
        node = root + child
    lo_u, lo_v = u - side / 2, v - side / 2
    density = val / (side * side)
    sp = 1
    stack_node[0] = root
    stack_square[0, 0], stack_square[0, 1], stack_square[0, 2] = 0.0, 0.0, 1.0
    while sp > 0:
        sp -= 1
        node = stack_node[sp]
        ox, oy, half = stack_square[sp, 0], stack_square[sp, 1], stack_square[sp, 2] / 2
        for q in range(4):
            qx, qy = ox + (q & 1) * half, oy + (q >> 1) * half
            wu = min(lo_u + side, qx + half) - max(lo_u, qx)
            wv = min(lo_v + side, qy + half) - max(lo_v, qy)
            if wu <= 0 or wv <= 0:
                continue
            b_energy[node, q] += density * wu * wv
            child = b_child[node, q]
            if child >= 0:
                stack_node[sp] = root + child
                stack_square[sp, 0], stack_square[sp, 1], stack_square[sp, 2] = qx, qy, half
                sp += 1


@njit(cache=True, error_model="numpy")
def refine(d_child, d_energy, d_start, rho, max_depth, out_child, out_energy, out_start):
    """New quadtree structures from energies (step 3 of ``build``) into out_child, and into
    out_energy each new node's energies projected from the old tree (a node the old tree
    has keeps its energies; the children of a split old leaf get a quarter of its
    quadrant's each); returns the rows used, or -1 when out_child is too small."""
    trees = d_start.shape[0] - 1
    capacity = out_child.shape[0]
    stack_old = np.empty(4 * max_depth + 8, dtype=np.int64)
    stack_new = np.empty(4 * max_depth + 8, dtype=np.int64)
    stack_depth = np.empty(4 * max_depth + 8, dtype=np.int64)
    stack_e = np.empty((4 * max_depth + 8, 4))
    row = 0
    for t in range(trees):
        out_start[t] = row
        if row >= capacity:
            return -1
        out_child[row, :] = -1
        root = d_start[t]
        out_energy[row, :] = d_energy[root, :]
        total = d_energy[root, 0] + d_energy[root, 1] + d_energy[root, 2] + d_energy[root, 3]
        row += 1
        if not total > 0:
            continue
        sp = 0
        stack_old[0], stack_new[0], stack_depth[0] = root, row - 1, 1
        stack_e[0, :] = d_energy[root, :]
        sp = 1
        while sp > 0:
            sp -= 1
            old, new, depth = stack_old[sp], stack_new[sp], stack_depth[sp]
            e = stack_e[sp].copy()
            for q in range(4):
                if depth < max_depth and e[q] > rho * total:
                    if row >= capacity:
                        return -1
                    out_child[row, :] = -1
                    out_child[new, q] = row - out_start[t]
                    stack_new[sp], stack_depth[sp] = row, depth + 1
                    if old >= 0 and d_child[old, q] >= 0:
                        stack_old[sp] = root + d_child[old, q]
                        stack_e[sp, :] = d_energy[root + d_child[old, q], :]
                    else:
                        stack_old[sp] = -1
                        stack_e[sp, :] = e[q] / 4
                    out_energy[row, :] = stack_e[sp, :]
                    sp += 1
                    row += 1
    out_start[trees] = row
    return row


@njit(cache=True, error_model="numpy")
def leaf_of(s_child, s_axis, box, p, n):
    """The spatial leaf of point p with normal n."""
    return sk.spatial_leaf(s_child, s_axis, box, p[0], p[1], p[2], sk.normal_class(n[0], n[1], n[2]))


@njit(cache=True, error_model="numpy")
def sample_many(s_child, s_axis, s_dtree, box, d_child, d_energy, d_start, points, normals, u, out):
    """out[i]: a direction drawn from the tree at (points[i], normals[i]) with uniforms u[i]
    (uniform on the sphere where the tree holds no data)."""
    for i in range(points.shape[0]):
        leaf = leaf_of(s_child, s_axis, box, points[i], normals[i])
        root = d_start[s_dtree[leaf]]
        if sk.tree_energy(d_energy, root) > 0:
            su, sv, _ = sk.dtree_sample(d_child, d_energy, root, u[i, 0], u[i, 1])
        else:
            su, sv = u[i, 0], u[i, 1]
        out[i, 0], out[i, 1], out[i, 2] = sk.square_to_direction(su, sv)


@njit(cache=True, error_model="numpy")
def pdf_many(s_child, s_axis, s_dtree, box, d_child, d_energy, d_start, points, normals, w, out):
    """out[i]: the solid-angle pdf of direction w[i] under the tree at (points[i], normals[i])."""
    for i in range(points.shape[0]):
        leaf = leaf_of(s_child, s_axis, box, points[i], normals[i])
        root = d_start[s_dtree[leaf]]
        if sk.tree_energy(d_energy, root) > 0:
            out[i] = sk.guide_direction_pdf(d_child, d_energy, root, w[i, 0], w[i, 1], w[i, 2])
        else:
            out[i] = 1 / (4 * math.pi)


def empty_trees(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n quadtrees of one root node each, no energy."""
    return np.full((n, 4), -1, dtype=np.int64), np.zeros((n, 4)), np.arange(n + 1, dtype=np.int64)


def refined(d_child, d_energy, d_start, rho, max_depth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``refine``'s (child, energy, start) of the new quadtrees, its output grown until they fit."""
    capacity = 4 * d_child.shape[0] + 64 * (d_start.shape[0] - 1)
    while True:
        out_child = np.empty((capacity, 4), dtype=np.int64)
        out_energy = np.empty((capacity, 4))
        out_start = np.empty(d_start.shape[0], dtype=np.int64)
        rows = refine(d_child, d_energy, d_start, rho, max_depth, out_child, out_energy, out_start)
        if rows >= 0:
            return out_child[:rows].copy(), out_energy[:rows].copy(), out_start
        capacity *= 2
