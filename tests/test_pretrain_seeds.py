"""Several pretraining seeds as one vmapped program: equal to the seeds trained one by one, each seed a
run of its own on disk, an exact resume, and clear errors for a bad seed count or a mixed-up folder."""

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from fgcltp_jax.train import compilation_cache, restore, sharding
from fgcltp_jax.train.guards import NonFiniteLossError, check_finite
from fgcltp_jax.train.loop import PretrainConfig, finished, read_startup, train
from fgcltp_jax.train.metrics import read_metrics
from fgcltp_jax.train.seeds import SeedLayoutError, take
from tests.conftest import tiny_config

STEPS = 6


def config_of(data, workdir, **changes):
    """The tests' tiny config with Adam's eps at 1e-2: a batched program rounds differently (the first
    gradients agree to 1e-4), and with eps 1e-6 Adam steps a parameter by about lr * sign(g) however
    small g is, so one rounding flips whole steps where a gradient is near zero (seen: 1e-3 apart after
    six steps). With a larger eps a step follows the gradient's size and the seeds compare closely."""
    base = tiny_config(data, workdir, **changes)
    return dataclasses.replace(base, optimizer=dataclasses.replace(base.optimizer, eps=1e-2))


def leaves(params):
    return [np.asarray(x) for x in jax.tree.leaves(params)]


@pytest.fixture(scope="module")
def three(pretrain_data, tmp_path_factory, _session_compilation_cache):
    """A 3-seed run (seeds 4, 5, 6) and the same three seeds trained one by one (the one-seed step
    compiled once, through the session's compilation cache: conftest)."""
    compilation_cache.enable(_session_compilation_cache)
    root = tmp_path_factory.mktemp("seeds")
    config = config_of(pretrain_data, root / "vmapped", max_steps=STEPS, seed=4, seeds=3)
    together = train(config)
    alone = [train(config_of(pretrain_data, root / f"alone{s}", max_steps=STEPS, seed=s)) for s in (4, 5, 6)]
    return config, together, alone


def test_vmapped_seeds_equal_the_seeds_trained_alone(three):
    config, together, alone = three
    assert together["step"] == STEPS and together["seeds"] == [4, 5, 6]
    for k, seed in enumerate((4, 5, 6)):
        steps = [m for m in read_metrics(f"{config.workdir}/seed{seed}") if m["split"] == "train"]
        single = [m for m in read_metrics(f"{config.workdir}/../alone{seed}") if m["split"] == "train"]
        np.testing.assert_allclose([m["loss"] for m in steps], [m["loss"] for m in single], rtol=1e-4, err_msg=f"seed {seed}")
        diffs = np.concatenate([np.abs(a - b).ravel() for a, b in zip(leaves(take(together["params"], k)), leaves(alone[k]["params"]))])
        # No parameter half a step's lr (1e-3) off; a few in a million a tenth of a step, where a sum of
        # nearly cancelling gradients amplifies the batched program's rounding (seen on one parameter).
        assert diffs.max() < 5e-4 and np.mean(diffs > 1e-4) < 1e-5, (seed, diffs.max(), int(np.sum(diffs > 1e-4)))
        assert np.median(diffs) < 1e-6  # another seed's data or init is off everywhere
    # The seeds differ from each other: own init, data order and augmentation.
    assert len({round(v, 6) for v in together["loss"]}) == 3


def test_each_seed_is_a_run_of_its_own(three):
    config, together, _ = three
    workdir = config.workdir
    assert json.loads((Path(workdir) / "seeds.json").read_text())["seeds"] == [4, 5, 6]
    for k, seed in enumerate((4, 5, 6)):
        run = f"{workdir}/seed{seed}"
        _, params, run_config = restore(run)
        assert run_config.seed == seed and run_config.seeds == 1 and run_config.workdir == run
        for a, b in zip(leaves(params), leaves(take(together["params"], k))):
            np.testing.assert_array_equal(a, b)
        assert [m["step"] for m in read_metrics(run)] == list(range(1, STEPS + 1))
        (startup,) = read_startup(run)
        assert startup["step"] == 0 and startup["compile_s"] > 0 and startup["total_s"] >= startup["compile_s"]
        assert finished(run_config)
    assert finished(config) and not finished(dataclasses.replace(config, max_steps=STEPS + 2))
    with pytest.raises(FileNotFoundError, match=r"holds the runs of seeds \[4, 5, 6\].*seed4"):
        restore(workdir)


@pytest.mark.slow  # two more 3-seed runs; a one-seed exact resume: test_pretrain's test_resume_gives_the_same_parameters
def test_a_killed_run_resumes_every_seed_exactly(pretrain_data, tmp_path, three):
    """Killed one step past a checkpoint, and between two seeds' saves of it: every seed resumes from
    the newest step all of them have, the one ahead set aside, and ends where the unbroken run did."""
    import shutil

    _, together, _ = three
    config = config_of(pretrain_data, tmp_path / "run", max_steps=STEPS, seed=4, seeds=3, checkpoint_every=2)
    train(config, stop_after=5)  # checkpoints at 2 and 4; step 5 lost
    for name in ("4", "4.checksum.json"):  # seed 6 never saved step 4
        path = tmp_path / "run" / "seed6" / "checkpoints" / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    assert not finished(config)
    resumed = train(config)
    assert resumed["step"] == STEPS and (tmp_path / "run" / "seed4" / "checkpoints.ahead" / "4").is_dir()
    for a, b in zip(leaves(resumed["params"]), leaves(together["params"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # packing is an option (the tree is the default); the default run checks it with the policies (test_policy_train)
def test_a_packed_state_trains_saves_and_resumes_as_the_tree(pretrain_data, tmp_path, three):
    """``pack_state=True`` (an option; the tree is the default): the 3-seed run stopped after a checkpoint, resumed, ends
    where the tree-state run did; its checkpoints hold the tree, as a tree-state run reads them."""
    _, together, _ = three
    config = config_of(pretrain_data, tmp_path / "run", max_steps=STEPS, seed=4, seeds=3, checkpoint_every=2, pack_state=True)
    train(config, stop_after=3)  # a checkpoint at step 2, saved from the packed state
    resumed = train(config)
    assert resumed["step"] == STEPS
    for a, b in zip(leaves(resumed["params"]), leaves(together["params"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    _, params, _ = restore(tmp_path / "run" / "seed5")
    for a, b in zip(leaves(params), leaves(take(together["params"], 1))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # a third 3-seed compile, of an option for one GPU's memory; the vmapped step it maps: the test above
def test_seeds_in_turns_train_as_the_seeds_at_once(pretrain_data, tmp_path, three, monkeypatch):
    """``seeds_at_once=2`` of 3 seeds (two vmapped, then the third, in one program: the memory of two seeds'
    steps): every seed ends where the 3-seed vmapped run did, each seed's recorded config a run of its own."""
    _, together, _ = three
    batch_sizes = []
    lax_map = jax.lax.map
    monkeypatch.setattr(jax.lax, "map", lambda f, xs, **kw: batch_sizes.append(kw.get("batch_size")) or lax_map(f, xs, **kw))
    config = config_of(pretrain_data, tmp_path / "run", max_steps=STEPS, seed=4, seeds=3, seeds_at_once=2)
    turns = train(config)
    assert batch_sizes == [2]  # the step program traced once, its seeds in turns of two
    assert turns["step"] == STEPS and turns["seeds"] == [4, 5, 6]
    np.testing.assert_allclose(turns["loss"], together["loss"], rtol=1e-4)
    for a, b in zip(leaves(turns["params"]), leaves(together["params"])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=5e-4)
    _, _, recorded = restore(tmp_path / "run" / "seed6")
    assert recorded.seeds == 1 and recorded.seeds_at_once is None
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="seeds_at_once must be a positive int"):
            PretrainConfig(seeds=3, seeds_at_once=bad)


def test_bad_seed_counts_and_mixed_folders_are_refused(pretrain_data, tmp_path, three):
    config, _, _ = three
    with pytest.raises(ValueError, match="seeds must be a positive int"):
        PretrainConfig(seeds=0)
    with pytest.raises(SeedLayoutError, match=r"seeds \[4, 5, 6\], not \[4, 5\]"):
        train(dataclasses.replace(config, seeds=2))
    with pytest.raises(SeedLayoutError, match="pass --seeds 3 --seed 4"):
        train(dataclasses.replace(config, seeds=1))
    one = config_of(pretrain_data, tmp_path / "one", max_steps=1)
    train(one)
    with pytest.raises(SeedLayoutError, match="holds a one-seed run"):
        train(dataclasses.replace(one, seeds=2))
    with pytest.raises(ValueError, match="3 seeds do not split over 2 devices"):
        sharding.make_mesh(np.asarray(jax.devices() * 2), seeds=3)


def test_a_non_finite_seed_is_named():
    with pytest.raises(NonFiniteLossError, match="seed 5 loss nan"):
        check_finite({"loss": np.asarray([1.0, np.nan, 2.0])}, 3, seeds=[4, 5, 6])


def test_one_pass_gives_every_seeds_features(three):
    """The evaluation's features of all seeds from one pass over the data, as each seed's alone."""
    from fgcltp_jax.eval.features import eval_loader, extract

    config, together, _ = three
    model, _, _ = restore(f"{config.workdir}/seed4")
    loader = lambda: eval_loader(config, config.data, "test", batch_size=16)
    every = extract(model, together["params"], loader(), seeds=True)
    assert every["features"].shape[0] == 3
    for k, seed in enumerate((4, 5, 6)):
        _, params, _ = restore(f"{config.workdir}/seed{seed}")
        alone = extract(model, params, loader())
        np.testing.assert_allclose(every["features"][k], alone["features"], rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(every["index"], alone["index"])
