"""Runs across processes on torch.distributed (the gloo backend on CPUs).

A run is a ``World`` of ``size`` ranks. Under ``torchrun`` (one machine or several:
``--nnodes``, ``--rdzv-endpoint``) the ranks read RANK / WORLD_SIZE / MASTER_ADDR /
MASTER_PORT from the environment that torchrun sets; ``spawn`` starts N local ranks
itself (``--nproc N`` of both console scripts) with the same environment on
127.0.0.1. What the ranks share is reduced explicitly:

* training (``mcnn.train``): each global batch of ``batch_size`` examples is split
  into contiguous shards, one per rank (``World.shard``), and DistributedDataParallel
  all-reduces the gradients, so step k sees the same examples and the same gradient
  as one process (torch's DistributedSampler would instead give every rank its own
  stream of batches, which changes what a step means);
* any other client (a renderer, say) uses ``World.all_reduce`` on what its ranks
  share, and ``World.rank`` / ``World.size`` to split its own work.

Failure: every collective waits at most ``timeout`` seconds, so a rank that dies or
hangs makes the others stop with an error (``spawn`` then stops every rank and
raises ``DistributedError`` naming the rank that failed first) instead of a hang.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

DEFAULT_TIMEOUT = 300.0  # seconds a collective may wait for the other ranks


class DistributedError(RuntimeError):
    """A rank failed, died or timed out; the others were stopped."""


@dataclass(frozen=True)
class World:
    """This process's place in the run: rank in 0..size-1 (size 1: a single process)."""

    rank: int = 0
    size: int = 1

    @property
    def active(self) -> bool:
        return self.size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, items: torch.Tensor) -> torch.Tensor:
        """This rank's contiguous share of ``items`` (sizes differ by at most one)."""
        return torch.tensor_split(items, self.size)[self.rank] if self.active else items

    def all_reduce(self, tensor: torch.Tensor) -> torch.Tensor:
        """In-place sum over the ranks (a no-op in a single process)."""
        if self.active:
            dist.all_reduce(tensor)
        return tensor

    def all_gather_floats(self, value: float) -> list[float]:
        """``value`` of every rank, in rank order."""
        if not self.active:
            return [value]
        out = [torch.zeros(1, dtype=torch.float64) for _ in range(self.size)]
        dist.all_gather(out, torch.tensor([value], dtype=torch.float64))
        return [float(v) for v in out]

    def barrier(self) -> None:
        if self.active:
            dist.barrier()


MAX_TIMEOUT = 7 * 24 * 3600.0  # a week: gloo's timeout is a timedelta of milliseconds


def env_int(name: str, default: int) -> int:
    """The integer environment variable ``name`` (``default`` when unset), or a ValueError naming it."""
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r}: expected an integer") from None


def current_world() -> World:
    """The world of an initialised process group, else a single process."""
    if dist.is_available() and dist.is_initialized():
        return World(dist.get_rank(), dist.get_world_size())
    return World()


@contextmanager
def process_group(timeout: float = DEFAULT_TIMEOUT, threads: int | None = None):
    """Join the run the environment describes (torchrun's or ``spawn``'s variables) and
    yield its World; a single process (no WORLD_SIZE, or 1) yields World() and joins nothing.

    ``threads``: torch threads of this rank (default: the cores shared evenly by the ranks
    on this machine, LOCAL_WORLD_SIZE of them).
    """
    size = env_int("WORLD_SIZE", 1)
    if threads is not None:
        torch.set_num_threads(int(threads))
    if size <= 1 or (dist.is_initialized()):
        yield current_world()
        return
    if not (timeout > 0 and math.isfinite(timeout) and timeout <= MAX_TIMEOUT):
        raise ValueError(
            f"timeout={timeout}: a collective needs a number of seconds to wait in (0, {MAX_TIMEOUT:g}]"
        )
    rank = env_int("RANK", 0)
    if not 0 <= rank < size:
        raise ValueError(f"environment variable RANK={rank}: expected 0 <= RANK < WORLD_SIZE={size}")
    local = max(env_int("LOCAL_WORLD_SIZE", size), 1)
    torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // local))
    dist.init_process_group("gloo", timeout=timedelta(seconds=timeout))
    try:
        yield World(dist.get_rank(), dist.get_world_size())
    finally:
        dist.destroy_process_group()


def check_same(world: World, tensors, what: str) -> None:
    """Raise RuntimeError unless every rank holds bitwise the same ``tensors`` (a SHA-256
    of their bytes is compared, so the check costs one small all-gather)."""
    if not world.active:
        return
    digest = hashlib.sha256()
    for t in tensors:
        t = t.detach().cpu().reshape(-1).contiguous()
        digest.update(str((t.dtype, t.numel())).encode())
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    mine = torch.tensor([int.from_bytes(digest.digest()[:7], "little")], dtype=torch.int64)
    every = [torch.zeros(1, dtype=torch.int64) for _ in range(world.size)]
    dist.all_gather(every, mine)
    differ = [r for r, h in enumerate(every) if int(h) != int(every[0])]
    if differ:
        raise RuntimeError(
            f"{what} differs between rank 0 and rank(s) {differ}: every rank must build it from the "
            "same options and seed (is the same mcnn version installed on every machine?)"
        )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_rank(rank: int, size: int, port: int, fn, args, errors) -> None:
    os.environ.update(
        {
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": str(size),
            "LOCAL_WORLD_SIZE": str(size),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
        }
    )
    try:
        result = fn(*args)
    except BaseException as err:  # reported to the parent with its rank, then re-raised
        errors.put((rank, f"{type(err).__name__}: {err}", traceback.format_exc()))
        raise
    if isinstance(result, int) and result != 0:  # a CLI entry point that reported an error
        errors.put((rank, f"exited with status {result}", ""))
        raise SystemExit(result)


def spawn(nproc: int, fn, *args) -> None:
    """Run ``fn(*args)`` in ``nproc`` local processes that form one gloo world.

    ``fn`` (a module-level function) joins the run with ``process_group``. If a rank
    raises, exits with an error or is killed, the others are stopped and
    DistributedError names the first rank that failed and why.
    """
    if isinstance(nproc, bool) or int(nproc) != nproc or nproc < 1:
        raise ValueError(f"nproc={nproc!r}: expected a number of processes >= 1")
    context = mp.get_context("spawn")
    errors = context.SimpleQueue()
    try:
        mp.start_processes(
            _run_rank,
            args=(int(nproc), free_port(), fn, args, errors),
            nprocs=int(nproc),
            start_method="spawn",
        )
    except mp.ProcessRaisedException as err:
        raise DistributedError(_first_failure(errors, err)) from None
    except mp.ProcessExitedException as err:
        raise DistributedError(_first_failure(errors, err)) from None


def _first_failure(errors, err) -> str:
    reports = []
    while not errors.empty():
        reports.append(errors.get())
    if not reports:  # killed without a report (a signal, os._exit)
        return f"rank {err.error_index} died ({err}); the other ranks were stopped"
    # reports arrive in the order the ranks failed; a rank whose peer died reports a gloo
    # connection error, so the first report that is not one names the root cause
    reports.sort(key=lambda r: "gloo" in r[1].lower() or "connection closed" in r[1].lower())
    rank, message, _ = reports[0]
    if message.startswith("exited with status"):
        message += ", its error is printed above"
    if "timed out" in message.lower():
        message += "; another rank did not reach the same step within the timeout (hung or too slow?)"
    return f"rank {rank} failed first ({message}); the other ranks were stopped"
