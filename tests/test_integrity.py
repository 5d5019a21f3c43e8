"""Nothing corrupt trains silently: damaged checkpoints, non-finite losses, corrupt shards and data of
another generator version each stop with an error that names the problem."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.data import store
from fgcltp_jax.data.generate import GENERATOR_VERSION
from fgcltp_jax.data.loader import LoaderConfig, TactileLoader
from fgcltp_jax.train.checkpoints import CheckpointMismatchError, Checkpointer, CorruptCheckpointError, state_checksum
from fgcltp_jax.train.guards import NonFiniteLossError, check_finite
from tests.conftest import tiny_config

REPO = Path(__file__).resolve().parents[1]


def flip(path: Path, count: int, at: float = 0.5) -> None:
    """Invert ``count`` bytes of ``path`` from the fraction ``at`` of its length on."""
    data = bytearray(path.read_bytes())
    start = int(len(data) * at)
    for i in range(start, start + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def largest_file(folder: Path) -> Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


# ----------------------------------------------------------------------------------------- datasets


@pytest.fixture
def data_copy(pretrain_data, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(pretrain_data, root)
    (root / store.STAMP_NAME).unlink(missing_ok=True)
    return root


def loader(root) -> TactileLoader:
    return TactileLoader(str(root), LoaderConfig(batch_size=8, captions=False, prefetch=0))


def test_the_loader_and_pretrain_refuse_a_shard_with_flipped_bytes(data_copy, tmp_path):
    from experiments import pretrain

    flip(data_copy / "shards" / "shard_00001" / "markers.npy", 64)
    with pytest.raises(store.DatasetError, match=r"shard_00001.markers\.npy: sha256 differs from the manifest"):
        loader(data_copy)
    with pytest.raises(SystemExit, match=r"error: .*shard_00001.markers\.npy: sha256 differs"):
        pretrain.main(["--data", str(data_copy), "--workdir", str(tmp_path / "run"), "--max-steps", "1"])


def test_shards_are_hashed_once_and_again_when_they_change(data_copy, monkeypatch):
    hashed = []
    real = store._sha256_file
    monkeypatch.setattr(store, "_sha256_file", lambda path: hashed.append(path) or real(path))
    monkeypatch.setattr(store, "_VERIFIED", {})
    files = len(json.loads((data_copy / "manifest.json").read_text())["fields"]) * 2
    loader(data_copy)
    assert len(hashed) == files and (data_copy / store.STAMP_NAME).is_file()
    monkeypatch.setattr(store, "_VERIFIED", {})  # a new process: the stamp alone vouches
    loader(data_copy)
    assert len(hashed) == files
    (data_copy / store.STAMP_NAME).unlink()  # this process remembers without the stamp
    loader(data_copy)
    assert len(hashed) == files
    # Flipped bytes with the old mtime put back are still seen (the ctime moved).
    path = data_copy / "shards" / "shard_00000" / "image.npy"
    before = path.stat()
    flip(path, 64)
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    with pytest.raises(store.DatasetError, match=r"shard_00000.image\.npy: sha256 differs"):
        loader(data_copy)


def test_another_generator_version_is_refused_unless_allowed(data_copy, monkeypatch, capsys):
    manifest = data_copy / "manifest.json"
    m = json.loads(manifest.read_text())
    m["metadata"]["generator_version"] = GENERATOR_VERSION - 1
    manifest.write_text(json.dumps(m))
    old = rf"generator_version {GENERATOR_VERSION - 1}, but this code generates version {GENERATOR_VERSION}"
    with pytest.raises(store.DatasetError, match=rf"manifest\.json: written by {old}.*allow_version_mismatch"):
        store.open_dataset(data_copy)
    with pytest.raises(store.DatasetError, match=old):
        loader(data_copy)
    assert store.main(["verify", str(data_copy)]) == 1 and old in capsys.readouterr().err
    with pytest.warns(UserWarning, match=old):
        assert store.main(["verify", str(data_copy), "--allow-version-mismatch"]) == 0
    with pytest.warns(UserWarning, match=old):
        store.open_dataset(data_copy, allow_version_mismatch=True)
    monkeypatch.setenv(store.ALLOW_VERSION_MISMATCH_ENV, "1")
    with pytest.warns(UserWarning, match=old):
        loader(data_copy)
    # The command line of data_tools.verify passes the flag through.
    monkeypatch.delenv(store.ALLOW_VERSION_MISMATCH_ENV)
    run = [sys.executable, "-m", "data_tools.verify", str(data_copy)]
    refused = subprocess.run(run, capture_output=True, text=True, cwd=REPO)
    allowed = subprocess.run([*run, "--allow-version-mismatch"], capture_output=True, text=True, cwd=REPO)
    assert refused.returncode == 1 and "generator_version" in refused.stderr, refused.stderr[-2000:]
    assert allowed.returncode == 0 and allowed.stdout.strip().endswith("ok"), allowed.stderr[-2000:]


# ------------------------------------------------------------------------------------------ checkpoints


def small_state(seed: int = 0):
    """A train state as the loop's, small. Random values: zstd cannot shrink them, so they fill a data file."""
    from fgcltp_jax.train.loop import TrainState

    rng = np.random.default_rng(seed)
    params = {"w": jnp.asarray(rng.standard_normal((256, 256)), jnp.float32), "b": jnp.zeros(7, jnp.bfloat16)}
    return TrainState(step=jnp.asarray(seed, jnp.int32), params=params, opt_state=({"mu": jnp.ones(3)},))


def save(directory: Path, states: dict) -> None:
    with Checkpointer(directory) as ckpt:
        for step, state in states.items():
            ckpt.save(step, state, {"step": step}, {"loss": 1.0 / step})


def same(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """Checkpoints of steps 1 and 2 (read only: tests damage copies)."""
    directory = tmp_path_factory.mktemp("ckpt") / "checkpoints"
    save(directory, {1: small_state(1), 2: small_state(2)})
    return directory


@pytest.fixture
def ckpt_dir(saved, tmp_path):
    directory = tmp_path / "checkpoints"
    shutil.copytree(saved, directory)
    return directory


def test_a_run_killed_after_its_save_committed_resumes_there(tmp_path):
    # No later save and no close: the process ends with the step committed, as a killed job does.
    directory = tmp_path / "checkpoints"
    ckpt = Checkpointer(directory)
    ckpt.save(1, small_state(1), {"step": 1}, {"loss": 1.0})
    ckpt.manager.wait_until_finished()
    with Checkpointer(directory) as again:
        step, restored, _ = again.restore_latest(small_state(0))
    assert step == 1 and same(restored, small_state(1))
    ckpt.manager.close()


def test_checksum_covers_every_leaf(ckpt_dir):
    assert json.loads((ckpt_dir / "2.checksum.json").read_text())["sha256"] == state_checksum(small_state(2))
    state = small_state(2)
    assert state_checksum(state) == state_checksum(jax.device_get(state))
    w = state.params["w"]
    changed = state.replace(params={**state.params, "w": w.at[3, 4].add(1e-3)})
    reshaped = state.replace(params={**state.params, "w": w.reshape(128, 512)})
    assert len({state_checksum(state), state_checksum(changed), state_checksum(reshaped)}) == 3
    with Checkpointer(ckpt_dir) as ckpt:
        step, restored, record = ckpt.restore_latest(small_state(0))
    assert step == 2 and same(restored, small_state(2)) and record["step"] == 2
    # Restored without a target (nested dicts, as train.restore reads a run) it checks against the same sum.
    with Checkpointer(ckpt_dir) as ckpt:
        raw, _ = ckpt.restore(2)
    assert state_checksum(raw) == state_checksum(small_state(2))


DAMAGE = {
    "flipped array bytes": (lambda d: flip(largest_file(d / "2" / "state"), 256), r"checkpoints/2\): its arrays differ from the checksum in 2\.checksum\.json"),
    "truncated array file": (lambda d: largest_file(d / "2" / "state").write_bytes(b"\0" * 100), r"2/state\): unreadable"),
    "deleted _METADATA": (lambda d: (d / "2" / "state" / "_METADATA").unlink(), r"2/state\): unreadable"),
    "corrupt record JSON": (lambda d: (d / "2" / "record" / "metadata").write_text("{not json"), r"2/record\): unreadable \(JSONDecodeError"),
    "missing checksum": (lambda d: (d / "2.checksum.json").unlink(), r"2\.checksum\.json\): checksum file missing"),
    "corrupt checksum": (lambda d: (d / "2.checksum.json").write_text("{"), r"2\.checksum\.json\): checksum file unreadable"),
}


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_checkpoint_is_an_error_or_falls_back_to_the_last_good(ckpt_dir, damage):
    hurt, message = DAMAGE[damage]
    hurt(ckpt_dir)
    with Checkpointer(ckpt_dir) as ckpt, pytest.raises(CorruptCheckpointError, match=r"checkpoint step 2 \(.*" + message + r".*--resume-from-last-good") as err:
        ckpt.restore_latest(small_state(0))
    assert err.value.step == 2
    with Checkpointer(ckpt_dir) as ckpt:
        step, restored, _ = ckpt.restore_latest(small_state(0), fall_back=True)
        assert step == 1 and same(restored, small_state(1))
        assert ckpt.all_steps() == [1] and (ckpt_dir.parent / "checkpoints.corrupt" / "2").is_dir()
        ckpt.save(2, small_state(3), {"step": 2}, {"loss": 0.5})  # the step moved aside can be saved again
    with Checkpointer(ckpt_dir) as ckpt:
        assert same(ckpt.restore(2, small_state(0))[0], small_state(3))


def test_a_sound_checkpoint_of_another_layout_is_refused_and_kept(ckpt_dir):
    """A state of other arrays (another optimizer layout: here Adam's moment of 4 values, not 3) is a clear
    error, never damage: even with the fall-back on, nothing is set aside."""
    other = small_state(0)
    other = other.replace(opt_state=({"mu": jnp.ones(4)},))
    for fall_back in (False, True):
        with Checkpointer(ckpt_dir) as ckpt, pytest.raises(CheckpointMismatchError, match=r"step 2 .*shapes only the checkpoint has: \[\(3,\)\]"):
            ckpt.restore_latest(other, fall_back=fall_back)
    assert not (ckpt_dir.parent / "checkpoints.corrupt").exists()
    with Checkpointer(ckpt_dir) as ckpt:
        assert ckpt.all_steps() == [1, 2] and same(ckpt.restore_latest(small_state(0))[1], small_state(2))


def test_no_good_checkpoint_left_is_an_error(ckpt_dir):
    for step in (1, 2):
        (ckpt_dir / f"{step}.checksum.json").write_text(json.dumps({"sha256": "0" * 64}))
    with Checkpointer(ckpt_dir) as ckpt, pytest.raises(CorruptCheckpointError, match="no good checkpoint left"):
        ckpt.restore_latest(small_state(0), fall_back=True)


def test_non_finite_or_legacy_checkpoints(tmp_path):
    for leaf in ("w", "b"):  # float32 and bfloat16
        nan = small_state(1)
        nan = nan.replace(params={**nan.params, leaf: nan.params[leaf].at[0].set(jnp.nan)})
        save(tmp_path / leaf, {1: nan})
        with Checkpointer(tmp_path / leaf) as ckpt, pytest.raises(CorruptCheckpointError, match=rf"step 1 .*non-finite values in \.params\['{leaf}'\]"):
            ckpt.restore(1, small_state(0))
    # Saved before checksums were kept: no checksum_file in the record. Restored, with a warning.
    save(tmp_path / "old", {1: small_state(1)})
    record = tmp_path / "old" / "1" / "record" / "metadata"
    record.write_text(json.dumps({"step": 1}))
    (tmp_path / "old" / "1.checksum.json").unlink()
    with Checkpointer(tmp_path / "old") as ckpt, pytest.warns(UserWarning, match="no checksum"):
        assert same(ckpt.restore(1, small_state(0))[0], small_state(1))


# ------------------------------------------------------------------------------- guards and the loop


def test_check_finite_names_the_step_and_the_metric():
    check_finite({"loss": jnp.float32(1.5), "grad_norm": jnp.float32(0.1), "acc": jnp.nan}, 3)  # only the guarded ones
    with pytest.raises(NonFiniteLossError, match=r"step 7: non-finite loss nan"):
        check_finite({"loss": jnp.float32(jnp.nan), "grad_norm": jnp.float32(1.0)}, 7)
    with pytest.raises(NonFiniteLossError, match=r"step 9: non-finite grad norm inf") as err:
        check_finite({"loss": 1.0, "grad_norm": np.inf}, 9)
    assert err.value.step == 9 and set(err.value.values) == {"grad_norm"}


def test_the_pretrain_cli_has_the_fall_back_flag():
    from fgcltp_jax.train.presets import PRETRAIN_PRESETS as PRESETS
    from fgcltp_jax.cli import parse_with_presets
    from fgcltp_jax.train.loop import PretrainConfig

    assert not parse_with_presets(PretrainConfig, PRESETS, "cpu-small", []).resume_from_last_good
    assert parse_with_presets(PretrainConfig, PRESETS, "cpu-small", ["--resume-from-last-good"]).resume_from_last_good


def test_a_nan_run_stops_unsaved_then_resumes_past_a_damaged_checkpoint(pretrain_data, tmp_path, monkeypatch):
    """The failures of a real run in order: the loss goes NaN (the run stops, and nothing after the
    last good checkpoint is saved), then that checkpoint is damaged (a plain resume refuses it) and
    --resume-from-last-good resumes from the one before."""
    from fgcltp_jax.train import loop
    from fgcltp_jax.train.metrics import read_metrics

    real = loop.make_train_step

    def poisoned(*args, **kwargs):
        step_fn, calls = real(*args, **kwargs), []

        def run(state, batch):
            calls.append(1)
            if len(calls) == 5:  # step 5 sees a NaN cloud: its loss, its gradients and every later state go NaN
                batch = {**batch, "points": batch["points"] * jnp.nan}
            return step_fn(state, batch)

        run.pack, run.unpack = step_fn.pack, step_fn.unpack  # the state as the step takes it
        return run

    # No log point before step 100: step 5 is caught by the check after the next step's dispatch.
    config = tiny_config(pretrain_data, tmp_path / "run", max_steps=6, checkpoint_every=2, log_every=100)
    with monkeypatch.context() as patch:
        patch.setattr(loop, "make_train_step", poisoned)
        with pytest.raises(NonFiniteLossError, match=r"step 5: non-finite loss nan, grad norm nan"):
            loop.train(config)
    checkpoints = tmp_path / "run" / "checkpoints"
    with Checkpointer(checkpoints) as ckpt:
        assert ckpt.all_steps() == [2, 4] and (checkpoints / "4.checksum.json").is_file()

    flip(largest_file(checkpoints / "4" / "state"), 256)
    with pytest.raises(CorruptCheckpointError, match=r"checkpoint step 4 \(.*(differ from the checksum|unreadable)"):
        loop.train(config)
    result = loop.train(dataclasses.replace(config, resume_from_last_good=True, log_every=1))
    assert result["step"] == 6 and np.isfinite(result["loss"])
    assert [m["step"] for m in read_metrics(tmp_path / "run")] == [3, 4, 5, 6]  # resumed at step 2
    assert (tmp_path / "run" / "checkpoints.corrupt" / "4").is_dir()
    with Checkpointer(checkpoints) as ckpt:
        assert ckpt.all_steps() == [2, 4, 6] and all((checkpoints / f"{s}.checksum.json").is_file() for s in (2, 4, 6))
