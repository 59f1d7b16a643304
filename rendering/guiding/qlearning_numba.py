"""The Q-guide's lookups for the compiled core: ``rendering.guiding.qlearning.QGuide``'s cell keys,
patch maps, sampling and pdf, on scalars, from the tables ``QGuide.tables()`` exports.

Each function is the numba twin of the QGuide method named in its docstring (same
formulas, float64; tested against them). The kernel never changes the guide: while a
guide learns, it records (cell key, patch, target) per traced segment and
``QGuide.update_keys`` applies the records after the call (through ``apply_targets``,
one pass over them), so within one call the kernel samples from a fixed guide (the
estimate stays unbiased given that guide).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

JIT = {"cache": True, "error_model": "numpy"}
PI = math.pi


@njit(**JIT)
def cell_key(px, py, pz, nx, ny, nz, cell_size):
    """QGuide._keys: grid coordinates (20 bits each, offset by 2^19) and the dominant axis
    and sign of the normal (the first of equal components, as torch.argmax)."""
    i = min(max(math.floor(px / cell_size) + (1 << 19), 0), (1 << 20) - 1)
    j = min(max(math.floor(py / cell_size) + (1 << 19), 0), (1 << 20) - 1)
    k = min(max(math.floor(pz / cell_size) + (1 << 19), 0), (1 << 20) - 1)
    ax, ay, az = abs(nx), abs(ny), abs(nz)
    if ax >= ay and ax >= az:
        axis, component = 0, nx
    elif ay >= az:
        axis, component = 1, ny
    else:
        axis, component = 2, nz
    side = 1 if component > 0 else 0
    return (i << 43) | (j << 23) | (k << 3) | (axis * 2 + side)


@njit(**JIT)
def cell_slot(keys, slots, key):
    """QGuide.cells in frozen mode: the slot of ``key``'s cell, or -1 if the guide has none."""
    m = keys.shape[0]
    if m == 0:
        return -1
    pos = min(np.searchsorted(keys, key), m - 1)
    return slots[pos] if keys[pos] == key else -1


@njit(**JIT)
def grid_slot(grid, box, keys, slots, key):
    """``cell_slot`` in O(1): ``grid`` (``QGuide.slot_grid``) holds the slot of every cell
    key in the grid box ``box`` (lowest i, j, k, then the box's extent along each) and -1
    elsewhere; an empty grid (a box too large to tabulate) falls back to the search."""
    if grid.shape[0] == 0:
        return cell_slot(keys, slots, key)
    i = (key >> 43) - box[0]
    j = ((key >> 23) & 0xFFFFF) - box[1]
    k = ((key >> 3) & 0xFFFFF) - box[2]
    if i < 0 or j < 0 or k < 0 or i >= box[3] or j >= box[4] or k >= box[5]:
        return -1
    return grid[((i * box[4] + j) * box[5] + k) * 6 + (key & 7)]


@njit(**JIT)
def square_to_hemisphere(u, v):
    """guiding.square_to_hemisphere: concentric square-to-disk map, then z = 1 - r^2."""
    a, b = 2 * u - 1, 2 * v - 1
    if abs(a) > abs(b):
        r, phi = a, (PI / 4) * (b / a)
    else:
        r, phi = b, PI / 2 - (PI / 4) * (a / (b if b != 0 else 1.0))
    r2 = r * r
    s = math.sqrt(max(2 - r2, 0.0))
    return r * s * math.cos(phi), r * s * math.sin(phi), 1 - r2


@njit(**JIT)
def cosine_from_square(u, v):
    """qlearning.cosine_from_square: the concentric map's disk point lifted by Malley's
    method, and the point of the square the equal-area map takes to that direction:
    (x, y, z, su, sv)."""
    a, b = 2 * u - 1, 2 * v - 1
    if abs(a) > abs(b):
        r, phi = a, (PI / 4) * (b / a)
    else:
        r, phi = b, PI / 2 - (PI / 4) * (a / (b if b != 0 else 1.0))
    z = math.sqrt(max(1 - r * r, 0.0))
    k = 1 / math.sqrt(1 + z)
    su, sv = min(max((a * k + 1) / 2, 0.0), 1.0), min(max((b * k + 1) / 2, 0.0), 1.0)
    return r * math.cos(phi), r * math.sin(phi), z, su, sv


@njit(**JIT)
def patch_of_square(su, sv, rows, cols):
    """QGuide.patch_of_square: the patch of a point of the square."""
    col = min(max(int(su * cols), 0), cols - 1)
    row = min(max(int(sv * rows), 0), rows - 1)
    return row * cols + col


@njit(**JIT)
def patch_pdf(cdf, n_cells, n, cell, patch):
    """QGuide.pdf_of_patch: solid-angle pdf n P_k / (2 pi), P_k the difference of the cell's
    float32 cumulative table at k (so exactly the probability ``sample_patch_direction``
    draws k with); uniform 1 / (2 pi) in a cell the guide does not hold (cell -1) or when it
    holds none."""
    if n_cells == 0:
        return 1 / (2 * PI)
    if cell < 0:
        return 1 / (2 * PI)
    at = cell * n + patch
    p = np.float64(cdf[at]) - (np.float64(cdf[at - 1]) if patch > 0 else 0.0)
    return p * n / (2 * PI)


@njit(**JIT)
def sample_patch_direction(cdf, n_cells, n, rows, cols, cell, u0, u1, u2):
    """QGuide.sample_local: patch k from the cell's row of the float32 cumulative table (the
    first entry above u0, compared as QGuide does: cell + cdf against cell + u0 in float64),
    or uniform in an unknown cell, then the point (u1, u2) inside it: (x, y, z, k)."""
    k = min(int(math.floor(u0 * n)), n - 1)
    if n_cells > 0 and cell >= 0:  # searchsorted(cdf_flat, cell + u0, side="right") in the row:
        # the number of entries <= the target (the last one, 1, never is), counted by halving
        # steps whose only branch is a select, so no step is mispredicted
        target, base, first, size = cell + u0, cell * n, cell * n, n
        while size > 1:
            half = size >> 1
            base = base + half if cell + np.float64(cdf[base + half - 1]) <= target else base
            size -= half
        k = base - first + (1 if cell + np.float64(cdf[base]) <= target else 0)
        k = min(k, n - 1)
    row, col = k // cols, k % cols
    x, y, z = square_to_hemisphere((col + u1) / cols, (row + u2) / rows)
    return x, y, z, k


@njit(**JIT)
def mixture_direction(cdf, n_cells, rows, cols, beta, cell, u0, u1, u_inside):
    """pathtracer._sample_guided: a local direction from beta p_guide + (1 - beta) cos / pi
    (u0 < beta picks the guide, rescaled; else cosine sampling, ``cosine_from_square``), its
    patch and the mixed pdf: (x, y, z, patch, pdf)."""
    n = rows * cols
    if u0 < beta:  # drawn inside patch k: its density there, without mapping it back
        x, y, z, patch = sample_patch_direction(
            cdf, n_cells, n, rows, cols, cell, min(u0 / beta, 1 - 1e-12), u1, u_inside
        )
    else:
        u0c = min(max((u0 - beta) / max(1 - beta, 1e-12), 0.0), 1 - 1e-12)
        x, y, z, su, sv = cosine_from_square(u0c, u1)
        patch = patch_of_square(su, sv, rows, cols)
    return x, y, z, patch, beta * patch_pdf(cdf, n_cells, n, cell, patch) + (1 - beta) * z / PI


@njit(**JIT)
def apply_targets(slot, patch, target, n, q, visits, alpha):
    """QGuide.update on the flat (cells * n) views of Q and its visits: every record r with
    slot[r] >= 0 adds its target to entry slot[r] * n + patch[r]; an entry hit c times with
    targets summing to s becomes the running mean (Q v + s) / (v + c), or with a constant
    ``alpha`` > 0 the blend (1 - alpha) Q + alpha s / c, and its visits v + c. The sums run
    in record order. Returns how many records it applied, or -1, with Q and the visits
    unchanged, if a kept target is not finite."""
    count, total = np.zeros(q.shape[0]), np.zeros(q.shape[0])
    applied = 0
    for r in range(slot.shape[0]):
        if slot[r] >= 0:
            t = target[r]
            if not np.isfinite(t):
                return -1
            applied += 1
            k = slot[r] * n + patch[r]
            count[k] += 1.0
            total[k] += t
    for k in range(q.shape[0]):
        c = count[k]
        if c > 0:
            if alpha > 0:
                q[k] = (1 - alpha) * q[k] + alpha * total[k] / c
            else:
                q[k] = (q[k] * visits[k] + total[k]) / (visits[k] + c)
            visits[k] += c
    return applied
