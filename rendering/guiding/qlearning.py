"""Path guiding by Q-learning (Dahm & Keller, "Learning light transport the reinforced
way", arXiv 1701.07403).

Q(x, w) approximates the radiance arriving at x from direction w. It lives on a
discretised hemisphere of n = rows x cols equal-area patches around the shading
normal, one hemisphere per cell of a spatial hash grid over the surfaces; a cell
exists only once a path reaches it (a sorted table of int64 keys packing the cell's grid
coordinates and the dominant axis and sign of the normal, so the two faces of a thin
wall never share a cell). The patches are the cells of a rows x cols grid
on the unit square, carried to the hemisphere by Shirley & Chiu's concentric map
("A low distortion map between disk and square", JGT 1997) followed by the
area-preserving disk-to-hemisphere map z = 1 - r^2 (Lambert's azimuthal projection),
so every patch has solid angle 2 pi / n and stays compact near the pole (unlike
rings in cos(theta) times sectors in phi, whose polar patches are thin wedges).

After a path goes from x in direction w to y, with NEE sampling the emitters at y:

    Q(x, w) <- (1 - a) Q(x, w) + a (rho_y / pi) (E_nee(y) + sum_k Q(y, w_k) C_k),

where E_nee(y) is the one-sample next-event estimate of the irradiance y gets
straight from the emitters, C_k = integral of cos over patch k, and a = 1 / (1 +
visits(x, w)) (so Q is the running mean of its targets; applied to a whole
wavefront at once by scatter-adds) or a constant. Q is the mean over RGB. This is
Dahm & Keller's update with Le(y, -w) left out and y's direct light taken from its
NEE sample: Q(x, w) is then the *reflected* radiance arriving from w, the part that
next-event estimation does not already find, and the direct part of the target is
a low-variance estimate instead of a rare hit on an emitter. With the ``bsdf``
strategy (no NEE) the integrator passes E_nee = 0 and adds Le(y, -w) instead.

Sampling: patch k with probability P_k ~ Q_k C_k (``product``, the default: the
Lambertian integrand L cos integrated over the patch; ``product=False``: ~ Q_k, which
sends as many samples towards a bright patch at the horizon as at the zenith), then
uniformly inside it, so p_guide(w) = n P_k / (2 pi); a cell whose Q is all zero
falls back to the uniform hemisphere, 1 / (2 pi). The integrator mixes it with
cosine sampling, p = beta p_guide + (1 - beta) cos / pi, which is never zero on the
hemisphere, and uses that p in the estimator and in MIS with NEE, so the estimate is
unbiased given the Q it sampled with. The patch probabilities of all cells are kept
as one flat cumulative table, cell c occupying (c, c + 1], so drawing a patch for N
points in any cells is a binary search (within the cell's row) and a pdf is a single
gather.

``prior_visits`` v0 shrinks each patch towards its cell's mean target before the
probabilities are formed, P_k ~ (v_k Q_k + v0 Q_cell) / (v_k + v0), so a patch with
few visits is not trusted to be dark (each direction the guide wrongly deems dark
costs a weight of 1 / (1 - beta) per bounce).

Unbiased and tested; what it gains (or costs) on each scene is on the results page
(``mcnn-render bench guiding``, benchmarks/README.md). ``tables`` / ``record`` serve the compiled core
(``rendering.guiding.qlearning_numba``), ``snapshot`` / ``merge`` runs across processes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from . import qlearning_numba as qk
from .options import GUIDE_Q_LEARNING, QLearningOptions

MAX_PATCH_SIDE = 64  # rows and cols: 4096 patches a cell at most (32 kB of Q per cell)
MAX_SLOT_GRID = 1 << 22  # entries of the kernel's dense cell lookup (16 MB of int32)


def _concentric(uv: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Shirley & Chiu's (1997) concentric square-to-disk map of (N, 2) points of [0, 1]^2:
    the square point (a, b) in [-1, 1]^2 and its disk point's signed radius r and angle phi."""
    a, b = 2 * uv[:, 0] - 1, 2 * uv[:, 1] - 1
    first = a.abs() > b.abs()
    safe_a = torch.where(a == 0, 1.0, a)
    safe_b = torch.where(b == 0, 1.0, b)
    r = torch.where(first, a, b)
    phi = torch.where(first, (math.pi / 4) * (b / safe_a), math.pi / 2 - (math.pi / 4) * (a / safe_b))
    return a, b, r, phi


def square_to_hemisphere(uv: torch.Tensor) -> torch.Tensor:
    """(N, 2) points of [0, 1]^2 -> (N, 3) unit directions with z >= 0, area-preserving:
    concentric square-to-disk map (Shirley & Chiu 1997), then z = 1 - r^2."""
    _, _, r, phi = _concentric(uv)
    r2 = r * r
    s = torch.sqrt((2 - r2).clamp(min=0))
    return torch.stack([r * s * torch.cos(phi), r * s * torch.sin(phi), 1 - r2], dim=1)


def hemisphere_to_square(w: torch.Tensor) -> torch.Tensor:
    """Inverse of ``square_to_hemisphere`` for unit directions with z >= 0."""
    r = torch.sqrt((1 - w[:, 2]).clamp(0, 1))
    planar = torch.sqrt(w[:, 0] ** 2 + w[:, 1] ** 2).clamp(min=1e-300)
    x, y = r * w[:, 0] / planar, r * w[:, 1] / planar  # the disk point
    first = x.abs() >= y.abs()
    safe_x = torch.where(x == 0, 1.0, x)
    safe_y = torch.where(y == 0, 1.0, y)
    a_first = torch.sign(x) * r
    a = torch.where(first, a_first, torch.sign(y) * r * (4 / math.pi) * torch.atan(x / safe_y))
    b = torch.where(first, a_first * (4 / math.pi) * torch.atan(y / safe_x), torch.sign(y) * r)
    return torch.stack([(a + 1) / 2, (b + 1) / 2], dim=1).clamp(0, 1)


def cosine_from_square(uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 2) points of [0, 1]^2 -> (N, 3) cosine-weighted directions about +z (pdf z / pi)
    and (N, 2) the points ``hemisphere_to_square`` maps them to: the concentric map to the
    disk (Shirley & Chiu 1997) lifted by Malley's method, z = sqrt(1 - r^2). The
    equal-area map (``square_to_hemisphere``) takes the same square ray (a, b) k to the same
    direction when its radius r k satisfies 1 - (r k)^2 = z, k = 1 / sqrt(1 + z): so the
    direction's patch needs no inverse map (no arctangent)."""
    a, b, r, phi = _concentric(uv)
    z = torch.sqrt((1 - r * r).clamp(min=0))
    k = 1 / torch.sqrt(1 + z)
    local = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)
    return local, torch.stack([(a * k + 1) / 2, (b * k + 1) / 2], dim=1).clamp(0, 1)


class QGuide:
    """Sample / pdf / update of a Q-learning guide over a spatial hash grid.

    ``cell_size``: edge of the grid cells (scene units); ``rows`` x ``cols``: patches
    per hemisphere; ``beta``: the guide's share of sampled directions;
    ``constant_alpha``: learning rate instead of 1 / (1 + visits); ``product``: sample
    patches ~ Q_k C_k (the Lambertian integrand) instead of ~ Q_k; ``learning``: update
    Q from the paths traced (set False to render with a trained, frozen guide).
    """

    kind = GUIDE_Q_LEARNING  # the compiled core's specialisation for this guide
    method = "q-learning"

    def __init__(
        self,
        cell_size: float,
        rows: int = 8,
        cols: int = 16,
        beta: float = 0.5,
        constant_alpha: float | None = None,
        product: bool = True,
        learning: bool = True,
        prior_visits: float = 4.0,
        decay: float = 1.0,
    ):
        if not (isinstance(cell_size, (int, float)) and math.isfinite(cell_size) and cell_size > 0):
            raise ValueError(f"cell_size={cell_size}: must be a finite number > 0 (scene units)")
        if not (1 <= int(rows) <= MAX_PATCH_SIDE and 1 <= int(cols) <= MAX_PATCH_SIDE):
            raise ValueError(
                f"rows={rows}, cols={cols}: patches per hemisphere side must be in [1, {MAX_PATCH_SIDE}] "
                "(each cell holds rows x cols values)"
            )
        if not 0 < beta <= 1:
            raise ValueError(f"beta={beta}: the guide's share of directions must be in (0, 1]")
        if constant_alpha is not None and not 0 < constant_alpha <= 1:
            raise ValueError(
                f"constant_alpha={constant_alpha}: must be in (0, 1] or None for 1 / (1 + visits)"
            )
        self.cell_size, self.rows, self.cols, self.beta = float(cell_size), int(rows), int(cols), beta
        if not (math.isfinite(prior_visits) and prior_visits >= 0):
            raise ValueError(f"prior_visits={prior_visits}: must be a finite number >= 0")
        self.constant_alpha, self.product, self.learning = constant_alpha, product, learning
        self.prior_visits = float(prior_visits)
        if not (isinstance(decay, (int, float)) and 0 < decay <= 1):
            raise ValueError(f"decay={decay}: the share of visits kept per iteration must be in (0, 1]")
        self.decay = float(decay)
        self.n = self.rows * self.cols
        self.options = QLearningOptions(
            beta=beta,
            cell_size=self.cell_size,
            rows=self.rows,
            cols=self.cols,
            alpha=constant_alpha,
            product=product,
            prior_visits=self.prior_visits,
            decay=self.decay,
        )
        self.cos_integral = self._cos_integrals()  # (n,) C_k
        # sorted cell keys, the slot of each (and the kernel's slot grid made of both)
        self._set_cells(torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int64))
        self.Q = torch.zeros(0, self.n, dtype=torch.float64)  # (cells, patches)
        self.visits = torch.zeros(0, self.n, dtype=torch.float64)
        self._refresh()

    @classmethod
    def for_scene(cls, scene, cell_size: float | None = None, **kw) -> QGuide:
        """The guide ``mcnn-render render --guiding q-learning`` uses: cells of
        ``cell_size`` (default: the scene's extent / 8), other options as given."""
        return cls(scene.extent() / 8 if cell_size is None else cell_size, **kw)

    @classmethod
    def from_options(cls, scene, options) -> QGuide:
        """The guide of a ``QLearningOptions`` for ``scene`` (``make_guide``)."""
        guide = cls.for_scene(
            scene,
            cell_size=options.cell_size,
            rows=options.rows,
            cols=options.cols,
            beta=options.beta,
            constant_alpha=options.alpha,
            product=options.product,
            prior_visits=options.prior_visits,
            decay=options.decay,
        )
        guide.options = options
        return guide

    # -- cells -----------------------------------------------------------------
    def _keys(self, p: torch.Tensor, ns: torch.Tensor) -> torch.Tensor:
        """Cell key: the grid coordinates (20 bits each, offset by 2^19) and the dominant
        axis and sign of the normal (3 bits), packed into one int64 without collisions."""
        ijk = (torch.floor(p / self.cell_size).long() + (1 << 19)).clamp(0, (1 << 20) - 1)
        axis = ns.abs().argmax(dim=1)
        side = (ns.gather(1, axis[:, None])[:, 0] > 0).long()
        return (ijk[:, 0] << 43) | (ijk[:, 1] << 23) | (ijk[:, 2] << 3) | (axis * 2 + side)

    def cells(self, p: torch.Tensor, ns: torch.Tensor) -> torch.Tensor:
        """(N,) slot of each point's cell; while learning, cells not seen before are
        allocated, else they are -1 (sampled uniformly)."""
        return self._slots_of_keys(self._keys(p, ns))

    def _slots_of_keys(self, keys: torch.Tensor) -> torch.Tensor:
        """(N,) slots of cell keys (allocating unseen cells while learning, else -1)."""
        m = self.keys.numel()
        if m:
            pos = torch.searchsorted(self.keys, keys).clamp(max=m - 1)
            known = self.keys[pos] == keys
        else:
            pos, known = keys, torch.zeros_like(keys, dtype=torch.bool)
        if known.all():
            return self.slots[pos]
        if not self.learning:
            return torch.where(known, self.slots[pos] if m else pos, -1)
        new = torch.unique(keys[~known])
        first = self.Q.shape[0]
        self.Q = torch.cat([self.Q, torch.zeros(new.numel(), self.n, dtype=torch.float64)])
        self.visits = torch.cat([self.visits, torch.zeros(new.numel(), self.n, dtype=torch.float64)])
        all_keys = torch.cat([self.keys, new])
        all_slots = torch.cat([self.slots, first + torch.arange(new.numel())])
        order = torch.argsort(all_keys)
        self._set_cells(all_keys[order], all_slots[order])
        self._refresh()
        return self.slots[torch.searchsorted(self.keys, keys)]

    # -- directions --------------------------------------------------------------
    def patch_of(self, local: torch.Tensor) -> torch.Tensor:
        """Patch index (row * cols + col) of local directions (z = cos theta >= 0)."""
        return self.patch_of_square(hemisphere_to_square(local))

    def patch_of_square(self, uv: torch.Tensor) -> torch.Tensor:
        """Patch index of points of the square (``hemisphere_to_square``'s)."""
        col = (uv[:, 0] * self.cols).long().clamp(0, self.cols - 1)
        row = (uv[:, 1] * self.rows).long().clamp(0, self.rows - 1)
        return row * self.cols + col

    def _cos_integrals(self, sub: int = 32) -> torch.Tensor:
        """C_k = integral over patch k of cos(theta) dw, by a sub x sub midpoint rule on
        the square (the map is area-preserving: dw = 2 pi du dv); sum_k C_k = pi."""
        t = (torch.arange(sub, dtype=torch.float64) + 0.5) / sub
        uu, vv = torch.meshgrid(t, t, indexing="xy")
        out = torch.empty(self.rows, self.cols, dtype=torch.float64)
        for row in range(self.rows):
            for col in range(self.cols):
                uv = torch.stack([((col + uu) / self.cols).flatten(), ((row + vv) / self.rows).flatten()], 1)
                out[row, col] = square_to_hemisphere(uv)[:, 2].mean() * 2 * math.pi / self.n
        return out.flatten()

    def cell_means(self) -> torch.Tensor:
        """(cells, 1) each cell's mean target over its visits (0 in a cell not visited)."""
        return (self.Q * self.visits).sum(1, keepdim=True) / self.visits.sum(1, keepdim=True).clamp(min=1)

    def _table_probabilities(self, prior: torch.Tensor | None = None) -> torch.Tensor:
        """(cells, n) patch probabilities P_k ~ q_k C_k (or q_k), q_k = (v_k Q_k + v0 prior_k) /
        (v_k + v0): each patch shrunk towards a prior by ``prior_visits`` v0 (the cell's mean
        target unless ``prior`` (cells, n) is given); uniform in a cell whose q is all zero."""
        q, v0 = self.Q, self.prior_visits
        if v0 > 0:  # shrink every patch towards its prior, by visits
            prior = self.cell_means() if prior is None else prior
            q = (self.visits * self.Q + v0 * prior) / (self.visits + v0)
        q = q * self.cos_integral if self.product else q
        total = q.sum(dim=1, keepdim=True)
        return torch.where(total > 0, q / torch.where(total > 0, total, 1.0), 1.0 / self.n)

    def _sampling_prior(self) -> torch.Tensor | None:
        """What each patch is shrunk towards when the guide samples: its cell's mean target
        here (None); ``rendering.guiding.neural.NeuralGuide``'s network predicts it."""
        return None

    def _refresh(self) -> None:
        """Rebuild the patch probabilities P (cells, n), the flat cumulative table and
        each cell's sum_k Q_k C_k from Q (after every update)."""
        probs = self._table_probabilities(self._sampling_prior())
        # one float32 table of each cell's cumulative probabilities (the compiled core's: 512
        # bytes a cell of 128 patches, a quarter of a float64 CDF and P, so more cells stay in
        # cache); P is that table's own differences, so sampling and pdf agree exactly
        cdf = torch.cumsum(probs, dim=1)
        cdf[:, -1] = 1.0
        self.cdf32 = cdf.float().contiguous()
        exact = self.cdf32.double()
        self.P = torch.diff(exact, dim=1, prepend=torch.zeros(exact.shape[0], 1, dtype=torch.float64))
        self.cdf_flat = (exact + torch.arange(self.Q.shape[0], dtype=torch.float64)[:, None]).flatten()
        self.irradiance = self.Q @ self.cos_integral  # (cells,) sum_k Q_k C_k

    def _set_cells(self, keys: torch.Tensor, slots: torch.Tensor) -> None:
        """The sorted cell keys and their slots, and the slot grid derived from them (rebuilt
        only when the cells change, not after every update)."""
        self.keys, self.slots = keys, slots
        self.slot_grid, self.slot_grid_box = self._slot_grid()

    def _slot_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Every cell's slot in a dense table over the box of grid coordinates the cells
        span (6 normal classes per grid point, -1 where the guide holds no cell): the
        compiled core's O(1) lookup (``qlearning_numba.grid_slot``), for a box of at most
        ``MAX_SLOT_GRID`` entries (else empty: the kernel binary-searches the keys)."""
        keys = self.keys.numpy()
        if keys.size == 0:
            return np.zeros(0, np.int32), np.zeros(6, np.int64)
        ijk = np.stack([keys >> 43, (keys >> 23) & 0xFFFFF, (keys >> 3) & 0xFFFFF], 1)
        lo, extent = ijk.min(0), ijk.max(0) - ijk.min(0) + 1
        if int(np.prod(extent)) * 6 > MAX_SLOT_GRID:
            return np.zeros(0, np.int32), np.zeros(6, np.int64)
        grid = np.full(int(np.prod(extent)) * 6, -1, np.int32)
        rel = ijk - lo
        grid[((rel[:, 0] * extent[1] + rel[:, 1]) * extent[2] + rel[:, 2]) * 6 + (keys & 7)] = (
            self.slots.numpy()
        )
        return grid, np.concatenate([lo, extent]).astype(np.int64)

    def pdf_of_patch(self, cell: torch.Tensor, patch: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf n P_k / (2 pi) of the guide anywhere inside patch k of each cell
        (uniform, 1 / (2 pi), in cells the guide has not allocated: cell = -1)."""
        if not self.Q.shape[0]:
            return torch.full(patch.shape, 1 / (2 * math.pi), dtype=torch.float64)
        probs = self.P.view(-1)[cell.clamp(min=0) * self.n + patch]
        return torch.where(cell >= 0, probs, 1.0 / self.n) * (self.n / (2 * math.pi))

    def pdf(self, cell: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf of the guide for local directions (0 below the surface)."""
        return torch.where(local[:, 2] > 0, self.pdf_of_patch(cell, self.patch_of(local)), 0.0)

    def sample_local(self, cell: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(N, 3) local directions from uniforms u (N, 3): u0 picks the patch by a binary
        search in the flat cumulative table, (u1, u2) the point inside it."""
        known = cell >= 0
        k = torch.floor(u[:, 0] * self.n).long().clamp(max=self.n - 1)  # uniform for unknown cells
        if self.Q.shape[0] and known.any():
            c = cell[known]
            flat = torch.searchsorted(self.cdf_flat, (c.double() + u[known, 0]).contiguous(), right=True)
            k[known] = (flat - c * self.n).clamp(0, self.n - 1)
        row, col = k // self.cols, k % self.cols
        uv = torch.stack([(col.double() + u[:, 1]) / self.cols, (row.double() + u[:, 2]) / self.rows], 1)
        return square_to_hemisphere(uv)

    def sample(self, cell: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Local directions (N, 3) and their guide pdf from uniforms u (N, 3)."""
        local = self.sample_local(cell, u)
        return local, self.pdf(cell, local)

    # -- learning ----------------------------------------------------------------
    def reflected_estimate(self, cell: torch.Tensor, rho_mean: torch.Tensor) -> torch.Tensor:
        """(rho / pi) sum_k Q(y, w_k) C_k: the radiance y reflects of the light in its Q."""
        e = torch.where(cell >= 0, self.irradiance[cell.clamp(min=0)] if self.Q.shape[0] else 0.0, 0.0)
        return rho_mean / math.pi * e

    def update(self, cell: torch.Tensor, patch: torch.Tensor, target: torch.Tensor) -> None:
        """Q(cell, patch) <- running mean of its targets (or a constant-alpha blend)."""
        if not self.learning or cell.numel() == 0 or self.Q.numel() == 0:
            return
        applied = qk.apply_targets(  # on the tensors' own memory, one pass over the records
            np.ascontiguousarray(cell.numpy(), dtype=np.int64),
            np.ascontiguousarray(patch.numpy(), dtype=np.int64),
            np.ascontiguousarray(target.numpy(), dtype=np.float64),
            self.n,
            self.Q.view(-1).numpy(),
            self.visits.view(-1).numpy(),
            0.0 if self.constant_alpha is None else float(self.constant_alpha),
        )
        if applied < 0:
            raise RuntimeError("non-finite Q-learning target: the scene produced NaN/Inf radiance")
        if applied > 0:
            self._refresh()

    # -- the compiled core ----------------------------------------------------------
    def tables(self) -> dict:
        """The numpy tables the compiled core (``rendering.tracer.pathtracer_numba``) samples
        from: views, valid until the next ``update`` (the kernel reads them and never writes;
        the records of a call are applied after it returns). ``q``: (keys, slots, the slot
        grid and its box, the float32 cumulative table (cells x n, each row ending at 1), each
        cell's sum_k Q_k C_k, rows, cols, cell size, beta)."""
        return {
            "kind": self.kind,
            "learning": self.learning,
            "q": (
                self.keys.numpy(),
                self.slots.numpy(),
                self.slot_grid,
                self.slot_grid_box,
                self.cdf32.reshape(-1).numpy(),
                self.irradiance.numpy(),
                int(self.rows),
                int(self.cols),
                float(self.cell_size),
                float(self.beta),
            ),
        }

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) ``update``'s kernel outside any timed render
        (``record`` and ``build`` are torch code around it)."""
        qk.apply_targets(
            np.zeros(1, dtype=np.int64),
            np.zeros(1, dtype=np.int64),
            np.zeros(1),
            1,
            np.zeros(1),
            np.zeros(1),
            0.0,
        )

    def update_keys(
        self, keys: torch.Tensor, patch: torch.Tensor, target: torch.Tensor, slots: torch.Tensor | None = None
    ) -> None:
        """``update`` from cell keys (the kernel's records): cells not held yet are
        allocated first, as ``cells`` does while learning. ``slots``: the keys' slots where
        already known (the kernel looked them up; -1 elsewhere), so only the others are
        searched."""
        if not self.learning or keys.numel() == 0:
            return
        if slots is None:
            slot = self._slots_of_keys(keys)
        else:
            slot, unknown = slots.clone(), slots < 0
            if unknown.any():
                slot[unknown] = self._slots_of_keys(keys[unknown])
        self.update(slot, patch, target)

    def record(self, out: dict) -> None:
        """The guide interface's record (``rendering.guiding.sdtree``): apply a kernel call's
        records (keys, their slots or -1, patches, targets; ``update_keys``)."""
        keys, slots, patch, target = (torch.from_numpy(a) for a in out["records"])
        self.update_keys(keys, patch, target, slots)

    def build(self, passes: int) -> None:
        """The guide interface's build after a training iteration: Q learns online (the next
        iteration samples from the Q its records left); every patch keeps ``decay`` of its
        visits, so later (brighter, better bootstrapped) targets weigh more in the running
        mean: after k iterations a target of iteration j counts decay^(k - j) visits (the
        decayed statistics OpenPGL keeps across iterations)."""
        if self.learning and self.decay < 1:
            self.visits *= self.decay
            self._refresh()

    # -- across ranks --------------------------------------------------------------
    def snapshot(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sorted keys, Q, visits) in key order: the state a round of learning starts from."""
        return self.keys.clone(), self.Q[self.slots].clone(), self.visits[self.slots].clone()

    def merge(self, world, base: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> None:
        """Combine what every rank learnt since ``base`` (its ``snapshot``, the same on
        every rank) into one guide, identical on every rank.

        Cells: the union of the ranks' cells, in key order. Running means (alpha =
        1 / (1 + visits)): Q v (the sum of targets) and v are additive, so
        S = S_base + sum_r (S_r - S_base), v likewise, and Q = S / v: exactly the running
        mean of every rank's targets. Constant alpha: Q = Q_base + sum_r (Q_r - Q_base).
        """
        base_keys, base_q, base_v = base
        keys, q, v = self.snapshot()
        pos = torch.searchsorted(keys, base_keys)  # cells are never removed: base keys are a subset
        q_base, v_base = torch.zeros_like(q), torch.zeros_like(v)
        q_base[pos], v_base[pos] = base_q, base_v
        additive = self.constant_alpha is None
        delta_v = v - v_base
        delta = (q * v - q_base * v_base) if additive else (q - q_base)
        every_keys = _all_gather_rows(world, keys[:, None])
        every_delta = _all_gather_rows(world, torch.cat([delta, delta_v], 1))
        union = torch.unique(torch.cat([base_keys, *[k[:, 0] for k in every_keys]]))
        S = torch.zeros(union.numel(), self.n, dtype=torch.float64)
        V = torch.zeros_like(S)
        at = torch.searchsorted(union, base_keys)
        S[at] = base_q * base_v if additive else base_q
        V[at] = base_v
        for k, d in zip(every_keys, every_delta):  # rank order: the same sums on every rank
            at = torch.searchsorted(union, k[:, 0])
            S.index_add_(0, at, d[:, : self.n])
            V.index_add_(0, at, d[:, self.n :])
        self._set_cells(union, torch.arange(union.numel()))
        self.Q = torch.where(V > 0, S / V.clamp(min=1e-300), 0.0) if additive else S
        self.visits = V
        self._refresh()

    def stats(self) -> dict:
        return {
            "method": self.method,
            "cells": int(self.Q.shape[0]),
            "patches_per_cell": self.n,
            "bytes": int(
                self.Q.numel() * 8 * 2
                + self.cdf32.numel() * 4
                + self.keys.numel() * 16
                + self.irradiance.numel() * 8
            ),
            "cell_size": self.cell_size,
            "beta": self.beta,
            "visits": int(self.visits.sum()),
            "options": dataclasses.asdict(self.options),
        }


def _all_gather_rows(world, rows: torch.Tensor) -> list[torch.Tensor]:
    """Every rank's (m_r, k) tensor (m_r may differ between ranks), in rank order."""
    import torch.distributed as dist

    counts = [torch.zeros(1, dtype=torch.int64) for _ in range(world.size)]
    dist.all_gather(counts, torch.tensor([rows.shape[0]], dtype=torch.int64))
    most = max(int(c) for c in counts)
    padded = torch.zeros(most, rows.shape[1], dtype=rows.dtype)
    padded[: rows.shape[0]] = rows
    out = [torch.zeros_like(padded) for _ in range(world.size)]
    dist.all_gather(out, padded)
    return [o[: int(c)] for o, c in zip(out, counts)]
