"""Trained-policy rollouts (``policy/runtime.py`` through ``envs.evaluate``'s batched protocol), at tiny
sizes with random weights: every method acts finitely in the jitted scan, replanning runs the model
once per chunk, a world acts alike whatever the batch, and nothing privileged reaches the policy.

The scene senses nothing (``tactile=False``: rest markers), which keeps its compile short; the touch
methods still run their frozen encoder on those markers.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.envs import evaluate, make
from fgcltp_jax.models.fgcltp import FGCLTP, ModelConfig
from fgcltp_jax.policy import runtime
from fgcltp_jax.policy import train as ptrain
from fgcltp_jax.policy.act import ACT
from fgcltp_jax.policy.dp import DiffusionPolicy
from fgcltp_jax.policy.data import NORMALIZER_KIND
from fgcltp_jax.policy.normalize import Normalizer, fit
from fgcltp_jax.policy.tactile import TouchEncoder
from fgcltp_jax.policy.tla import TLA, TLAConfig
from fgcltp_jax.train.compilation_cache import FAST_COMPILE_OPTIONS

HOST_INIT = dict(compiler_options=FAST_COMPILE_OPTIONS)
"""Random weights' inits run once: compiled at XLA's backend level 0, in about half the time (as the library's own inits)."""

HORIZON = 10
INSTRUCTION = (np.array([1, 5, 7, 2, 0, 0, 0, 0], np.int32), np.array([1, 1, 1, 1, 0, 0, 0, 0], np.int32))


@pytest.fixture(scope="module")
def env():
    # The scene of test_envs_scenes' demonstrations (its horizon, both pads sensing), whose recorded rollout
    # at batch 2 compiles the host loop's scene programs: the rollout here reads them back.
    return make("insert_tube", horizon=HORIZON)


@pytest.fixture(scope="module")
def encoder():
    config = ModelConfig(variant="fgcltp", point_preset="tiny", displacement_channels=True)
    points = jnp.zeros((1, 529, 6))
    params = jax.jit(lambda k: FGCLTP(config).init(k, {"points": points}, method=FGCLTP.encode)["params"], **HOST_INIT)(jax.random.PRNGKey(0))
    return TouchEncoder.from_params(params, config)


def normalizers(env, kind: str) -> dict:
    """Normalisers around the scene's start pose, so that random networks act near the hand (the pose
    alone, jitted: no scene physics to compile)."""
    rng = np.random.default_rng(0)
    start = np.asarray(jax.jit(env.initial_action)(jax.random.key(0)))
    rows = start + rng.normal(0, 0.01, (64, 10))
    rows[:, 9] = 1.0  # the grip never moves: a constant dim
    return {"action": fit(rows, kind), "proprio": fit(rows, kind)}


def policy_of(method: str, env, encoder, *, abstract: bool = False):
    """A policy of ``method`` with random weights (``abstract``: their shapes alone, nothing compiled)."""
    config = ptrain.preset(method, size="cpu-small", tla=TLAConfig.tiny(touch_dim=128, vocab_size=64, instruction_length=8, horizon=16))
    net = config.model_config(encoder.dim)
    key = jax.random.PRNGKey(1)
    frame = {"image": jnp.zeros((1, 16, 16)), "proprio": jnp.zeros((1, 10)), "touch": jnp.zeros((1, 2, encoder.dim))}

    def init(key):
        if config.family == "tla":
            return TLA(net).init_params(key)
        if config.family == "dp":
            window = jax.tree.map(lambda x: jnp.stack([x, x], 1), frame)
            return DiffusionPolicy(net).init(key, window, jnp.zeros((1, net.horizon, 10)), jnp.zeros(1, jnp.int32))["params"]
        return ACT(net).init(key, frame)["params"]

    params = jax.eval_shape(init, key) if abstract else jax.jit(init, **HOST_INIT)(key)  # one compile, not one per op
    kind = NORMALIZER_KIND[method]
    return runtime.make_policy(config, params, normalizers(env, kind), encoder, INSTRUCTION if config.family == "tla" else None)


@pytest.mark.parametrize("method", ["tla", pytest.param("dp_t", marks=pytest.mark.slow), pytest.param("act_t", marks=pytest.mark.slow)])
def test_every_method_acts_finitely_in_the_jitted_rollout(method, env, encoder, monkeypatch):
    policy = policy_of(method, env, encoder)
    calls = []
    if method == "tla":  # the replan branch runs the model once per chunk, not every step
        chunk = runtime.TLAPolicy.chunk

        def counted(self, obs, keys):
            jax.debug.callback(lambda: calls.append(1))
            return chunk(self, obs, keys)

        monkeypatch.setattr(runtime.TLAPolicy, "chunk", counted)
    result = evaluate.evaluate(env, policy, seeds=range(2), paths=True)
    # Every action of every active step finite, with a valid rotation: none had to be held.
    assert result.invalid_actions.tolist() == [0, 0] and (result.steps > 0).all()
    if method == "tla":
        assert len(calls) == math.ceil(HORIZON / runtime.EXECUTE)


@pytest.mark.parametrize("method", ["tla", "dp", "act"])
def test_a_clocked_policy_sees_the_scan_step_over_the_horizon(method, monkeypatch):
    """Each method's model gets proprio with ``t / clock`` appended, DP's past frame its own step's."""
    horizon = 150
    tiny = dataclasses.replace(ptrain.preset("tla", size="cpu-small").tla, horizon=16, use_touch=False)
    config = ptrain.preset(method, size="cpu-small", clock=horizon, tla=tiny)
    identity = {"action": Normalizer("minmax", np.zeros(10), np.ones(10)), "proprio": Normalizer("minmax", np.zeros(11), np.ones(11))}
    instruction = (np.zeros(tiny.instruction_length, np.int32), np.ones(tiny.instruction_length, np.int32))
    policy = runtime.make_policy(config, {}, identity, None, instruction if method == "tla" else None)
    seen = []
    chunk_len = {"tla": config.tla.horizon, "dp": config.dp.horizon, "act": config.act.chunk}[method]

    def chunk(self, *args):  # (obs, keys) for 3D-TLA, (previous, obs, keys) for DP, (obs,) for ACT
        frames = args[:2] if method == "dp" else args[:1]
        seen.append([np.asarray(f["proprio"]) for f in frames])
        return jnp.zeros((2, chunk_len, 10))

    monkeypatch.setattr(type(policy), "chunk", chunk)
    obs = {"image": jnp.zeros((2, 16, 16)), "proprio": jnp.full((2, 10), 0.5)}
    steps = (0, 8, 80)  # replanning steps of 3D-TLA and DP (every 8)
    with jax.disable_jit():
        carry = policy.init_batch(obs)
        for t in steps:
            carry, _ = policy.act_batch(carry, obs, jnp.int32(t), jax.random.split(jax.random.key(0), 2))
    for t, frames in zip(steps, seen, strict=True):
        for f in frames:
            assert f.shape == (2, 11) and (f[:, :10] == 0.5).all()
        assert np.allclose(frames[-1][:, 10], t / horizon)
        if method == "dp":  # the past frame: the step before (t = 0 repeats itself)
            assert np.allclose(frames[0][:, 10], steps[max(steps.index(t) - 1, 0)] / horizon)


@pytest.mark.slow  # three more rollout compiles; the batched protocol has no state argument to leak through
def test_a_world_acts_alike_whatever_the_batch_and_sees_nothing_privileged(env, encoder):
    policy = policy_of("tla", env, encoder)

    def actions(scene, seeds):
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
        return np.asarray(jax.jit(lambda k: evaluate.rollout(scene, policy, k, horizon=3, record=True)[1]["action"])(keys))

    pair = actions(env, [0, 1])
    np.testing.assert_allclose(actions(env, [0])[:, 0], pair[:, 0], atol=1e-5)

    class Scrambled:
        """The scene with its privileged state (randomisation, metrics) replaced after each reset."""

        def __init__(self, inner):
            self.inner, self.horizon, self.task = inner, inner.horizon, inner.task

        def reset(self, key):
            state = self.inner.reset(key)
            noise = lambda x: x + 1.0  # noqa: E731
            return state.replace(params=jax.tree.map(noise, state.params), metrics=jax.tree.map(noise, state.metrics))

        def step(self, state, action):
            return self.inner.step(state, action)

    scrambled = actions(Scrambled(env), [0, 1])
    # The first chunk comes from the reset's observations alone, which the scrambling left as they were.
    np.testing.assert_array_equal(scrambled[0], pair[0])


def test_nan_observations_hold_the_action_and_flag_the_episode(env, encoder):
    policy = policy_of("act_t", env, encoder)
    # Two worlds' observations of the reset's shapes (traced, not compiled) at the start pose.
    shapes = jax.eval_shape(env.reset, jax.random.key(0)).obs
    obs = {k: jnp.zeros((2, *v.shape), v.dtype) for k, v in shapes.items()}
    obs["proprio"] = obs["proprio"].at[:, :10].set(jax.jit(env.initial_action)(jax.random.key(0)))
    obs = {**obs, "proprio": obs["proprio"].at[1, 0].set(jnp.nan)}
    act = jax.jit(lambda p, o, k: p.act_batch(p.init_batch(o), o, jnp.zeros((), jnp.int32), k))
    _, actions = act(policy, obs, jax.random.split(jax.random.key(0), 2))
    actions = np.asarray(actions)
    assert np.isfinite(actions[0]).all() and np.isnan(actions[1]).all()


def test_a_policy_refuses_a_missing_encoder_or_one_of_another_width(env, encoder):
    policy = policy_of("dp_t", env, encoder, abstract=True)  # the checks read shapes alone
    assert runtime.touch_width(policy.params) == encoder.dim == 128
    config = ptrain.preset("dp_t", size="cpu-small")
    norms = normalizers(env, "minmax")
    with pytest.raises(ValueError, match="pass the frozen touch encoder"):
        runtime.make_policy(config, policy.params, norms, None)
    base = ModelConfig(variant="fgcltp", point_preset="base", displacement_channels=True)
    shapes = jax.eval_shape(lambda k: FGCLTP(base).init(k, {"points": jnp.zeros((1, 529, 6))}, method=FGCLTP.encode)["params"],
                            jax.random.PRNGKey(0))
    wide = TouchEncoder.from_params(shapes, base)
    with pytest.raises(ValueError, match=f"gives {wide.dim}-wide features.*trained on 128-wide"):
        runtime.make_policy(config, policy.params, norms, wide)


@pytest.mark.slow  # a demo collection and a rollout compile; the pre-flight probe runs once, before a gpu-full study
def test_the_probe_rebuilds_each_demonstration_s_privileged_draw_from_its_seed(env, tmp_path):
    from fgcltp_jax.envs import demos as demo_files
    from fgcltp_jax.envs import experts
    from fgcltp_jax.policy.probe import episode_params

    root = demo_files.collect(env, experts.expert_for(env.task), tmp_path / "demos", episodes=2, batch=2, seed=5).parent
    manifest, arrays = demo_files.load(root)
    params = episode_params(env, manifest["seeds"])
    # The mount starts at the drawn in-hand offset, exactly.
    np.testing.assert_array_equal(np.asarray(arrays["qpos"][:, 0])[:, env.mount_qpos], params["offset"])
    assert not np.allclose(params["hole_xy"][0], params["hole_xy"][1])
