"""MJX contact-rich scenes with two tactile finger pads (the project's sensor model), scripted
experts, demonstrations and a batched evaluation harness. See ``docs/envs.md``."""

from __future__ import annotations

from fgcltp_jax.envs.base import ACTION_DIM, SceneConfig, State, TactileEnv
from fgcltp_jax.envs.handwriting import Handwriting
from fgcltp_jax.envs.insert_tube import InsertTube
from fgcltp_jax.envs.wipe_board import WipeBoard

TASKS = {"insert_tube": InsertTube, "wipe_board": WipeBoard, "handwriting": Handwriting}


def make(name: str, config: SceneConfig = SceneConfig(), *, shift: bool = False, **task_fields) -> TactileEnv:
    """The scene of task ``name`` (``TASKS``), with any task field overridden; ``shift``: randomised
    beyond the demonstrations' ranges (``Task.shifted``)."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {sorted(TASKS)}")
    task = TASKS[name](**task_fields)
    return TactileEnv(task.shifted() if shift else task, config)


__all__ = ["ACTION_DIM", "SceneConfig", "State", "TactileEnv", "TASKS", "make", "InsertTube", "WipeBoard", "Handwriting"]
