"""The policy study's bookkeeping and report (``policy/study.py``, ``policy/report.py``, ``policy/probe.py``):
jobs and shards, each arm's config, the paired statistics against references, the report written from
evaluation files alone, and the probe's ridge regression. Nothing here simulates or trains."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy import stats

from fgcltp_jax.policy import report, study
from fgcltp_jax.policy import train as ptrain
from fgcltp_jax.policy.probe import cross_validated


def test_shards_partition_the_jobs_and_put_the_expert_rows_first():
    config = study.PolicyStudyConfig(tasks=("insert_tube", "wipe_board"), methods=("tla", "dp"), ablations=("no_touch", "cltp"))
    every = study.jobs(config)
    assert every[:4] == [("insert_tube", "expert"), ("insert_tube", "blind"), ("wipe_board", "expert"), ("wipe_board", "blind")]
    # Ablations only where asked (insert_tube by default).
    assert ("insert_tube", "tla_cltp") in every and ("wipe_board", "tla_cltp") not in every
    shards = [study.jobs(study.PolicyStudyConfig(**{**config.__dict__, "shard": f"{k}/3"})) for k in (1, 2, 3)]
    assert sorted(sum(shards, [])) == sorted(every) and sum(map(len, shards)) == len(every)
    main = study.jobs(study.POLICY_PRESETS["main"])
    assert main == [("insert_tube", "blind"), ("insert_tube", "tla")]  # the main command's short stage


@pytest.mark.parametrize("bad, match", [({"shard": "3/2"}, "K must be"), ({"shard": "two"}, "K/N"),
                                        ({"methods": ("pi0",)}, "unknown method"), ({"ablations": ("x",)}, "unknown ablation"),
                                        ({"tasks": ("juggle",)}, "unknown task"), ({"episodes": 0}, "positive"),
                                        ({"references": ("oracle",)}, "unknown reference"),
                                        ({"checkpoint_every": 0}, "checkpoint_every"), ({"steps_per_call": 0}, "steps_per_call")])
def test_bad_study_settings_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        study.PolicyStudyConfig(**bad)


def test_each_arm_gets_its_method_touch_encoder_and_seeds():
    config = study.PolicyStudyConfig(seeds=(0, 1, 2), ablation_seeds=(0,), ablations=tuple(study.ABLATIONS))
    assert [study.arm_encoder(a) for a in ("tla", "dp", "act", "dp_t", "act_t")] == ["fgcltp", None, None, "fgcltp", "fgcltp"]
    assert [study.arm_encoder(f"tla_{a}") for a in ("no_touch", "cltp", "notoken", "random")] == [None, "cltp", "fgcltp_notoken", "random"]
    tla2 = study.arm_config(config, "insert_tube", "tla", 2)
    assert (tla2.method, tla2.stage, tla2.steps, tla2.seeds, tla2.tla.use_touch) == ("tla", 2, 100, (0, 1, 2), True)
    assert tla2.pretrained_text and tla2.tla.width == 384  # cpu-small's 3D-TLA is MiniLM-sized
    blind = study.arm_config(config, "insert_tube", "tla_no_touch")
    assert not blind.tla.use_touch and blind.seeds == (0,)
    assert study.arm_root(config, "tla_cltp") == config.out / "ablations" / "cltp" and study.arm_root(config, "dp") == config.out
    # One stage for both stages' steps: stage 1 alone, or stage 2 alone from a fresh init.
    assert study.stages_of(config, "tla_stage1_only") == (1,) and study.stages_of(config, "tla_no_stage1") == (2,)
    only1, only2 = study.arm_config(config, "insert_tube", "tla_stage1_only", 1), study.arm_config(config, "insert_tube", "tla_no_stage1", 2)
    assert (only1.stage, only1.steps, only2.stage, only2.steps, only2.from_stage1) == (1, 200, 2, 200, False)
    assert tla2.from_stage1 and study.stages_of(config, "tla") == (1, 2)
    # The multi-task 3D-TLA: trained once on every task, its clock in the longest horizon's steps.
    multi = study.PolicyStudyConfig(ablations=("multitask",), obs=study.Observations(clock=True))
    assert study.trained_tasks(multi, "insert_tube", "tla_multitask") == tuple(multi.tasks)
    assert study.trained_tasks(multi, "insert_tube", "tla") == ("insert_tube",)
    cfg = study.arm_config(multi, "insert_tube", "tla_multitask")
    assert (cfg.task, cfg.clock, study.arm_config(multi, "insert_tube", "tla").clock) == ("multitask", 300, 150)
    with pytest.raises(ValueError, match="two or more"):
        study.PolicyStudyConfig(tasks=("insert_tube",), ablations=("multitask",))
    gpu = study.POLICY_PRESETS["gpu-full"]
    assert study.arm_config(gpu, "insert_tube", "tla_no_stage1", 2).steps == 25_000
    dp = study.arm_config(study.POLICY_PRESETS["gpu-full"], "wipe_board", "dp_t")
    assert (dp.steps, dp.ema, dp.use_touch, dp.dp.down_dims) == (50_000, True, True, (256, 512, 1024))
    # A full DP seed's state is about 1 GB: gpu-full saves every arm every 5,000 steps; elsewhere each method's own.
    assert dp.checkpoint_every == 5_000 and study.arm_config(gpu, "insert_tube", "tla", 2).checkpoint_every == 5_000
    assert study.arm_config(config, "insert_tube", "act").checkpoint_every == ptrain.preset("act", size="cpu-small").checkpoint_every
    # Steps a jitted call, the study's for every arm.
    fused = dataclasses.replace(gpu, steps_per_call=10)
    assert {study.arm_config(fused, "insert_tube", a, s).steps_per_call for a, s in (("tla", 1), ("tla", 2), ("dp", 1), ("act", 1))} == {10}


def test_mcnemar_matches_the_exact_binomial_test():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.random(200) < rng.random(), rng.random(200) < rng.random()
        t = report.mcnemar_exact(a, b)
        n, k = t["only_first"] + t["only_second"], min(t["only_first"], t["only_second"])
        expected = stats.binomtest(k, n, 0.5).pvalue if n else 1.0
        assert t["p"] == pytest.approx(expected, rel=1e-9)
    assert report.mcnemar_exact(np.zeros(10, bool), np.ones(10, bool))["p"] == pytest.approx(2 / 2**10)


def _arm(rates, episodes=200, seed=0):
    rng = np.random.default_rng(seed)
    return {"seeds": list(range(len(rates))), "success": [(rng.random(episodes) < r).tolist() for r in rates],
            "unstable": [[False] * episodes for _ in rates], "flagged": [[False] * episodes for _ in rates], "metrics": {}}


def test_summary_pools_seeds_and_the_verdict_needs_intervals_apart():
    arms = {"tla": _arm([0.9, 0.85, 0.95], seed=1), "dp": _arm([0.5, 0.55, 0.45], seed=2), "act": _arm([0.85, 0.9, 0.88], seed=3),
            "expert": _arm([1.0]), "blind": _arm([0.14])}
    s = report.summarize(arms["tla"])
    success = np.asarray(arms["tla"]["success"])
    assert s["pooled"] == pytest.approx(success.mean()) and s["episodes"] == 600
    assert s["seed_std"] == pytest.approx(success.mean(1).std(ddof=1)) and s["trials_20"] == f"{success[0, :20].sum()}/20"
    verdict = report.verdict({"insert_tube": arms})
    assert verdict["beats_baselines"]["insert_tube"] == {"dp": True, "act": False}
    assert not verdict["beats_both_on_every_task"]
    table = report.table_iv({"insert_tube": arms})
    assert "| insert_tube |" in table and "85.0" in table  # the paper's number beside ours


def test_the_report_is_written_from_evaluation_files_alone(tmp_path):
    config = study.PolicyStudyConfig(out=tmp_path, tasks=("insert_tube",), report_only=True)
    directory = tmp_path / "eval" / "insert_tube"
    directory.mkdir(parents=True)
    for arm, rates in {"tla": [0.8], "dp": [0.6], "expert": [1.0], "blind": [0.2], "tla_no_touch": [0.3]}.items():
        (directory / f"{arm}.json").write_text(json.dumps(_arm(rates, episodes=16)))
    shifted = study.eval_dir(config, shifted=True) / "insert_tube"
    shifted.mkdir(parents=True)
    for arm, rates in {"tla": [0.5], "expert": [0.9]}.items():
        (shifted / f"{arm}.json").write_text(json.dumps(_arm(rates, episodes=16)))
    markdown = study.run(config)
    assert "3D-TLA w/o touch" in markdown and (tmp_path / "report" / "table_iv.md").exists()
    assert "## Under shift" in markdown
    results = json.loads((tmp_path / "report" / "results.json").read_text())
    assert set(results["summary"]["insert_tube"]) == {"tla", "dp", "expert", "blind", "tla_no_touch"}
    assert set(results["shift"]["summary"]["insert_tube"]) == {"tla", "expert"}


def test_seeds_run_in_separate_calls_pool_into_one_record_and_each_report_reads_its_own(tmp_path, monkeypatch):
    from pathlib import Path
    from types import SimpleNamespace

    from fgcltp_jax.envs.evaluate import Evaluation

    trained, evaluated = [], []

    def train_seeds(cfg, data, touch, out):
        trained.append(cfg.seeds)
        return SimpleNamespace(step=cfg.steps, trainable=7, metrics=[{"loss": float(s)} for s in cfg.seeds])

    def evaluate(env, policy, seeds, paths=False):
        seed = int(Path(policy).name.removeprefix("seed"))  # the fake load returns the run folder
        evaluated.append(seed)
        n = len(seeds)
        return Evaluation(task="insert_tube", seeds=list(seeds), success=(np.arange(n) + seed) % 2 == 0, unstable=np.zeros(n, bool),
                          steps=np.full(n, 5), metrics={"error": np.full(n, float(seed))}, invalid_actions=np.zeros(n, int))

    monkeypatch.setattr(study.ptrain, "train_seeds", train_seeds)
    monkeypatch.setattr(study.runtime, "load", lambda run, **_: run)
    monkeypatch.setattr(study.evaluate, "evaluate", evaluate)
    monkeypatch.setattr(study, "make", lambda task, shift=False: SimpleNamespace(horizon=150, instruction="insert the tube"))
    demos = SimpleNamespace(manifest={})
    one = study.PolicyStudyConfig(out=tmp_path, tasks=("insert_tube",), methods=("dp",), ablations=(), seeds=(0,), episodes=4)
    three = dataclasses.replace(one, seeds=(0, 1, 2))
    for config in (one, three, three):  # seed 0 in one call, then seeds 1 and 2, then nothing new
        study.train_stage(config, "insert_tube", "dp", demos)
        study.evaluate_stage(config, "insert_tube", "dp", demos)
    assert trained == [(0,), (1, 2)] and evaluated == [0, 1, 2]
    record = json.loads((tmp_path / "eval" / "insert_tube" / "dp.json").read_text())
    assert record["seeds"] == [0, 1, 2] and [sum(s) for s in record["success"]] == [2, 2, 2] and record["metrics"] == {"error": 1.0}
    assert [f["loss"] for f in json.loads((tmp_path / "train" / "insert_tube" / "dp.json").read_text())["stage1"]["final"]] == [0, 1, 2]
    # Each study reports its own seeds from the pooled file.
    assert study.saved_results(one)["insert_tube"]["dp"]["seeds"] == [0]
    assert study.saved_results(one)["insert_tube"]["dp"]["metrics"] == {"error": 0.0}
    assert report.summarize(study.saved_results(three)["insert_tube"]["dp"])["episodes"] == 12
    # Another number of episodes cannot be paired with the held ones.
    with pytest.raises(ValueError, match="evaluation seeds"):
        study.evaluate_stage(dataclasses.replace(three, episodes=8), "insert_tube", "dp", demos)


def test_an_older_record_pools_with_a_new_one_and_overlapping_seeds_are_refused():
    from fgcltp_jax.policy.records import merge_seed_records, select_seeds

    def record(seed, success, error, **extra):
        n = len(success)
        return {"task": "insert_tube", "arm": "tla", "seeds": [seed], "eval_seeds": [1, n], "success": [success],
                "unstable": [[False] * n], "flagged": [[False] * n], "steps": [[5] * n], "metrics": {"error": error}, **extra}

    old = record(0, [True, False, False, False], 2.0, device="NVIDIA H100")  # before per-seed devices and metrics
    new = record(1, [True] * 4, 4.0, devices=["cpu"], seed_metrics=[{"error": 4.0}])
    merged = merge_seed_records(old, new)
    assert merged["seeds"] == [0, 1] and merged["devices"] == ["NVIDIA H100", "cpu"] and "device" not in merged
    assert merged["metrics"] == {"error": 3.0} and report.summarize(merged)["pooled"] == 5 / 8
    assert select_seeds(merged, [1])["metrics"] == {"error": 4.0} and select_seeds(merged, [1])["success"] == [[True] * 4]
    assert select_seeds(merged, [2]) is None
    with pytest.raises(ValueError, match="overlap"):
        merge_seed_records(merged, new)


def test_the_clock_reaches_every_arm_and_a_study_of_other_observations_is_refused(tmp_path):
    from fgcltp_jax.cli import parse_with_presets

    config = parse_with_presets(study.PolicyStudyConfig, study.POLICY_PRESETS, "cpu-small",
                                ["--obs.clock", "--shift", "--out", str(tmp_path)], "")
    assert config.obs.clock and config.shift
    assert [study.arm_config(config, t, "dp").clock for t in ("insert_tube", "wipe_board")] == [150, 300]
    assert study.arm_config(study.PolicyStudyConfig(), "insert_tube", "tla").clock == 0
    study.check_identity(config, write=True)
    study.check_identity(config, write=True)  # the same observations: resumed
    with pytest.raises(ValueError, match="another --out"):
        study.check_identity(dataclasses.replace(config, obs=study.Observations()), write=True)
    old = tmp_path / "old"  # a study from before study.json: its runs saw the default observations
    (old / "runs").mkdir(parents=True)
    with pytest.raises(ValueError, match="another --out"):
        study.check_identity(dataclasses.replace(config, out=old), write=False)


def test_the_probe_recovers_a_linear_target_and_not_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(120, 30))
    y = np.stack([x[:, 0] * 3 + x[:, 1], rng.normal(size=120)], axis=-1)
    r = cross_validated(x, y)
    assert r["mae"][0] < 0.1 * r["baseline_mae"][0]  # the signal is found
    assert r["mae"][1] > 0.9 * r["baseline_mae"][1]  # noise is not
