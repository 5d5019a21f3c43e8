"""Expert demonstrations on disk: collected in batches of worlds, resumable, atomically written.

Layout of a task's folder (one per task)::

    manifest.json         schema, task, instruction, control rate, horizon, fields (shape, dtype),
                          per-episode seed, success, length; written last
    chunk_00000/          one batch of episodes, written to a temporary folder and renamed
        <field>.npy       (episodes, horizon, ...) arrays, memory-mappable
        episode.json      seeds, success, length of the chunk's episodes

Fields: ``tactile_markers`` (2, N, 3) float16 mm and ``tactile_wrench`` (2, 6) float32 on each pad
(pad frames, see ``envs.tactile_pads``), ``image`` (H, W) uint8 depth (255 = far), ``proprio`` (10,)
and ``action`` (10,) float32 in the action's layout (``envs.base``), ``active`` bool: the step belongs
to the episode (False after it ended), ``qpos`` (nq,) float32, the simulator state (privileged: for
replays and videos, not for policies). Observations are those seen before each action, at 30 Hz.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs import evaluate
from fgcltp_jax.envs.base import TactileEnv
from fgcltp_jax.io_utils import atomic_path

SCHEMA = "fgcltp-demos/1"
FIELDS = {
    "tactile_markers": np.float16,
    "tactile_wrench": np.float32,
    "image": np.uint8,
    "proprio": np.float32,
    "action": np.float32,
    "active": np.bool_,
    "qpos": np.float32,
}


def _chunk_arrays(trace) -> dict[str, np.ndarray]:
    obs = trace["obs"]
    arrays = {
        "tactile_markers": obs["tactile_markers"],
        "tactile_wrench": obs["tactile_wrench"],
        "image": jnp.round(obs["image"] * 255),
        "proprio": obs["proprio"],
        "action": trace["action"],
        "active": trace["active"],
        "qpos": trace["qpos"],
    }
    # (T, B, ...) -> (B, T, ...)
    return {k: np.swapaxes(np.asarray(v), 0, 1).astype(FIELDS[k]) for k, v in arrays.items()}


def collect(env: TactileEnv, policy, root: str | Path, episodes: int, batch: int = 50, seed: int = 0, progress=None) -> Path:
    """Record ``episodes`` rollouts of ``policy`` (seeds seed, seed+1, ...) under ``root``; a rerun
    skips finished chunks and refuses a folder made with other settings."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    settings = {"schema": SCHEMA, "task": env.task.name, "episodes": episodes, "batch": batch, "seed": seed, "horizon": env.horizon}
    stamp = root / "settings.json"
    if stamp.exists():
        old = json.loads(stamp.read_text())
        if old != settings:
            raise ValueError(f"{root} holds demonstrations made with {old}, not {settings}: use another folder")
    else:
        with atomic_path(stamp) as tmp:
            tmp.write_text(json.dumps(settings, indent=1))
    starts = list(range(0, episodes, batch))
    for i, start in enumerate(starts):
        final = root / f"chunk_{i:05d}"
        if not final.exists():
            seeds = list(range(seed + start, seed + min(start + batch, episodes)))
            # A short last batch is padded (and trimmed after) so that every batch reuses one compile.
            padded = seeds + [seeds[-1]] * (batch - len(seeds))
            keys = jax.vmap(jax.random.key)(jnp.asarray(padded, jnp.uint32))
            states, trace, _ = evaluate.recorded_rollout(env, policy, keys)
            n = len(seeds)
            states = jax.tree.map(lambda x: x[:n], states)
            trace = jax.tree.map(lambda x: x[:, :n], trace)
            tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{final.name}."))
            try:
                for name, array in _chunk_arrays(trace).items():
                    np.save(tmp / f"{name}.npy", array)
                unstable = np.asarray(states.unstable)
                info = {
                    "seeds": seeds,
                    "success": (np.asarray(states.success) & ~unstable).tolist(),
                    "unstable": unstable.tolist(),
                    "length": np.asarray(states.t).tolist(),
                }
                (tmp / "episode.json").write_text(json.dumps(info))
                os.replace(tmp, final)
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp)
        if progress is not None:
            progress(i + 1, len(starts))
    return write_manifest(env, root, len(starts))


def write_manifest(env: TactileEnv, root: Path, chunks: int) -> Path:
    infos = [json.loads((root / f"chunk_{i:05d}" / "episode.json").read_text()) for i in range(chunks)]
    first = root / "chunk_00000"
    fields = {}
    for name in FIELDS:
        a = np.load(first / f"{name}.npy", mmap_mode="r")
        fields[name] = {"shape": list(a.shape[1:]), "dtype": str(a.dtype)}
    manifest = {
        "schema": SCHEMA, "task": env.task.name, "instruction": env.instruction, "control_hz": env.config.control_hz,
        "horizon": env.horizon, "profile": env.profile.name, "fields": fields, "chunks": chunks,
        "seeds": sum((i["seeds"] for i in infos), []), "success": sum((i["success"] for i in infos), []),
        "unstable": sum((i["unstable"] for i in infos), []), "length": sum((i["length"] for i in infos), []),
    }
    path = root / "manifest.json"
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1))
    return path


def load(root: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(manifest, arrays (episodes, horizon, ...)) of a demonstration folder; checks what it reads."""
    root = Path(root)
    path = root / "manifest.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the collection did not finish (rerun it to resume)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    if manifest.get("schema") != SCHEMA:
        raise ValueError(f"{path} has schema {manifest.get('schema')!r}; this reader reads {SCHEMA!r}")
    arrays = {}
    for name, spec in manifest["fields"].items():
        parts = []
        for i in range(manifest["chunks"]):
            file = root / f"chunk_{i:05d}" / f"{name}.npy"
            try:
                a = np.load(file, mmap_mode="r")
            except (OSError, ValueError) as e:
                raise ValueError(f"{file} is unreadable or truncated: {e}") from None
            if list(a.shape[1:]) != spec["shape"] or str(a.dtype) != spec["dtype"]:
                raise ValueError(f"{file} holds {a.shape} {a.dtype}, the manifest says (*, {spec['shape']}) {spec['dtype']}")
            parts.append(a)
        arrays[name] = np.concatenate(parts) if len(parts) > 1 else parts[0]
    if arrays["action"].shape[0] != len(manifest["seeds"]):
        raise ValueError(f"{root}: {arrays['action'].shape[0]} episodes on disk, the manifest lists {len(manifest['seeds'])}")
    return manifest, arrays
