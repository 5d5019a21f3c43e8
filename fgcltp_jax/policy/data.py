"""The policies' training data: a task's demonstrations, its split, the frozen touch features, and the
per-method windows and chunks as index arithmetic that runs inside the jitted step.

* Split by the manifest's seeds: 0-149 train, 150-165 validation. Normalisers see training episodes
  only (their active steps).
* Frames (e, t) are drawn uniformly over the active steps of the training episodes.
* A chunk of H actions starting at step s takes steps s, s+1, ... clamped into [0, L-1] (L: the
  episode's length), so targets past the end repeat the last action; ``is_pad`` marks them (ACT).
  3D-TLA and ACT start at t; DP starts at its oldest frame, t-1, as Diffusion Policy's sampler (so a
  DP rollout executes its chunk from index 1). DP's frames (t-1, t) are clamped at 0, so t = 0 repeats.
* Every gather indexes one episode's own (T, ...) rows, so no window or chunk crosses episodes.
* Depth stays uint8 on the device and becomes ``u8 / 255``; the encoders apply
  ``vision.preprocess_depth`` (quantise, then [-1, 1]) themselves.
* Touch: the frozen features (E, T, 2, F) of ``policy.tactile``, computed once per (encoder run, demo
  folder) and cached.
* Several tasks (the multi-task 3D-TLA): ``merge_demos`` concatenates their episodes, padded to the
  longest horizon, each with its own task's instruction.
* Clock (optional, ``PolicyTrainConfig.clock``): the episode's ``t / horizon`` as one more proprio
  column, for states the expert's dwells leave ambiguous; normalised with the rest of proprio.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fgcltp_jax.envs import TASKS, demos as demo_files
from fgcltp_jax.policy.normalize import Normalizer, fit

TRAIN_SEEDS = range(0, 150)
VAL_SEEDS = range(150, 166)
METHODS = ("tla", "dp", "act", "dp_t", "act_t")
NORMALIZER_KIND = {"tla": "quantile", "dp": "minmax", "dp_t": "minmax", "act": "meanstd", "act_t": "meanstd"}


@dataclasses.dataclass(frozen=True, eq=False)
class TaskDemos:
    """One task's demonstrations, E episodes of horizon T (arrays as stored, memory-mapped)."""

    root: Path
    manifest: dict
    markers: np.ndarray | None  # (E, T, 2, N, 3) float16 mm; None: not kept (``merge_demos(markers=False)``)
    image: np.ndarray  # (E, T, H, W) uint8 depth
    proprio: np.ndarray  # (E, T, P) float32
    action: np.ndarray  # (E, T, A) float32
    length: np.ndarray  # (E,) int32 active steps (a prefix of each episode)

    @property
    def task(self) -> str:
        return self.manifest["task"]

    @property
    def instruction(self) -> str:
        return self.manifest["instruction"]

    @property
    def instructions(self) -> list[str]:
        """Each episode's instruction: one task's throughout, or each episode's task's (``merge_demos``)."""
        return self.manifest.get("instructions") or [self.instruction] * len(self.length)

    @property
    def seeds(self) -> np.ndarray:
        return np.asarray(self.manifest["seeds"], np.int64)


def load_task_demos(root: str | Path, task: str | None = None) -> TaskDemos:
    """The demonstrations in ``root`` (a task's folder, or its parent when ``task`` is given);
    a foreign schema, another task or a gap in ``active`` is a clear error."""
    root = Path(root)
    if task is not None and not (root / "manifest.json").exists() and (root / task / "manifest.json").exists():
        root = root / task
    manifest, arrays = demo_files.load(root)
    if task is not None and manifest["task"] != task:
        raise ValueError(f"{root} holds demonstrations of task {manifest['task']!r}, not {task!r}")
    active = np.asarray(arrays["active"], bool)
    length = active.sum(axis=1).astype(np.int32)
    if not np.array_equal(active, np.arange(active.shape[1]) < length[:, None]):
        raise ValueError(f"{root}: 'active' is not a prefix of every episode")
    if (length == 0).any():
        raise ValueError(f"{root}: episodes {np.flatnonzero(length == 0).tolist()} have no active step")
    return TaskDemos(root, manifest, arrays["tactile_markers"], arrays["image"], arrays["proprio"], arrays["action"], length)


MULTITASK = "multitask"
"""The task name of merged demonstrations (``merge_demos``): one policy for several tasks."""


def pad_steps(x: np.ndarray, horizon: int) -> np.ndarray:
    """``x`` (E, T, ...) zero-padded along its step axis to ``horizon`` (never read: chunks and windows
    stay within an episode's active steps)."""
    x = np.asarray(x)
    return np.pad(x, [(0, 0), (0, horizon - x.shape[1])] + [(0, 0)] * (x.ndim - 2))


@functools.cache
def longest_horizon() -> int:
    """The longest scene horizon (``envs.TASKS``): training data is padded to it (``policy_data(steps=...)``),
    so that one method's arms of every task have data of one shape and train through one compiled step."""
    return max(TASKS[name]().horizon for name in TASKS)


def merge_demos(parts: Sequence[TaskDemos], markers: bool = True) -> TaskDemos:
    """Several tasks' demonstrations as one set, task ``multitask``: episodes concatenated, each padded
    to the longest horizon and keeping its own task's instruction (``instructions``) and seed.
    ``markers=False`` leaves the pad markers out (None), for training on touch features computed per task:
    a copy of every marker frame is the largest array of the set and training never reads it."""
    if len({p.task for p in parts}) != len(parts) or len(parts) < 2:
        raise ValueError(f"merge the demonstrations of two or more different tasks, got {[p.task for p in parts]}")
    horizon = max(p.action.shape[1] for p in parts)
    cat = lambda name: np.concatenate([pad_steps(getattr(p, name), horizon) for p in parts])  # noqa: E731
    manifest = {
        "task": MULTITASK, "tasks": [p.task for p in parts], "horizon": horizon, "profile": parts[0].manifest.get("profile"),
        "instruction": None, "instructions": [text for p in parts for text in p.instructions],
        "seeds": [int(s) for p in parts for s in p.seeds],
    }
    return TaskDemos(parts[0].root.parent / MULTITASK, manifest, cat("markers") if markers else None, cat("image"), cat("proprio"),
                     cat("action"), np.concatenate([p.length for p in parts]))


def split_episodes(seeds, train=TRAIN_SEEDS, val=VAL_SEEDS) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices (into the manifest's order) of the training and the validation seeds."""
    seeds = np.asarray(seeds)
    train_idx = np.flatnonzero(np.isin(seeds, np.asarray(train)))
    val_idx = np.flatnonzero(np.isin(seeds, np.asarray(val)))
    if train_idx.size == 0:
        raise ValueError(f"no episode has a training seed; the demonstrations' seeds are {seeds.tolist()}")
    return train_idx, val_idx


def active_rows(x: np.ndarray, length: np.ndarray) -> np.ndarray:
    """The active steps of ``x`` (E, T, D) stacked: (sum(length), D)."""
    return np.concatenate([np.asarray(x[e, :n], np.float32) for e, n in enumerate(length)])


def append_clock(proprio, t, clock: int):
    """``proprio`` (..., P) with the episode clock ``t / clock`` as one more column (..., P + 1), ``t``
    broadcast over proprio's leading axes (numpy in, numpy out; jax likewise); unchanged at ``clock`` 0."""
    if not clock:
        return proprio
    xp = jnp if isinstance(proprio, jax.Array) or isinstance(t, jax.Array) else np
    proprio = xp.asarray(proprio, xp.float32)
    column = xp.broadcast_to(xp.asarray(t, xp.float32) / clock, proprio.shape[:-1])[..., None]
    return xp.concatenate([proprio, column], axis=-1)


def demo_proprio(demos: TaskDemos, episodes: np.ndarray, clock: int = 0) -> np.ndarray:
    """The proprio (E, T, P) of ``episodes``, with the clock column where ``clock`` is set: it must then be
    the demonstrations' horizon, the clock the scenes give at evaluation."""
    if clock and clock != demos.proprio.shape[1]:
        raise ValueError(f"the clock divides by {clock}, but these demonstrations have horizon {demos.proprio.shape[1]}")
    proprio = np.asarray(demos.proprio[episodes], np.float32)
    return append_clock(proprio, np.arange(proprio.shape[1]), clock)


def fit_normalizers(demos: TaskDemos, episodes: np.ndarray, kind: str, clock: int = 0) -> dict[str, Normalizer]:
    """``{"action", "proprio"}`` normalisers of ``kind`` over the active steps of ``episodes`` (proprio
    with its clock column where ``clock`` is set)."""
    length = demos.length[episodes]
    arrays = {"action": demos.action[episodes], "proprio": demo_proprio(demos, episodes, clock)}
    return {name: fit(active_rows(x, length), kind) for name, x in arrays.items()}


def normalizers_to_json(normalizers: dict[str, Normalizer]) -> str:
    return json.dumps({k: v.to_dict() for k, v in normalizers.items()}, indent=1)


def normalizers_from_json(text: str) -> dict[str, Normalizer]:
    return {k: Normalizer.from_dict(v) for k, v in json.loads(text).items()}


# ------------------------------------------------------------------------------ index arithmetic


def frame_table(length: np.ndarray) -> np.ndarray:
    """(sum(length), 2) int32 rows (episode, step) of every active step of episodes with ``length`` (E,)."""
    e = np.repeat(np.arange(len(length)), length)
    t = np.concatenate([np.arange(n) for n in length])
    return np.stack([e, t], axis=-1).astype(np.int32)


def chunk_index(t: jax.Array, length: jax.Array, horizon: int, start: int = 0) -> tuple[jax.Array, jax.Array]:
    """Steps ``t + start + [0, H)`` (..., H) clamped into [0, length - 1], and ``is_pad`` (..., H): True
    past the episode's end. ``t``, ``length``: (...,) int."""
    steps = jnp.asarray(t)[..., None] + start + jnp.arange(horizon)
    last = jnp.asarray(length)[..., None] - 1
    return jnp.clip(steps, 0, last), steps > last


def window_index(t: jax.Array, frames: int) -> jax.Array:
    """The observation frames ``t - frames + 1 .. t`` (..., frames), clamped at 0 (t = 0 repeats)."""
    return jnp.maximum(jnp.asarray(t)[..., None] - (frames - 1) + jnp.arange(frames), 0)


def stored_depth(image_u8: jax.Array) -> jax.Array:
    """Stored uint8 depth -> float32 in [0, 1], what the encoders take (they quantise and map it)."""
    return image_u8.astype(jnp.float32) / 255.0


# ------------------------------------------------------------------------------ device data


@struct.dataclass
class PolicyData:
    """A method's training episodes on the device (E episodes, horizon T), normalised."""

    frames: jax.Array  # (M, 2) int32 (episode, step) of every active step, then rows never drawn
    frame_count: jax.Array  # () int32: the rows of ``frames`` in use
    length: jax.Array  # (E,) int32
    image: jax.Array  # (E, T, H, W) uint8
    proprio: jax.Array  # (E, T, P) float32, normalised
    action: jax.Array  # (E, T, A) float32, normalised
    touch: jax.Array | None  # (E, T, 2, F) float32, or None without touch
    instruction_ids: jax.Array | None  # (L,) int32 (3D-TLA), or (E, L): each episode's (several tasks)
    instruction_mask: jax.Array | None  # (L,) or (E, L) int32


def policy_data(demos: TaskDemos, episodes: np.ndarray, normalizers: dict[str, Normalizer], touch: np.ndarray | None = None,
                instruction: tuple[np.ndarray, np.ndarray] | None = None, clock: int = 0, steps: int | None = None) -> PolicyData:
    """``episodes`` of ``demos`` as :class:`PolicyData`; ``touch`` (E_all, T, 2, F) is sliced alike, and
    so is ``instruction`` where it is (E_all, L) (each episode's); ``clock``: proprio gains the clock
    column (:func:`append_clock`). ``steps``: the step axis zero-padded to this many and the frame table
    to E x ``steps`` rows (none of them read: :func:`pad_steps`), so that demonstrations of another
    horizon give arrays of the same shapes; None: the demonstrations' own."""
    if instruction is not None and np.ndim(instruction[0]) == 2:
        instruction = tuple(np.asarray(x)[episodes] for x in instruction)
    length = demos.length[episodes]
    horizon = demos.action.shape[1]
    if steps is not None and steps < horizon:
        raise ValueError(f"steps {steps} is shorter than the demonstrations' horizon {horizon}")
    table = frame_table(length)
    rows = table.shape[0] if steps is None else len(length) * steps
    steps = horizon if steps is None else steps
    return PolicyData(
        frames=jnp.asarray(np.pad(table, [(0, rows - table.shape[0]), (0, 0)])),
        frame_count=jnp.asarray(table.shape[0], jnp.int32),
        length=jnp.asarray(length),
        image=jnp.asarray(pad_steps(demos.image[episodes], steps)),
        proprio=jnp.asarray(pad_steps(normalizers["proprio"].encode(demo_proprio(demos, episodes, clock)), steps)),
        action=jnp.asarray(pad_steps(normalizers["action"].encode(np.asarray(demos.action[episodes], np.float32)), steps)),
        touch=None if touch is None else jnp.asarray(pad_steps(np.asarray(touch, np.float32)[episodes], steps)),
        instruction_ids=None if instruction is None else jnp.asarray(instruction[0], jnp.int32),
        instruction_mask=None if instruction is None else jnp.asarray(instruction[1], jnp.int32),
    )


def sample_frames(data: PolicyData, key: jax.Array, batch: int) -> tuple[jax.Array, jax.Array]:
    """(episode (B,), step (B,)) drawn uniformly over the active steps."""
    rows = data.frames[jax.random.randint(key, (batch,), 0, data.frame_count)]
    return rows[:, 0], rows[:, 1]


def _obs(data: PolicyData, rows: jax.Array, steps: jax.Array) -> dict:
    """The observation dict of the policies (``tla.py``) at ``data[rows, steps]``: image in [0, 1],
    proprio, and touch when the data has it."""
    obs = {"image": stored_depth(data.image[rows, steps]), "proprio": data.proprio[rows, steps]}
    if data.touch is not None:
        obs["touch"] = data.touch[rows, steps]
    return obs


def tla_batch(data: PolicyData, e: jax.Array, t: jax.Array, horizon: int) -> tuple[dict, jax.Array]:
    """3D-TLA's frame t and its chunk from t: (obs: image (B, H, W), proprio (B, P), touch (B, 2, F),
    instruction_ids and _mask (B, L); actions (B, horizon, A))."""
    steps, _ = chunk_index(t, data.length[e], horizon)
    b = e.shape[0]
    obs = _obs(data, e, t)
    for name in ("instruction_ids", "instruction_mask"):
        x = getattr(data, name)
        obs[name] = x[e] if x.ndim == 2 else jnp.broadcast_to(x, (b, x.shape[0]))
    return obs, data.action[e[:, None], steps]


def dp_batch(data: PolicyData, e: jax.Array, t: jax.Array, obs_horizon: int, horizon: int) -> tuple[dict, jax.Array]:
    """DP's frames (t-1, t) and its chunk from t-1: (obs: image (B, To, H, W), proprio (B, To, P),
    touch (B, To, 2, F); actions (B, horizon, A))."""
    frames = window_index(t, obs_horizon)
    steps, _ = chunk_index(t, data.length[e], horizon, start=-(obs_horizon - 1))
    return _obs(data, e[:, None], frames), data.action[e[:, None], steps]


def act_batch(data: PolicyData, e: jax.Array, t: jax.Array, chunk: int) -> tuple[dict, jax.Array, jax.Array]:
    """ACT's frame t and its chunk from t: (obs: image (B, H, W), proprio (B, P), touch (B, 2, F);
    actions (B, chunk, A); is_pad (B, chunk))."""
    steps, is_pad = chunk_index(t, data.length[e], chunk)
    return _obs(data, e, t), data.action[e[:, None], steps], is_pad


__all__ = [
    "TRAIN_SEEDS", "VAL_SEEDS", "METHODS", "NORMALIZER_KIND", "MULTITASK", "TaskDemos", "load_task_demos", "pad_steps",
    "longest_horizon", "merge_demos", "split_episodes",
    "active_rows", "append_clock", "demo_proprio", "fit_normalizers", "normalizers_to_json", "normalizers_from_json", "frame_table", "chunk_index",
    "window_index", "stored_depth", "PolicyData", "policy_data", "sample_frames", "tla_batch", "dp_batch", "act_batch",
]
