"""Policy training (``policy/train.py``) at tiny sizes on a written demo folder: seeds as one vmapped
program, each method's loss falls, 3D-TLA's two stages, trainable counts, resume and the run folders.

Each run is a module fixture shared by several tests, and runs that differ only in seeds, logging or
checkpoints share one compiled step (``train._static``).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.envs import demos as demo_files
from fgcltp_jax.policy import data as pdata
from fgcltp_jax.policy import tactile
from fgcltp_jax.policy import lora
from fgcltp_jax.policy import train as ptrain
from fgcltp_jax.policy.act import ACTConfig
from fgcltp_jax.policy.dp import DPConfig
from fgcltp_jax.policy.tla import TLA, TLAConfig
from fgcltp_jax.train.metrics import read_metrics

TRUNK = (8, 8, 8)
NETS = {
    "tla": TLAConfig.tiny(layers=1, width=16, heads=2, mlp_dim=32, expert_mlp_dim=32),
    "dp": DPConfig(horizon=8, keypoints=4, image_features=8, touch_features=4, down_dims=(8,), kernel_size=3, groups=4,
                   step_embed_dim=8, trunk_channels=TRUNK),
    "act": ACTConfig(chunk=8, width=16, heads=2, ff_dim=32, encoder_layers=1, decoder_layers=1, vae_layers=1, latent_dim=4,
                     dropout=0.0, trunk_channels=TRUNK),
}
STEPS = 40
F = 8  # touch feature width
CLOCK = 12  # the episode clock ACT is trained with (--obs.clock): proprio gains a column


def config(method: str, **changes) -> ptrain.PolicyTrainConfig:
    family = method.removesuffix("_t")
    # Adam's eps raised: a bias before a softmax has a numerically zero gradient, which eps = 1e-8 turns
    # into full steps driven by float noise; the vmapped and single-seed runs then part ways there.
    base = dict(steps=STEPS, seeds=(0, 1), peak_lr=3e-3, warmup_steps=4, eps=1e-3, log_every=10, checkpoint_every=1_000,
                **{family: NETS[family]})
    return ptrain.preset(method, size="cpu-small", **{**base, **changes})


def fake_demos(root: Path, lengths=(12, 9, 7, 5), horizon: int = 12, seeds=None, task: str = "insert_tube") -> Path:
    """A demonstration folder as ``envs.demos.collect`` writes it; the grip never moves."""
    rng = np.random.default_rng(0)
    (root / "chunk_00000").mkdir(parents=True)
    e = len(lengths)
    rest = tactile.rest_lattice()
    arrays = {
        "tactile_markers": rest + rng.normal(0, 0.05, (e, horizon, 2) + rest.shape),
        "tactile_wrench": np.zeros((e, horizon, 2, 6)),
        "image": rng.integers(0, 256, (e, horizon, 16, 16)), "proprio": rng.normal(0, 1, (e, horizon, 10)),
        "action": np.cumsum(rng.normal(0, 0.1, (e, horizon, 10)), axis=1), "qpos": np.zeros((e, horizon, 10)),
        "active": np.arange(horizon)[None] < np.asarray(lengths)[:, None],
    }
    arrays["action"][..., 9] = arrays["proprio"][..., 9] = 1.0
    fields = {}
    for name, dtype in demo_files.FIELDS.items():
        a = np.asarray(arrays[name]).astype(dtype)
        np.save(root / "chunk_00000" / f"{name}.npy", a)
        fields[name] = {"shape": list(a.shape[1:]), "dtype": str(a.dtype)}
    manifest = {"schema": demo_files.SCHEMA, "task": task, "instruction": "insert the tube", "control_hz": 30.0,
                "horizon": horizon, "profile": "dmtac", "fields": fields, "chunks": 1,
                "seeds": list(range(e)) if seeds is None else list(seeds),
                "success": [True] * e, "unstable": [False] * e, "length": list(lengths)}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


class Tokenizer:
    """Ids inside the tiny vocabulary (the real tokenizer's are not)."""

    def encode_batch(self, texts, max_length):
        ids = np.zeros((1, max_length), np.int32)
        ids[0, :4] = [1, 5, 7, 2]
        return {"input_ids": ids, "attention_mask": (ids > 0).astype(np.int32)}


def flat(tree) -> dict:
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def losses(run_dir: Path) -> list[float]:
    """The training losses logged (not the validation ones)."""
    return [m["loss"] for m in read_metrics(run_dir) if m["split"] == "train"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return pdata.load_task_demos(fake_demos(tmp_path_factory.mktemp("demos") / "insert_tube"))


@pytest.fixture(scope="module")
def features(demos):
    return np.random.default_rng(1).normal(size=demos.action.shape[:2] + (2, F)).astype(np.float32)


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("out")


def train(method: str, demos, features, out: Path, stop_after: int | None = None, **changes) -> ptrain.TrainResult:
    return ptrain.train_seeds(config(method, **changes), demos, features, out, tokenizer=Tokenizer(), stop_after=stop_after)


@pytest.fixture(scope="module")
def tla1(demos, features, out):
    return train("tla", demos, features, out)


@pytest.fixture(scope="module")
def dp(demos, features, out):
    return train("dp", demos, features, out)


@pytest.fixture(scope="module")
def dp_alone(demos, features, tmp_path_factory):
    """Each seed of ``dp`` trained on its own (one program of one seed, compiled once for both)."""
    return {seed: train("dp", demos, features, tmp_path_factory.mktemp(f"alone{seed}"), seeds=(seed,)) for seed in (0, 1)}


@pytest.fixture(scope="module")
def val_demos(tmp_path_factory):
    """``demos`` with its last episode of a validation seed (150): three training episodes, one held out."""
    return pdata.load_task_demos(fake_demos(tmp_path_factory.mktemp("val_demos") / "insert_tube", seeds=(0, 1, 2, 150)))


@pytest.fixture(scope="module")
def act_t(val_demos, features, out):
    """ACT-T with the episode clock and a held-out validation episode: one run (one compiled step and
    validation loss) for the loss, run-folder, non-finite and validation tests."""
    return train("act_t", val_demos, features, out, clock=CLOCK)


@pytest.mark.parametrize("method", ["tla", "dp", "act_t"])
def test_each_methods_loss_falls_and_seeds_differ(method, tla1, dp, act_t, out):
    result = {"tla": tla1, "dp": dp, "act_t": act_t}[method]
    c = config(method)  # act_t's run has the clock too: the folder and the steps are the same
    assert result.step == STEPS
    for seed in c.seeds:
        logged = losses(ptrain.run_dir(out, c, seed))
        assert len(logged) == STEPS // c.log_every and logged[-1] < 0.9 * logged[0], logged
    a, b = flat(result.params[0]), flat(result.params[1])
    assert any(not np.array_equal(a[k], b[k]) for k in a)  # own init and own batches per seed
    assert losses(ptrain.run_dir(out, c, 0)) != losses(ptrain.run_dir(out, c, 1))


def test_vmapped_seeds_equal_single_seed_runs(dp, dp_alone):
    for i, seed in enumerate((0, 1)):
        a, b = flat(dp_alone[seed].state["params"]), flat(jax.tree.map(lambda x: x[i:i + 1], dp.state["params"]))
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_another_schedule_or_adamw_numbers_reuse_the_compiled_step(dp, demos, features, tmp_path):
    """A run that differs only in its optimizer's numbers (length, peak, warm-up, floor, weight decay,
    Adam's b2) trains through the step already compiled: they are an argument of the step, and the
    rate follows the run's own."""
    sweep = dict(steps=6, peak_lr=1e-3, warmup_steps=2, end_lr_ratio=0.5, weight_decay=1e-3, b2=0.99)
    assert ptrain._static(config("dp", **sweep)) == ptrain._static(config("dp"))
    np.testing.assert_allclose(ptrain.optimizer_numbers(config("dp", **sweep))[:7], [1e-3, 2, 6, 5e-4, 1e-3, 0.95, 0.99])
    step = ptrain._train_step[config("dp").compile_fast]
    compiled = step._cache_size()
    assert train("dp", demos, features, tmp_path / "sweep", **sweep).step == 6
    assert step._cache_size() == compiled  # (the static config's schedule is zero: every loss that falls here read the run's)


def test_another_task_of_another_horizon_reuses_the_compiled_step(dp, features, tmp_path):
    """Training data is padded to the longest scene's horizon and the task is not the program's: another
    task's demonstrations, as long as the longest scene and with other episode lengths, train through the
    step already compiled."""
    horizon = pdata.longest_horizon()
    other = pdata.load_task_demos(fake_demos(tmp_path / "wipe_board", lengths=(10, 8, 6, 4), horizon=horizon, task="wipe_board"))
    step = ptrain._train_step[config("dp").compile_fast]
    compiled = step._cache_size()
    touch = np.zeros((4, horizon, 2, F), np.float32)
    result = ptrain.train_seeds(config("dp", task="wipe_board", steps=4), other, touch, tmp_path / "out", tokenizer=Tokenizer())
    assert result.step == 4 and step._cache_size() == compiled
    assert ptrain.run_dir(tmp_path / "out", config("dp", task="wipe_board"), 0).parent.parent.name == "wipe_board"


def test_dp_acts_with_its_ema_weights(dp):
    ema, raw = flat(jax.tree.map(lambda x: x[0], dp.state["ema"]["params"])), flat(dp.params[0])
    assert all(np.array_equal(ema[k], raw[k]) for k in ema)
    live = flat(jax.tree.map(lambda x: x[0], dp.state["params"]["params"]))
    assert any(not np.array_equal(live[k], ema[k]) for k in live)


def test_resume_gives_the_same_params(dp_alone, demos, features, tmp_path):
    """Preempted at step 33, five steps a jitted call (``steps_per_call``; its last three steps one a call),
    then resumed from the checkpoint of step 20 one step a call: the run trained without a stop, to rounding."""
    changes = dict(seeds=(0,), checkpoint_every=20)
    train("dp", demos, features, tmp_path, stop_after=33, steps_per_call=5, **changes)
    # Windows are read back one late; the call still wrote its last (step 30) before it left.
    assert [m["step"] for m in read_metrics(ptrain.run_dir(tmp_path, config("dp"), 0))] == [10, 20, 30]
    resumed = train("dp", demos, features, tmp_path, **changes)
    assert resumed.step == STEPS
    a, b = flat(dp_alone[0].state), flat(resumed.state)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-6, err_msg=k)
    steps = [m["step"] for m in read_metrics(ptrain.run_dir(tmp_path, config("dp"), 0))]
    assert steps == list(range(10, STEPS + 1, 10))  # the steps run twice are logged once


def test_sigterm_saves_at_the_step_reached_and_the_run_resumes_there(dp_alone, demos, features, tmp_path, monkeypatch):
    """SIGTERM (what ``timeout`` or a scheduler sends) during step 23, between checkpoints: the run logs
    steps 21-23, saves a checkpoint of step 23 and raises KeyboardInterrupt; rerun, it resumes there and
    ends where the run without a stop does."""
    import signal

    from fgcltp_jax.train.checkpoints import Checkpointer

    calls, step_once = [0], ptrain.train_step

    def stopped_in_step_23(*args):
        calls[0] += 1
        if calls[0] == 23:
            os.kill(os.getpid(), signal.SIGTERM)
        return step_once(*args)

    monkeypatch.setattr(ptrain, "train_step", stopped_in_step_23)
    changes = dict(seeds=(0,), checkpoint_every=1_000)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        train("dp", demos, features, tmp_path, **changes)
    assert signal.getsignal(signal.SIGTERM) is before and calls[0] == 23
    folder = ptrain.run_dir(tmp_path, config("dp"), 0)
    assert Checkpointer(folder / "checkpoints").all_steps() == [23]
    assert [m["step"] for m in read_metrics(folder)] == [10, 20, 23]
    monkeypatch.setattr(ptrain, "train_step", step_once)
    resumed = train("dp", demos, features, tmp_path, **changes)
    assert resumed.step == STEPS and calls[0] == 23
    a, b = flat(dp_alone[0].state), flat(resumed.state)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_the_flat_optimizer_trains_as_the_tree_one_and_its_folder_refuses_the_other(dp_alone, demos, features, tmp_path):
    """``flat_optimizer``: the run of ``dp_alone[0]`` to rounding, its grad norm logged alike; a folder it
    checkpointed refuses a resume with the other layout, naming the flag."""
    result = train("dp", demos, features, tmp_path, seeds=(0,), flat_optimizer=True, checkpoint_every=20)
    a, b = flat(dp_alone[0].state["params"]), flat(result.state["params"])
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-5, err_msg=k)
    np.testing.assert_allclose(result.metrics[0]["grad_norm"], dp_alone[0].metrics[0]["grad_norm"], rtol=1e-4)
    assert len(jax.tree.leaves(result.state["opt_state"])) == 5
    with pytest.raises(ValueError, match="flat_optimizer=True.*--flat-optimizer"):
        train("dp", demos, features, tmp_path, seeds=(0,), steps=STEPS + 20, checkpoint_every=20)


def test_a_packed_state_trains_as_the_tree(dp_alone, demos, features, tmp_path):
    """``pack_state=True`` (the default on accelerators; the CPU passes the tree): the same run to rounding."""
    result = train("dp", demos, features, tmp_path, seeds=(0,), pack_state=True)
    a, b = flat(dp_alone[0].state), flat(result.state)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=k)


def test_steps_per_call_divides_the_logging_and_checkpoint_steps():
    assert config("dp", steps_per_call=5).steps_per_call == 5
    with pytest.raises(ValueError, match="steps_per_call must be positive and divide log_every"):
        config("dp", steps_per_call=3)


def test_validation_episodes_are_held_out_and_their_loss_logged(act_t, val_demos, features, out, tmp_path):
    # Trained with the episode clock (--obs.clock): proprio gains a column, recorded with the run.
    folder = ptrain.run_dir(out, config("act_t"), 0)
    rows = read_metrics(folder)
    val = [r for r in rows if r["split"] == "val"]
    assert [r["step"] for r in val] == list(range(10, STEPS + 1, 10)) and all(np.isfinite(r["loss"]) for r in val)
    assert act_t.metrics[0].keys() == {"loss", "l1", "kl", "grad_norm"}  # the last train line, not the val one
    _, _, normalizers, loaded = ptrain.load_policy(folder, "act_t")
    assert loaded.clock == CLOCK and normalizers["proprio"].offset.shape == (11,)
    # 3D-TLA's state token is sized by its config, not the data: the clock widens it too.
    assert config("tla", clock=CLOCK).model_config(F).proprio_dim == config("tla").model_config(F).proprio_dim + 1
    copy = tmp_path / "copy"  # the refusal on a copy of the run: the module's folder stays as it is
    shutil.copytree(folder, ptrain.run_dir(copy, config("act_t"), 0))
    with pytest.raises(ValueError, match=f"trained with clock {CLOCK}"):
        train("act_t", val_demos, features, copy, seeds=(0,))


def test_run_folders_and_another_methods_checkpoint(act_t, demos, out):
    c = config("act_t")
    folder = ptrain.run_dir(out, c, 1)
    assert folder == out / "runs" / "insert_tube" / "act_t" / "seed1"
    assert {p.name for p in folder.iterdir()} >= {"config.json", "normalizer.json", "metrics.jsonl", "checkpoints"}
    model, params, normalizers, loaded = ptrain.load_policy(folder, "act_t")
    assert loaded.method == "act_t" and normalizers["action"].kind == "meanstd"
    assert all(np.array_equal(x, y) for x, y in zip(flat(params).values(), flat(act_t.params[1]).values()))
    with pytest.raises(ValueError, match="holds a act_t checkpoint, not act"):
        ptrain.load_policy(folder, "act")
    moved = out / "moved"
    shutil.copytree(folder, ptrain.run_dir(moved, config("act"), 0))
    with pytest.raises(ValueError, match="holds a act_t"):
        ptrain.train_seeds(config("act", seeds=(0,)), demos, None, moved)


def test_a_non_finite_loss_stops_the_run_naming_the_step(act_t, val_demos, features, tmp_path):
    from fgcltp_jax.train.guards import NonFiniteLossError

    with pytest.raises(NonFiniteLossError, match=r"^step 1: non-finite loss nan") as err:  # act_t's run, its step compiled
        train("act_t", val_demos, np.full_like(features, np.nan), tmp_path, clock=CLOCK)
    assert err.value.__notes__ == ["seed 0 of (0, 1)"]
    checkpoints = ptrain.run_dir(tmp_path, config("act_t"), 0) / "checkpoints"
    assert not any(p.name.isdigit() for p in checkpoints.iterdir())  # nothing saved after the bad step
    ones = np.ones(2)
    bad = [{"loss": ones, "grad_norm": ones}, {"loss": ones, "grad_norm": np.array([1.0, np.inf])}]
    with pytest.raises(NonFiniteLossError, match=r"^step 11: non-finite grad norm inf") as err:
        ptrain.check_finite(bad, 10, (2, 3))
    assert err.value.__notes__ == ["seed 3 of (2, 3)"]


@pytest.fixture(scope="module")
def tla2(tla1, demos, features, out):
    """Stage 2 before any step, and after one (no warm-up: its first step would have a rate of 0)."""
    changes = dict(stage=2, lora_rank=4, lora_alpha=8.0, warmup_steps=0)
    start = train("tla", demos, features, out, stop_after=0, **changes)
    one = train("tla", demos, features, out, stop_after=1, **changes)
    return start, one


def test_stage2_with_b_zero_starts_exactly_at_stage1(tla1, tla2):
    start, _ = tla2
    a, b = flat(tla1.params[0]), flat(start.params[0])
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    model = TLA(config("tla").model_config(F))
    c = model.config
    rng = np.random.default_rng(0)
    obs = {"instruction_ids": jnp.asarray([[1, 5, 7, 2] + [0] * (c.instruction_length - 4)] * 2),
           "instruction_mask": jnp.asarray([[1] * 4 + [0] * (c.instruction_length - 4)] * 2),
           "image": jnp.asarray(rng.uniform(size=(2, 16, 16)), jnp.float32),
           "touch": jnp.asarray(rng.normal(size=(2, 2, F)), jnp.float32),
           "proprio": jnp.asarray(rng.normal(size=(2, 10)), jnp.float32)}
    x, t = jnp.asarray(rng.normal(size=(2, c.horizon, 10)), jnp.float32), jnp.array([0.3, 0.9])
    velocity = jax.jit(model.velocity)
    assert np.array_equal(velocity(tla1.params[0], obs, x, t), velocity(start.params[0], obs, x, t))


def test_stage2_step_moves_lora_b_and_nothing_frozen(tla1, tla2):
    start, one = tla2
    before, after = tla1.state["params"]["params"], one.state["params"]["params"]
    for part in ("language", "transformer"):
        frozen = before[part] if part == "language" else before[part]["backbone"]
        moved = after[part] if part == "language" else after[part]["backbone"]
        assert all(np.array_equal(x, y) for x, y in zip(flat(frozen).values(), flat(moved).values())), part
    assert not any("point" in k for k in flat(after))  # FG-CLTP is an input (its features), never a parameter
    assert all(not np.any(b) for _, b in start.state["params"]["lora"].values())
    # The prefix's last-layer output feeds nothing the action reads, so of the last backbone layer only
    # the key and value kernels get gradients (and here there is one layer).
    moved = {path for path, (_, b) in one.state["params"]["lora"].items() if np.any(b)}
    assert moved == {p for p in one.state["params"]["lora"] if "/key/" in p or "/value/" in p}, moved
    expert_before, expert_after = flat(before["transformer"]["expert"]), flat(after["transformer"]["expert"])
    assert any(not np.array_equal(expert_before[k], expert_after[k]) for k in expert_before)


def test_stage2_without_stage1_starts_from_a_fresh_init(tla2, demos, features, tmp_path):
    # The no-stage-1 ablation: no stage-1 run in its folder; its start is stage 1's init, LoRA's B zero.
    changes = dict(stage=2, lora_rank=4, lora_alpha=8.0, warmup_steps=0, from_stage1=False)
    start = train("tla", demos, features, tmp_path / "ablation", stop_after=0, **changes)
    fresh = train("tla", demos, features, tmp_path / "fresh", stop_after=0)
    a, b = flat(fresh.state["params"]["params"]), flat(start.state["params"]["params"])
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert all(not np.any(b) for _, b in start.state["params"]["lora"].values())
    one = train("tla", demos, features, tmp_path / "ablation", stop_after=1, **changes)
    moved = flat(one.state["params"]["params"]["transformer"]["expert"])
    before = flat(start.state["params"]["params"]["transformer"]["expert"])
    assert one.step == 1 and any(not np.array_equal(moved[k], before[k]) for k in before)


def test_trainable_counts(tla1, tla2):
    c = config("tla").model_config(F)
    params = jax.tree.map(lambda x: x[0], tla1.state["params"]["params"])
    frozen = sum(np.size(x) for x in jax.tree.leaves((params["language"], params["transformer"]["backbone"])))
    assert tla1.trainable == sum(np.size(x) for x in jax.tree.leaves(params)) - frozen
    w, m, r = c.width, c.mlp_dim, 4  # q, k, v, attention output (w -> w), intermediate (w -> m), output (m -> w)
    adapters = c.layers * r * (4 * (w + w) + (w + m) + (m + w))
    assert lora.count(jax.tree.map(lambda x: x[0], tla2[1].state["params"]["lora"])) == adapters
    assert tla2[1].trainable == tla1.trainable + adapters
