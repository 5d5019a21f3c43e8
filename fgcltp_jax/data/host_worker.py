"""Set-up for processes that do host-side data work (the host half of training batches)."""

from __future__ import annotations

import jax


def init_host_worker() -> None:
    """Keep a worker process off the accelerator: each would otherwise claim most of a GPU's memory
    (seen on a GPU machine: out of memory). XLA's CPU threading is left as it is, so a worker computes
    the same bits as the main process."""
    jax.config.update("jax_platforms", "cpu")
