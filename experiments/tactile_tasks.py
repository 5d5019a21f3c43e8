"""Evaluate the scripted experts of the MJX tactile tasks against a blind baseline, with pictures.

    python -m experiments.tactile_tasks [--tasks ...] [--episodes 64] [--out outputs/tactile_tasks] [--video]

For each task: success rate with its 95 % Wilson interval over ``--episodes`` seeded worlds (all at
once, one jitted scan) for the expert (true in-hand offset and contact force) and for the same
expert blind to the in-hand offset; the task metrics; a plot of hand trajectories of both (like the
paper's Fig. 2b); with ``--video``, a GIF of one expert episode (set ``MUJOCO_GL=egl`` or ``osmesa``
on a machine without a display). Everything lands in OUT, the numbers in ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from fgcltp_jax.envs import TASKS, evaluate, experts, make, render
from fgcltp_jax.io_utils import atomic_path


@dataclasses.dataclass(frozen=True)
class TaskEvalArgs:
    tasks: tuple[str, ...] = tuple(TASKS)
    episodes: int = 64
    """Seeded worlds per task and policy."""
    plot_worlds: int = 4
    """Trajectories drawn per policy."""
    out: Path = Path("outputs/tactile_tasks")
    video: bool = False
    """Also render a GIF of one expert episode per task (needs an OpenGL back end)."""


def run(args: TaskEvalArgs) -> dict:
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for name in args.tasks:
        env = make(name)
        expert = experts.expert_for(env.task)
        # The expert as a blind expert that sees the whole offset: both rows run one compiled rollout.
        policies = {"expert": experts.Blind(expert, seen=jnp.ones((), jnp.float32)), "blind to the grasp": experts.Blind(expert)}
        record = jax.jit(lambda k, p: evaluate.rollout(env, p, k, record=True))
        summary[name] = {}
        paths = {}
        for label, policy in policies.items():
            ev = evaluate.evaluate(env, policy, range(args.episodes))
            summary[name][label] = ev.summary()
            lo, hi = ev.interval
            print(f"{name:12s} {label:20s} success {ev.success_rate:6.1%}  95% CI [{lo:.2f}, {hi:.2f}]  unstable {len(ev.unstable_seeds)}")
            keys = jax.vmap(jax.random.key)(jnp.arange(args.plot_worlds, dtype=jnp.uint32))
            states, trace = record(keys, policy)
            paths[label] = (np.asarray(trace["obs"]["proprio"][..., :3]), np.asarray(trace["active"]))
            if args.video and label == "expert":
                params = jax.tree.map(lambda x: np.asarray(x[0]), states.params)
                render.video(env, params, np.asarray(trace["qpos"][:, 0]), args.out / f"{name}_expert.gif")
        render.trajectory_plot(paths, args.out / f"{name}_trajectories.png", f"{name}: hand trajectories")
    with atomic_path(args.out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    run(tyro.cli(TaskEvalArgs, description=__doc__.splitlines()[0]))
