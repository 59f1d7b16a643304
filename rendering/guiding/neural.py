"""The neural guide: an mcnn path net learns, from the Q-learning guide's records, where
light comes from at every cell of the scene (the seed's "learn where radiance comes
from" with an artificial neural network; Mueller et al. 2019, "Neural importance
sampling", and Dong et al. 2023, "Neural parametric mixtures", learn such functions
from a tracer's records).

It is a ``QGuide`` (``rendering.guiding.qlearning``): the same hash grid of hemispheres
of rows x cols equal-area patches, the same bootstrapped targets recorded by the same
kernel code, so the compiled core samples it through the Q-guide's tables and a frozen
neural guide costs what a frozen Q-guide costs per sample. What differs is where the
patch probabilities come from. After each training iteration (``build``) the net
f_theta (a ``mcnn.PathMLP``, sparse from scratch on Sobol' walks) maps a cell's features
(its centre x in the scene's box, encoded as x, sin(2^j pi x), cos(2^j pi x) for
j < ``frequencies``, and the one-hot class of its normal: axis and sign) to logits
over the patches, trained by Adam on the cross-entropy

    loss = sum_c w_c sum_k T_ck (-log softmax(f_theta(x_c))_k) / sum_c w_c,

which is the KL divergence from each cell's table distribution T_c (its patches'
running-mean targets times C_k, shrunk towards the cell mean: the Q-guide's P) up to a
constant, with w_c = V_c / (V_c + 16) (V_c: the cell's visits; a cell seen a few times
counts less). The running mean per patch already divides out how often a patch was
sampled, so this is the records' L cos / p loss of the guiding literature aggregated
per patch. The net shares its weights across cells, so a cell with few records borrows
from its neighbours and from cells of the same orientation: where the table starves.
The net's prediction then replaces the cell mean as the prior each patch is shrunk
towards (the Q-guide's ``prior_visits`` v0):

    q_ck = (v_ck Q_ck + v0 N_ck pi Qbar_c / C_k) / (v_ck + v0),   P_ck ~ q_ck C_k,

with N_c = softmax(f_theta(x_c)) and Qbar_c the cell's mean target (so the prior carries
the energy pi Qbar_c, as the flat cell-mean prior does): a patch with many visits keeps
its own value, an unvisited one takes the net's. P is computed once per cell and baked
into the Q-guide's cumulative table; cells first reached after the last build keep the
cell-mean prior. Measured: on the door-ajar scene at 64 x 64 and 10 s (3 seeds) it gives
0.61x unguided relMSE against the Q-guide's 0.55x, its training taking about 15 % of the
samples (benchmarks/README.md has the equal-time rows). Deterministic per ``seed``
(the net's paths and initial weights; full-batch training).
"""

from __future__ import annotations

import dataclasses
import math
import time

import torch

from mcnn.mlp import PathMLP

from .options import NeuralOptions
from .qlearning import QGuide

CELL_WEIGHT_VISITS = 16.0  # w_c = V_c / (V_c + this)


class NeuralGuide(QGuide):
    """A Q-learning guide whose sampling distributions an mcnn path net learns (module docstring)."""

    method = "neural"

    def __init__(self, cell_size: float, box: tuple, options: NeuralOptions | None = None, learning=True):
        """``cell_size``: the hash grid's cell edge; ``box``: (centre (3,), half extent) of the
        scene in the packed frame, for the position encoding; ``options``: ``NeuralOptions``."""
        o = options = NeuralOptions() if options is None else options
        for name in ("hidden", "layers", "paths", "steps", "warm_steps"):
            value, least = getattr(o, name), 0 if name.endswith("steps") else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"neural guide {name}={value!r}: expected an integer >= {least}")
        if not (isinstance(o.frequencies, int) and 0 <= o.frequencies <= 16):
            raise ValueError(f"neural guide frequencies={o.frequencies!r}: expected an integer in [0, 16]")
        if not (math.isfinite(o.learning_rate) and o.learning_rate > 0):
            raise ValueError(f"neural guide learning_rate={o.learning_rate!r}: expected a number > 0")
        self.box_center = torch.as_tensor(box[0], dtype=torch.float64)
        self.box_half = float(box[1])
        self.net = None  # built on the first ``build`` (its input width is known already)
        self._net_keys = torch.zeros(0, dtype=torch.int64)  # cells the net's probabilities are for
        self._net_probs = torch.zeros(0, o.rows * o.cols, dtype=torch.float64)
        self.history: list[dict] = []  # per build: cells, loss, seconds
        super().__init__(
            cell_size,
            rows=o.rows,
            cols=o.cols,
            beta=o.beta,
            learning=learning,
            prior_visits=o.prior_visits,
        )
        self.options = dataclasses.replace(o, cell_size=self.cell_size)

    @classmethod
    def from_options(cls, scene, options: NeuralOptions) -> NeuralGuide:
        """The guide of a ``NeuralOptions`` for ``scene`` (``make_guide``): cells of
        ``cell_size`` (default the scene's extent / 8), positions encoded in the scene's
        box (in the packed frame the tracer's points are in: ``Scene.center`` subtracted)."""
        lo, hi = scene.bounds()
        center = (lo + hi) / 2 - scene.center()
        cell_size = scene.extent() / 8 if options.cell_size is None else options.cell_size
        return cls(cell_size, (center, scene.extent()), options)

    # -- the net's inputs ----------------------------------------------------------
    def features(self, keys: torch.Tensor) -> torch.Tensor:
        """(cells, 3 + 6 F + 6) float32 features of cell keys (``QGuide._keys``): the cell
        centre in [-1, 1]^3 of the scene's box, its sin / cos octaves, the normal class."""
        ijk = torch.stack([keys >> 43, (keys >> 23) & 0xFFFFF, (keys >> 3) & 0xFFFFF], 1) - (1 << 19)
        x = ((ijk.double() + 0.5) * self.cell_size - self.box_center) / self.box_half
        parts = [x]
        for j in range(self.options.frequencies):
            parts += [torch.sin(2**j * math.pi * x), torch.cos(2**j * math.pi * x)]
        parts.append(torch.nn.functional.one_hot(keys & 7, 6).double())
        return torch.cat(parts, 1).float()

    def _make_net(self, inputs: int) -> PathMLP:
        o = self.options
        sizes = (inputs, *([o.hidden] * o.layers), self.n)
        return PathMLP(  # paths and initial weights from ``seed`` alone (not torch's global RNG)
            sizes, walk="sobol", num_paths=max(o.paths, max(sizes)), seed=o.seed
        )

    def warm_up(self) -> None:
        """Before a render's clock: the one-time imports of the net's first training
        (torch's first optimizer imports ``torch._dynamo``: 2.4 s, measured, which the
        first ``build`` of a process paid inside the budget), and the Q-guide's own."""
        super().warm_up()
        torch.optim.Adam([torch.zeros(1, requires_grad=True)])

    # -- learning ----------------------------------------------------------------------
    def build(self, passes: int) -> None:
        """After a training iteration: the Q-guide's build, then the net trained on every
        cell's table distribution and its probabilities baked per cell (module docstring)."""
        super().build(passes)
        if not self.learning or self.Q.shape[0] == 0:
            return
        t0 = time.perf_counter()
        rows = self.slots  # the cells in key order
        keys, visits = self.keys, self.visits[rows].sum(1)
        table = self._table_probabilities()[rows]  # shrunk towards the cell means, not the net
        x = self.features(keys)
        first = self.net is None
        if first:
            self.net = self._make_net(x.shape[1])
            self._optimizer = torch.optim.Adam(self.net.parameters(), lr=self.options.learning_rate)
        w = (visits / (visits + CELL_WEIGHT_VISITS)).float()
        w = w / w.sum().clamp(min=1e-30)
        target = table.float()
        loss = torch.zeros(())
        self.net.train()
        for _ in range(self.options.steps if first else self.options.warm_steps):
            self._optimizer.zero_grad(set_to_none=True)
            logp = torch.log_softmax(self.net(x), dim=1)
            loss = -(w * (target * logp).sum(1)).sum()
            loss.backward()
            self._optimizer.step()
        self.net.eval()
        with torch.no_grad():
            net_probs = torch.softmax(self.net(x).double(), dim=1)
        self._net_keys, self._net_probs = keys.clone(), net_probs
        entropy = float(
            -(w.double() * (target.double() * target.double().clamp(min=1e-30).log()).sum(1)).sum()
        )
        self.history.append(
            {
                "cells": int(keys.numel()),
                "loss": float(loss.detach()),
                "kl": float(loss.detach()) - entropy,  # the weighted KL from the tables (nats)
                "seconds": time.perf_counter() - t0,
            }
        )
        self._refresh()

    def _sampling_prior(self) -> torch.Tensor | None:
        """The prior each patch is shrunk towards: the net's share of the cell's energy,
        N_ck pi Qbar_c / C_k (Qbar_c: the cell's mean target, whose flat prior carries the
        energy pi Qbar_c), in cells the net has seen; the cell mean in the others."""
        mean = self.cell_means()
        if self._net_keys.numel() == 0 or mean.shape[0] == 0:
            return None
        key_of_row = torch.empty(mean.shape[0], dtype=torch.int64)
        key_of_row[self.slots] = self.keys
        pos = torch.searchsorted(self._net_keys, key_of_row).clamp(max=self._net_keys.numel() - 1)
        known = (self._net_keys[pos] == key_of_row)[:, None]
        net = self._net_probs[pos] * (math.pi / self.cos_integral) * mean
        return torch.where(known, net, mean.expand_as(net))

    def stats(self) -> dict:
        out = super().stats()
        net = self.net or self._make_net(self.features(torch.zeros(1, dtype=torch.int64)).shape[1])
        out.update(
            {
                "net_sizes": list(net.sizes),
                "net_parameters": int(net.nnz),
                "net_density": net.nnz / net.dense_nnz,
                "training": self.history,
                "training_seconds": sum(h["seconds"] for h in self.history),
            }
        )
        return out
