"""Where a jitted step's device time goes: a kernel profile from ``jax.profiler``, summed by kind.

``profile(fn, arg, steps)`` traces ``steps`` calls, reads the trace back (``jax.profiler.ProfileData``)
and sums the GPU kernels' durations by kind: matrix products (cuBLAS / CUTLASS GEMMs), fused
attention (cuDNN), convolutions, and the rest (XLA's fused elementwise and reduction kernels,
copies). It also measures how busy the device was: the union of the kernels' intervals against the
wall time of the traced steps, so launch gaps show up as idle time. On a backend with no device
plane in its trace (the CPU) it returns an empty summary with ``device_plane`` False.
"""

from __future__ import annotations

import collections
import re
import tempfile
from pathlib import Path

import jax

KINDS = (
    ("attention", re.compile(r"fmha|flash|cudnn.*attn|attention|sdpa", re.I)),
    ("matmul", re.compile(r"gemm|cutlass|xmma|nvjet|cublas|wgmma|matmul|dot", re.I)),
    # "conv" but not XLA's "convert" fusions (seen: loop_convert_multiply_fusion counted as a conv).
    ("convolution", re.compile(r"conv(?!ert)|implicit_convolve|winograd|fprop|dgrad|wgrad", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy", re.I)),
)


def kernel_kind(name: str) -> str:
    """``matmul``, ``attention``, ``convolution``, ``copy`` or ``other`` (elementwise, reductions)."""
    return next((kind for kind, pattern in KINDS if pattern.search(name)), "other")


def busy_ns(intervals: list[tuple[int, int]]) -> int:
    """Total length of the union of ``(start, end)`` intervals."""
    total, end = 0, None
    for s, e in sorted(intervals):
        if end is None or s > end:
            total += e - s
            end = e
        elif e > end:
            total += e - end
            end = e
    return total


def summarise(events: list[tuple[str, int, int]], wall_ns: int, steps: int) -> dict:
    """Per-step figures from ``(kernel name, start ns, duration ns)`` events over ``wall_ns``."""
    by_kind: dict[str, float] = collections.defaultdict(float)
    by_name: dict[str, list] = collections.defaultdict(lambda: [0.0, 0])
    for name, _, duration in events:
        by_kind[kernel_kind(name)] += duration
        by_name[name][0] += duration
        by_name[name][1] += 1
    busy = busy_ns([(s, s + d) for _, s, d in events])
    top = sorted(by_name.items(), key=lambda kv: -kv[1][0])[:20]
    return {
        "device_plane": True,
        "steps": steps,
        "wall_ms": wall_ns / steps / 1e6,
        "busy_ms": busy / steps / 1e6,
        "kernels": len(events) / steps,
        "by_kind_ms": {k: v / steps / 1e6 for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])},
        "top": [(name[:90], total / steps / 1e6, count / steps, kernel_kind(name)) for name, (total, count) in top],
    }


def _device_events(path: Path) -> tuple[list[tuple[str, int, int]], int] | None:
    """(kernel events, ns from the first kernel's start to the last one's end); None: no GPU plane."""
    from jax.profiler import ProfileData

    planes = [p for p in ProfileData.from_file(str(path)).planes if p.name.startswith("/device:GPU")]
    if not planes:
        return None
    # Kernel lines are the streams; "XLA Modules" / "XLA Ops" repeat the same time as spans.
    events = [(e.name, int(e.start_ns), int(e.duration_ns))
              for plane in planes for line in plane.lines if line.name.lower().startswith("stream") for e in line.events]
    if not events:
        return events, 0
    return events, max(s + d for _, s, d in events) - min(s for _, s, _ in events)


def profile(fn, arg, steps: int = 5) -> dict:
    """Kernel summary of ``steps`` back-to-back calls of ``fn(arg)`` (warmed up first)."""
    jax.block_until_ready(fn(arg))
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        try:
            out = None
            for _ in range(steps):
                out = fn(arg)
            jax.block_until_ready(out)
        finally:
            jax.profiler.stop_trace()
        files = sorted(Path(tmp).rglob("*.xplane.pb"))
        found = _device_events(files[-1]) if files else None
    if found is None:
        return {"device_plane": False, "steps": steps}
    events, wall = found
    return summarise(events, wall, steps)


def print_summary(summary: dict, flops_per_step: float | None = None, peak: float | None = None) -> None:
    if not summary.get("device_plane"):
        print("kernel profile: no device plane in the trace (CPU backend); nothing to summarise")
        return
    wall, busy = summary["wall_ms"], summary["busy_ms"]
    print(f"kernel profile, per step: {wall:.2f} ms from first kernel to last, device busy {busy:.2f} ms "
          f"({busy / wall:.0%}), {summary['kernels']:.0f} kernels")
    for kind, ms in summary["by_kind_ms"].items():
        extra = ""
        if kind == "matmul" and flops_per_step and peak:
            extra = f"  (matrix-product kernels alone at {flops_per_step / (ms / 1e3) / peak:.0%} of peak)"
        print(f"  {kind:12s} {ms:8.2f} ms  {ms / wall:5.1%}{extra}")
    print("  top kernels (ms/step, calls/step, kind):")
    for name, ms, count, kind in summary["top"]:
        print(f"    {ms:7.3f}  {count:5.0f}  {kind:11s} {name}")
