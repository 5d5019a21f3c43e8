"""Checkpoints with orbax: asynchronous saves, the last N plus the best kept, exact resume.

A checkpoint holds the train state (step, params, optimizer state) and a small JSON record (the
config it was trained with and the metrics at that step). ``latest`` / ``restore`` let a job
restart from its work folder without being told.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp


class Checkpointer:
    """``create=False`` for readers: a missing folder then stays missing (no checkpoints, latest None)
    instead of being made empty, which would look like a started run."""

    def __init__(self, directory: str | Path, *, keep: int = 3, best_metric: str = "loss", async_save: bool = True,
                 create: bool = True):
        self.directory = Path(directory).absolute()
        self.best_metric = best_metric
        policy = pp.AnyPreservationPolicy(
            [
                pp.LatestN(n=keep),
                # Ascending order on -metric: the lowest loss is the "largest", and BestN keeps it.
                pp.BestN(get_metric_fn=lambda metrics: -float(metrics[best_metric]), n=1),
            ]
        )
        options = ocp.CheckpointManagerOptions(preservation_policy=policy, enable_async_checkpointing=async_save, create=create)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, record: dict, metrics: dict | None = None) -> None:
        args = ocp.args.Composite(state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record))
        clean = {k: float(v) for k, v in (metrics or {}).items()}
        if self.best_metric not in clean:
            clean = None
        self.manager.save(step, args=args, metrics=clean)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def restore(self, step: int, abstract_state: Any = None) -> tuple[Any, dict]:
        """``(state, record)`` at ``step``. Without ``abstract_state`` the state comes back as saved:
        nested dicts of arrays (``state["params"]``), with no optimizer or model to build."""
        restored = self.manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state), record=ocp.args.JsonRestore())
        )
        return restored["state"], restored["record"]

    def restore_record(self, step: int) -> dict:
        """The JSON record at ``step`` alone (the config the run trained with)."""
        return self.manager.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"]

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
