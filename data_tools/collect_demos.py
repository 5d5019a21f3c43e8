"""Collect scripted-expert demonstrations of the MJX tactile tasks (150 per task by default, 30 Hz).

    python -m data_tools.collect_demos [--tasks insert_tube wipe_board handwriting] [--out DIR] [--episodes 150]

Writes DIR/<task>/ in the format of ``fgcltp_jax.envs.demos`` and prints each expert's success rate.
A killed run resumes from its last finished batch when run again with the same arguments.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import tyro
from tqdm import tqdm

from fgcltp_jax.envs import TASKS, demos, experts, make


@dataclasses.dataclass(frozen=True)
class CollectArgs:
    tasks: tuple[str, ...] = tuple(TASKS)
    """Tasks to record."""
    out: Path = Path("outputs/demos")
    episodes: int = 150
    """Demonstrations per task (the paper's 150)."""
    batch: int = 50
    """Worlds simulated at once."""
    seed: int = 0
    horizon: int | None = None
    """Control steps per episode (default: the task's)."""


def main(args: CollectArgs) -> dict[str, float]:
    rates = {}
    for name in args.tasks:
        overrides = {} if args.horizon is None else {"horizon": args.horizon}
        env = make(name, **overrides)
        with tqdm(total=args.episodes, unit="episode", desc=name, dynamic_ncols=True) as bar:

            def progress(done, total):
                bar.update(min(done * args.batch, args.episodes) - bar.n)

            path = demos.collect(env, experts.expert_for(env.task), args.out / name, args.episodes, args.batch, args.seed, progress)
        manifest, _ = demos.load(path.parent)
        rates[name] = float(np.mean(manifest["success"]))
        print(f"{name}: expert success {rates[name]:.1%} over {args.episodes} episodes -> {path.parent}")
    return rates


if __name__ == "__main__":
    main(tyro.cli(CollectArgs, description=__doc__.splitlines()[0]))
