"""Checkpoints with orbax: asynchronous saves, the last N plus the best kept, exact resume.

A checkpoint holds the train state (step, params, optimizer state) and a small JSON record (the
config it was trained with and the metrics at that step). ``latest`` / ``restore`` let a job
restart from its work folder without being told.

Nothing damaged is restored silently. Each checkpoint has a checksum of its arrays beside its step
folder, ``DIR/STEP.checksum.json`` (``state_checksum``: sha256 over every leaf's key path, dtype, shape
and bytes), written as the asynchronous save starts: orbax lists a step only once its save has
committed, so a run killed at any moment leaves every listed step with its checksum. ``restore`` recomputes it from what it
read and raises ``CorruptCheckpointError``, naming the step and the file or folder, for an unreadable
checkpoint, a missing or different checksum, or non-finite arrays. ``restore_latest(fall_back=True)``
moves such a checkpoint aside (``DIR.corrupt/STEP``, so the run can save that step again) and takes
the newest good one. A checkpoint saved before checksums were kept (its record has no
``checksum_file``) is restored with a warning, its arrays checked finite only.
"""

from __future__ import annotations

import collections
import gc
import hashlib
import json
import os
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from fgcltp_jax.io_utils import atomic_path

CHECKSUM_SUFFIX = ".checksum.json"
FALL_BACK_HINT = ("restore_latest(fall_back=True) (the pretraining flag --resume-from-last-good) resumes from the "
                  "newest good checkpoint instead")


class CorruptCheckpointError(RuntimeError):
    """A checkpoint that cannot be trusted: unreadable, or not the arrays its checksum was taken of."""

    def __init__(self, step: int | None, path: str | os.PathLike, problem: str):
        self.step, self.path, self.problem = step, Path(path), problem
        where = f"checkpoint step {step}" if step is not None else "checkpoints"
        super().__init__(f"{where} ({self.path}): {problem}")


class CheckpointMismatchError(ValueError):
    """A sound checkpoint of another state's layout (another network, or another optimizer layout) than the
    state it is restored into: never damaged, so never set aside."""


def _shapes(tree: Any) -> list[tuple[int, ...]]:
    return sorted(tuple(int(d) for d in (x.shape if hasattr(x, "shape") else np.shape(x))) for x in jax.tree.leaves(tree))


def _key_name(key) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def state_checksum(tree: Any) -> str:
    """sha256 over every leaf's key path, dtype, shape and bytes, leaves sorted by their '/'-joined path
    (device arrays are fetched to the host first; a replicated multi-process array from its local copy).
    The plain path names make the sum the same for the train state and for the nested dicts orbax gives
    back when the state is restored without a target."""
    digest = hashlib.sha256()
    leaves, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))
    named = sorted(("/".join(_key_name(k) for k in path), leaf) for path, leaf in leaves)
    for name, leaf in named:
        arr = np.ascontiguousarray(leaf)
        digest.update(f"{name}|{arr.dtype.name}|{arr.shape}\n".encode())
        digest.update(arr.reshape(-1).view(np.uint8))
    return digest.hexdigest()


def _first_nonfinite(tree: Any) -> str | None:
    """Key path of the first floating leaf holding a NaN or infinity, or None."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]:
        arr = np.asarray(leaf)
        if jnp.issubdtype(arr.dtype, jnp.inexact) and not np.all(np.isfinite(arr)):  # jnp's knows bfloat16
            return jax.tree_util.keystr(path)
    return None


def _short(err: BaseException, limit: int = 160) -> str:
    """The error's type and first line, cut short (tensorstore's run to pages)."""
    lines = str(err).strip().splitlines()
    line = lines[0] if lines else ""
    return f"{type(err).__name__}: {line if len(line) <= limit else line[:limit] + '...'}"


def _collect_quietly() -> None:
    """A failed orbax read leaves the array reads it had started suspended; when the garbage collector
    closes them later, each prints an "Exception ignored" traceback over the real error. Close them
    now, without the noise."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _: None
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook


class Checkpointer:
    """``create=False`` for readers: a missing folder then stays missing (no checkpoints, latest None)
    instead of being made empty, which would look like a started run."""

    def __init__(self, directory: str | Path, *, keep: int = 3, best_metric: str = "loss", async_save: bool = True,
                 create: bool = True):
        self.directory = Path(directory).absolute()
        self.best_metric = best_metric
        self._started: int | None = None  # the step whose save may still be running
        policy = pp.AnyPreservationPolicy(
            [
                pp.LatestN(n=keep),
                # Ascending order on -metric: the lowest loss is the "largest", and BestN keeps it.
                pp.BestN(get_metric_fn=lambda metrics: -float(metrics[best_metric]), n=1),
            ]
        )
        options = ocp.CheckpointManagerOptions(preservation_policy=policy, enable_async_checkpointing=async_save, create=create)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def checksum_path(self, step: int) -> Path:
        return self.directory / f"{int(step)}{CHECKSUM_SUFFIX}"

    def save(self, step: int, state: Any, record: dict, metrics: dict | None = None) -> None:
        # Taken from the arrays handed to orbax, before the caller's next step can donate them.
        checksum = state_checksum(state)
        record = {**record, "checksum_file": self.checksum_path(step).name}
        args = ocp.args.Composite(state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record))
        clean = {k: float(v) for k, v in (metrics or {}).items()}
        if self.best_metric not in clean:
            clean = None
        if self.manager.save(step, args=args, metrics=clean):
            self._write_checksum(int(step), checksum)
            self._started = int(step)
            self._drop_stale_checksums()

    def _write_checksum(self, step: int, checksum: str) -> None:
        if jax.process_index() == 0:
            with atomic_path(self.checksum_path(step)) as tmp:
                with open(tmp, "w", encoding="utf-8") as f:
                    json.dump({"step": step, "sha256": checksum}, f)
                    f.flush()
                    os.fsync(f.fileno())

    def _drop_stale_checksums(self) -> None:
        """Remove the checksums of steps that are gone (deleted by the preservation policy, or a save that
        never committed), except the one whose save may still be running."""
        if jax.process_index() != 0:
            return
        for path in self.directory.glob(f"*{CHECKSUM_SUFFIX}"):
            stem = path.name[: -len(CHECKSUM_SUFFIX)]
            if stem.isdigit() and int(stem) != self._started and not (self.directory / stem).is_dir():
                path.unlink(missing_ok=True)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def restore(self, step: int, abstract_state: Any = None) -> tuple[Any, dict]:
        """The state and record of ``step``, checked against its checksum (``CorruptCheckpointError`` if not).
        Without ``abstract_state`` the state comes back as saved: nested dicts of arrays (``state["params"]``),
        with no optimizer or model to build."""
        folder = self.directory / str(step)
        if abstract_state is not None:
            self._check_layout(step, abstract_state)
        # One item at a time, so that an error names the part that is damaged.
        items = {"record": ocp.args.JsonRestore(), "state": ocp.args.StandardRestore(abstract_state)}
        restored, problem = {}, None
        for name, item in items.items():
            try:
                restored[name] = self.manager.restore(step, args=ocp.args.Composite(**{name: item}))[name]
            except Exception as err:  # noqa: BLE001 - orbax and tensorstore raise many kinds for damaged files
                problem = (name, f"unreadable ({_short(err)})")
                break
        if problem is not None:  # raised here, not in the handler, so that orbax's leftovers can go first
            _collect_quietly()
            raise CorruptCheckpointError(step, folder / problem[0], problem[1])
        state, record = restored["state"], restored["record"]
        host = jax.device_get(state)
        if not isinstance(record, dict):
            raise CorruptCheckpointError(step, folder / "record", "the record is not a JSON object")
        if "checksum_file" not in record:
            warnings.warn(f"checkpoint step {step} ({folder}) has no checksum (saved before checksums were kept); "
                          "restored unverified", stacklevel=2)
        else:
            path = self.checksum_path(step)
            try:
                want = json.loads(path.read_text(encoding="utf-8"))["sha256"]
            except FileNotFoundError:
                raise CorruptCheckpointError(step, path, "checksum file missing (deleted, or a save by an older version killed before it wrote it)") from None
            except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
                raise CorruptCheckpointError(step, path, f"checksum file unreadable ({_short(err)})") from None
            if state_checksum(host) != want:
                raise CorruptCheckpointError(step, folder, f"its arrays differ from the checksum in {path.name} (damaged files)")
        leaf = _first_nonfinite(host)
        if leaf is not None:
            raise CorruptCheckpointError(step, folder, f"non-finite values in {leaf}")
        return state, record

    def _check_layout(self, step: int, abstract_state: Any) -> None:
        """Refuse a checkpoint whose arrays' shapes (sorted: orbax keeps its own key order) are not the
        target's, before orbax reports it as unreadable, which would read as damage."""
        handler = ocp.StandardCheckpointHandler()  # the manager knows no handler before its first save or restore
        try:
            saved = handler.metadata(self.directory / str(step) / "state")
            saved = getattr(saved, "tree", saved)
        except Exception:  # noqa: BLE001 - unreadable metadata: restore below reports it as damage
            return
        finally:
            handler.close()
        if saved is None:
            return
        have, want = _shapes(saved), _shapes(abstract_state)
        if have != want:
            extra = sorted((collections.Counter(have) - collections.Counter(want)).elements())[:3]
            raise CheckpointMismatchError(
                f"checkpoint step {step} ({self.directory / str(step)}) holds a state of {len(have)} arrays, the run restoring it "
                f"has {len(want)}{f' (shapes only the checkpoint has: {extra})' if extra else ''}: it was saved by another "
                "configuration (another network, or another optimizer layout, OptimizerConfig.flat); resume with that "
                "configuration or train into another folder")

    def restore_latest(self, abstract_state: Any, *, fall_back: bool = False) -> tuple[int, Any, dict] | None:
        """(step, state, record) of the newest checkpoint, verified; None when there is none.

        A corrupt newest checkpoint raises ``CorruptCheckpointError``; with ``fall_back`` it is moved to
        ``DIR.corrupt/`` and the next older one is tried, until a good one (none good: the error)."""
        quarantined = []
        for step in sorted(self.all_steps(), reverse=True):
            try:
                state, record = self.restore(step, abstract_state)
            except CorruptCheckpointError as err:
                if not fall_back:
                    raise CorruptCheckpointError(err.step, err.path, f"{err.problem}. {FALL_BACK_HINT}") from None
                quarantined.append(self.quarantine(step))
                print(f"{err}: moved to {quarantined[-1]}; trying the previous checkpoint", flush=True)
                continue
            return step, state, record
        if quarantined:
            raise CorruptCheckpointError(None, self.directory, f"no good checkpoint left (the corrupt ones are in "
                                                               f"{quarantined[0].parent}); remove the work folder to start over")
        return None

    def quarantine(self, step: int) -> Path:
        """Move checkpoint ``step`` (and its checksum) to ``DIR.corrupt/``; returns where it went."""
        self.wait()
        target_dir = self.directory.with_name(self.directory.name + ".corrupt")
        target, n = target_dir / str(step), 1
        while target.exists():
            target, n = target_dir / f"{step}-{n}", n + 1
        if jax.process_index() == 0:
            target_dir.mkdir(parents=True, exist_ok=True)
            shutil.move(self.directory / str(step), target)
            if self.checksum_path(step).exists():
                shutil.move(self.checksum_path(step), target_dir / f"{target.name}{CHECKSUM_SUFFIX}")
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"checkpoint quarantine {step}")
        self.manager.reload()
        return target

    def restore_record(self, step: int) -> dict:
        """The JSON record at ``step`` alone (the config the run trained with)."""
        return self.manager.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"]

    def wait(self) -> None:
        self.manager.wait_until_finished()
        self._started = None
        self._drop_stale_checksums()

    def close(self) -> None:
        self.wait()
        self.manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
