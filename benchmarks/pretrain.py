"""Train-step speed of FG-CLTP pretraining: samples/s and model FLOPs utilisation.

    python -m benchmarks.pretrain [--quick] [--preset tiny|base] [--batch N] [--bf16] [--breakdown]
        [--gelu erf|tanh] [--profile]

Synthetic batches of the real shapes (529-point clouds, 128 x 128 images, 64-token captions); the
text tower has MiniLM's real size with random weights. FLOPs per step are the step's matrix-multiply
FLOPs counted from its jaxpr (``benchmarks.flops``; XLA's cost analysis, also printed, misses the
products handed to cuBLAS on GPU); MFU divides the achieved FLOP/s by the device's peak (bf16 dense:
H100 SXM 989 TFLOP/s, H200 the same; unknown devices, the CPU among them, report FLOP/s only).
``--breakdown`` also times each tower alone on the same batch (the point and image towers forward
and backward, the frozen text tower forward), with their matrix-multiply FLOPs: where a step's time
goes. ``--profile`` traces a few steps and sums the GPU kernels by kind (``benchmarks.kernels``):
matrix products, the rest (XLA's fused elementwise and reduction kernels), and the device's idle
time between kernels.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np

from benchmarks import kernels
from benchmarks.common import report, time_call
from benchmarks.flops import matmul_flops
from fgcltp_jax.data.targets import NUM_TARGETS
from fgcltp_jax.train import loop, sharding
from fgcltp_jax.models.fgcltp import ModelConfig

PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def synthetic_batch(batch: int, seed: int = 0, length: int = 64, channels: int = 6) -> dict:
    """``channels``: 6 with the displacement channels (the model default), 3 without."""
    rng = np.random.default_rng(seed)
    return {
        "points": rng.normal(size=(batch, 529, channels)).astype(np.float32) * 0.5,
        "image": rng.uniform(size=(batch, 128, 128, 3)).astype(np.float32),
        "input_ids": rng.integers(1000, 30000, size=(batch, length)).astype(np.int32),
        "attention_mask": np.ones((batch, length), np.int32),
        "caption_id": rng.integers(0, 2**62, size=batch).astype(np.int64),
        "targets": rng.uniform(size=(batch, NUM_TARGETS)).astype(np.float32),
        "target_valid": np.ones((batch, NUM_TARGETS), bool),
    }


def _timed(fn, arg, quick: bool) -> tuple[float, float]:
    """(seconds a call, matrix-multiply FLOPs a call) of jitted ``fn`` on ``arg``."""
    compiled = jax.jit(fn).lower(arg).compile()
    seconds = time_call(compiled, arg, repeats=2 if quick else 10, min_seconds=0.5 if quick else 2.0)
    return seconds, float(matmul_flops(fn, arg))


def tower_breakdown(model, params, batch, quick: bool) -> list[tuple[str, float, float]]:
    """(part, seconds, FLOPs) of each tower alone, in the step's dtype."""
    import jax.numpy as jnp

    def tower(method, inputs):
        return lambda p: jnp.sum(model.apply({"params": p}, *inputs, method=method).astype(jnp.float32))

    parts = []
    if "tactile" in model.config.modalities:
        parts.append(("point tower, forward + backward", jax.grad(tower(lambda m, x: m.point(x), (batch["points"],)))))
    parts.append(("image tower, forward + backward", jax.grad(tower(lambda m, x: m.image(x), (batch["image"],)))))
    parts.append(("text tower, forward", tower(lambda m, i, a: m.text(i, a), (batch["input_ids"], batch["attention_mask"]))))
    return [(name, *_timed(fn, params, quick)) for name, fn in parts]


def peak_flops() -> float | None:
    kind = getattr(jax.devices()[0], "device_kind", "")
    return next((v * jax.device_count() for k, v in PEAK_BF16.items() if k in kind), None)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--preset", default=None, help="tower preset: tiny or base (default: tiny on CPU, base elsewhere)")
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--bf16", action="store_true")
    parser.add_argument("--breakdown", action="store_true", help="also time each tower alone")
    parser.add_argument("--gelu", default="erf", help="the towers' GELU: erf or tanh")
    parser.add_argument("--profile", action="store_true", help="also sum a few traced steps' GPU kernels by kind")
    args = parser.parse_args(argv)
    on_cpu = jax.default_backend() == "cpu"
    preset = args.preset or ("tiny" if on_cpu else "base")
    batch_size = args.batch or (16 if on_cpu else 256)
    config = loop.PretrainConfig(
        model=ModelConfig(point_preset=preset, image_preset=preset, embed_dim=256 if preset == "tiny" else 512, bf16=args.bf16, gelu=args.gelu),
        batch_size=batch_size,
        pretrained_text=False,
    )
    mesh = sharding.make_mesh()
    batch = synthetic_batch(batch_size, channels=6 if config.model.displacement_channels else 3)
    model, optimizer, state = loop.build(config, batch)
    state = jax.device_put(state, sharding.replicated(mesh))
    step = loop.make_train_step(model, optimizer, config, mesh)
    device_batch = sharding.shard_batch(batch, mesh)
    compiled = step.lower(state, device_batch).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    xla_flops = float(cost.get("flops", 0.0)) if cost else 0.0
    flops = float(matmul_flops(step, state, device_batch))

    holder = {"state": state}

    def run(b):
        holder["state"], metrics = step(holder["state"], b)
        return metrics["loss"]

    seconds = time_call(run, device_batch, repeats=2 if args.quick else 10, min_seconds=1.0 if args.quick else 5.0)
    rate = batch_size / seconds
    achieved = flops / seconds
    peak = peak_flops()
    mfu = achieved / peak if peak else None
    figures = {}
    if args.breakdown:
        for name, t, f in tower_breakdown(model, holder["state"].params, jax.device_put(batch), args.quick):
            share = t / seconds
            mfu_part = f / t / peak if peak else None
            print(f"{name}: {t * 1e3:.1f} ms ({share:.0%} of a step), {f / 1e12:.3f} TFLOP, {f / t / 1e12:.2f} TFLOP/s" + ("" if mfu_part is None else f", MFU {100 * mfu_part:.1f} %"), flush=True)
            key = name.split(",")[0].replace(" ", "_")
            figures[f"{key}_ms"] = round(t * 1e3, 2)
            figures[f"{key}_tflop"] = round(f / 1e12, 4)
    if args.profile:
        summary = kernels.profile(run, device_batch, steps=3 if args.quick else 5)
        kernels.print_summary(summary, flops, peak)
        if summary.get("device_plane"):
            figures.update({"profile_busy_ms": round(summary["busy_ms"], 2), "profile_wall_ms": round(summary["wall_ms"], 2),
                            "profile_kernels": round(summary["kernels"]), **{f"profile_{k}_ms": round(v, 2) for k, v in summary["by_kind_ms"].items()}})
    params = sum(x.size for x in jax.tree.leaves(holder["state"].params))
    rows = [[preset, batch_size, "bf16" if args.bf16 else "f32", f"{params / 1e6:.1f}M", f"{seconds * 1e3:.1f}", f"{rate:.1f}",
             f"{achieved / 1e12:.3f}", "n/a" if mfu is None else f"{100 * mfu:.1f} %"]]
    report(
        "pretrain",
        ["preset", "batch", "dtype", "params", "ms/step", "samples/s", "TFLOP/s", "MFU"],
        rows,
        {"preset": preset, "batch": batch_size, "bf16": args.bf16, "gelu": args.gelu, "params": int(params), "flops_per_step": flops, "xla_flops_per_step": xla_flops,
         "samples_per_s": round(rate, 2), "tflops": round(achieved / 1e12, 4), "mfu": None if mfu is None else round(mfu, 4), **figures},
    )


if __name__ == "__main__":
    main()
