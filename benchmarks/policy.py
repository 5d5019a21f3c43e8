"""Speed of the policies: training steps, the touch-feature cache, batched MJX evaluation, one 3D-TLA chunk.

    python -m benchmarks.policy [--quick] [--methods tla dp act] [--batch-worlds 1024] [--no-eval] [--random-text]
                                [--steps-per-call K] [--flat-optimizer] [--seeds S] [--pack-state auto|on|off]

Full-size networks (3D-TLA on MiniLM's size with its weights, DP's UNet1D (256, 512, 1024), ACT's
d 512) with random weights elsewhere, on synthetic demonstrations of the stored shapes (16 x 16 depth,
2 x 400 markers, 150 steps). Figures:

* train steps/s: one seed, the method's batch (3D-TLA and DP 64, ACT 8), touch features cached,
  timed between two step counts of the same compiled program (compilation excluded);
* touch-feature cache: clouds/s of the frozen FG-CLTP point tower over pad markers, as the study caches them
  (the ``gpu-full`` encoder's config: base, bf16, xyz alone; ``tactile.CACHE_BATCH`` clouds a call);
* evaluation: insert_tube episodes/s at B worlds, the policy in the rollout's scan (full horizon,
  done worlds included), second call of one compiled program;
* 3D-TLA chunk at B = 1: the prefix once and 10 Euler steps of the suffix, KV cached, in ms.

``--quick`` shrinks everything (B = 8 worlds, 20 steps) for a CPU check of the harness.
``--random-text`` keeps 3D-TLA's MiniLM-sized backbone at its random init and feeds fixed instruction
ids: the same programs and speed, for a machine without the MiniLM weights installed.
``--steps-per-call K`` trains K steps a jitted call (``PolicyTrainConfig.steps_per_call``; it divides both step
counts): against 1, what dispatching one call a step costs. ``--flat-optimizer`` runs the optimizer on one vector
per weight-decay group (``PolicyTrainConfig.flat_optimizer``): against the default, what its per-array operations cost.
``--seeds S`` trains S seeds as one vmapped program (as the study does); the rate is steps/s of each seed.
``--pack-state`` passes the train state to the step packed into one vector per dtype (``PolicyTrainConfig.pack_state``;
auto: packed unless on the CPU): off against on, what passing the state as hundreds of arrays costs a call.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import PACK_STATE, report, time_call
from fgcltp_jax.envs import evaluate, make
from fgcltp_jax.eval.study import PAPER_PRESETS
from fgcltp_jax.models.fgcltp import FGCLTP
from fgcltp_jax.policy import runtime
from fgcltp_jax.policy import train as ptrain
from fgcltp_jax.policy.data import NORMALIZER_KIND, TaskDemos, fit_normalizers
from fgcltp_jax.policy.tactile import TouchEncoder, rest_lattice, touch_features

TARGETS = {"train_tla": 60.0, "train_dp": 120.0, "train_act": 100.0, "touch_clouds": 20_000.0,
           "eval_tla": 100.0, "eval_dp": 100.0, "eval_act": 60.0, "chunk_ms": 10.0}


def synthetic_demos(episodes: int, horizon: int, seed: int = 0) -> TaskDemos:
    """Demonstrations of the stored shapes and dtypes (random values), all episodes full length."""
    rng = np.random.default_rng(seed)
    rest = rest_lattice()
    markers = (rest + rng.normal(0, 0.05, (episodes, horizon, 2) + rest.shape)).astype(np.float16)
    action = np.cumsum(rng.normal(0, 0.01, (episodes, horizon, 10)), axis=1).astype(np.float32)
    action[..., 9] = 1.0
    manifest = {"task": "insert_tube", "instruction": make("insert_tube").instruction, "seeds": list(range(episodes)),
                "profile": "dmtac"}
    return TaskDemos(Path("synthetic"), manifest, markers, rng.integers(0, 256, (episodes, horizon, 16, 16), dtype=np.uint8),
                     action.copy(), action, np.full(episodes, horizon, np.int32))


def base_encoder(quick: bool) -> TouchEncoder:
    """The fgcltp point tower as the study's encoder runs it (``gpu-full``: base, bf16, xyz alone), random weights."""
    paper = PAPER_PRESETS["cpu-small" if quick else "gpu-full"]
    config = dataclasses.replace(paper.pretrain.model, variant="fgcltp", displacement_channels=paper.displacement_channels)
    channels = 6 if config.displacement_channels else 3
    params = jax.jit(lambda k: FGCLTP(config).init(k, {"points": jnp.zeros((1, 529, channels))}, method=FGCLTP.encode))(
        jax.random.PRNGKey(0))["params"]
    return TouchEncoder.from_params(params, config)


class FixedTokenizer:
    """Instruction ids without a tokenizer file (``--random-text``): only their count matters for speed."""

    def encode_batch(self, texts, max_length):
        ids = np.full((len(texts), max_length), 1000, np.int32)
        return {"input_ids": ids, "attention_mask": np.ones_like(ids)}


def method_config(method: str, quick: bool, random_text: bool, steps_per_call: int = 1,
                  flat_optimizer: bool = False, seeds: int = 1, pack_state: bool | None = None) -> ptrain.PolicyTrainConfig:
    config = ptrain.preset(method, size="cpu-small" if quick else "full", seeds=tuple(range(seeds)), checkpoint_every=10**9, log_every=10**9,
                           steps_per_call=steps_per_call, flat_optimizer=flat_optimizer, pack_state=pack_state)
    if method == "tla" and not quick:
        config = dataclasses.replace(config, pretrained_text=not random_text)
    if method == "tla" and quick:  # the tiny network keeps the chunking (H = 16, E = 8), as the study's
        config = dataclasses.replace(config, tla=dataclasses.replace(config.tla, horizon=16))
    return config


def tokenizer(random_text: bool):
    return FixedTokenizer() if random_text else None


def train_steps_per_second(method: str, demos: TaskDemos, features: np.ndarray, steps: tuple[int, int], quick: bool,
                           random_text: bool, steps_per_call: int = 1, flat_optimizer: bool = False, seeds: int = 1,
                           pack_state: bool | None = None) -> float:
    """Steps/s between ``steps[0]`` and ``steps[1]`` steps of one compiled program (``stop_after``)."""
    config = method_config(method, quick, random_text, steps_per_call, flat_optimizer, seeds, pack_state)
    times = []
    for n in (steps[0], *steps):  # the first call compiles
        with tempfile.TemporaryDirectory() as out:
            config_n = dataclasses.replace(config, steps=max(steps) + 1)
            start = time.perf_counter()
            result = ptrain.train_seeds(config_n, demos, features, out, stop_after=n, tokenizer=tokenizer(random_text))
            jax.block_until_ready(result.state)
            times.append(time.perf_counter() - start)
    return (steps[1] - steps[0]) / (times[2] - times[1])


def random_policy(method: str, demos: TaskDemos, encoder: TouchEncoder, quick: bool, random_text: bool):
    """A batched policy of the method's full-size network with initial weights (speed only)."""
    config = method_config(method, quick, random_text)
    with tempfile.TemporaryDirectory() as out:
        features = np.zeros((*demos.action.shape[:2], 2, encoder.dim), np.float32)
        result = ptrain.train_seeds(dataclasses.replace(config, steps=2), demos, features, out, stop_after=1, tokenizer=tokenizer(random_text))
    normalizers = fit_normalizers(demos, np.arange(len(demos.seeds)), NORMALIZER_KIND[method])
    instruction = ptrain.instruction_tokens(demos.instruction, config.tla, tokenizer(random_text)) if method == "tla" else None
    return runtime.make_policy(config, result.params[0], normalizers, encoder if config.use_touch else None, instruction)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--methods", nargs="+", default=["tla", "dp", "act"])
    parser.add_argument("--batch-worlds", type=int, default=1024)
    parser.add_argument("--no-eval", action="store_true", help="skip the MJX evaluation figures")
    parser.add_argument("--random-text", action="store_true", help="3D-TLA's backbone at random init (module docstring)")
    parser.add_argument("--steps-per-call", type=int, default=1, help="train steps a jitted call (module docstring)")
    parser.add_argument("--flat-optimizer", action="store_true", help="the optimizer on one vector per group (module docstring)")
    parser.add_argument("--seeds", type=int, default=1, help="seeds trained as one vmapped program (module docstring)")
    parser.add_argument("--pack-state", choices=tuple(PACK_STATE), default="auto", help="the train state packed (module docstring)")
    args = parser.parse_args(argv)
    steps = (5, 15) if args.quick else (20, 420)
    if args.steps_per_call < 1 or any(n % args.steps_per_call for n in steps):
        parser.error(f"--steps-per-call must be positive and divide the timed step counts {steps}")
    if args.seeds < 1:
        parser.error(f"--seeds must be positive, got {args.seeds}")
    quick = args.quick
    demos = synthetic_demos(8 if quick else 64, 40 if quick else 150)
    encoder = base_encoder(quick)
    rows, figures = [], {}

    clouds = demos.markers[: 2 if quick else 16]  # (E, T, 2, N, 3)
    touch_features(encoder, clouds[:, :4])  # compile; the batch the study's cache uses
    start = time.perf_counter()
    touch_features(encoder, clouds)
    figures["touch_clouds_per_s"] = round(2 * clouds.shape[0] * clouds.shape[1] / (time.perf_counter() - start), 1)
    rows.append(["touch-feature cache", "clouds/s", figures["touch_clouds_per_s"], TARGETS["touch_clouds"]])

    features = np.zeros((*demos.action.shape[:2], 2, encoder.dim), np.float32)
    for method in args.methods:
        rate = train_steps_per_second(method, demos, features, steps, quick, args.random_text, args.steps_per_call,
                                      args.flat_optimizer, args.seeds, PACK_STATE[args.pack_state])
        figures[f"train_{method}_steps_per_s"] = round(rate, 2)
        rows.append([f"train {method}, batch {method_config(method, quick, args.random_text).batch_size}", "steps/s", round(rate, 2), TARGETS[f"train_{method}"]])

    env = make("insert_tube")
    worlds = 8 if quick else args.batch_worlds
    horizon = 20 if quick else env.horizon
    for method in args.methods:
        policy = random_policy(method, demos, encoder, quick, args.random_text)
        if method == "tla":
            obs = jax.tree.map(lambda x: x[:1], jax.vmap(env.reset)(jax.vmap(jax.random.key)(jnp.arange(1, dtype=jnp.uint32))).obs)
            chunk = jax.jit(lambda p, o, k: p.chunk(o, k))
            ms = 1e3 * time_call(chunk, policy, obs, jax.random.split(jax.random.key(0), 1), repeats=20)
            figures["tla_chunk_ms"] = round(ms, 2)
            rows.append(["3D-TLA chunk, B = 1", "ms", round(ms, 2), TARGETS["chunk_ms"]])
        if args.no_eval:
            continue
        seeds = range(worlds)
        evaluate.evaluate(env, policy, seeds, horizon=horizon)  # compile
        start = time.perf_counter()
        evaluate.evaluate(env, policy, seeds, horizon=horizon)
        rate = worlds / (time.perf_counter() - start) * (horizon / env.horizon)
        figures[f"eval_{method}_episodes_per_s"] = round(rate, 2)
        rows.append([f"insert_tube eval {method}, B = {worlds}", "episodes/s", round(rate, 2), TARGETS[f"eval_{method}"]])

    report("policies", ["what", "unit", "figure", "target"], rows, {**figures, "quick": quick, "random_text": args.random_text,
                                                                       "steps_per_call": args.steps_per_call,
                                                                       "flat_optimizer": args.flat_optimizer, "seeds": args.seeds,
                                                                       "pack_state": args.pack_state})
    return figures


if __name__ == "__main__":
    main()
