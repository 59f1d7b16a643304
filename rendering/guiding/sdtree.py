"""Practical path guiding: an SD-tree learned from Monte Carlo estimates of the incident
radiance (Mueller, Gross & Novak, "Practical Path Guiding for Efficient Light-Transport
Simulation", EGSR 2017; their code: Tom94/practical-path-guiding).

Six binary trees over the scene's bounding cube, one per normal class (the dominant
axis and sign of the shading normal, so a floor and the ceiling above it never share a
leaf), split at midpoints, axes x, y, z in turn; every leaf holds a quadtree over the
sphere of directions (``rendering.guiding.sdtree_numba``). Rendering runs in iterations
(``integrator.render``): iteration k traces 1, 1, 2, 4, ... passes while sampling from
the trees built after iteration k - 1 and recording, at every path vertex x with
sampled direction w (mixture pdf p), the estimate L(x, w) of the radiance arriving
along w; the energy L cos / p (``product``, the Lambertian integrand, default) or L / p
(Mueller et al.) is splatted into a *building* tree of the same structure (every
quadtree level adds it, so a node's energy estimates the integral over its directions).
``build`` then, after each training iteration of n passes:

1. spatial refinement: a leaf that received more than c sqrt(n) records is halved,
   recursively (each half assumed to get half), both halves copying its quadtree;
2. the building trees become the sampling trees; each keeps guiding (share beta) only
   if its records estimate the mixture's variance E[(f / p_mix)^2] - I^2 at least
   ``min_gain`` times below cosine sampling's E[(f / (cos / pi))^2] - I^2, f = L cos / pi,
   I = E[f / p] their common mean, all from the same records by importance weights
   (else beta = 0 there: cosine sampling at the unguided cost, while its data keeps
   being recorded);
3. new building trees: a quadrant whose share of its tree's energy exceeds rho is a
   node (down to ``max_depth`` levels; a quadrant that was a leaf is split with a
   quarter of its energy in each child), other quadrants are leaves, their energies
   set to ``decay`` d times the energies just learnt (projected onto the new structure;
   the halves of a halved leaf a half each), so the next tree learns from
   d E_k + E_{k+1}: every iteration's energies estimate the same integrals whatever
   guide sampled them, and a tree keeps what its iterations saw (statistics kept across
   iterations, as OpenPGL's fields keep theirs; d = 1 by default, which cut the door
   ajar's relMSE ratio at 60 s from 0.66x to 0.51x, results page; PPG 2017 resets the
   energies, d = 0).

Russian roulette takes its survival probability from the *unguided* throughput (the
guide's cos / (pi p_mix) weights divided out, as Cycles does), so the paths the guide
sends towards the light are not the ones it kills, and a record of a vertex whose
segment survived the roulette with probability q carries L / q, so the records stay
unbiased under roulette (Mueller et al. turn roulette off on guided vertices instead).

Three options of Mueller's "Practical Path Guiding in Production" (2019), off by default
(what each bought is on the results page): ``spatial_filter="stochastic"`` trains, with
each record, the leaf at its vertex jittered uniformly within the vertex's own leaf box
(a stochastic box filter over space: a leaf learns from its neighbours' records too);
``directional_filter="box"`` spreads a record's energy over a square of the side of the
quadtree leaf it falls in, centred on its direction, each quadrant getting the share it
overlaps; ``share_loss="kl"`` / ``"variance"`` learns each tree's share beta by Adam on
the KL divergence (or relative variance) of the mixture to the records' integrand
(``_splat``), replacing the on / off test of step 2.

What is recorded is the radiance NEE does not already find: with NEE on (``mis`` /
``nee``) an emitter hit straight through w is left out of L(x, w) (as the Q-guide's
targets do; ``direct=True`` keeps it, as Mueller et al.); with ``bsdf`` it is part of
it. A tree without energy has beta = 0, so before the first build the guide traces
exactly the unguided image (tested bit for bit). Directions come from
beta p_guide + (1 - beta) cos / pi, and that mixed pdf enters the estimator and both
MIS weights: the image is unbiased given the trees it sampled with, which are fixed
during an iteration.

Unbiased and tested; what it gains (or costs) on each scene is on the results page
(``mcnn-render bench guiding``, benchmarks/README.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from numba import njit

from . import sdtree_numba as sk
from .options import GUIDE_SD_TREE, SDTreeOptions

MAX_LEAVES = 1 << 16
_warm = False  # warm_up ran in this process


SPATIAL_FILTERS = ("nearest", "stochastic")
DIRECTIONAL_FILTERS = ("nearest", "box")
SHARE_LOSSES = ("none", "kl", "variance")
SHARE_LEARNING_RATE, SHARE_L2 = 0.01, 0.01  # Adam's step and the L2 pull of theta (PPG 2019's)
# a learnt share stays <= 0.95: cosine sampling keeps 5 % of the directions, so a quadrant
# the tree has no energy in (pdf 0) is still sampled with a bounded weight
SHARE_LOGIT_RANGE = (-20.0, math.log(0.95 / 0.05))


@njit(cache=True, error_model="numpy")
def _splat(building, spatial, tree, sd, jitter, counts, gain, share, beta, product, box_splat, share_power):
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
                _share_step(share, t, f, p, p_tree, p_cos, share_power, beta)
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
            _splat_box(b_child, b_energy, root, uu, vv, val, stack_node, stack_square)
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
def _share_step(share, t, f, p, p_tree, p_cos, power, prior):
    """One Adam step (beta1 0.9, beta2 0.999, eps 1e-8) of tree t's share logit, pulled
    towards logit ``prior`` (``_splat``)."""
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
def _splat_box(b_child, b_energy, root, u, v, val, stack_node, stack_square):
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
def _refine(d_child, d_energy, d_start, rho, max_depth, out_child, out_energy, out_start):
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
def _leaf(s_child, s_axis, box, p, n):
    return sk.spatial_leaf(s_child, s_axis, box, p[0], p[1], p[2], sk.normal_class(n[0], n[1], n[2]))


@njit(cache=True, error_model="numpy")
def _sample_many(s_child, s_axis, s_dtree, box, d_child, d_energy, d_start, points, normals, u, out):
    for i in range(points.shape[0]):
        leaf = _leaf(s_child, s_axis, box, points[i], normals[i])
        root = d_start[s_dtree[leaf]]
        if sk.tree_energy(d_energy, root) > 0:
            su, sv, _ = sk.dtree_sample(d_child, d_energy, root, u[i, 0], u[i, 1])
        else:
            su, sv = u[i, 0], u[i, 1]
        out[i, 0], out[i, 1], out[i, 2] = sk.square_to_direction(su, sv)


@njit(cache=True, error_model="numpy")
def _pdf_many(s_child, s_axis, s_dtree, box, d_child, d_energy, d_start, points, normals, w, out):
    for i in range(points.shape[0]):
        leaf = _leaf(s_child, s_axis, box, points[i], normals[i])
        root = d_start[s_dtree[leaf]]
        if sk.tree_energy(d_energy, root) > 0:
            out[i] = sk.guide_direction_pdf(d_child, d_energy, root, w[i, 0], w[i, 1], w[i, 2])
        else:
            out[i] = 1 / (4 * math.pi)


class SDTreeGuide:
    """Record / build / sample / pdf of a practical-path-guiding SD-tree.

    ``box``: (lo, hi) of the region the spatial trees cover, in the packed scene's
    frame (``for_scene`` uses the scene's bounding cube); there is one spatial tree per
    normal class (the dominant axis and sign of the shading normal); ``beta``: the
    guide's share of sampled directions where its tree holds data;
    ``spatial_threshold``: c of the c sqrt(2^k) records above which a leaf is halved;
    ``rho``: the energy share above which a quadrant is subdivided; ``max_depth``:
    quadtree levels; ``min_gain``: a tree keeps guiding only while its records estimate
    the mixture's variance min_gain times below cosine sampling's (else it samples
    cosine-weighted directions at the unguided cost); ``product``: learn
    L(x, w) cos(theta), the Lambertian integrand (records L cos / p), instead of Mueller
    et al.'s L(x, w) (records L / p); ``direct``: L holds the light of an emitter hit
    straight through w also with NEE on (as Mueller et al.), instead of only what NEE
    does not find; ``clamp``: records' L clamped at clamp times the mean nonzero L of
    their kernel call before they train the trees (0: off); ``decay``: the share of its
    energies a tree keeps into the next iteration (1, the default: all of them; 0: PPG's
    reset; module docstring).
    """

    kind = GUIDE_SD_TREE  # the compiled core's specialisation for this guide
    method = "sd-tree"

    def __init__(
        self,
        box: tuple,
        beta: float = 0.3,
        spatial_threshold: float = 4000.0,
        rho: float = 0.01,
        max_depth: int = 20,
        product: bool = True,
        direct: bool = False,
        min_gain: float = 1.2,
        clamp: float = 0.0,
        spatial_filter: str = "nearest",
        directional_filter: str = "nearest",
        share_loss: str = "none",
        decay: float = 1.0,
        seed: int = 0,
    ):
        lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in box)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi > lo).all()):
            raise ValueError(f"box=({lo.tolist()}, {hi.tolist()}): need finite corners with hi > lo")
        if not 0 < beta <= 1:
            raise ValueError(f"beta={beta}: the guide's share of directions must be in (0, 1]")
        if not (math.isfinite(spatial_threshold) and spatial_threshold >= 1):
            raise ValueError(f"spatial_threshold={spatial_threshold}: must be a number of records >= 1")
        if not 0 < rho < 1:
            raise ValueError(f"rho={rho}: the subdivision share must be in (0, 1)")
        if not 1 <= int(max_depth) <= 30:
            raise ValueError(f"max_depth={max_depth}: quadtree levels must be in [1, 30]")
        if not (math.isfinite(min_gain) and min_gain > 0):
            raise ValueError(f"min_gain={min_gain}: must be a finite number > 0 (1: guide wherever it helps)")
        self.min_gain = float(min_gain)
        if not (math.isfinite(clamp) and clamp >= 0):
            raise ValueError(f"clamp={clamp}: must be a finite multiple of the mean record >= 0 (0: off)")
        self.clamp = float(clamp)
        if not 0 <= decay <= 1:
            raise ValueError(
                f"decay={decay}: the share of its energies a tree keeps must be in [0, 1] (0: PPG's reset)"
            )
        self.decay = float(decay)
        for name, value, allowed in (
            ("spatial_filter", spatial_filter, SPATIAL_FILTERS),
            ("directional_filter", directional_filter, DIRECTIONAL_FILTERS),
            ("share_loss", share_loss, SHARE_LOSSES),
        ):
            if value not in allowed:
                raise ValueError(f"{name}={value!r}: expected one of {', '.join(allowed)}")
        self.spatial_filter, self.directional_filter, self.share_loss = (
            spatial_filter,
            directional_filter,
            share_loss,
        )
        self.seed = int(seed)
        self.options = SDTreeOptions(
            beta=beta,
            spatial_threshold=spatial_threshold,
            rho=rho,
            max_depth=int(max_depth),
            product=bool(product),
            direct=bool(direct),
            min_gain=self.min_gain,
            clamp=self.clamp,
            spatial_filter=spatial_filter,
            directional_filter=directional_filter,
            share_loss=share_loss,
            decay=self.decay,
            seed=self.seed,
        )
        self.box = np.concatenate([lo, hi])
        self.beta, self.spatial_threshold, self.rho, self.max_depth = (
            beta,
            spatial_threshold,
            rho,
            int(max_depth),
        )
        self.product, self.direct = bool(product), bool(direct)
        self.learning = True
        self.iterations = 0
        classes = 6  # spatial roots 0..5, one per normal class, each a leaf with its own tree
        self.s_child = np.full((classes, 2), -1, dtype=np.int64)
        self.s_axis = np.zeros(classes, dtype=np.int64)
        self.s_dtree = np.arange(classes, dtype=np.int64)
        self.d_child, self.d_energy, self.d_start = _empty_trees(classes)  # sampling: no data yet
        self.b_child, self.b_energy, self.b_start = _empty_trees(classes)  # building
        self.counts = np.zeros(classes)
        self.d_beta = np.full(classes, float(beta))  # each sampling tree's share of directions
        self.gain = np.zeros((classes, 4))
        # each tree's learned share (share_loss): logit, Adam's moments and steps, sum f / p, n
        self.share = np.zeros((classes, 6))
        top = SHARE_LOGIT_RANGE[1]
        self.share[:, 0] = min(math.log(beta / (1 - beta)), top) if beta < 1 else top  # from beta up
        self.calls = 0  # record calls this iteration (the spatial filter's random stream)

    @classmethod
    def for_scene(cls, scene, **kw) -> SDTreeGuide:
        """The scene's bounding box made a cube (as Mueller et al.), padded by 1e-3 of its
        side, in the packed frame (``Scene.pack``'s origin offset subtracted)."""
        lo, hi = (b.numpy() - scene.center().numpy() for b in scene.bounds())
        side = float((hi - lo).max()) * (1 + 2e-3) + 1e-9
        mid = (lo + hi) / 2
        return cls((mid - side / 2, mid + side / 2), **kw)

    @classmethod
    def from_options(cls, scene, options) -> SDTreeGuide:
        """The guide of an ``SDTreeOptions`` for ``scene`` (``make_guide``)."""
        return cls.for_scene(scene, **dataclasses.asdict(options))

    # -- the compiled core --------------------------------------------------------------
    def tables(self) -> dict:
        """The arrays the compiled core (``rendering.tracer.pathtracer_numba``) samples from,
        fixed until the next ``build``. ``sd``: (s_child, s_axis, s_dtree, box, d_child,
        d_energy, d_start, d_beta, product, direct), ``sdtree_numba``'s layout."""
        return {
            "kind": self.kind,
            "learning": self.learning,
            "sd": (
                *self._lookup_arrays(),
                np.asarray(self.d_beta, dtype=np.float64),
                bool(self.product),
                bool(self.direct),
            ),
        }

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) what ``record`` and ``build`` call, once per
        process, so that a render's clock and time budget never pay for it: a throwaway
        guide records one segment and builds twice."""
        global _warm
        if _warm:
            return
        for box_splat in (False, True):  # both directional filters, every other option on
            scratch = SDTreeGuide(
                (self.box[:3], self.box[3:]),
                product=self.product,
                spatial_filter="stochastic",
                directional_filter="box" if box_splat else "nearest",
                share_loss="kl",
            )
            record = np.array([[0.5, 0.5, 1.0, 1.0, 1.0, 1.0, *self.box[:3], 0.0]])
            for _ in range(2):
                scratch.record({"records": (np.zeros(1, dtype=np.int64), record.copy())})
                scratch.build(1)
        _warm = True

    def record(self, out: dict) -> None:
        """Splat a kernel call's records (trees (N,), (N, RECORD_COLUMNS) in ``sdtree_numba``'s
        layout, one per traced segment) into the building trees, their gain statistics and,
        with ``share_loss``, the trees' shares (``_splat``)."""
        tree, sd = out["records"]
        if tree.size == 0 or not self.learning:
            return
        if not np.isfinite(sd).all():
            raise RuntimeError("non-finite radiance record: the scene produced NaN/Inf radiance")
        sd = np.ascontiguousarray(sd)
        sd[:, 2] = np.maximum(sd[:, 2], 0.0)
        if self.clamp > 0:  # one lucky record must not hold a leaf's energy (OpenPGL clamps too)
            positive = sd[:, 2] > 0
            if positive.any():
                np.minimum(sd[:, 2], self.clamp * sd[positive, 2].mean(), out=sd[:, 2])
        if self.spatial_filter == "stochastic":
            if sd.shape[1] < sk.RECORD_COLUMNS:
                raise ValueError(
                    f"records of {sd.shape[1]} columns: the stochastic spatial filter needs "
                    f"{sk.RECORD_COLUMNS} (sdtree_numba's layout, with each record's vertex)"
                )
            rng = np.random.default_rng([self.seed, self.iterations, self.calls])
            jitter = rng.random((sd.shape[0], 3))
        else:
            jitter = np.empty((0, 3))
        self.calls += 1
        learn_share = self.share_loss != "none"
        _splat(
            (self.b_child, self.b_energy, self.b_start),
            (self.s_child, self.s_axis, self.s_dtree, self.box),
            np.ascontiguousarray(tree, dtype=np.int64),
            sd,
            jitter,
            self.counts,
            self.gain,
            self.share,
            self.beta,
            self.product,
            self.directional_filter == "box",
            {"none": 0.0, "kl": 1.0, "variance": 2.0}[self.share_loss],
        )
        if learn_share:  # the next kernel call samples with the shares learnt so far
            self.d_beta = 1.0 / (1.0 + np.exp(-self.share[:, 0]))

    def build(self, passes: int) -> None:
        """End of a training iteration of ``passes`` passes: refine space, make the building
        trees the sampling trees, start new building trees (module docstring)."""
        threshold = self.spatial_threshold * math.sqrt(max(passes, 1))
        # a tree guides (beta) unless its records say the mixture's second moment is not
        # min_gain times below cosine sampling's (no records with data: try it)
        # variances, not second moments: both estimators have the mean sum(f / p) / n
        a, b, n, s = self.gain[:, 0], self.gain[:, 1], self.gain[:, 2], self.gain[:, 3]
        mean2 = np.where(n > 0, (s / np.maximum(n, 1)) ** 2, 0.0)
        var_mix = np.maximum(a / np.maximum(n, 1) - mean2, 0.0)
        var_cos = np.maximum(b / np.maximum(n, 1) - mean2, 0.0)
        pays = (n == 0) | (var_mix * self.min_gain < var_cos)
        source = self._refine_space(threshold)
        self.share = self.share[source]  # a halved leaf's halves start from its share
        if self.share_loss == "none":
            self.d_beta = np.where(pays, self.beta, 0.0)[source]
        else:  # the learnt share replaces the on / off test
            self.d_beta = 1.0 / (1.0 + np.exp(-self.share[:, 0]))
        self.gain = np.zeros((len(source), 4))
        self.calls = 0
        rows = [np.arange(self.b_start[t], self.b_start[t + 1]) for t in source]
        sizes = np.array([r.size for r in rows], dtype=np.int64)
        take = np.concatenate(rows)
        self.d_child, self.d_energy = self.b_child[take].copy(), self.b_energy[take].copy()
        self.d_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.b_child, kept, self.b_start = _refined(
            self.d_child, self.d_energy, self.d_start, self.rho, self.max_depth
        )
        # statistics kept across iterations (``decay``): the new building trees start from
        # decay times the energies just learnt, a halved leaf's halves from their share
        copies = np.bincount(source)[source].astype(np.float64)  # new trees sharing each one's old leaf
        self.b_energy = kept * (self.decay / np.repeat(copies, np.diff(self.b_start)))[:, None]
        self.counts = np.zeros(len(source))
        self.iterations += 1

    def _refine_space(self, threshold: float) -> list[int]:
        """Halve leaves with more than ``threshold`` records (recursively, each half taking
        half); returns, for each new tree index, the old tree it copies."""
        child, axis, dtree = list(map(list, self.s_child)), list(self.s_axis), list(self.s_dtree)
        source = list(range(len(self.counts)))
        leaves = [(s, float(self.counts[dtree[s]])) for s in range(len(dtree)) if child[s][0] < 0]
        while leaves:
            s, count = leaves.pop()
            if count <= threshold or len(source) >= MAX_LEAVES:
                continue
            first = len(child)
            child[s] = [first, first + 1]
            old_tree = dtree[s]
            for half in range(2):
                child.append([-1, -1])
                axis.append((axis[s] + 1) % 3)
                if half == 0:
                    dtree.append(old_tree)
                else:
                    dtree.append(len(source))
                    source.append(source[old_tree])
                leaves.append((first + half, count / 2))
            dtree[s] = -1
        self.s_child = np.array(child, dtype=np.int64).reshape(-1, 2)
        self.s_axis = np.array(axis, dtype=np.int64)
        self.s_dtree = np.array(dtree, dtype=np.int64)
        return source

    # -- across ranks ------------------------------------------------------------------
    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The building energies, record counts, gain sums and learnt shares a round of
        recording starts from."""
        return self.b_energy.copy(), self.counts.copy(), self.gain.copy(), self.share.copy()

    def merge(self, world, base: tuple) -> None:
        """Add what every rank recorded since ``base`` (its ``snapshot``, the same on every
        rank): the trees have one structure on every rank, built from the same sums; the
        learnt shares (and their Adam moments) move by the mean of the ranks' moves, so
        they are close to, not equal to, a one-process run's (whose steps are sequential)."""
        for name, start in zip(("b_energy", "counts", "gain", "share"), base):
            delta = torch.from_numpy(getattr(self, name) - start)
            world.all_reduce(delta)
            if name == "share":  # logit, moments, steps: the mean move; sum f / p and n: summed
                delta[:, :4] /= world.size
            setattr(self, name, start + delta.numpy())
        if self.share_loss != "none":
            self.d_beta = 1.0 / (1.0 + np.exp(-self.share[:, 0]))

    # -- sampling and density, for tests and users ---------------------------------------
    def _lookup_arrays(self) -> tuple:
        """The spatial and directional trees ``sdtree_numba``'s lookups read, in their order."""
        return self.s_child, self.s_axis, self.s_dtree, self.box, self.d_child, self.d_energy, self.d_start

    def sample(self, points: np.ndarray, normals: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World directions (N, 3) drawn from the guide at surface ``points`` (N, 3, packed
        frame) with shading ``normals`` (N, 3) from uniforms u (N, 2), and their solid-angle
        pdf (uniform 1 / (4 pi) where the tree holds no data)."""
        points, normals, u = (np.ascontiguousarray(a, np.float64) for a in (points, normals, u))
        w = np.empty((points.shape[0], 3))
        _sample_many(*self._lookup_arrays(), points, normals, u, w)
        return w, self.pdf(points, normals, w)

    def pdf(self, points: np.ndarray, normals: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The guide's solid-angle pdf of unit directions ``w`` (N, 3) at ``points``."""
        out = np.empty(points.shape[0])
        points, normals, w = (np.ascontiguousarray(a, np.float64) for a in (points, normals, w))
        _pdf_many(*self._lookup_arrays(), points, normals, w, out)
        return out

    def stats(self) -> dict:
        leaves = int((self.s_child[:, 0] < 0).sum())
        arrays = (
            self.s_child,
            self.s_axis,
            self.s_dtree,
            self.d_child,
            self.d_energy,
            self.d_start,
            self.d_beta,
        )
        building = (self.b_child, self.b_energy, self.b_start, self.counts, self.gain, self.share)
        return {
            "method": self.method,
            "leaves": leaves,
            "cells": leaves,
            "quadtree_nodes": int(self.d_child.shape[0]),
            "bytes": int(sum(a.nbytes for a in arrays)),
            "building_bytes": int(sum(a.nbytes for a in building)),
            "iterations": self.iterations,
            "guiding_leaves": int((self.d_beta[self.s_dtree[self.s_child[:, 0] < 0]] > 0).sum()),
            "min_gain": self.min_gain,
            "beta": self.beta,
            "spatial_threshold": self.spatial_threshold,
            "rho": self.rho,
            "product": self.product,
            "direct": self.direct,
            "spatial_filter": self.spatial_filter,
            "directional_filter": self.directional_filter,
            "share_loss": self.share_loss,
            "share_mean": float(self.d_beta[self.s_dtree[self.s_child[:, 0] < 0]].mean()),
            "options": dataclasses.asdict(self.options),
        }


def _empty_trees(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n quadtrees of one root node each, no energy."""
    return np.full((n, 4), -1, dtype=np.int64), np.zeros((n, 4)), np.arange(n + 1, dtype=np.int64)


def _refined(d_child, d_energy, d_start, rho, max_depth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_refine``'s (child, energy, start) of the new quadtrees."""
    capacity = 4 * d_child.shape[0] + 64 * (d_start.shape[0] - 1)
    while True:
        out_child = np.empty((capacity, 4), dtype=np.int64)
        out_energy = np.empty((capacity, 4))
        out_start = np.empty(d_start.shape[0], dtype=np.int64)
        rows = _refine(d_child, d_energy, d_start, rho, max_depth, out_child, out_energy, out_start)
        if rows >= 0:
            return out_child[:rows].copy(), out_energy[:rows].copy(), out_start
        capacity *= 2
