"""The SD-tree's lookups on scalars, for the compiled core and for ``rendering.guiding.sdtree``.

An SD-tree (Mueller, Gross & Novak, "Practical Path Guiding for Efficient Light-Transport
Simulation", EGSR 2017) is a binary tree over space whose every leaf holds a quadtree
over the sphere of directions. The quadtree lives on the square [0, 1]^2 carried to the
sphere by the cylindrical map (cos theta, phi) = (2 u - 1, 2 pi v), which preserves area:
dw = 4 pi du dv, so a density p on the square is p / (4 pi) per steradian.

Arrays (built by ``rendering.guiding.sdtree.SDTreeGuide``):
* spatial trees: one per normal class (``normal_class``), rooted at nodes 0..5 of
  ``s_child`` (S, 2) int64 (-1 at leaves), ``s_axis`` (S,), all over the box
  ``box`` (6,) = (lo, hi); a node halves its box at the midpoint of its axis; leaf node
  s holds the quadtree ``s_dtree[s]``;
* quadtrees: ``d_child`` (M, 4) int64 child row relative to the tree's first row
  ``d_start[t]`` (-1: the quadrant is a leaf), ``d_energy`` (M, 4) float64 the energy of
  each quadrant (quadrant q = 2 * (v >= 1/2) + (u >= 1/2) of its node's square).

Records (what the compiled core hands ``SDTreeGuide.record`` while it learns), one row of
``RECORD_COLUMNS`` per traced segment leaving a vertex x along w: (u, v) the square point
of w, L the radiance estimate along w, cos the cosine of w to the shading normal, p the
mixture's pdf w was drawn with, p_tree the sampling tree's pdf of w (0: no data), x
(three columns, the packed frame) and x's normal class.

Sampling descends from the root choosing quadrants with probability proportional to
their energy (u first, then v given u; both uniforms rescaled at every level) and ends
uniformly inside a leaf quadrant; the density on the square is the product over the
levels of 4 e_q / sum(e), which ``dtree_pdf`` computes for any point.
"""

from __future__ import annotations

import math

from numba import njit

JIT = {"cache": True, "error_model": "numpy"}
RECORD_COLUMNS = 10  # u, v, L, cos, p, p_tree, x, y, z, normal class
PI = math.pi
ONE_BELOW = 1.0 - 2.0**-53


@njit(**JIT)
def normal_class(nx, ny, nz):
    """Which of the six spatial trees a surface point belongs to: the dominant axis of its
    shading normal and that component's sign (axis * 2 + (component > 0)), as the
    Q-guide's cell keys, so that no leaf mixes a floor with a ceiling."""
    ax, ay, az = abs(nx), abs(ny), abs(nz)
    if ax >= ay and ax >= az:
        return 1 if nx > 0 else 0
    if ay >= az:
        return 3 if ny > 0 else 2
    return 5 if nz > 0 else 4


@njit(**JIT)
def spatial_leaf_box(s_child, s_axis, box, px, py, pz, root):
    """The leaf under spatial node ``root`` (a normal class's tree) whose box holds
    (px, py, pz) (points outside the root box go to the nearest leaf along each split),
    and that box's three edge lengths: (leaf, dx, dy, dz)."""
    lo0, lo1, lo2, hi0, hi1, hi2 = box[0], box[1], box[2], box[3], box[4], box[5]
    node = root
    while s_child[node, 0] >= 0:
        a = s_axis[node]
        if a == 0:
            mid = 0.5 * (lo0 + hi0)
            if px >= mid:
                node, lo0 = s_child[node, 1], mid
            else:
                node, hi0 = s_child[node, 0], mid
        elif a == 1:
            mid = 0.5 * (lo1 + hi1)
            if py >= mid:
                node, lo1 = s_child[node, 1], mid
            else:
                node, hi1 = s_child[node, 0], mid
        else:
            mid = 0.5 * (lo2 + hi2)
            if pz >= mid:
                node, lo2 = s_child[node, 1], mid
            else:
                node, hi2 = s_child[node, 0], mid
    return node, hi0 - lo0, hi1 - lo1, hi2 - lo2


@njit(**JIT)
def spatial_leaf(s_child, s_axis, box, px, py, pz, root):
    """``spatial_leaf_box``'s leaf alone."""
    return spatial_leaf_box(s_child, s_axis, box, px, py, pz, root)[0]


@njit(**JIT)
def direction_to_square(x, y, z):
    """The cylindrical map's inverse: a unit direction -> (u, v) in [0, 1)^2."""
    u = min(max(0.5 * (z + 1.0), 0.0), ONE_BELOW)
    phi = math.atan2(y, x)
    if phi < 0:
        phi += 2 * PI
    return u, min(max(phi / (2 * PI), 0.0), ONE_BELOW)


@njit(**JIT)
def square_to_direction(u, v):
    """(u, v) in [0, 1]^2 -> the unit direction with cos theta = 2 u - 1, phi = 2 pi v."""
    z = 2.0 * u - 1.0
    s = math.sqrt(max(1.0 - z * z, 0.0))
    phi = 2 * PI * v
    return s * math.cos(phi), s * math.sin(phi), z


@njit(**JIT)
def tree_energy(d_energy, root):
    """A quadtree's total energy (0: the tree has no data)."""
    return d_energy[root, 0] + d_energy[root, 1] + d_energy[root, 2] + d_energy[root, 3]


@njit(**JIT)
def dtree_sample(d_child, d_energy, root, u0, u1):
    """A point (u, v) of the square drawn from the quadtree rooted at row ``root`` (whose
    energy must be > 0), from two uniforms, and its density on the square (``dtree_pdf``
    of the point, from the same descent): (u, v, density)."""
    node = root
    ox, oy, size = 0.0, 0.0, 1.0
    density = 1.0
    while True:
        e0, e1, e2, e3 = d_energy[node, 0], d_energy[node, 1], d_energy[node, 2], d_energy[node, 3]
        total = e0 + e1 + e2 + e3
        p_left = (e0 + e2) / total if total > 0 else 0.5
        if u0 < p_left:
            ubit, u0 = 0, u0 / p_left
            a, b = e0, e2
        else:
            ubit, u0 = 1, (u0 - p_left) / (1.0 - p_left)
            a, b = e1, e3
        p_low = a / (a + b) if a + b > 0 else 0.5
        if u1 < p_low:
            vbit, u1 = 0, u1 / p_low
        else:
            vbit, u1 = 1, (u1 - p_low) / (1.0 - p_low)
        u0, u1 = min(max(u0, 0.0), ONE_BELOW), min(max(u1, 0.0), ONE_BELOW)
        size *= 0.5
        ox += ubit * size
        oy += vbit * size
        q = 2 * vbit + ubit
        density *= 4.0 * d_energy[node, q] / total
        child = d_child[node, q]
        if child < 0:
            return ox + u0 * size, oy + u1 * size, density
        node = root + child


@njit(**JIT)
def dtree_pdf(d_child, d_energy, root, u, v):
    """The quadtree's density on the square at (u, v) in [0, 1)^2 (0 where it holds no
    energy); per steradian it is this / (4 pi)."""
    node = root
    p = 1.0
    while True:
        total = d_energy[node, 0] + d_energy[node, 1] + d_energy[node, 2] + d_energy[node, 3]
        if total <= 0:
            return 0.0
        ubit = 1 if u >= 0.5 else 0
        vbit = 1 if v >= 0.5 else 0
        u, v = 2.0 * u - ubit, 2.0 * v - vbit
        q = 2 * vbit + ubit
        p *= 4.0 * d_energy[node, q] / total
        child = d_child[node, q]
        if child < 0 or p <= 0:
            return p
        node = root + child


@njit(**JIT)
def guide_direction_pdf(d_child, d_energy, root, x, y, z):
    """The guide's solid-angle pdf of a world direction: dtree_pdf / (4 pi)."""
    u, v = direction_to_square(x, y, z)
    return dtree_pdf(d_child, d_energy, root, u, v) / (4 * PI)
