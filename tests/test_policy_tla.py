"""3D-TLA: depth encoder, openpi's attention mask, MiniLM-compatible backbone, cached sampling, overfit.

Every model call goes through a few module-level jitted functions at fixed shapes, so each compiles
once for the file; shape-only checks use ``jax.eval_shape`` and compile nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from fgcltp_jax.models import text_minilm as tm
from fgcltp_jax.policy import backbone as bb
from fgcltp_jax.policy import flow, tla, vision
from fgcltp_jax.train import optim

CONFIG = tla.TLAConfig.tiny()
MODEL = tla.TLA(CONFIG)
BATCH = 2


def _shapes(tree):
    return jax.tree_util.tree_map(lambda a: tuple(a.shape), tree)


def _obs(seed: int, batch: int = BATCH, config: tla.TLAConfig = CONFIG) -> dict:
    """Random observations; row b keeps its first 3 + b instruction tokens, the rest is padding."""
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    length = config.instruction_length
    mask = (jnp.arange(length)[None] < 3 + jnp.arange(batch)[:, None]).astype(jnp.int32)
    return {
        "instruction_ids": jax.random.randint(k[0], (batch, length), 1, config.vocab_size) * mask,
        "instruction_mask": mask,
        "image": jax.random.uniform(k[1], (batch, config.image_size, config.image_size)),
        "touch": jax.random.normal(k[2], (batch, 2, config.touch_dim)),
        "proprio": jax.random.normal(k[3], (batch, config.proprio_dim)),
    }


def _chunk(seed: int, batch: int = BATCH) -> jax.Array:
    return jax.random.normal(jax.random.PRNGKey(seed), (batch, CONFIG.horizon, CONFIG.action_dim))


@jax.jit
def _joint(p, obs, x, t):
    """One joint forward: (prefix outputs (B, P, W), prefix mask (B, P), v (B, H, A))."""

    def fn(mod, obs, x, t):
        prefix, mask = mod.embed_prefix(obs)
        out, v = mod.transformer(prefix, mask, x, t)
        return out, mask, v

    return MODEL.apply({"params": p}, obs, x, t, method=fn)


@jax.jit
def _cached(p, obs, x, t):
    """v (B, H, A) from the prefix cache, as sampling computes it."""
    cache = MODEL.apply({"params": p}, obs, method=tla.TLA.prefix_cache)
    return MODEL.apply({"params": p}, cache, x, t, method=tla.TLA.suffix_velocity), cache


_sample = jax.jit(MODEL.sample)


@pytest.fixture(scope="module")
def params():
    return jax.jit(MODEL.init_params)(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def busy_params(params):
    """Init params plus noise: zero-init adaLN gates would otherwise hide the suffix's attention."""
    rng = np.random.default_rng(1)  # numpy: no compile per leaf shape
    return jax.tree_util.tree_map(lambda x: x + 0.1 * rng.standard_normal(x.shape, np.float32), params)


def test_depth_encoder_shapes_and_preprocessing():
    image = jax.random.uniform(jax.random.PRNGKey(0), (3, 2, 16, 16))
    x = np.asarray(vision.preprocess_depth(image))
    assert x.shape == (3, 2, 16, 16, 1) and x.min() >= -1.0 and x.max() <= 1.0
    levels = (x + 1) / 2 * vision.DEPTH_LEVELS
    np.testing.assert_allclose(levels, np.round(levels), atol=1e-4)  # 8-bit levels, as the demos store
    enc = vision.DepthEncoder(width=24)
    key = jax.random.PRNGKey(0)
    fmap_params = jax.eval_shape(enc.init, key, image)["params"]
    assert "head" not in fmap_params  # the baselines' feature-map path creates no token head
    assert jax.eval_shape(enc.apply, {"params": fmap_params}, image).shape == (3, 2, 8, 8, 128)
    tokens = lambda v, img: enc.apply(v, img, method=vision.DepthEncoder.tokens)  # noqa: E731
    tok_params = jax.eval_shape(lambda k, img: enc.init(k, img, method=vision.DepthEncoder.tokens), key, image)
    assert jax.eval_shape(tokens, tok_params, image).shape == (3, 2, 64, 24)


def test_make_attn_mask_openpi_examples():
    n = np.arange(6)
    causal = bb.make_attn_mask(jnp.ones((1, 6), bool), jnp.array([[1, 1, 1, 1, 1, 1]]))[0]
    np.testing.assert_array_equal(causal, np.tril(np.ones((6, 6), bool)))
    prefix_lm = bb.make_attn_mask(jnp.ones((1, 6), bool), jnp.array([[0, 0, 0, 1, 1, 1]]))[0]
    np.testing.assert_array_equal(prefix_lm, (n[None] < 3) | (n[None] <= n[:, None]))
    blocks = bb.make_attn_mask(jnp.ones((1, 10), bool), jnp.array([[1, 0, 1, 0, 1, 0, 0, 1, 0, 0]]))[0]
    block = np.array([0, 0, 1, 1, 2, 2, 2, 3, 3, 3])
    np.testing.assert_array_equal(blocks, block[None] <= block[:, None])
    padded = np.asarray(bb.make_attn_mask(jnp.array([[1, 1, 0, 1]], bool), jnp.zeros(4, bool))[0])
    assert not padded[:, 2].any() and not padded[2].any() and padded[np.ix_([0, 1, 3], [0, 1, 3])].all()
    np.testing.assert_array_equal(bb.suffix_ar_mask(3, 2), [0, 0, 0, 1, 0])


def test_backbone_takes_minilm_weights(params, busy_params):
    minilm = jax.eval_shape(lambda: tm.init_random(CONFIG.text)[1])
    embed, layers = bb.split_minilm(minilm)
    assert _shapes(params["transformer"]["backbone"]) == _shapes(layers)
    assert _shapes(params["language"]) == _shapes(embed)
    assert _shapes(jax.eval_shape(tla.with_minilm, params, minilm)) == _shapes(params)
    # Our embedding block + split layers over MiniLMEncoder's params = its hidden states at valid tokens.
    mp = {**busy_params["language"], **busy_params["transformer"]["backbone"]}
    obs = _obs(0)
    ids, mask = obs["instruction_ids"], obs["instruction_mask"]
    encoder = tm.MiniLMEncoder(CONFIG.text)
    _, hidden = jax.jit(lambda p: encoder.apply({"params": p}, ids, mask, return_hidden=True))(mp)

    @jax.jit
    def ours(p):
        x = bb.MiniLMEmbed(CONFIG.text).apply({"params": bb.split_minilm(p)[0]}, ids)
        return bb.MiniLMBackbone(CONFIG.text).apply({"params": bb.split_minilm(p)[1]}, x, mask > 0)

    valid = np.asarray(mask, bool)
    np.testing.assert_allclose(np.asarray(ours(mp))[valid], np.asarray(hidden)[valid], atol=1e-5)


def test_frozen_rules_freeze_the_embedding_block_and_the_backbone(params):
    labels = optim.optimizer_labels(params, optim.OptimizerConfig(frozen_rules=tla.FROZEN_RULES))
    assert set(jax.tree_util.tree_leaves(labels["language"])) == {optim.FROZEN}
    assert set(jax.tree_util.tree_leaves(labels["transformer"]["backbone"])) == {optim.FROZEN}
    assert set(jax.tree_util.tree_leaves(labels["transformer"]["expert"])) == {optim.TRAIN}
    rest = {k: v for k, v in labels.items() if k not in ("language", "transformer")}
    assert set(jax.tree_util.tree_leaves(rest)) == {optim.TRAIN}


def test_prefix_blind_to_suffix(busy_params):
    obs = _obs(1)
    out_a, mask, v_a = _joint(busy_params, obs, _chunk(0), jnp.array([0.2, 0.7]))
    out_b, _, v_b = _joint(busy_params, obs, _chunk(1), jnp.array([0.9, 0.1]))
    valid = np.asarray(mask)
    np.testing.assert_array_equal(np.asarray(out_a)[valid], np.asarray(out_b)[valid])
    assert not np.allclose(v_a, v_b)


def test_language_padding_is_masked(busy_params):
    obs = _obs(2)
    other = dict(obs, instruction_ids=jnp.where(obs["instruction_mask"] > 0, obs["instruction_ids"], 7))
    x, t = _chunk(2), jnp.array([0.4, 0.6])
    out_a, mask, v_a = _joint(busy_params, obs, x, t)
    out_b, _, v_b = _joint(busy_params, other, x, t)
    valid = np.asarray(mask)
    np.testing.assert_allclose(np.asarray(out_a)[valid], np.asarray(out_b)[valid], atol=1e-6)
    np.testing.assert_allclose(v_a, v_b, atol=1e-6)
    real = dict(obs, instruction_ids=obs["instruction_ids"].at[:, 0].add(1))  # a real token does matter
    assert not np.allclose(_joint(busy_params, real, x, t)[2], v_a)


def test_cached_velocity_and_sampling_match_joint_forward(busy_params):
    obs, x, t = _obs(3), _chunk(3), jnp.array([0.35, 0.8])
    joint = _joint(busy_params, obs, x, t)[2]
    cached, cache = _cached(busy_params, obs, x, t)
    assert cache.k.shape == (CONFIG.layers, BATCH, CONFIG.prefix_len, CONFIG.heads, CONFIG.width // CONFIG.heads)
    np.testing.assert_allclose(cached, joint, atol=1e-5)
    # Sampling = 10 Euler steps of the joint forward from t = 1 to t = 0.
    reference = x
    for i in range(CONFIG.sample_steps):
        t_i = jnp.full((BATCH,), 1.0 - i / CONFIG.sample_steps)
        reference = reference - _joint(busy_params, obs, reference, t_i)[2] / CONFIG.sample_steps
    np.testing.assert_allclose(_sample(busy_params, obs, x), reference, atol=1e-5)


def test_adaln_zero_expert_blocks_are_identity_at_init(params):
    x = jax.random.normal(jax.random.PRNGKey(4), (BATCH, CONFIG.horizon, CONFIG.width))
    c = jax.random.normal(jax.random.PRNGKey(5), (BATCH, CONFIG.width))
    mask = jnp.ones((BATCH, CONFIG.horizon, CONFIG.horizon), bool)
    block = lambda mod, x, c: mod.post(x, bb.attention(*mod.qkv(x, c), mask), c)  # noqa: E731
    run = jax.jit(lambda p: bb.ExpertLayer(CONFIG.expert).apply({"params": p}, x, c, method=block))
    for i in range(CONFIG.layers):
        np.testing.assert_array_equal(run(params["transformer"]["expert"][f"layer_{i}"]), x)


def test_jit_vmap_over_worlds(busy_params):
    obs, noise = _obs(5), _chunk(5)

    def one_world(o, n):  # a scene's policy sees one world's unbatched observation
        return MODEL.sample(busy_params, jax.tree_util.tree_map(lambda a: a[None], o), n[None])[0]

    worlds = jax.jit(jax.vmap(one_world))(obs, noise)
    assert worlds.shape == noise.shape and np.isfinite(worlds).all()
    np.testing.assert_allclose(worlds, _sample(busy_params, obs, noise), atol=1e-5)


def test_without_touch_removes_its_tokens():
    config = tla.TLAConfig.tiny(use_touch=False)
    model = tla.TLA(config)
    p = jax.eval_shape(model.init_params, jax.random.PRNGKey(0))
    assert "touch" not in p and config.prefix_len == CONFIG.prefix_len - tla.NUM_PADS
    obs = {k: v for k, v in _obs(6, config=config).items() if k != "touch"}
    cache = jax.eval_shape(lambda p, o: model.apply({"params": p}, o, method=tla.TLA.prefix_cache), p, obs)
    assert cache.mask.shape == (BATCH, config.prefix_len)
    assert jax.eval_shape(model.sample, p, obs, _chunk(6)).shape == (BATCH, config.horizon, config.action_dim)


def test_overfits_one_chunk(params):
    obs = jax.tree_util.tree_map(lambda a: a[:1], _obs(7))
    chunk = jax.random.uniform(jax.random.PRNGKey(8), (1, CONFIG.horizon, CONFIG.action_dim), minval=-1, maxval=1)
    batch, steps = 128, 400
    opt = optax.adam(optax.cosine_decay_schedule(3e-2, steps))

    def velocity(mod, obs, x_t, t):
        # Every row has the same observation: its prefix K, V once, broadcast over the rows (the
        # same function as the joint forward, as the cached-velocity test checks).
        cache = mod.prefix_cache(obs)
        rows = lambda a, axis: jnp.broadcast_to(a, a.shape[:axis] + (batch,) + a.shape[axis + 1:])  # noqa: E731
        return mod.suffix_velocity(bb.PrefixCache(rows(cache.k, 1), rows(cache.v, 1), rows(cache.mask, 0)), x_t, t)

    def step(carry, key):
        p, state = carry
        k_noise, k_time = jax.random.split(key)
        noise = jax.random.normal(k_noise, (batch,) + chunk.shape[1:])
        t = flow.sample_time(k_time, (batch,))
        x_t, _ = flow.interpolate(noise, chunk, t)
        loss_fn = lambda p: flow.flow_loss(MODEL.apply({"params": p}, obs, x_t, t, method=velocity), noise, chunk)  # noqa: E731
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, state = opt.update(grads, state, p)
        return (optax.apply_updates(p, updates), state), loss

    @jax.jit
    def train(p):
        (p, _), losses = jax.lax.scan(step, (p, opt.init(p)), jax.random.split(jax.random.PRNGKey(9), steps))
        return p, losses

    trained, losses = train(params)
    two = jax.tree_util.tree_map(lambda a: jnp.repeat(a, BATCH, axis=0), obs)
    samples = jnp.concatenate([_sample(trained, two, _chunk(10 + i)) for i in range(4)])  # 8 noises
    err = float(jnp.abs(samples - chunk).max())
    assert err < 0.05, (err, float(losses[-20:].mean()))
