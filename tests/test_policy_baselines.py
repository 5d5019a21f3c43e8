"""The DP and ACT baseline networks (``policy/dp.py``, ``policy/act.py``) at tiny sizes: shapes, jit and
vmap, which inputs each output depends on, and that each can overfit one demonstration."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from fgcltp_jax.envs.base import ACTION_DIM
from fgcltp_jax.policy import act_loss, diffusion
from fgcltp_jax.policy.act import ACT, ACTConfig
from fgcltp_jax.policy.dp import DiffusionPolicy, DPConfig

TRUNK = (8, 8, 16)  # the real trunk's layout at a fraction of its channels
DP_TINY = DPConfig(keypoints=8, image_features=16, touch_features=8, down_dims=(16, 32, 32), step_embed_dim=16,
                   trunk_channels=TRUNK)
ACT_TINY = ACTConfig(chunk=8, width=32, heads=2, ff_dim=64, encoder_layers=1, decoder_layers=1, vae_layers=1,
                     latent_dim=4, trunk_channels=TRUNK)
B, F = 3, 12  # batch, touch feature width
H = DP_TINY.horizon
# Most checks run eagerly: jax caches each op's compiled kernel across models and tests, where a jit
# compiles the whole network again. Data from numpy and rbg keys: threefry's kernels compile slowly.
RNG = np.random.default_rng(0)


def _key(seed: int) -> jax.Array:
    return jax.random.key(seed, impl="rbg")


def _normal(*shape: int) -> jax.Array:
    return jnp.asarray(RNG.standard_normal(shape), jnp.float32)


def _uniform(*shape: int, low: float = 0.0) -> jax.Array:
    return jnp.asarray(RNG.uniform(low, 1.0, shape), jnp.float32)


def _obs(frames: tuple[int, ...]) -> dict:
    """image (B, *frames, 16, 16), proprio (B, *frames, 10), touch (B, *frames, 2, F)."""
    return {"image": _uniform(B, *frames, 16, 16), "proprio": _normal(B, *frames, ACTION_DIM),
            "touch": _normal(B, *frames, 2, F)}


def _with(obs: dict, **changes) -> dict:
    return {**obs, **changes}


def _first(obs: dict, n: int = 1) -> dict:
    """The first example's observation, repeated ``n`` times."""
    return {k: jnp.repeat(v[:1], n, 0) for k, v in obs.items()}


def _close(a, b) -> bool:
    return bool(np.allclose(np.asarray(a), np.asarray(b), atol=1e-5))


@pytest.fixture(scope="module")
def dp():
    """{use_touch: (model, variables)} and a batch (obs, noisy, t)."""
    batch = (_obs((DP_TINY.obs_horizon,)), _normal(B, H, ACTION_DIM), jnp.array([0, 40, 99]))
    models = {}
    for use_touch in (False, True):
        model = DiffusionPolicy(dataclasses.replace(DP_TINY, use_touch=use_touch))
        models[use_touch] = (model, jax.jit(model.init)(_key(0), *batch))  # jitted: one compile, not one per op
    return models, batch


@pytest.fixture(scope="module")
def act():
    """{use_touch: (model, variables)} and a batch (obs, actions)."""
    obs, actions = _obs(()), _normal(B, ACT_TINY.chunk, ACTION_DIM)
    models = {}
    for use_touch in (False, True):
        model = ACT(dataclasses.replace(ACT_TINY, use_touch=use_touch))
        models[use_touch] = (model, jax.jit(model.init)(_key(1), obs))  # no actions; jitted: one compile
    return models, (obs, actions)


def test_dp_shapes_jit_vmap(dp):
    models, batch = dp
    for use_touch, (model, variables) in models.items():
        eps = model.apply(variables, *batch)
        assert eps.shape == (B, H, ACTION_DIM)
        cond = model.apply(variables, batch[0], method=DiffusionPolicy.encode)
        per_frame = DP_TINY.image_features + ACTION_DIM + (2 * DP_TINY.touch_features if use_touch else 0)
        assert cond.shape == (B, DP_TINY.obs_horizon * per_frame)
        assert _close(model.apply(variables, batch[1], batch[2], cond, method=DiffusionPolicy.denoise), eps)
        if use_touch:  # jitted (one compile: the touch model covers every path), per example under vmap
            single = jax.jit(jax.vmap(lambda *x: model.apply(variables, *x)))(*batch)
            assert _close(single, eps)  # the batch's answer: no statistic mixes samples


def test_dp_film_is_live(dp):
    """The UNet's output depends on the diffusion step and on the observation condition."""
    (model, variables), (obs, noisy, t) = dp[0][False], dp[1]
    eps = model.apply(variables, obs, noisy, t)
    assert not _close(model.apply(variables, obs, noisy, t + 1), eps)
    assert not _close(model.apply(variables, _with(obs, proprio=obs["proprio"] + 1.0), noisy, t), eps)
    assert not _close(model.apply(variables, _with(obs, image=1.0 - obs["image"]), noisy, t), eps)


def test_dp_touch(dp):
    """DP+T reads the touch features (and needs them); DP ignores them (and runs without them)."""
    models, (obs, noisy, t) = dp
    no_touch = {k: v for k, v in obs.items() if k != "touch"}
    for use_touch, (model, variables) in models.items():
        before, after = (model.apply(variables, _with(obs, touch=x), noisy, t) for x in (obs["touch"], -obs["touch"]))
        assert (not _close(before, after)) == use_touch
        if use_touch:
            with pytest.raises(ValueError, match="touch"):
                model.apply(variables, no_touch, noisy, t)
        else:
            assert _close(model.apply(variables, no_touch, noisy, t), before)


def test_act_shapes_jit_vmap(act):
    models, (obs, actions) = act
    chunk, z = ACT_TINY.chunk, ACT_TINY.latent_dim
    for use_touch, (model, variables) in models.items():
        pred, mu, logvar = model.apply(variables, obs, actions, rngs={"latent": _key(2)})
        assert pred.shape == (B, chunk, ACTION_DIM) and mu.shape == logvar.shape == (B, z)
        pred, mu, logvar = model.apply(variables, obs)
        assert pred.shape == (B, chunk, ACTION_DIM) and mu is None and logvar is None
        if use_touch:
            single, _, _ = jax.jit(jax.vmap(lambda o: model.apply(variables, o)))(obs)
            assert _close(single, pred)


def test_act_test_mode_is_deterministic(act):
    """At test (no actions: z = 0) with dropout off the rngs do not matter; with dropout on they do."""
    (model, variables), (obs, _) = act[0][False], act[1]

    def run(seed: int, deterministic: bool) -> jax.Array:
        rngs = {"dropout": _key(seed), "latent": _key(seed + 1)}
        return model.apply(variables, obs, deterministic=deterministic, rngs=rngs)[0]

    assert _close(run(0, True), run(7, True))
    assert _close(run(0, True), model.apply(variables, obs)[0])
    assert not _close(run(0, False), run(7, False))


def test_act_cvae_encoder_only_in_training(act):
    """Perturbing the CVAE encoder's weights moves training outputs only; padded actions are hidden from it."""
    (model, variables), (obs, actions) = act[0][False], act[1]
    params = variables["params"]
    moved = {"params": {**params, "vae": jax.tree_util.tree_map(lambda p: p + 0.5, params["vae"])}}
    train = lambda v, a, pad=None: model.apply(v, obs, a, pad, rngs={"latent": _key(3)})  # noqa: E731
    test = lambda v: model.apply(v, obs)[0]  # noqa: E731
    assert _close(test(moved), test(variables))
    assert not _close(train(moved, actions)[0], train(variables, actions)[0])
    is_pad = jnp.arange(ACT_TINY.chunk)[None].repeat(B, 0) >= 5
    _, mu, logvar = train(variables, actions, is_pad)
    _, mu2, logvar2 = train(variables, jnp.where(is_pad[..., None], 9.0, actions), is_pad)
    assert _close(mu, mu2) and _close(logvar, logvar2)


def test_act_touch(act):
    """ACT+T reads the touch features; ACT ignores them."""
    models, (obs, _) = act
    for use_touch, (model, variables) in models.items():
        before, after = (model.apply(variables, _with(obs, touch=x))[0] for x in (obs["touch"], -obs["touch"]))
        assert (not _close(before, after)) == use_touch


def _fit(loss_fn, params, steps: int, lr: float):
    """``steps`` adam steps on ``loss_fn(params, step)``; the first and last losses."""
    opt = optax.adam(lr)

    @jax.jit
    def run(params):
        def body(carry, step):
            p, s = carry
            loss, grads = jax.value_and_grad(loss_fn)(p, step)
            updates, s = opt.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), loss

        (params, _), losses = jax.lax.scan(body, (params, opt.init(params)), jnp.arange(steps))
        return params, losses

    params, losses = run(params)
    return params, float(losses[0]), float(losses[-1])


def test_dp_overfits_one_demo(dp):
    """The epsilon objective on one (obs, chunk) with a fixed set of (noise, timestep) pairs falls 10x."""
    (model, variables), (obs, _, _) = dp[0][False], dp[1]
    n = 8  # (noise, timestep) pairs, all of the first example's observation
    obs = _first(obs, n)
    chunk = _uniform(1, H, ACTION_DIM, low=-1.0)
    noise = _normal(n, H, ACTION_DIM)
    t = jnp.linspace(0, diffusion.NUM_TRAIN_STEPS - 1, n).astype(jnp.int32)
    noisy = diffusion.add_noise(jnp.repeat(chunk, n, 0), noise, t)

    def loss_fn(p, step):
        return diffusion.epsilon_loss(model.apply(p, obs, noisy, t), noise)

    _, first, last = _fit(loss_fn, variables, 300, 1e-3)
    assert last < first / 10, (first, last)


def test_act_overfits_one_demo(act):
    """ACT's objective (L1 + 10 KL) on one (obs, chunk); at test (z = 0) the chunk is within 0.05 L1.
    The variables come from an init without actions, so this also checks that init made the CVAE's."""
    (model, variables), (obs, _) = act[0][False], act[1]
    obs = _first(obs)
    chunk = _uniform(1, ACT_TINY.chunk, ACTION_DIM, low=-1.0)
    is_pad = jnp.zeros((1, ACT_TINY.chunk), bool)

    def loss_fn(p, step):
        # Dropout off: the test is whether the network can fit, not how a regulariser trades it off.
        rngs = {"latent": jax.random.fold_in(_key(4), step)}
        pred, mu, logvar = model.apply(p, obs, chunk, is_pad, rngs=rngs)
        return act_loss.l1_chunk_loss(pred, chunk, is_pad) + 10.0 * act_loss.kl_divergence(mu, logvar)

    params, _, _ = _fit(loss_fn, variables, 300, 1e-3)
    pred, _, _ = model.apply(params, obs)
    l1 = float(jnp.mean(jnp.abs(pred - chunk)))
    assert l1 < 0.05, l1
