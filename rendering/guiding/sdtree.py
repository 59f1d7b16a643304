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
(``sdtree_kernels.splat``), replacing the on / off test of step 2.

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

from . import sdtree_kernels as kernels
from . import sdtree_numba as sk
from .options import GUIDE_SD_TREE, SDTreeOptions

MAX_LEAVES = 1 << 16
_warm = False  # warm_up ran in this process


SPATIAL_FILTERS = ("nearest", "stochastic")
DIRECTIONAL_FILTERS = ("nearest", "box")
SHARE_LOSSES = ("none", "kl", "variance")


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
        self.d_child, self.d_energy, self.d_start = kernels.empty_trees(classes)  # sampling: no data yet
        self.b_child, self.b_energy, self.b_start = kernels.empty_trees(classes)  # building
        self.counts = np.zeros(classes)
        self.d_beta = np.full(classes, float(beta))  # each sampling tree's share of directions
        self.gain = np.zeros((classes, 4))
        # each tree's learned share (share_loss): logit, Adam's moments and steps, sum f / p, n
        self.share = np.zeros((classes, 6))
        top = kernels.SHARE_LOGIT_RANGE[1]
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
        with ``share_loss``, the trees' shares (``sdtree_kernels.splat``)."""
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
        kernels.splat(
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
        self.b_child, kept, self.b_start = kernels.refined(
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
        kernels.sample_many(*self._lookup_arrays(), points, normals, u, w)
        return w, self.pdf(points, normals, w)

    def pdf(self, points: np.ndarray, normals: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The guide's solid-angle pdf of unit directions ``w`` (N, 3) at ``points``."""
        out = np.empty(points.shape[0])
        points, normals, w = (np.ascontiguousarray(a, np.float64) for a in (points, normals, w))
        kernels.pdf_many(*self._lookup_arrays(), points, normals, w, out)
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
