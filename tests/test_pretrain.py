"""Pretraining: the loss falls, frozen weights stay put, a resumed run equals an uninterrupted one,
and a step sharded over 8 host devices equals the single-device step."""

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.models.fgcltp import ModelConfig
from fgcltp_jax.train import optim
from fgcltp_jax.train.loop import PretrainConfig, finished, train
from tests.conftest import tiny_config
from fgcltp_jax.train.metrics import read_metrics

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(pretrain_data):
    return pretrain_data


def flat(params):
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(params)[0]}


def test_loss_falls_and_frozen_weights_do_not_move(dataset, tmp_path):
    from fgcltp_jax.train.loop import build, loader_for

    # 24 steps: the loss of the last six is about 0.83 of the first six's (warm-up of 6); one save: checkpoints are tested elsewhere
    config = tiny_config(dataset, tmp_path / "run", max_steps=24, checkpoint_every=24)
    first = next(iter(loader_for(config).epoch(0)))
    _, initial = build(config, first)
    before = flat(initial.params)
    result = train(config)
    after = flat(result["params"])
    losses = [m["loss"] for m in read_metrics(tmp_path / "run")]
    assert len(losses) == 24
    assert np.mean(losses[-6:]) < 0.95 * np.mean(losses[:6])
    text = [k for k in before if k.startswith("['text']")]
    numeric = [k for k in text if "numeric" in k]
    assert numeric and len(text) > len(numeric)
    for k in text:
        if k in numeric:
            assert not np.array_equal(before[k], after[k]), k
        else:
            assert np.array_equal(before[k], after[k]), k
    point = [k for k in before if k.startswith("['point']")]
    assert point and all(not np.array_equal(before[k], after[k]) for k in point if k.endswith("['kernel']"))
    assert (tmp_path / "run" / "tb").is_dir()


def test_resume_gives_the_same_parameters(dataset, tmp_path):
    whole = train(tiny_config(dataset, tmp_path / "whole", max_steps=8))
    # Killed after 7 steps (mid-epoch of 5 steps, three steps past its last checkpoint), then run again.
    train(tiny_config(dataset, tmp_path / "split", max_steps=8), stop_after=7)
    assert not finished(tiny_config(dataset, tmp_path / "split", max_steps=8))  # stopped at step 7
    resumed = train(tiny_config(dataset, tmp_path / "split", max_steps=8))
    assert finished(tiny_config(dataset, tmp_path / "split", max_steps=8))
    assert not finished(tiny_config(dataset, tmp_path / "split", max_steps=10))
    assert not finished(tiny_config(dataset, tmp_path / "never-run", max_steps=8))
    assert resumed["step"] == whole["step"] == 8
    a, b = flat(whole["params"]), flat(resumed["params"])
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-6, err_msg=k)


@pytest.mark.slow  # packing is an option (a run's default is the tree); the default run checks it with the policies (test_policy_train)
def test_one_seed_packed_trains_as_the_tree(dataset, tmp_path):
    """``pack_state=True`` with one seed (no seed axis): the same parameters as the tree-state run."""
    tree = train(tiny_config(dataset, tmp_path / "tree", max_steps=4, pack_state=False))
    packed = train(tiny_config(dataset, tmp_path / "packed", max_steps=4, pack_state=True))
    assert packed["step"] == tree["step"] == 4
    a, b = flat(tree["params"]), flat(packed["params"])
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=k)


@pytest.mark.parametrize("variant", [pytest.param("image2d", marks=pytest.mark.slow), "fgcltp_notoken"])  # cltp: compile_ahead's run; image2d: test_paper
def test_every_variant_trains(dataset, tmp_path, variant):
    config = tiny_config(dataset, tmp_path / variant, max_steps=2, model=dataclasses.replace(tiny_config(dataset, tmp_path).model, variant=variant))
    result = train(config)
    assert result["step"] == 2 and np.isfinite(result["loss"])
    assert ("regression" in result) == config.model.regression


SHARDED = textwrap.dedent(
    """
    import os, sys, dataclasses
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax, numpy as np
    sys.path.insert(0, {repo!r})
    from tests.conftest import tiny_config
    from fgcltp_jax.train import loop, sharding
    config = tiny_config({data!r}, {work!r})
    batch = next(iter(loop.loader_for(config).epoch(0)))
    batch = loop._model_batch(batch)
    results = []
    for devices in (jax.devices()[:1], jax.devices()):
        mesh = sharding.make_mesh(devices)
        model, state = loop.build(config, batch)
        state = jax.device_put(state, sharding.replicated(mesh))
        step = loop.make_train_step(model, config, mesh)
        state, metrics = step(state, sharding.shard_batch(batch, mesh))
        jax.block_until_ready(state)
        results.append((jax.device_get(state.params), float(metrics["loss"])))
    (p1, l1), (p8, l8) = results
    assert len(jax.devices()) == 8
    assert abs(l1 - l8) < 1e-4 * max(1.0, abs(l1)), (l1, l8)
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p8)):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
    print("SHARDED-OK", l1, l8)
    """
)


@pytest.mark.slow
def test_step_sharded_over_8_host_devices_equals_one_device(dataset, tmp_path):
    script = SHARDED.format(repo=str(REPO), data=str(dataset), work=str(tmp_path / "sharded"))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    # Its own process (the device count is fixed when JAX starts) with a hard time limit, so a stalled
    # collective can fail this test but never hang the suite.
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, env=env, cwd=REPO)
    assert proc.returncode == 0 and "SHARDED-OK" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-4000:]


def test_sweep_sets_nested_fields():
    from experiments.sweep import set_field

    config = set_field(PretrainConfig(), "model.variant", "cltp")
    config = set_field(config, "optimizer.schedule.peak_lr", "3e-4")
    config = set_field(config, "max_steps", "12")
    assert config.model.variant == "cltp" and config.optimizer.schedule.peak_lr == 3e-4 and config.max_steps == 12
    with pytest.raises(KeyError, match="no field"):
        set_field(config, "model.nope", "1")


def test_trainable_grads_match_the_plain_gradient(dataset, tmp_path):
    """Stopping the gradient at frozen parameters leaves the trainable ones' gradients as they were
    and makes the frozen ones' exactly zero."""
    import jax.numpy as jnp

    from fgcltp_jax.train import loop
    from fgcltp_jax.train.optim import trainable_mask

    config = tiny_config(dataset, tmp_path / "run")
    batch = next(iter(loop.loader_for(config).epoch(0)))
    model, state = loop.build(config, batch)
    inputs = jax.tree.map(jnp.asarray, loop._model_batch(batch))
    # Both gradients from one program: one compile rather than two.
    plain, stopped = jax.jit(lambda p: (jax.grad(loop.loss_fn, has_aux=True)(p, inputs, model, config)[0],
                                        loop.trainable_grads(p, inputs, model, config)[0]))(state.params)
    mask = flat(trainable_mask(state.params, config.optimizer))
    plain, stopped = flat(plain), flat(stopped)
    assert any(not m for m in mask.values()) and any(mask.values())
    for key, trains in mask.items():
        if trains:
            np.testing.assert_allclose(stopped[key], plain[key], rtol=1e-4, atol=1e-6, err_msg=key)
        else:
            assert not np.any(stopped[key]), key


INTERRUPTED = textwrap.dedent(
    """
    import faulthandler
    import signal
    import sys
    sys.path.insert(0, {repo!r})
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test asks for the stacks of a hang
    from tests.conftest import tiny_config
    from fgcltp_jax.train.loop import train

    if __name__ == "__main__":
        train(tiny_config({data!r}, {work!r}, epochs=500, checkpoint_every=100_000, loader_workers=2))
    """
)


@pytest.mark.slow  # a subprocess compiling its own run; the interrupt's flag-then-raise: test_deferred_interrupt_sets_a_flag_then_raises_on_the_second
def test_ctrl_c_with_loader_workers_exits_and_keeps_its_steps(dataset, tmp_path):
    """Ctrl-C (SIGINT to the process group, workers included) ends the run promptly with a checkpoint
    at the step reached; before, an interrupted worker could leave the main process hanging."""
    import signal
    import time

    work = tmp_path / "interrupted"
    script = tmp_path / "run.py"
    script.write_text(INTERRUPTED.format(repo=str(REPO), data=str(dataset), work=str(work)))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=REPO, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if (work / "metrics.jsonl").exists() and len((work / "metrics.jsonl").read_text().splitlines()) >= 3:
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        os.killpg(proc.pid, signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGUSR1)  # every thread's stack, then fail with them
            time.sleep(3)
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail("no exit within 120 s of Ctrl-C; the process's threads:\n" + proc.communicate()[0][-12000:])
    finally:
        if proc.poll() is None:  # never let a hang outlive the test
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode != 0 and "KeyboardInterrupt" in out, out[-3000:]
    from fgcltp_jax.train.checkpoints import Checkpointer

    steps = Checkpointer(work / "checkpoints").all_steps()
    logged = max(m["step"] for m in read_metrics(work))
    assert "interrupted" in out and steps and max(steps) >= 3 and max(steps) >= logged, (steps, logged, out[-2000:])


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_deferred_interrupt_sets_a_flag_then_raises_on_the_second(name):
    import signal

    from fgcltp_jax.train.interrupt import DeferredInterrupt

    sig = getattr(signal, name)
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with DeferredInterrupt() as stop:
        os.kill(os.getpid(), sig)
        assert stop.requested  # the first signal only asks
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), sig)
    assert {s: signal.getsignal(s) for s in before} == before


@pytest.mark.slow
def test_the_clip_text_tower_trains(dataset, tmp_path):
    # The paper's text tower: a CLIP transformer on the project's tokenizer, from random init.
    from fgcltp_jax.models.fgcltp import CLIP_ON_PROJECT_TOKENIZER

    clip = dataclasses.replace(CLIP_ON_PROJECT_TOKENIZER, hidden_size=32, num_layers=2, num_heads=4, intermediate_size=64, max_position=64)
    model = dataclasses.replace(tiny_config(dataset, tmp_path).model, text_tower="clip", clip=clip)
    config = tiny_config(dataset, tmp_path / "clip", max_steps=24, model=model)
    result = train(config)
    losses = [m["loss"] for m in read_metrics(tmp_path / "clip")]
    assert np.mean(losses[-4:]) < 0.95 * np.mean(losses[:4])
    assert set(result["params"]["text"]) >= {"token_embedding", "layers_0", "final_layer_norm"}
    with pytest.raises(ValueError, match="no pretrained weights ship for the 'clip' text tower"):
        train(dataclasses.replace(config, pretrained_text=True, workdir=str(tmp_path / "clip-pretrained")))


def test_factorial_cells_and_controls(dataset, tmp_path):
    """The captions x regression factorial has its six cells, the paper's three among them; the
    touch-image control trains without a text tower; the random-init control is its initial state."""
    from fgcltp_jax.models.fgcltp import FACTORIAL, ModelConfig
    from fgcltp_jax.train.runs import restore

    assert set(FACTORIAL) == {(c, r) for c in ("words", "numbers", "tokens") for r in (False, True)}
    assert (FACTORIAL["tokens", True], FACTORIAL["numbers", True], FACTORIAL["words", False]) == ("fgcltp", "fgcltp_notoken", "cltp")
    with pytest.raises(ValueError, match="unknown variant"):
        ModelConfig(variant="fgcltp_w/o")
    base = tiny_config(dataset, tmp_path).model
    touch = tiny_config(dataset, tmp_path / "touch_image", max_steps=2, model=dataclasses.replace(base, variant="touch_image"))
    result = train(touch)
    assert result["step"] == 2 and np.isfinite(result["loss"]) and "text" not in result["params"]
    assert "acc/tactile_to_image" in result and not any("text" in k for k in result if k.startswith("acc/"))
    floor = tiny_config(dataset, tmp_path / "random_init", model=dataclasses.replace(base, variant="random_init"))
    assert train(floor)["step"] == 0 and finished(floor)
    _, params, config = restore(floor.workdir)
    assert config.model.variant == "random_init"
    from fgcltp_jax.train import loop

    _, init = loop.build(floor, next(iter(loop.loader_for(floor).epoch(0))))
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(init.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_pretrained_text_tower_is_loaded_not_initialised(dataset, tmp_path):
    """With pretrained text the init leaves the text tower out (``FGCLTP(text=False)``): every other
    parameter equals a full init's, and the text tower is MiniLM's own."""
    from fgcltp_jax.models.fgcltp import FGCLTP
    from fgcltp_jax.models.text_minilm import load_minilm
    from fgcltp_jax.train.loop import MODEL_INPUTS, build, loader_for

    config = tiny_config(dataset, tmp_path / "run", pretrained_text=True,
                         model=ModelConfig(point_preset="tiny", image_preset="tiny", embed_dim=32))
    first = next(iter(loader_for(config).epoch(0)))
    _, state = build(config, first)
    one = {k: jnp.asarray(first[k])[:1] for k in MODEL_INPUTS if k in first}
    full = jax.jit(FGCLTP(config.model).init)(jax.random.key(config.seed), one)["params"]
    _, text, _ = load_minilm()
    got, want = flat(state.params), flat({**full, "text": text})
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_numeric_rows_freeze_where_no_caption_holds_a_token(dataset, tmp_path):
    """A run whose captions hold no numeric token (cltp's words, fgcltp_notoken's numbers written out)
    never reads the numeric-token rows: they are frozen (so the step skips the text tower's backward
    pass), and every other parameter moves exactly as with them trainable. The frozen step is
    fgcltp_notoken's own train step (its packing as ``train`` passes it): in this module
    test_every_variant_trains compiled it already, and this test reuses that jitted program."""
    from fgcltp_jax.train import sharding
    from fgcltp_jax.train.loop import MODEL_INPUTS, build, loader_for, make_train_step, optimizer_of, state_packing

    base = tiny_config(dataset, tmp_path).model
    words = tiny_config(dataset, tmp_path / "w", model=dataclasses.replace(base, variant="cltp"))
    assert optimizer_of(words.optimizer, words).frozen_rules[0] == optim.NUMERIC_ROWS_REGEX
    config = tiny_config(dataset, tmp_path / "run", model=dataclasses.replace(base, variant="fgcltp_notoken"))
    assert optimizer_of(config.optimizer, config).frozen_rules[0] == optim.NUMERIC_ROWS_REGEX
    tokens = tiny_config(dataset, tmp_path / "t")
    assert optimizer_of(tokens.optimizer, tokens) == tokens.optimizer
    assert optimizer_of(config.optimizer, dataclasses.replace(config, magnitude_order_weight=0.1)) == config.optimizer
    batch = next(iter(loader_for(config).epoch(0)))
    inputs = {k: batch[k] for k in MODEL_INPUTS if k in batch}
    mesh = sharding.make_mesh(jax.devices()[:1])
    after = {}
    for name, opt in (("frozen", optimizer_of(config.optimizer, config)), ("trainable", config.optimizer)):
        run = dataclasses.replace(config, optimizer=opt)
        model, state = build(run, batch)
        mask = flat(optim.trainable_mask(state.params, opt))
        numeric = [k for k in mask if "numeric" in k]
        assert numeric and all(mask[k] == (name == "trainable") for k in numeric)
        state = jax.device_put(state, sharding.replicated(mesh))
        step = make_train_step(model, run, mesh, state_packing(run, state))
        state = step.pack(state)
        for _ in range(2):
            state, _ = step(state, sharding.shard_batch(inputs, mesh))
        state = step.unpack(state)
        after[name] = flat(jax.device_get(state.params))
    for k, value in after["trainable"].items():
        if "numeric" in k:  # no gradient, only the weight decay moved them
            continue
        np.testing.assert_allclose(after["frozen"][k], value, rtol=1e-5, atol=1e-6, err_msg=k)


def test_compiled_programs_are_dropped_only_when_the_process_maps_too_many_regions(monkeypatch):
    from fgcltp_jax.train import compilation_cache

    traces = []

    @jax.jit
    def double(x):
        traces.append(1)  # runs once a compile
        return 2 * x

    double(jnp.ones(3))
    monkeypatch.setattr(compilation_cache, "mapped_regions", lambda: (100, 1000))
    assert not compilation_cache.release_programs(above=0.5)
    double(jnp.ones(3))
    assert len(traces) == 1
    monkeypatch.setattr(compilation_cache, "mapped_regions", lambda: (600, 1000))
    assert compilation_cache.release_programs(above=0.5)
    double(jnp.ones(3))
    assert len(traces) == 2
    monkeypatch.setattr(compilation_cache, "mapped_regions", lambda: None)  # off Linux: never
    assert not compilation_cache.release_programs(above=0.0)
    monkeypatch.undo()
    regions = compilation_cache.mapped_regions()
    assert regions is None or 0 < regions[0] < regions[1]


# packed, as an option (a run's default is the tree): slow
@pytest.mark.parametrize("pack_state", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_compile_ahead_leaves_the_run_a_cache_read(dataset, tmp_path, pack_state):
    """``compile_ahead`` writes the init and the train step to the persistent cache exactly as ``train``
    compiles them, the state as a tree or packed: the run that follows writes no new step or init program."""
    from jax.experimental.compilation_cache import compilation_cache as jax_cache

    from fgcltp_jax.train import compilation_cache
    from fgcltp_jax.train.loop import compile_ahead

    cache = tmp_path / "cache"
    compilation_cache.enable(cache)
    jax_cache.reset_cache()
    jax.clear_caches()  # programs an earlier test compiled in this process would not be written to this cache
    programs = lambda: sorted(p.name for p in cache.glob("jit_*-cache") if p.name.startswith(("jit_step-", "jit_init-")))  # noqa: E731
    config = tiny_config(dataset, tmp_path / "run", max_steps=2, model=dataclasses.replace(tiny_config(dataset, tmp_path).model, variant="cltp"),
                         pack_state=pack_state)
    assert compile_ahead(config) > 0
    ahead = programs()
    assert [name.split("-")[0] for name in ahead] == ["jit_init", "jit_step"]
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())
    result = train(config)  # cltp's own run: it trains (no regression head) from the programs compiled ahead
    assert result["step"] == 2 and np.isfinite(result["loss"]) and "regression" not in result
    assert programs() == ahead
    # Another schedule (a sweep's next learning rate, another length) runs the same step program: the
    # schedule is an argument of the step, not compiled into it.
    schedule = optim.ScheduleConfig(peak_lr=3e-3, warmup_steps=1, total_steps=3)
    swept = dataclasses.replace(config, workdir=str(tmp_path / "swept"), max_steps=3,
                                optimizer=dataclasses.replace(config.optimizer, schedule=schedule))
    assert train(swept)["step"] == 3
    assert programs() == ahead


def test_fields_the_step_does_not_read_leave_its_program_and_runs_share_one_traced_step(dataset, tmp_path):
    """``program_config`` normalises only fields the train step's program does not read: a config that
    differs in each of them lowers to the same program text; so runs of one process that differ only
    there share one jitted step and init (traced once), and a field the program reads makes another."""
    from fgcltp_jax.data.augment import AugmentConfig
    from fgcltp_jax.train import loop, sharding

    config = loop.fitted(tiny_config(dataset, tmp_path / "a"), 6)
    schedule = optim.ScheduleConfig(peak_lr=3e-2, warmup_steps=2, total_steps=40, end_lr_ratio=0.1)
    other = dataclasses.replace(
        config, data=str(tmp_path / "elsewhere"), workdir=str(tmp_path / "b"), epochs=3, max_steps=7, seed=5, pretrained_text=True,
        paraphrases=True, augment=AugmentConfig(marker_dropout=0.1, rotation_deg=30.0), loader_workers=2, log_every=3, checkpoint_every=9, keep_checkpoints=2,
        resume_from_last_good=True, progress=True, pack_state=True, seeds_at_once=4,  # one seed: all its seeds at once
        optimizer=dataclasses.replace(config.optimizer, schedule=schedule, weight_decay=0.3, b1=0.8, b2=0.9, eps=1e-3, grad_clip_norm=4.0))
    assert loop.program_config(other) == loop.program_config(config)
    batch = next(iter(loop.loader_for(config).epoch(0)))
    mesh = sharding.make_mesh(jax.devices()[:1])
    model, state = loop.build(config, batch)
    state = jax.device_put(state, sharding.replicated(mesh))
    inputs = sharding.shard_batch(loop._model_batch(batch), mesh)

    def text(run):  # the step as built from the raw config, no normalising, no sharing
        return loop._step_program.__wrapped__(model, run, mesh).lower(state, inputs, run.optimizer.numbers()).as_text()

    plain = text(config)  # lowered once, compared twice
    assert text(other) == plain
    assert loop.make_train_step(model, other, mesh).program is loop.make_train_step(model, config, mesh).program
    hits = loop._jitted_init.cache_info().hits
    assert loop.build(dataclasses.replace(config, seed=5), batch)[0] == model and loop._jitted_init.cache_info().hits == hits + 1
    # A field the program reads: another loss weight is another program.
    weighted = dataclasses.replace(config, regression_weight=0.5)
    assert loop.make_train_step(model, weighted, mesh).program is not loop.make_train_step(model, config, mesh).program
    assert text(weighted) != plain
