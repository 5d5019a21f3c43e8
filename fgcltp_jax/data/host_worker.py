"""Set-up for processes that do host-side data work (the host half of training batches)."""

from __future__ import annotations

import signal

import jax


def init_host_worker() -> None:
    """Keep a worker process off the accelerator: each would otherwise claim most of a GPU's memory
    (seen on a GPU machine: out of memory). XLA's CPU threading is left as it is, so a worker computes
    the same bits as the main process.

    Ctrl-C (SIGINT to the whole process group) is left to the main process, which then shuts its pool
    down: a worker interrupted inside the pool's queue lock left the main process hanging at exit
    (seen on a GPU machine, a ``timeout -s INT`` run that never ended)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    jax.config.update("jax_platforms", "cpu")
