"""Batched MJX scene steps per second with tactile observations, against CPU MuJoCo.

    python -m benchmarks.envs [--quick] [--task insert_tube] [--batches 1 64 1024 4096] [--steps 30]

Each figure times ``--steps`` control steps of the task's scripted expert over B worlds (one jitted
``lax.scan``; compilation excluded). Physics steps/s = B * substeps * control steps / seconds.
``tactile share`` = 1 - (time without sensing) / (time with sensing): the part of a step spent in
the two pads' contact solves, markers and wrenches. The CPU MuJoCo row steps one world of the same
scene with ``mujoco.mj_step`` (the C library, one thread).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import mujoco

from benchmarks.common import report, time_call
from fgcltp_jax.envs import SceneConfig, TASKS, evaluate, experts, make


def rollout_seconds(env, batch: int, steps: int, repeats: int) -> float:
    expert = experts.expert_for(env.task)
    keys = jax.vmap(jax.random.key)(jnp.arange(batch, dtype=jnp.uint32))
    # Return the observations too: the expert reads privileged state only, so without them XLA
    # would drop the sensing as dead code. (Warm starts chain every step's solve into the last.)
    run = jax.jit(lambda k: (lambda s: (s.t, jax.tree.map(jnp.sum, s.obs)))(evaluate.rollout(env, expert, k, horizon=steps)[0]))
    return time_call(run, keys, repeats=repeats, min_seconds=1.0)


def solver_iterations(env, batch: int, steps: int) -> dict:
    """Mean and largest iteration counts of the pads' normal and tangential solves over the rollout,
    and the share of tangential solves stopped by the cap rather than the tolerance."""
    expert = experts.expert_for(env.task)
    keys = jax.vmap(jax.random.key)(jnp.arange(batch, dtype=jnp.uint32))

    def stats(k):
        m = evaluate.rollout(env, expert, k, horizon=steps, record=True)[1]["metrics"]
        n, t = m["pad_normal_iterations"], m["pad_tangential_iterations"]
        cap = env.config.tangential_max_iter
        return {"normal_mean": n.mean(), "normal_max": n.max(), "tangential_mean": t.mean(), "tangential_max": t.max(), "tangential_at_cap": (t >= cap).mean()}

    return {k: float(v) for k, v in jax.jit(stats)(keys).items()}


def cpu_mujoco_steps_per_second(env, seconds: float = 1.0) -> float:
    model = env.mj_model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(1000):
            mujoco.mj_step(model, data)
        n += 1000
    return n / (time.perf_counter() - start)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--task", default="insert_tube", choices=sorted(TASKS))
    parser.add_argument("--batches", type=int, nargs="+", default=None)
    parser.add_argument("--steps", type=int, default=None, help="control steps timed per rollout")
    parser.add_argument("--share-batches", type=int, nargs="*", default=None, help="batches that also time the scene without sensing (default: all)")
    parser.add_argument("--tangential-max-iter", type=int, default=None, help="cap on the pads' tangential iterations (default: SceneConfig's)")
    parser.add_argument("--normal-tol", type=float, default=None, help="the pads' normal-solve tolerance (default: SceneConfig's)")
    parser.add_argument("--compaction", type=float, nargs="*", default=None, help="the pads' tangential compaction: FIRST SHARE, or nothing for plain vmapped solves (default: SceneConfig's)")
    parser.add_argument("--iterations-batch", type=int, default=None, help="also report the pads' solver iteration counts over a rollout of this many worlds")
    args = parser.parse_args(argv)
    on_cpu = jax.default_backend() == "cpu"
    batches = args.batches or ([1, 16] if args.quick else [1, 64, 256] if on_cpu else [1, 64, 1024, 4096])
    steps = args.steps or (10 if args.quick else 30)
    scene = SceneConfig()
    if args.tangential_max_iter is not None:
        scene = dataclasses.replace(scene, tangential_max_iter=args.tangential_max_iter)
    if args.normal_tol is not None:
        scene = dataclasses.replace(scene, normal_tol=args.normal_tol)
    if args.compaction is not None:
        if len(args.compaction) not in (0, 2):
            parser.error("--compaction takes FIRST SHARE, or nothing")
        scene = dataclasses.replace(scene, tangential_compaction=(int(args.compaction[0]), float(args.compaction[1])) if args.compaction else None)
    with_touch = make(args.task, scene)
    without = make(args.task, dataclasses.replace(scene, tactile=False))
    substeps = with_touch.config.substeps
    rows, figures = [], {"task": args.task, "substeps": substeps, "control_steps": steps, "tangential_max_iter": scene.tangential_max_iter, "normal_tol": scene.normal_tol, "tangential_compaction": scene.tangential_compaction}
    share_batches = batches if args.share_batches is None else args.share_batches
    for b in batches:
        repeats = 1 if args.quick else 2
        t_on = rollout_seconds(with_touch, b, steps, repeats)
        physics = b * substeps * steps / t_on
        figures[f"physics_steps_per_s_b{b}"] = round(physics, 1)
        figures[f"control_steps_per_s_b{b}"] = round(b * steps / t_on, 1)
        row = [b, f"{b * steps / t_on:,.0f}", f"{physics:,.0f}", "-", "-"]
        if b in share_batches:
            t_off = rollout_seconds(without, b, steps, repeats)
            share = max(0.0, 1.0 - t_off / t_on)
            row[3:] = [f"{b * substeps * steps / t_off:,.0f}", f"{share:.0%}"]
            figures[f"physics_steps_per_s_no_tactile_b{b}"] = round(b * substeps * steps / t_off, 1)
            figures[f"tactile_share_b{b}"] = round(share, 3)
        rows.append(row)
        print(*row, flush=True)
    if args.iterations_batch:
        its = solver_iterations(with_touch, args.iterations_batch, steps)
        print(f"pad solver iterations, B = {args.iterations_batch}, {steps} control steps: " + ", ".join(f"{k} {v:.2f}" for k, v in its.items()), flush=True)
        figures.update({f"iterations_{k}": round(v, 3) for k, v in its.items()})
    cpu = cpu_mujoco_steps_per_second(with_touch)
    rows.append(["CPU MuJoCo, 1 world", f"{cpu / substeps:,.0f}", f"{cpu:,.0f}", f"{cpu:,.0f}", "no sensing"])
    figures["cpu_mujoco_physics_steps_per_s"] = round(cpu, 1)
    report(
        f"benchmarks.envs: {args.task}, {substeps} physics steps per control step",
        ["worlds", "control steps/s", "physics steps/s (tactile)", "physics steps/s (no tactile)", "tactile share"],
        rows,
        figures,
    )


if __name__ == "__main__":
    main()
