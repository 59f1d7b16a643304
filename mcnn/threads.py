"""OpenMP's wait policy on a busy machine, chosen before torch loads its OpenMP runtime.

torch's CPU kernels run on GNU OpenMP (``libgomp``), whose idle threads spin for a while
after each parallel region before they sleep. On a machine whose cores are already
taken, the spinning threads compete with the threads doing the work: one 784/300/300/10
training loop of 400 Adam steps, 2 threads, with 4 busy processes on 2 cores, took
10.4 s and 164 s wall (6.9 and 109 CPU seconds) in two runs, against 2.6-2.8 s wall
(1.3 CPU seconds) with ``OMP_WAIT_POLICY=PASSIVE`` (threads sleep at once) and
3.1-3.5 s with one thread. Idle, the passive policy costs about 1.3x on that loop (0.86
to 1.36 s against 0.69 to 0.90 s: every region wakes its threads), and spin counts of
1000 and 10000 were 2x and 6x slower than passive under load. Hence the rule: passive
when the machine is busy as mcnn is imported, libgomp's default otherwise.
"""

from __future__ import annotations

import os
import sys

BUSY_LOAD_PER_CPU = 0.5  # 1-minute load average per CPU from which waits are passive


def wait_policy(load: float, cpus: int, environ, torch_loaded: bool) -> str | None:
    """The OMP_WAIT_POLICY to set: ``"PASSIVE"`` when the load average reaches
    ``BUSY_LOAD_PER_CPU`` per CPU, unless the user set a policy or torch (and so its
    OpenMP runtime, which reads it once) is already loaded; else None (leave it)."""
    if "OMP_WAIT_POLICY" in environ or "GOMP_SPINCOUNT" in environ or torch_loaded:
        return None
    return "PASSIVE" if load >= BUSY_LOAD_PER_CPU * max(cpus, 1) else None


def prefer_passive_wait_when_busy() -> str | None:
    """Apply ``wait_policy`` to this process (called by ``import mcnn`` before torch)."""
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available on this platform
        return None
    policy = wait_policy(load, os.cpu_count() or 1, os.environ, "torch" in sys.modules)
    if policy is not None:
        os.environ["OMP_WAIT_POLICY"] = policy
    return policy
