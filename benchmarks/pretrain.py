"""Train-step speed of FG-CLTP pretraining: samples/s and model FLOPs utilisation.

    python -m benchmarks.pretrain [--quick] [--preset tiny|base] [--batch N] [--bf16] [--breakdown]
        [--gelu erf|tanh] [--attention xla|cudnn|auto] [--seeds N [--seeds-at-once K]] [--variant NAME] [--profile]
        [--pack-state auto|on|off]

Synthetic batches of the real shapes (529-point clouds, 128 x 128 images, 64-token captions); the
text tower has MiniLM's real size with random weights. FLOPs per step are the step's matrix-multiply
FLOPs counted from its jaxpr (``benchmarks.flops``; XLA's cost analysis, also printed, misses the
products handed to cuBLAS on GPU); MFU divides the achieved FLOP/s by the device's peak (bf16 dense:
H100 SXM 989 TFLOP/s, H200 the same; unknown devices, the CPU among them, report FLOP/s only).
``--variant`` (default fgcltp) times that variant's step as a run trains it: a variant whose captions
hold no numeric token freezes the numeric rows and skips the text tower's backward pass
(``loop.optimizer_of``). ``--breakdown`` also times each tower alone on the same batch (the point and image towers forward
and backward, the frozen text tower forward), with their matrix-multiply FLOPs: where a step's time
goes. ``--profile`` traces a few steps and sums the GPU kernels by kind (``benchmarks.kernels``):
matrix products, the rest (XLA's fused elementwise and reduction kernels), and the device's idle
time between kernels. ``--pack-state`` passes the train state to the step packed into one vector per dtype
(``PretrainConfig.pack_state``; off by default, as a run trains; auto: packed unless on the CPU): off against on,
what passing the state as about a thousand arrays costs a call. ``--seeds-at-once K`` times the ``--seeds`` step with
K seeds' steps at once and the others in turns (``PretrainConfig.seeds_at_once``: the memory of K seeds' steps). Steps are timed awaited one by one (ms/step, samples/s, MFU) and queued, as a
run dispatches them (``queued samples/s``): there the host's part of a call overlaps the device's last step.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from benchmarks import kernels
from benchmarks.common import PACK_STATE, report, time_call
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


def measure(config: loop.PretrainConfig, quick: bool) -> dict:
    """Compile and time ``config``'s train step on synthetic batches (one a seed, stacked for several),
    with the optimizer config a run of it trains with (``loop.optimizer_of``)."""
    config = dataclasses.replace(config, optimizer=loop.optimizer_of(config.optimizer, config))
    mesh = sharding.make_mesh(seeds=config.seeds)
    channels = 6 if config.model.displacement_channels else 3
    every = [synthetic_batch(config.batch_size, seed=k, channels=channels) for k in range(config.seeds)]
    batch = every[0] if config.seeds == 1 else {k: np.stack([b[k] for b in every]) for k in every[0]}
    model, state = loop.build(config, every[0])
    state = jax.device_put(state, sharding.state_sharding(mesh))
    step = loop.make_train_step(model, config, mesh, loop.state_packing(config, state))
    state = step.pack(state)
    device_batch = sharding.shard_batch(batch, mesh)
    clock = time.perf_counter()
    compiled = step.compiled(state, device_batch)
    compile_s = time.perf_counter() - clock
    cost = compiled.program.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(matmul_flops(step, state, device_batch))  # before the first call donates ``state``
    holder = {"state": state}

    def run(b):
        holder["state"], metrics = compiled(holder["state"], b)
        return metrics["loss"]

    seconds = time_call(run, device_batch, repeats=2 if quick else 10, min_seconds=1.0 if quick else 5.0)
    queued = time_queued(run, device_batch, calls=3 if quick else 50)
    return {"model": model, "run": run, "params": lambda: step.unpack(holder["state"]).params,  # params at call time
            "batch": batch, "device_batch": device_batch, "state": holder, "seconds": seconds,
            "compile_s": compile_s, "flops": flops,
            "xla_flops": float(cost.get("flops", 0.0)) if cost else 0.0, "samples": config.batch_size * config.seeds, "queued_seconds": queued}


def time_queued(run, batch, calls: int) -> float:
    """Seconds a step when the calls are not awaited one by one, as a training run dispatches them: the
    host prepares the next call while the device runs the last, so what passing the state costs the host
    is hidden where the device's step takes longer."""
    jax.block_until_ready(run(batch))
    start = time.perf_counter()
    for _ in range(calls):
        loss = run(batch)
    jax.block_until_ready(loss)
    return (time.perf_counter() - start) / calls


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--preset", default=None, help="tower preset: tiny or base (default: tiny on CPU, base elsewhere)")
    parser.add_argument("--batch", type=int, default=None, help="samples a step (a seed)")
    parser.add_argument("--bf16", action="store_true")
    parser.add_argument("--seeds", type=int, default=1, help="also time this many seeds as one vmapped step, against one seed")
    parser.add_argument("--seeds-at-once", type=int, default=None,
                        help="with --seeds, run that many seeds' steps at once and the others in turns, in one program (PretrainConfig.seeds_at_once)")
    parser.add_argument("--breakdown", action="store_true", help="also time each tower alone")
    parser.add_argument("--gelu", default="erf", help="the towers' GELU: erf or tanh")
    parser.add_argument("--attention", default="xla", help="the towers' attention kernel: xla, cudnn (GPU, with --bf16) or auto (cudnn where it runs)")
    parser.add_argument("--profile", action="store_true", help="also sum a few traced steps' GPU kernels by kind")
    parser.add_argument("--variant", default="fgcltp", help="the variant whose step is timed (models.fgcltp.VARIANTS)")
    parser.add_argument("--pack-state", choices=tuple(PACK_STATE), default="off",
                        help="the train state packed (module docstring); default off, as a run trains")
    args = parser.parse_args(argv)
    on_cpu = jax.default_backend() == "cpu"
    preset = args.preset or ("tiny" if on_cpu else "base")
    batch_size = args.batch or (16 if on_cpu else 256)
    config = loop.PretrainConfig(
        model=ModelConfig(point_preset=preset, image_preset=preset, embed_dim=256 if preset == "tiny" else 512, bf16=args.bf16, gelu=args.gelu,
                          attention=args.attention, variant=args.variant),
        batch_size=batch_size,
        pretrained_text=False,
        pack_state=PACK_STATE[args.pack_state],
    )
    one = measure(config, args.quick)
    seconds, flops, xla_flops, compile_s = one["seconds"], one["flops"], one["xla_flops"], one["compile_s"]
    print(f"one seed: {batch_size / seconds:.1f} samples/s awaiting each step, {batch_size / one['queued_seconds']:.1f} queued; "
          f"compiled in {compile_s:.1f} s", flush=True)
    rate = batch_size / seconds
    achieved = flops / seconds
    peak = peak_flops()
    mfu = achieved / peak if peak else None
    figures = {}
    if args.breakdown:
        for name, t, f in tower_breakdown(one["model"], one["params"](), jax.device_put(one["batch"]), args.quick):
            share = t / seconds
            mfu_part = f / t / peak if peak else None
            print(f"{name}: {t * 1e3:.1f} ms ({share:.0%} of a step), {f / 1e12:.3f} TFLOP, {f / t / 1e12:.2f} TFLOP/s" + ("" if mfu_part is None else f", MFU {100 * mfu_part:.1f} %"), flush=True)
            key = name.split(",")[0].replace(" ", "_")
            figures[f"{key}_ms"] = round(t * 1e3, 2)
            figures[f"{key}_tflop"] = round(f / 1e12, 4)
    if args.profile:
        summary = kernels.profile(one["run"], one["device_batch"], steps=3 if args.quick else 5)
        kernels.print_summary(summary, flops, peak)
        if summary.get("device_plane"):
            figures.update({"profile_busy_ms": round(summary["busy_ms"], 2), "profile_wall_ms": round(summary["wall_ms"], 2),
                            "profile_kernels": round(summary["kernels"]), **{f"profile_{k}_ms": round(v, 2) for k, v in summary["by_kind_ms"].items()}})
    params = sum(x.size for x in jax.tree.leaves(one["params"]()))
    dtype = "bf16" if args.bf16 else "f32"

    def row(seeds, m):
        t, f = m["seconds"], m["flops"]
        mfu_of = f / t / peak if peak else None
        return [preset, seeds, batch_size, dtype, f"{params / 1e6:.1f}M", f"{m['compile_s']:.1f}", f"{t * 1e3:.1f}", f"{m['samples'] / t:.1f}",
                f"{m['samples'] / m['queued_seconds']:.1f}", f"{f / t / 1e12:.3f}", "n/a" if mfu_of is None else f"{100 * mfu_of:.1f} %"]

    rows = [row(1, one)]
    queued_rate = batch_size / one["queued_seconds"]
    if args.seeds > 1:
        del one  # its state and compiled step, before the larger program's
        many = measure(dataclasses.replace(config, seeds=args.seeds, seeds_at_once=args.seeds_at_once), args.quick)
        rows.append(row(args.seeds, many))
        per_sample = (many["seconds"] / many["samples"]) / (seconds / batch_size)
        print(f"{args.seeds} seeds as one program: a sample costs {per_sample:.2f} x one seed's (target <= 1.1)", flush=True)
        figures.update({"seeds": args.seeds, "seeds_at_once": args.seeds_at_once, "seeds_samples_per_s": round(many["samples"] / many["seconds"], 2),
                        "seeds_queued_samples_per_s": round(many["samples"] / many["queued_seconds"], 2),
                        "seeds_compile_s": round(many["compile_s"], 2), "seeds_per_sample_cost": round(per_sample, 4),
                        "seeds_mfu": None if not peak else round(many["flops"] / many["seconds"] / peak, 4)})
    report(
        "pretrain",
        ["preset", "seeds", "batch", "dtype", "params", "compile s", "ms/step", "samples/s", "queued samples/s", "TFLOP/s", "MFU"],
        rows,
        {"preset": preset, "variant": args.variant, "batch": batch_size, "bf16": args.bf16, "gelu": args.gelu, "attention": args.attention, "pack_state": args.pack_state, "params": int(params), "flops_per_step": flops, "xla_flops_per_step": xla_flops,
         "samples_per_s": round(rate, 2), "queued_samples_per_s": round(queued_rate, 2), "compile_s": round(compile_s, 1), "tflops": round(achieved / 1e12, 4), "mfu": None if mfu is None else round(mfu, 4), **figures},
    )


if __name__ == "__main__":
    main()
