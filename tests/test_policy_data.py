"""The policies' data (``policy/data.py``): loading and split, chunks and windows by index arithmetic,
normalisers, and the cached frozen touch features against online ones.

Demo folders are written here in ``envs.demos``' format (collecting real ones compiles a scene). In
them ``action[e, t, 0] = 1000 e + t``, so a gathered value names its episode and step, and actions and
proprio are NaN past each episode's end, so any read there would show.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.envs import demos as demo_files
from fgcltp_jax.policy import data as pdata
from fgcltp_jax.policy import tactile
from fgcltp_jax.policy.normalize import KINDS, Normalizer
from fgcltp_jax.policy.vision import preprocess_depth

SEEDS = (0, 1, 2, 150, 170)  # three training episodes, one validation episode, one in neither
LENGTHS = (12, 9, 7, 5, 4)
HORIZON = 12


def fake_demos(root: Path, seeds=SEEDS, lengths=LENGTHS, horizon: int = HORIZON, task: str = "insert_tube") -> Path:
    """A demonstration folder as ``envs.demos.collect`` writes it, with coded actions (module docstring)."""
    rng = np.random.default_rng(0)
    chunk = root / "chunk_00000"
    chunk.mkdir(parents=True)
    e = len(seeds)
    active = np.arange(horizon)[None] < np.asarray(lengths)[:, None]
    rest = tactile.rest_lattice()
    action = rng.normal(0, 1, (e, horizon, 10))
    action[..., 0] = 1000 * np.arange(e)[:, None] + np.arange(horizon)
    proprio = rng.normal(0, 1, (e, horizon, 10))
    action[..., 9] = proprio[..., 9] = 1.0  # the grip never moves: a constant dim
    action[~active] = proprio[~active] = np.nan
    arrays = {
        "tactile_markers": rest + rng.normal(0, 0.05, (e, horizon, 2) + rest.shape),
        "tactile_wrench": np.zeros((e, horizon, 2, 6)),
        "image": rng.integers(0, 256, (e, horizon, 16, 16)), "proprio": proprio, "action": action, "active": active,
        "qpos": np.zeros((e, horizon, 10)),
    }
    fields = {}
    for name, dtype in demo_files.FIELDS.items():
        a = np.asarray(arrays[name]).astype(dtype)
        np.save(chunk / f"{name}.npy", a)
        fields[name] = {"shape": list(a.shape[1:]), "dtype": str(a.dtype)}
    manifest = {"schema": demo_files.SCHEMA, "task": task, "instruction": "insert the tube", "control_hz": 30.0,
                "horizon": horizon, "profile": "dmtac", "fields": fields, "chunks": 1, "seeds": list(seeds),
                "success": [True] * e, "unstable": [False] * e, "length": list(lengths)}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


IDENTITY = {k: Normalizer("minmax", np.zeros(10), np.ones(10)) for k in ("action", "proprio")}


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> pdata.TaskDemos:
    return pdata.load_task_demos(fake_demos(tmp_path_factory.mktemp("demos") / "insert_tube"))


@pytest.fixture(scope="module")
def raw(demos) -> pdata.PolicyData:
    """All episodes, unnormalised, with an instruction and touch features equal to the step's code."""
    touch = np.broadcast_to(np.asarray(demos.action[..., :1], np.float32)[:, :, None], demos.markers.shape[:3] + (1,))
    instruction = (np.arange(4, dtype=np.int32), np.ones(4, np.int32))
    return pdata.policy_data(demos, np.arange(len(SEEDS)), IDENTITY, touch, instruction)


def _code(e, steps) -> np.ndarray:
    return 1000 * np.asarray(e)[..., None] + np.asarray(steps)


def test_load_finds_the_task_folder_and_refuses_another_task_or_schema(demos, tmp_path):
    assert demos.task == "insert_tube" and demos.length.tolist() == list(LENGTHS)
    assert pdata.load_task_demos(demos.root.parent, task="insert_tube").root == demos.root
    with pytest.raises(ValueError, match="task 'insert_tube', not 'wipe_board'"):
        pdata.load_task_demos(demos.root, task="wipe_board")
    other = tmp_path / "other"
    shutil.copytree(demos.root, other)
    manifest = json.loads((other / "manifest.json").read_text())
    (other / "manifest.json").write_text(json.dumps({**manifest, "schema": "fgcltp-demos/0"}))
    with pytest.raises(ValueError, match="schema"):
        pdata.load_task_demos(other)


def test_split_by_the_manifest_seeds(demos):
    train, val = pdata.split_episodes(demos.seeds)
    assert train.tolist() == [0, 1, 2] and val.tolist() == [3]
    with pytest.raises(ValueError, match="no episode has a training seed"):
        pdata.split_episodes([150, 151])


def test_frames_are_uniform_over_active_steps(raw):
    table = np.asarray(raw.frames)
    assert len(table) == sum(LENGTHS) and len({tuple(r) for r in table}) == len(table)
    assert (table[:, 1] < np.asarray(LENGTHS)[table[:, 0]]).all()
    e, t = jax.jit(pdata.sample_frames, static_argnums=2)(raw, jax.random.PRNGKey(0), 20_000)
    counts = np.bincount(np.asarray(e) * HORIZON + np.asarray(t), minlength=len(SEEDS) * HORIZON)
    active = counts[(table[:, 0] * HORIZON + table[:, 1])]
    assert counts.sum() == active.sum()  # nothing drawn past an end
    assert np.abs(active / (20_000 / len(table)) - 1).max() < 0.25


def test_chunks_past_the_end_repeat_the_last_action_and_act_marks_them(raw):
    e, t = jnp.array([0, 3, 4]), jnp.array([10, 3, 0])  # lengths 12, 5, 4
    _, actions = pdata.tla_batch(raw, e, t, 4)
    np.testing.assert_array_equal(actions[..., 0], _code(e, [[10, 11, 11, 11], [3, 4, 4, 4], [0, 1, 2, 3]]))
    _, actions, is_pad = pdata.act_batch(raw, e, t, 6)
    np.testing.assert_array_equal(actions[..., 0], _code(e, [[10, 11, 11, 11, 11, 11], [3, 4, 4, 4, 4, 4], [0, 1, 2, 3, 3, 3]]))
    np.testing.assert_array_equal(is_pad, [[0, 0, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1], [0, 0, 0, 0, 1, 1]])


def test_dp_window_at_t0_repeats_and_its_chunk_starts_at_the_oldest_frame(raw):
    e, t = jnp.array([1, 1]), jnp.array([0, 5])
    obs, actions = pdata.dp_batch(raw, e, t, 2, 4)
    np.testing.assert_array_equal(obs["touch"][..., 0, 0], _code(e, [[0, 0], [4, 5]]))
    assert np.array_equal(obs["image"][0, 0], obs["image"][0, 1]) and not np.array_equal(obs["image"][1, 0], obs["image"][1, 1])
    np.testing.assert_array_equal(actions[..., 0], _code(e, [[0, 0, 1, 2], [4, 5, 6, 7]]))


def test_no_window_or_chunk_crosses_episodes(raw):
    """Every active frame of every episode: all gathered values are that episode's, none past its end."""
    table = np.asarray(raw.frames)
    e, t = jnp.asarray(table[:, 0]), jnp.asarray(table[:, 1])
    obs, tla_actions = pdata.tla_batch(raw, e, t, 16)
    dp_obs, dp_actions = pdata.dp_batch(raw, e, t, 2, 16)
    act_obs, act_actions, _ = pdata.act_batch(raw, e, t, 100)
    gathered = (tla_actions[..., 0], dp_actions[..., 0], act_actions[..., 0], dp_obs["touch"][..., 0, 0], obs["touch"][..., 0])
    for values in gathered:
        values = np.asarray(values).reshape(len(table), -1)
        assert np.isfinite(values).all()
        assert (values // 1000 == table[:, :1]).all()
        assert (values % 1000 < np.asarray(LENGTHS)[table[:, :1]]).all()
    for batch in (obs, dp_obs, act_obs):
        assert np.isfinite(np.asarray(batch["proprio"])).all()


@pytest.mark.parametrize("kind", KINDS)
def test_normalisers_round_trip_with_a_constant_grip(demos, kind):
    train, _ = pdata.split_episodes(demos.seeds)
    normalizers = pdata.fit_normalizers(demos, train, kind)
    again = pdata.normalizers_from_json(pdata.normalizers_to_json(normalizers))
    for name, norm in normalizers.items():
        x = pdata.active_rows(getattr(demos, name)[train], demos.length[train])
        z = np.asarray(again[name].encode(x))
        assert np.isfinite(z).all() and (z[:, 9] == 0).all()
        np.testing.assert_allclose(norm.decode(z), x, rtol=1e-5, atol=1e-6 * np.abs(x).max())  # float32 near the codes
        if kind == "minmax":
            assert np.abs(z).max() <= 1 + 1e-6
    # Statistics see training episodes only: the validation episode's action changes nothing.
    shifted = dataclasses.replace(demos, action=np.where(np.arange(5)[:, None, None] == 3, 1e6, demos.action))
    assert pdata.fit_normalizers(shifted, train, kind)["action"].to_dict() == normalizers["action"].to_dict()


def test_the_clock_column_is_t_over_the_horizon_normalised_with_proprio(demos):
    train, _ = pdata.split_episodes(demos.seeds)
    clocked = pdata.demo_proprio(demos, train, HORIZON)
    np.testing.assert_array_equal(clocked[..., :10], np.asarray(demos.proprio[train], np.float32))  # NaN where NaN
    np.testing.assert_allclose(clocked[..., 10], np.broadcast_to(np.arange(HORIZON) / HORIZON, clocked.shape[:2]))
    normalizers = pdata.fit_normalizers(demos, train, "minmax", HORIZON)
    assert normalizers["proprio"].offset.shape == (11,) and normalizers["action"].offset.shape == (10,)
    data = pdata.policy_data(demos, train, normalizers, clock=HORIZON)
    rows = np.asarray(data.proprio)[np.asarray(data.frames[:, 0]), np.asarray(data.frames[:, 1])]
    assert rows.shape[-1] == 11 and np.isfinite(rows).all() and np.abs(rows).max() <= 1 + 1e-6
    # The same rule at run time, for a batch of worlds at one scan step.
    np.testing.assert_allclose(pdata.append_clock(jnp.ones((3, 10)), jnp.int32(6), HORIZON)[:, 10], 0.5)
    x = np.ones((2, 10))
    assert pdata.append_clock(x, 6, 0) is x
    with pytest.raises(ValueError, match=f"horizon {HORIZON}"):
        pdata.demo_proprio(demos, train, 150)


def test_merged_tasks_keep_each_episode_its_steps_and_its_instruction(demos, tmp_path):
    other = fake_demos(tmp_path / "wipe_board", seeds=(0, 1, 151), lengths=(15, 3, 6), horizon=16, task="wipe_board")
    manifest = json.loads((other / "manifest.json").read_text())
    (other / "manifest.json").write_text(json.dumps({**manifest, "instruction": "wipe the board"}))
    merged = pdata.merge_demos([demos, pdata.load_task_demos(other)])
    assert merged.task == pdata.MULTITASK and merged.action.shape[:2] == (8, 16) and merged.markers.shape[1] == 16
    assert merged.instructions == ["insert the tube"] * 5 + ["wipe the board"] * 3
    assert merged.seeds.tolist() == [*SEEDS, 0, 1, 151] and merged.length.tolist() == [*LENGTHS, 15, 3, 6]
    np.testing.assert_array_equal(merged.action[:5, :HORIZON], demos.action)
    train, val = pdata.split_episodes(merged.seeds)
    assert train.tolist() == [0, 1, 2, 5, 6] and val.tolist() == [3, 7]
    ids = np.arange(8 * 4, dtype=np.int32).reshape(8, 4)  # each episode's own instruction ids
    data = pdata.policy_data(merged, train, IDENTITY, None, (ids, np.ones_like(ids)))
    e, t = pdata.sample_frames(data, jax.random.key(0), 64)
    obs, actions = pdata.tla_batch(data, e, t, 4)
    np.testing.assert_array_equal(np.asarray(obs["instruction_ids"]), ids[train][np.asarray(e)])
    assert np.isfinite(np.asarray(actions)).all()  # no chunk reaches the padding
    with pytest.raises(ValueError, match="different tasks"):
        pdata.merge_demos([demos, demos])
    lean = pdata.merge_demos([demos, pdata.load_task_demos(other)], markers=False)
    assert lean.markers is None
    np.testing.assert_array_equal(lean.action, merged.action)
    with pytest.raises(ValueError, match="merged without their markers"):
        tactile.TouchCache(tmp_path / "cache").get(tmp_path, lean)


def test_stored_depth_goes_through_the_vision_preprocessing_unchanged():
    levels = jnp.arange(256, dtype=jnp.uint8)
    np.testing.assert_allclose(preprocess_depth(pdata.stored_depth(levels))[..., 0], 2 * np.arange(256) / 255 - 1, atol=1e-6)


@pytest.fixture(scope="module")
def encoder_run(tmp_path_factory) -> Path:
    """A tiny FG-CLTP run folder as the pretraining loop writes it (its config record and params at a
    step), holding the point tower alone: encoding reads nothing else, and training a run takes long."""
    from fgcltp_jax.models.fgcltp import FGCLTP
    from fgcltp_jax.train.checkpoints import Checkpointer
    from tests.conftest import tiny_config

    workdir = tmp_path_factory.mktemp("encoder")
    config = tiny_config("unused", workdir)
    model = FGCLTP(config.model)
    points = jnp.zeros((1, 529, 6 if config.model.displacement_channels else 3))
    params = jax.jit(lambda k: model.init(k, {"points": points}, method=FGCLTP.encode))(jax.random.PRNGKey(0))["params"]
    checkpointer = Checkpointer(workdir / "checkpoints")
    record = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    checkpointer.save(1, {"step": 1, "params": params}, {"config": record, "step": 1})
    checkpointer.close()
    return workdir


def test_cached_touch_features_equal_online_ones(demos, encoder_run, tmp_path, monkeypatch):
    from fgcltp_jax.data.augment import points_from_markers
    from fgcltp_jax.models.fgcltp import FGCLTP
    from fgcltp_jax.train.runs import restore

    cache = tactile.TouchCache(tmp_path / "cache", batch=64)
    features = cache.get(encoder_run, demos)
    assert features.shape[:3] == (len(SEEDS), HORIZON, 2) and cache.path(encoder_run, demos).exists()

    model, params, config = restore(encoder_run)
    frames = [(0, 0, 0), (0, 11, 1), (3, 2, 0), (4, 7, 1)]
    markers = np.stack([demos.markers[f] for f in frames])
    clouds = points_from_markers(markers, tactile.rest_lattice(), config.model.displacement_channels)
    online = jax.jit(lambda p, x: model.apply({"params": p}, {"points": x}, method=FGCLTP.encode))(params, clouds)
    assert not np.allclose(online[0], online[1])  # the features see the markers
    np.testing.assert_allclose(np.stack([features[f] for f in frames]), online, atol=1e-5, rtol=1e-5)

    def never(*args, **kwargs):
        raise AssertionError("a cached feature array was computed again")

    monkeypatch.setattr(tactile, "touch_features", never)
    np.testing.assert_array_equal(cache.get(encoder_run, demos), features)
    other = pdata.load_task_demos(fake_demos(tmp_path / "elsewhere" / "insert_tube"))
    assert cache.path(encoder_run, other) != cache.path(encoder_run, demos)  # keyed by the demo folder too
