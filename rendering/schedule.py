"""When a render trains its guide, and whether the guide pays: the decisions of the
iteration schedule (``rendering.driver._iterations``), made from the iterations' film sums
and clocks alone, so they are tested without rendering.

An iteration is a dict of ``driver._trace_passes``'s film sums (``L`` (P, 3), ``L2`` (P,),
``passes``, ``kernel_seconds``) with ``seconds`` (the wall clock since the last one ended)
and ``guided``. Every decision is the same on every rank (clocks averaged or maximised
over the ranks of ``world``), so the ranks trace the same iterations.
"""

from __future__ import annotations

import math
import time

import torch

from mcnn.distributed import World

PROBE_PASSES = 2  # unguided passes a guided render within a time budget starts with
DUEL_ROUNDS = 8  # at most, of a frozen guided and an unguided pass each, before the final iteration


def pays(guided: dict, unguided: list[dict], weighting: list[dict], world: World) -> bool:
    """Whether the frozen guide (iteration ``guided``) is more efficient than unguided tracing
    (``unguided``: the probe and the duel's unguided passes, their sample variances pooled):
    ``cost`` with the path loop's seconds, lower for the guide, the relative variance
    weighted by the training iterations (``weighting``: samples neither side's variance
    is taken from)."""
    weight = relative_weight(weighting)
    return cost([guided], weight, world) <= cost(unguided, weight, world)


def relative_weight(iterations: list[dict]) -> torch.Tensor:
    """(P,) relMSE's per-pixel weight 1 / (m^2 + 0.01), m the mean-of-RGB radiance of the
    ``iterations``' passes."""
    m = sum(it["L"] for it in iterations).mean(1) / sum(it["passes"] for it in iterations)
    return 1.0 / (m * m + 0.01)


def cost(its: list[dict], weight: torch.Tensor, world: World, seconds: str = "kernel_seconds") -> float:
    """Relative variance per pass times seconds per pass of iterations ``its`` (their sample
    variances pooled): the mean over pixels of the sample variance times ``weight``
    (``relative_weight``), times the iterations' ``seconds`` (the path loop's, or the
    wall clock's "seconds") per pass averaged over ranks, so every rank comes to the same
    number. Lower is more efficient: the time one unit of relMSE takes."""
    dof = sum(it["passes"] - 1 for it in its)
    s2 = sum((it["passes"] - 1) * sample_variance(it) for it in its) / dof
    per_pass = torch.tensor([sum(it[seconds] for it in its) / sum(it["passes"] for it in its)])
    per_pass = world.all_reduce(per_pass.double()) / world.size if world.active else per_pass
    return float((s2 * weight).mean()) * float(per_pass)


def balanced(iterations: list[dict], time_budget: float, world: World) -> bool:
    """Whether training has reached its balance with rendering (Mueller et al., "Practical
    path guiding for efficient light-transport simulation", 2017, "Balancing learning and
    rendering"): with tau_k = V_k B_k the budget to unit variance of
    training iteration k (``cost`` on the wall clock) and B^_k the budget left at its
    start, the final image rendered with iteration k's guide would have variance
    V^_k = tau_k / B^_k; training stops after the first iteration whose V^ exceeds its
    predecessor's (tau falls ever more slowly while B^ shrinks). Iterations of one pass
    (no sample variance) and unguided ones are not counted; the clocks are averaged over
    ranks, so every rank comes to the same verdict."""
    training = [k for k, it in enumerate(iterations) if it["guided"] and it["passes"] >= 2]
    if len(training) < 2 or training[-1] != len(iterations) - 1:
        return False
    weight = relative_weight([iterations[k] for k in training])
    seconds = torch.tensor([it["seconds"] for it in iterations], dtype=torch.float64)
    seconds = world.all_reduce(seconds) / world.size if world.active else seconds

    def predicted(k):
        left = time_budget - float(seconds[:k].sum())
        return cost([iterations[k]], weight, world, "seconds") / max(left, 1e-9)

    return predicted(training[-1]) > predicted(training[-2])


def next_iteration(
    done, spp, time_budget, t0, iterations, trains, world, balance=False
) -> tuple[int | None, bool]:
    """(passes, final) of the next iteration: as many passes as are done (1, 1, 2, 4, ..., or
    2, 4, 8, ... after a probe of 2: the passes done stay a power of two, so every
    iteration's sample indices are an aligned block of the Sobol' sequence) while the final
    iteration keeps at least half the spp, or, within a time budget, while the next
    training iteration (timed by the last one's seconds per pass) ends before half the
    budget, decided on the slowest rank's clock, and (``balance``) until training has
    reached its balance with rendering (``balanced``); the final iteration gets the rest
    (None: until the budget is spent)."""
    if not trains:
        return (None if time_budget is not None else spp), True
    n = max(done, 1)  # [done, 2 done): a Sobol' net
    if time_budget is None:
        return (n, False) if 2 * (done + n) <= spp else (spp - done, True)
    if not (math.isfinite(time_budget) and time_budget > 0):
        raise ValueError(f"time_budget={time_budget}: expected a positive number of seconds")
    elapsed = time.perf_counter() - t0
    per_pass = iterations[-1]["seconds"] / max(iterations[-1]["passes"], 1) if iterations else 0.0
    stop = torch.tensor([elapsed + n * per_pass > time_budget / 2], dtype=torch.int64)
    if int(world.all_reduce(stop)) > 0 or (balance and balanced(iterations, time_budget, world)):
        return None, True
    return n, False


def sample_variance(iteration: dict, reflected: bool = False) -> torch.Tensor:
    """(P,) unbiased sample variance over an iteration's passes of each pixel's mean-of-RGB
    radiance, or with ``reflected`` of its reflected radiance (the radiance less the
    emission seen directly: films R and R2); 0 with fewer than 2 passes."""
    m = iteration["passes"]
    second = iteration["R2" if reflected else "L2"]
    if m < 2:
        return torch.zeros_like(second)
    mean = (iteration["R"] if reflected else iteration["L"].mean(1)) / m
    return (second / m - mean * mean).clamp(min=0) * (m / (m - 1))
