"""Path guiding by Q-learning (Dahm & Keller, "Learning light transport the reinforced
way", arXiv 1701.07403).

Q(x, w) approximates the radiance arriving at x from direction w. It lives on
discretised hemispheres of n = rings x sectors equal-area patches (rings equal in
cos(theta), sectors equal in phi, each of solid angle 2 pi / n) around the shading
normal, one hemisphere per cell of a spatial hash grid over the surfaces; a cell
exists only once a path reaches it. After a path goes from x in direction w to y:

    Q(x, w) <- (1 - a) Q(x, w) + a (Le(y, -w) + (2 pi / n) sum_k fs(y) cos(t_k) Q(y, w_k)),

with a = 1 / (1 + visits(x, w)) (so Q is the running mean of its targets; applied
to a whole wavefront at once by scatter-adds) and, for Lambertian y, fs = rho / pi.
Q is the mean over RGB.

Sampling: patch k with probability Q_k / sum Q (``product=True``: Q_k cos_k / sum,
measured worse on ``occluded``), then uniformly inside it, so
p_guide(w) = n Q_k / (2 pi sum Q); a cell whose Q is all zero falls back to the
uniform hemisphere, 1 / (2 pi).

Status: unbiased (guided and unguided renders agree, tested) but not yet useful: on
``occluded`` at 256 spp it measured RMSE 0.020 against 0.011 unguided, at 3x the
time per sample. Issue 6 stays open for tuning (training passes, cell size, Q
initialisation) and its benchmark. The integrator mixes it with cosine sampling,
p = beta p_guide + (1 - beta) cos / pi, which is never zero on the hemisphere, and
uses that p in the estimator and in MIS with NEE, so each pass stays unbiased given
the Q it sampled with (the guide learns online, between bounces and passes).
"""
from __future__ import annotations

import math

import torch

from mcnn.qmc import MASK32, hash32


class QGuide:
    """Sample / pdf / update of a Q-learning guide over a spatial hash grid."""

    def __init__(self, cell_size: float, rings: int = 8, sectors: int = 16, beta: float = 0.5,
                 constant_alpha: float | None = None, product: bool = False):
        if not cell_size > 0:
            raise ValueError(f"cell_size={cell_size}: must be > 0")
        if not 0 < beta <= 1:
            raise ValueError(f"beta={beta}: the guide's share of directions must be in (0, 1]")
        self.cell_size, self.rings, self.sectors, self.beta = cell_size, rings, sectors, beta
        self.constant_alpha = constant_alpha
        self.product = product
        self.n = rings * sectors
        self.keys = torch.zeros(0, dtype=torch.int64)  # sorted cell keys
        self.slots = torch.zeros(0, dtype=torch.int64)  # slot of each sorted key
        self.Q = torch.zeros(0, self.n, dtype=torch.float64)  # (cells, patches)
        self.visits = torch.zeros(0, self.n, dtype=torch.float64)

    # -- cells -----------------------------------------------------------------
    def _keys(self, p: torch.Tensor, ns: torch.Tensor) -> torch.Tensor:
        """Hash of the grid cell of p and the dominant axis and sign of its normal."""
        ijk = torch.floor(p / self.cell_size).long()
        axis = ns.abs().argmax(dim=1)
        side = (ns.gather(1, axis[:, None])[:, 0] > 0).long()
        h = hash32(ijk[:, 0] & MASK32)
        h = hash32(h ^ (ijk[:, 1] & MASK32))
        h = hash32(h ^ (ijk[:, 2] & MASK32))
        return (h << 3) | (axis * 2 + side)  # distinct normal classes never collide

    def cells(self, p: torch.Tensor, ns: torch.Tensor) -> torch.Tensor:
        """(N,) slot of each point's cell, allocating the cells not seen before."""
        keys = self._keys(p, ns)
        pos = torch.searchsorted(self.keys, keys)
        known = (pos < self.keys.numel()) & (self.keys[pos.clamp(max=max(self.keys.numel() - 1, 0))] == keys) \
            if self.keys.numel() else torch.zeros_like(keys, dtype=torch.bool)
        new = torch.unique(keys[~known])
        if new.numel():
            first = self.Q.shape[0]
            self.Q = torch.cat([self.Q, torch.zeros(new.numel(), self.n, dtype=torch.float64)])
            self.visits = torch.cat([self.visits, torch.zeros(new.numel(), self.n, dtype=torch.float64)])
            all_keys = torch.cat([self.keys, new])
            all_slots = torch.cat([self.slots, first + torch.arange(new.numel())])
            order = torch.argsort(all_keys)
            self.keys, self.slots = all_keys[order], all_slots[order]
        return self.slots[torch.searchsorted(self.keys, keys)]

    # -- directions --------------------------------------------------------------
    def patch_of(self, local: torch.Tensor) -> torch.Tensor:
        """Patch index of local directions (z = cos theta >= 0)."""
        ring = (local[:, 2].clamp(0, 1 - 1e-12) * self.rings).long()
        phi = torch.atan2(local[:, 1], local[:, 0]) % (2 * math.pi)
        sector = (phi / (2 * math.pi) * self.sectors).long().clamp(max=self.sectors - 1)
        return ring * self.sectors + sector

    def _cos_centres(self) -> torch.Tensor:
        """(n,) cos(theta) at the centre of every patch."""
        c = (torch.arange(self.rings, dtype=torch.float64) + 0.5) / self.rings
        return c.repeat_interleave(self.sectors)

    def _distribution(self, cell: torch.Tensor) -> torch.Tensor:
        """(N, n) patch probabilities ~ Q_k cos_k (the Lambertian integrand); uniform where Q is 0."""
        q = self.Q[cell] * (self._cos_centres() if self.product else 1.0)
        total = q.sum(dim=1, keepdim=True)
        return torch.where(total > 0, q / torch.where(total > 0, total, 1.0), 1.0 / self.n)

    def pdf(self, cell: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf of the guide for local directions (0 below the surface)."""
        probs = self._distribution(cell).gather(1, self.patch_of(local)[:, None])[:, 0]
        return torch.where(local[:, 2] > 0, probs * self.n / (2 * math.pi), 0.0)

    def sample(self, cell: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Local directions (N, 3) and their guide pdf from uniforms u (N, 3)."""
        cdf = torch.cumsum(self._distribution(cell), dim=1)
        cdf[:, -1] = 1.0
        k = torch.searchsorted(cdf, u[:, :1].contiguous(), right=True)[:, 0].clamp(max=self.n - 1)
        ring, sector = k // self.sectors, k % self.sectors
        z = (ring.double() + u[:, 1]) / self.rings  # cos(theta) uniform in the ring
        phi = 2 * math.pi * (sector.double() + u[:, 2]) / self.sectors
        r = torch.sqrt((1 - z * z).clamp(min=0))
        local = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)
        return local, self.pdf(cell, local)

    # -- learning ----------------------------------------------------------------
    def incident_estimate(self, cell: torch.Tensor, rho_mean: torch.Tensor) -> torch.Tensor:
        """(2 pi / n) sum_k (rho / pi) cos(t_k) Q(y, w_k): radiance y reflects, from its Q."""
        cos_k = (torch.arange(self.rings, dtype=torch.float64) + 0.5) / self.rings
        cos_k = cos_k.repeat_interleave(self.sectors)  # (n,) patch centres
        return (2 * math.pi / self.n) * (rho_mean / math.pi) * (self.Q[cell] @ cos_k)

    def update(self, cell: torch.Tensor, patch: torch.Tensor, target: torch.Tensor) -> None:
        """Q(cell, patch) <- running mean of its targets (or a constant-alpha blend)."""
        flat = cell * self.n + patch
        count = torch.zeros(self.Q.numel(), dtype=torch.float64).index_add_(0, flat, torch.ones_like(target))
        total = torch.zeros(self.Q.numel(), dtype=torch.float64).index_add_(0, flat, target)
        q, v = self.Q.view(-1), self.visits.view(-1)
        hit = count > 0
        mean = total[hit] / count[hit]
        if self.constant_alpha is None:
            q[hit] = (q[hit] * v[hit] + total[hit]) / (v[hit] + count[hit])
        else:
            q[hit] = (1 - self.constant_alpha) * q[hit] + self.constant_alpha * mean
        v[hit] += count[hit]

    def stats(self) -> dict:
        return {"cells": int(self.Q.shape[0]), "patches_per_cell": self.n,
                "bytes": int(self.Q.numel() * 8 * 2 + self.keys.numel() * 16)}
