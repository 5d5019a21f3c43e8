"""Guards that stop a training run before a broken state is saved: a non-finite loss or gradient norm.

A NaN or infinite loss poisons every later step through the update, and a checkpoint of it would
replace the good ones; so any loop checks each step's metrics with ``check_finite`` before it saves
or logs that step, and stops with ``NonFiniteLossError`` instead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

# Metric key -> how an error names it.
GUARDED = {"loss": "loss", "grad_norm": "grad norm"}


class NonFiniteLossError(FloatingPointError):
    """A step's loss or global gradient norm is NaN or infinite; the run stops before saving it."""

    def __init__(self, step: int, values: Mapping[str, float]):
        self.step = int(step)
        self.values = dict(values)
        bad = ", ".join(f"{GUARDED.get(k, k)} {v}" for k, v in self.values.items())
        super().__init__(f"step {self.step}: non-finite {bad}; the run stopped without saving this state")


def check_finite(metrics: Mapping[str, Any], step: int, keys: Sequence[str] = tuple(GUARDED), seeds: Sequence[int] | None = None) -> None:
    """Raise ``NonFiniteLossError`` if any of ``keys`` present in ``metrics`` is not finite.

    ``seeds``: the metrics are stacked, one value a seed (a vmapped run), and the error names the seeds
    that went bad. Only those scalars are fetched to the host, so on device metrics this waits for their step."""
    values = jax.device_get({k: metrics[k] for k in keys if k in metrics})
    bad = {}
    for k in keys:
        if k not in values:
            continue
        if seeds is None:
            if not np.isfinite(values[k]):
                bad[k] = float(values[k])
            continue
        for seed, v in zip(seeds, np.asarray(values[k]).reshape(-1)):
            if not np.isfinite(v):
                bad[f"seed {seed} {GUARDED.get(k, k)}"] = float(v)
    if bad:
        raise NonFiniteLossError(step, bad)
