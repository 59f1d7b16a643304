"""A bounding volume hierarchy over a packed scene's quads and spheres, built once per scene.

Binary tree of axis-aligned boxes, built top-down with the surface area heuristic
(MacDonald & Booth 1990; the full sweep of Wald, Boulos & Shirley 2007): a node's
primitives, sorted by box centre along each axis, are split where
A(left) n_left + A(right) n_right is least (A: box surface area, the chance that a ray
through the node enters the child), until a leaf holds at most ``LEAF_SIZE``
primitives. SAH keeps the room's large walls near the root instead of inflating the
leaves of the small boxes beside them (on ``boxes`` median splits were 2.7x slower).
Up to ``FLAT_SCENE`` primitives the tree is one leaf.
Flattened depth-first, so an inner node's first child is the next node and only the
second child's index is stored; a ray visits the nearer child first and skips a
node whose box it enters beyond the nearest hit found so far, so time per ray grows
about logarithmically with the number of shapes.

Primitive ids: 0..Q-1 are quads, Q..Q+S-1 spheres (the packed order, as in
``rendering.tracer.intersect``). Boxes are padded by 1e-9 of the scene's extent so that a quad
lying in an axis plane still has a box that a ray can enter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEAF_SIZE = 4
# up to this many primitives the whole scene is one leaf: testing all of them (4 ns each,
# measured) is cheaper than walking boxes (the Cornell box's 18 quads: 81 against 184 ns a ray)
FLAT_SCENE = 32
MAX_DEPTH = 64  # levels of the tree: the traversal's stack (128 entries) holds one sibling per level


@dataclass
class BVH:
    lo: np.ndarray  # (M, 3) float64 node box corners
    hi: np.ndarray  # (M, 3)
    second: np.ndarray  # (M,) int64: index of the second child (inner nodes), -1 for leaves
    start: np.ndarray  # (M,) int64: first entry of the leaf's primitives in ``order``
    count: np.ndarray  # (M,) int64: primitives of a leaf (0 for inner nodes)
    order: np.ndarray  # (Q + S,) int64 primitive ids, leaf by leaf

    @property
    def num_nodes(self) -> int:
        return int(self.lo.shape[0])

    def depth(self) -> int:
        """Longest root-to-leaf path (in nodes)."""
        longest, stack = 0, [(0, 1)] if self.num_nodes else []
        while stack:
            node, level = stack.pop()
            longest = max(longest, level)
            if self.second[node] >= 0:
                stack += [(node + 1, level + 1), (int(self.second[node]), level + 1)]
        return longest


def primitive_boxes(packed: dict) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (Q + S, 3) float64 boxes of the quads (their 4 corners) and spheres."""
    p0 = packed["quad_p0"].double().numpy()
    u, v = packed["quad_u"].double().numpy(), packed["quad_v"].double().numpy()
    corners = np.stack([p0, p0 + u, p0 + v, p0 + u + v], axis=1)  # (Q, 4, 3)
    c = packed["sphere_center"].double().numpy()
    r = packed["sphere_radius"].double().numpy()[:, None]
    lo = np.concatenate([corners.min(axis=1), c - r]) if len(corners) else c - r
    hi = np.concatenate([corners.max(axis=1), c + r]) if len(corners) else c + r
    return lo.reshape(-1, 3), hi.reshape(-1, 3)


def _area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    e = np.maximum(hi - lo, 0.0)
    return 2 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0])


def _sah_split(ids, lo, hi, centre) -> tuple[np.ndarray, int, float]:
    """(ids ordered along the chosen axis, split position, its SAH cost) of least cost."""
    best = (np.inf, None, 0)
    n = len(ids)
    for axis in range(3):
        ranked = ids[np.argsort(centre[ids, axis], kind="stable")]
        left = _area(np.minimum.accumulate(lo[ranked]), np.maximum.accumulate(hi[ranked]))[:-1]
        right = _area(
            np.minimum.accumulate(lo[ranked][::-1])[::-1], np.maximum.accumulate(hi[ranked][::-1])[::-1]
        )[1:]
        count = np.arange(1, n)
        cost = left * count + right * (n - count)
        i = int(np.argmin(cost))
        if cost[i] < best[0]:
            best = (float(cost[i]), ranked, i + 1)
    return best[1], best[2], best[0]


def build_bvh(packed: dict) -> BVH:
    """The BVH of a packed scene (``rendering.scene.packed``), built without recursion: a
    node becomes a leaf when it holds at most the leaf size, when no split is cheaper by
    SAH than the leaf (coincident or fully overlapping primitives: splitting them off one
    by one made a tree as deep as the scene is large), or at ``MAX_DEPTH`` (the walk's
    stack holds 128 entries)."""
    lo, hi = primitive_boxes(packed)
    pad = 1e-9 * float(packed["scale"])
    lo, hi = lo - pad, hi + pad
    centre = (lo + hi) / 2
    nodes: list[list] = []  # [lo, hi, second, start, count]
    order: list[int] = []
    leaf_size = FLAT_SCENE if lo.shape[0] <= FLAT_SCENE else LEAF_SIZE
    n = lo.shape[0]
    stack = [(np.arange(n), -1, 0)] if n else []  # (ids, parent whose second child this is, depth)
    while stack:  # depth first, so an inner node's first child is the next node
        ids, parent, depth = stack.pop()
        index = len(nodes)
        if parent >= 0:
            nodes[parent][2] = index
        box_lo, box_hi = lo[ids].min(axis=0), hi[ids].max(axis=0)
        nodes.append([box_lo, box_hi, -1, 0, 0])
        if len(ids) > leaf_size and depth < MAX_DEPTH:
            ranked, half, cost = _sah_split(ids, lo, hi, centre)
            if cost < len(ids) * float(_area(box_lo, box_hi)) * (1 - 1e-9):
                stack.append((ranked[half:], index, depth + 1))
                stack.append((ranked[:half], -1, depth + 1))
                continue
        nodes[index][3], nodes[index][4] = len(order), len(ids)
        order.extend(int(i) for i in ids)
    return BVH(
        lo=np.array([x[0] for x in nodes], dtype=np.float64).reshape(-1, 3),
        hi=np.array([x[1] for x in nodes], dtype=np.float64).reshape(-1, 3),
        second=np.array([x[2] for x in nodes], dtype=np.int64),
        start=np.array([x[3] for x in nodes], dtype=np.int64),
        count=np.array([x[4] for x in nodes], dtype=np.int64),
        order=np.array(order, dtype=np.int64),
    )
