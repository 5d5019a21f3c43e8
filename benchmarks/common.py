"""Shared timing helpers for the benchmarks."""

from __future__ import annotations

import datetime
import json
import platform
import time

import jax


# ``--pack-state`` of the train-step benchmarks: a config's ``pack_state`` (auto: ``train.packing.pack_by_default``).
PACK_STATE = {"auto": None, "on": True, "off": False}

def device_description() -> str:
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    if dev.platform == "cpu":
        import os

        return f"cpu ({os.cpu_count()} cores, {platform.processor() or platform.machine()})"
    return f"{dev.platform} ({kind}) x{jax.device_count()}"


def time_call(fn, *args, repeats: int, min_seconds: float = 0.0) -> float:
    """Median-free best-of timing: mean seconds per call over ``repeats`` calls after one warm-up."""
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    n = 0
    while n < repeats or time.perf_counter() - start < min_seconds:
        jax.block_until_ready(fn(*args))
        n += 1
    return (time.perf_counter() - start) / n


def report(title: str, header: list[str], rows: list[list], figures: dict) -> None:
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    print(title)
    print("  ".join(str(h).rjust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(str(c).rjust(w) for c, w in zip(r, widths)))
    figures = {
        "benchmark": title,
        "device": device_description(),
        "jax": jax.__version__,
        "date": datetime.date.today().isoformat(),
        **figures,
    }
    print(json.dumps(figures))
