"""Several training seeds as one program: their folders, their stacked state and their checkpoints.

A run of ``seeds = S`` trains seeds ``seed, seed + 1, ..., seed + S - 1`` together (the step vmapped over
a leading seed axis of parameters, optimizer state and batch). Seed ``s`` is a run of its own on disk,
``WORKDIR/seed<s>/`` (checkpoints, metrics), whose records hold the config of that seed trained alone
(``seeds = 1``), so ``train.restore(WORKDIR/seed<s>)`` and every evaluation read it like any run.
``WORKDIR/seeds.json`` names the seeds: a resume with another seed list, or into a folder of a one-seed
run, is refused rather than mixing seeds. A resume restores every seed at the newest step that all of
them saved; a seed's later checkpoints (a run killed between two seeds' saves) move to
``checkpoints.ahead/``, never deleted.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.io_utils import atomic_path
from fgcltp_jax.train.checkpoints import FALL_BACK_HINT, Checkpointer, CorruptCheckpointError

SEEDS_FILE = "seeds.json"


class SeedLayoutError(ValueError):
    """A work folder holds a run of other seeds than the config asks for."""


def seed_values(seed: int, seeds: int) -> tuple[int, ...]:
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be a positive int (the number of seeds trained together), got {seeds!r}")
    return tuple(int(seed) + k for k in range(seeds))


def seed_workdirs(workdir: str | Path, seeds: tuple[int, ...]) -> list[Path]:
    """The run folder of each seed: ``workdir`` itself for one seed, else ``workdir/seed<s>``."""
    workdir = Path(workdir)
    return [workdir] if len(seeds) == 1 else [workdir / f"seed{s}" for s in seeds]


def claim(workdir: str | Path, seeds: tuple[int, ...]) -> None:
    """Check that ``workdir`` holds nothing but a run of exactly ``seeds`` (or nothing), and record them."""
    workdir = Path(workdir)
    path = workdir / SEEDS_FILE
    recorded = json.loads(path.read_text(encoding="utf-8"))["seeds"] if path.is_file() else None
    if len(seeds) == 1:
        if recorded is not None:
            raise SeedLayoutError(f"{workdir} holds a run of seeds {recorded}; pass --seeds {len(recorded)} --seed {recorded[0]}, or use another workdir")
        return
    if recorded is None and (workdir / "checkpoints").is_dir():
        raise SeedLayoutError(f"{workdir} holds a one-seed run; train {len(seeds)} seeds in another workdir")
    if recorded is not None and list(recorded) != list(seeds):
        raise SeedLayoutError(f"{workdir} holds a run of seeds {recorded}, not {list(seeds)}; pass --seeds {len(recorded)} --seed {recorded[0]}, or use another workdir")
    if recorded is None:
        workdir.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            Path(tmp).write_text(json.dumps({"seeds": list(seeds)}), encoding="utf-8")


def recorded_seeds(workdir: str | Path) -> tuple[int, ...] | None:
    """The seeds of the several-seed run in ``workdir`` (None: not one)."""
    path = Path(workdir) / SEEDS_FILE
    return tuple(json.loads(path.read_text(encoding="utf-8"))["seeds"]) if path.is_file() else None


def stack(trees: list[Any]) -> Any:
    """Trees of equal structure stacked on a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def take(tree: Any, k: int) -> Any:
    """Seed ``k`` of a stacked tree."""
    return jax.tree.map(lambda x: x[k], tree)


class SeedCheckpoints:
    """The checkpointers of a run's seeds, saved and restored together (one seed: a plain run)."""

    def __init__(self, workdirs: list[Path], keep: int):
        self.checkpointers = [Checkpointer(Path(w) / "checkpoints", keep=keep) for w in workdirs]
        self.stacked = len(workdirs) > 1

    def latest_step(self) -> int | None:
        return self.checkpointers[0].latest_step()

    def save(self, step: int, state: Any, records: list[dict], metrics: list[dict | None]) -> None:
        if not self.stacked:
            self.checkpointers[0].save(step, state, records[0], metrics[0])
            return
        for k, checkpointer in enumerate(self.checkpointers):
            checkpointer.save(step, take(state, k), records[k], metrics[k])

    def restore(self, state: Any, *, fall_back: bool = False) -> tuple[int, Any] | None:
        """(step, state) at the newest step every seed has, verified; None when no seed has one."""
        if not self.stacked:
            restored = self.checkpointers[0].restore_latest(state, fall_back=fall_back)
            return None if restored is None else (restored[0], restored[1])
        steps = [set(c.all_steps()) for c in self.checkpointers]
        if not any(steps):
            return None
        common = set.intersection(*steps)
        for checkpointer, own in zip(self.checkpointers, steps):
            for step in sorted(own - common):
                self._set_aside(checkpointer, step, max(common, default=0))
        abstract = take(state, 0)
        for step in sorted(common, reverse=True):
            try:
                return step, stack([c.restore(step, abstract)[0] for c in self.checkpointers])
            except CorruptCheckpointError as err:
                if not fall_back:
                    raise CorruptCheckpointError(err.step, err.path, f"{err.problem}. {FALL_BACK_HINT}") from None
                for checkpointer in self.checkpointers:  # the step goes for every seed: they resume together
                    if step in checkpointer.all_steps():
                        moved = checkpointer.quarantine(step)
                print(f"{err}: step {step} moved aside for every seed (last: {moved}); trying the previous one", flush=True)
        if common:
            raise CorruptCheckpointError(None, self.checkpointers[0].directory.parent.parent,
                                         "no step left that every seed saved intact; remove the work folder to start over")
        return None

    @staticmethod
    def _set_aside(checkpointer: Checkpointer, step: int, resume: int) -> None:
        target_dir = checkpointer.directory.with_name(checkpointer.directory.name + ".ahead")
        target_dir.mkdir(parents=True, exist_ok=True)
        shutil.move(checkpointer.directory / str(step), target_dir / str(step))
        if checkpointer.checksum_path(step).exists():
            shutil.move(checkpointer.checksum_path(step), target_dir / checkpointer.checksum_path(step).name)
        checkpointer.manager.reload()
        print(f"{checkpointer.directory}: step {step} is ahead of the other seeds; moved to {target_dir}, resuming from {resume}", flush=True)

    def close(self) -> None:
        for checkpointer in self.checkpointers:
            checkpointer.close()


def per_seed(metrics: dict, k: int, stacked: bool) -> dict:
    """Seed ``k``'s scalars of host metrics (one seed: the metrics themselves)."""
    return {key: float(np.asarray(v).reshape(-1)[k]) if stacked else float(v) for key, v in metrics.items()}


__all__ = ["SEEDS_FILE", "SeedCheckpoints", "SeedLayoutError", "claim", "per_seed", "recorded_seeds", "seed_values", "seed_workdirs", "stack", "take"]
