"""The policy's pure math (flow matching, DDPM/DDIM and EMA, ACT's losses and temporal ensembling,
normalisers, LoRA) against direct numpy references."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.policy import act_loss, diffusion, flow, lora, normalize, temporal_ensemble


def _rng(seed=0):
    return np.random.default_rng(seed)


# ---------------------------------------------------------------------------------------------
# Flow matching


def test_flow_loss_and_interpolate_match_numpy():
    r = _rng()
    e, a, v = (r.normal(size=(4, 5, 3)).astype(np.float32) for _ in range(3))
    t = r.uniform(size=4).astype(np.float32)
    x_t, u = flow.interpolate(e, a, t)
    np.testing.assert_allclose(x_t, t[:, None, None] * e + (1 - t[:, None, None]) * a, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(u, e - a, rtol=1e-6)
    np.testing.assert_allclose(flow.flow_loss(v, e, a), np.mean((v - (e - a)) ** 2), rtol=1e-6)


def test_time_sampler_mean_and_floor():
    t = np.asarray(flow.sample_time(jax.random.PRNGKey(0), (1_000_000,)))
    assert abs(t.mean() - (1.5 / 2.5 * 0.999 + 0.001)) < 3e-3
    assert abs(t.mean() - 0.6004) < 3e-3
    assert t.min() >= 1e-3 and t.max() <= 1.0
    x = np.array([0.1, 0.3, 0.5, 0.7, 0.9])  # the whole law, not only its mean: Beta(1.5, 1) CDF x^1.5
    np.testing.assert_allclose([(t <= v).mean() for v in x], ((x - 1e-3) / 0.999) ** 1.5, atol=3e-3)


def test_euler_with_oracle_velocity_returns_data_and_visits_the_right_times():
    r = _rng(1)
    a = jnp.asarray(r.normal(size=(2, 4, 3)), jnp.float32)
    e = jnp.asarray(r.normal(size=(2, 4, 3)), jnp.float32)
    seen = []

    def velocity(x, t):
        jax.debug.callback(lambda tt: seen.append(np.asarray(tt).copy()), t, ordered=True)
        return (x - a) / t[:, None, None]

    x0 = jax.jit(lambda n: flow.euler_sample(velocity, n, steps=10))(e)
    jax.effects_barrier()
    np.testing.assert_allclose(x0, a, atol=1e-5)
    times = np.stack(seen)
    assert times.shape == (10, 2)
    np.testing.assert_array_equal(times[:, 0], times[:, 1])
    np.testing.assert_array_equal(times[:, 0], np.float32(np.arange(10, 0, -1)) / np.float32(10))


def test_posemb_sincos_matches_formula():
    t = np.array([0.0, 0.25, 1.0], np.float32)
    emb = np.asarray(flow.posemb_sincos(jnp.asarray(t), 8))
    period = 4e-3 * (4.0 / 4e-3) ** np.linspace(0, 1, 4)
    ang = t[:, None] * 2 * np.pi / period
    # Angles reach 2 pi / 4e-3 rad, so float32 carries them only to ~1e-4.
    np.testing.assert_allclose(emb, np.concatenate([np.sin(ang), np.cos(ang)], -1), atol=5e-4)


# ---------------------------------------------------------------------------------------------
# Diffusion Policy: DDPM schedule, DDIM, EMA


def _np_alphas_cumprod(T=100):
    f = lambda s: np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    i = np.arange(T)
    betas = np.minimum(1 - f((i + 1) / T) / f(i / T), 0.999)
    return betas, np.cumprod(1 - betas)


def test_ddpm_schedule_and_add_noise():
    betas, abar = _np_alphas_cumprod()
    np.testing.assert_allclose(diffusion.betas(), betas, rtol=1e-6)
    # float32 as diffusers: the last 1 - beta (beta capped at 0.999) loses digits to cancellation.
    np.testing.assert_allclose(diffusion.ALPHAS_CUMPROD, abar, rtol=5e-5)
    assert diffusion.betas().shape == (100,) and diffusion.betas().max() <= 0.999
    r = _rng(2)
    x0, n = r.uniform(-1, 1, (3, 4, 2)).astype(np.float32), r.normal(size=(3, 4, 2)).astype(np.float32)
    t = np.array([0, 50, 99])
    ref = np.sqrt(abar[t])[:, None, None] * x0 + np.sqrt(1 - abar[t])[:, None, None] * n
    np.testing.assert_allclose(diffusion.add_noise(x0, n, t), ref, rtol=1e-5, atol=1e-6)


def test_ddim_timesteps_and_one_step():
    np.testing.assert_array_equal(diffusion.ddim_timesteps(), np.arange(90, -1, -10))
    _, abar = _np_alphas_cumprod()
    r = _rng(3)
    x, eps = r.normal(size=(2, 4, 3)).astype(np.float32), r.normal(size=(2, 4, 3)).astype(np.float32)
    for t, prev_abar in [(50, abar[40]), (0, 1.0)]:
        x0 = np.clip((x - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t]), -1, 1)
        ref = np.sqrt(prev_abar) * x0 + np.sqrt(1 - prev_abar) * eps
        np.testing.assert_allclose(diffusion.ddim_step(x, eps, jnp.int32(t)), ref, rtol=1e-4, atol=1e-5)


def test_ddim_with_oracle_epsilon_returns_x0():
    r = _rng(4)
    x0 = jnp.asarray(r.uniform(-0.9, 0.9, (2, 6, 3)), jnp.float32)
    noise = jnp.asarray(r.normal(size=(2, 6, 3)), jnp.float32)
    abar = jnp.asarray(diffusion.ALPHAS_CUMPROD)
    seen = []

    def eps_fn(x, t):
        jax.debug.callback(lambda tt: seen.append(int(np.asarray(tt)[0])), t, ordered=True)
        a = abar[t][:, None, None]
        return (x - jnp.sqrt(a) * x0) / jnp.sqrt(1 - a)

    out = jax.jit(lambda n: diffusion.ddim_sample(eps_fn, n))(noise)
    jax.effects_barrier()
    np.testing.assert_allclose(out, x0, atol=1e-5)
    assert seen == list(range(90, -1, -10))


def test_ema_decay_and_update():
    for step in (1, 10, 1000):
        assert float(diffusion.ema_decay(step)) == pytest.approx(min(max(1 - step**-0.75, 0.0), 0.9999), rel=1e-6)
    assert float(diffusion.ema_decay(0)) == 0.0 and float(diffusion.ema_decay(10**9)) == pytest.approx(0.9999)
    ema, params = {"w": jnp.ones(3)}, {"w": jnp.zeros(3)}
    d = 1 - 10**-0.75
    np.testing.assert_allclose(diffusion.ema_update(ema, params, 10)["w"], np.full(3, d), rtol=1e-6)
    np.testing.assert_array_equal(diffusion.ema_update(ema, params, 0)["w"], params["w"])  # first update copies


# ---------------------------------------------------------------------------------------------
# ACT: KL, padded L1, temporal ensembling


def test_kl_matches_numpy_and_monte_carlo():
    r = _rng(5)
    mu = r.normal(scale=0.8, size=(3, 4)).astype(np.float32)
    logvar = r.normal(scale=0.5, size=(3, 4)).astype(np.float32)
    kl = float(act_loss.kl_divergence(jnp.asarray(mu), jnp.asarray(logvar)))
    ref = np.mean(np.sum(-(1 + logvar - mu**2 - np.exp(logvar)) / 2, -1))
    assert kl == pytest.approx(ref, rel=1e-6)
    # E_q[log q(z) - log p(z)] with z ~ q = N(mu, exp(logvar)), p = N(0, I).
    std = np.exp(logvar / 2)
    eps = r.normal(size=(100_000,) + mu.shape)
    z = mu + std * eps
    log_ratio = np.sum(-0.5 * eps**2 - np.log(std) + 0.5 * z**2, -1)  # (S, B)
    assert kl == pytest.approx(log_ratio.mean(0).mean(), rel=0.01)
    assert float(act_loss.kl_divergence(jnp.zeros((2, 4)), jnp.zeros((2, 4)))) == 0.0


def test_l1_ignores_padded_targets():
    r = _rng(6)
    pred, target = r.normal(size=(2, 5, 3)).astype(np.float32), r.normal(size=(2, 5, 3)).astype(np.float32)
    is_pad = np.zeros((2, 5), bool)
    is_pad[0, 3:] = True
    is_pad[1, 4:] = True
    loss = float(act_loss.l1_chunk_loss(pred, target, is_pad))
    assert loss == pytest.approx(np.abs(pred - target)[~is_pad].mean(), rel=1e-6)
    changed = target.copy()
    changed[is_pad] = 1e6
    assert float(act_loss.l1_chunk_loss(pred, changed, is_pad)) == loss
    changed[is_pad] = np.nan
    assert float(act_loss.l1_chunk_loss(pred, changed, is_pad)) == loss


def _act_buffer_ensemble(chunks, k):
    """ACT's algorithm: all chunks in a (T, T+H, D) buffer, the oldest prediction first."""
    steps, batch, H, D = chunks.shape
    buf = np.zeros((steps, steps + H, batch, D))
    out = []
    for t in range(steps):
        buf[t, t : t + H] = np.moveaxis(chunks[t], 1, 0)
        preds = buf[max(0, t - H + 1) : t + 1, t]  # (n, B, D), oldest first
        w = np.exp(-k * np.arange(len(preds)))
        out.append(np.einsum("n,nbd->bd", w / w.sum(), preds))
    return np.stack(out)


@pytest.mark.parametrize("k", [temporal_ensemble.ACT_K, 0.5])
def test_running_ensemble_equals_act_buffer(k):
    batch, H, D, steps = 2, 8, 3, 30
    chunks = _rng(7).normal(size=(steps, batch, H, D)).astype(np.float32)
    step = jax.jit(lambda s, c: temporal_ensemble.ensemble_step(s, c, k))
    state, got = temporal_ensemble.ensemble_init(batch, H, D), []
    for c in chunks:
        state, action = step(state, jnp.asarray(c))
        got.append(np.asarray(action))
    np.testing.assert_allclose(np.stack(got), _act_buffer_ensemble(chunks.astype(np.float64), k), rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Normalisers


@pytest.mark.parametrize("kind", normalize.KINDS)
def test_normalizer_round_trip_with_constant_grip(kind):
    r = _rng(8)
    data = np.concatenate([r.normal(2.0, 3.0, (500, 3)), np.full((500, 1), 0.04)], axis=1)
    norm = normalize.fit(data, kind)
    back = normalize.Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_array_equal(back.offset, norm.offset)
    np.testing.assert_array_equal(back.scale, norm.scale)
    z = back.encode(data.astype(np.float32))
    assert np.isfinite(z).all()
    np.testing.assert_array_equal(z[:, 3], 0.0)  # the constant dim codes to 0 ...
    np.testing.assert_allclose(back.decode(z), data, rtol=1e-5, atol=1e-5)  # ... and decodes to it
    np.testing.assert_allclose(back.decode(np.zeros(4, np.float32))[3], 0.04, rtol=1e-6)
    if kind == "minmax":
        np.testing.assert_allclose([z[:, :3].min(), z[:, :3].max()], [-1, 1], atol=1e-6)
    if kind == "quantile":
        q = np.quantile(z[:, :3], [0.01, 0.99], axis=0)
        np.testing.assert_allclose(q, [[-1] * 3, [1] * 3], atol=1e-5)
    if kind == "meanstd":
        np.testing.assert_allclose(z[:, :3].mean(0), 0, atol=1e-5)
        np.testing.assert_allclose(z[:, :3].std(0, ddof=1), 1, atol=1e-5)
    jitted = jax.jit(back.encode)(jnp.asarray(data, jnp.float32))
    np.testing.assert_allclose(jitted, z, rtol=1e-6, atol=1e-6)


def test_normalizer_rejects_nan_and_clamps_std():
    data = np.zeros((10, 2))
    data[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        normalize.fit(data, "quantile")
    tiny = np.stack([np.linspace(0, 1e-4, 50), np.linspace(0, 1, 50)], 1)
    assert normalize.fit(tiny, "meanstd").scale[0] == np.float32(1e-2)


# ---------------------------------------------------------------------------------------------
# LoRA


def _fake_minilm(r, hidden=384, inter=1536, layers=6):
    def dense(i, o):
        return {"kernel": r.normal(size=(i, o)).astype(np.float32), "bias": r.normal(size=(o,)).astype(np.float32)}

    params = {"word_embeddings": {"embedding": r.normal(size=(10, hidden)).astype(np.float32)}}
    for i in range(layers):
        params[f"layer_{i}"] = {
            "attention": {n: dense(hidden, hidden) for n in ("query", "key", "value", "output")},
            "attention_ln": {"scale": np.ones(hidden, np.float32), "bias": np.zeros(hidden, np.float32)},
            "intermediate": dense(hidden, inter),
            "output": dense(inter, hidden),
            "output_ln": {"scale": np.ones(hidden, np.float32), "bias": np.zeros(hidden, np.float32)},
        }
    return {"text": params}


def test_lora_count_on_minilm_l6():
    params = _fake_minilm(_rng(9))
    adapters = lora.init(jax.random.PRNGKey(0), params, rank=16)
    assert len(adapters) == 6 * 6
    assert lora.count(adapters) == 663_552
    assert "text/layer_0/attention/output/kernel" in adapters and "text/layer_5/output/kernel" in adapters
    a, b = adapters["text/layer_0/intermediate/kernel"]
    assert a.shape == (384, 16) and b.shape == (16, 1536) and not np.any(b)
    assert abs(float(jnp.std(a)) - lora.INIT_STD) < 1e-3


def _at(tree, keys):
    for k in keys:
        tree = tree[k]
    return tree


def test_lora_merge():
    params = _fake_minilm(_rng(10), hidden=8, inter=16, layers=2)
    adapters = lora.init(jax.random.PRNGKey(1), params, rank=4)
    merged = lora.merge(params, adapters, alpha=8.0, rank=4)  # B = 0: bitwise the backbone
    for x, y in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(merged)):
        np.testing.assert_array_equal(np.asarray(y), x)
    r = _rng(11)
    adapters = {p: (a, jnp.asarray(r.normal(size=b.shape), jnp.float32)) for p, (a, b) in adapters.items()}
    merged = jax.jit(lambda p, l: lora.merge(p, l, alpha=8.0, rank=4))(params, adapters)
    for path, (a, b) in adapters.items():
        keys = path.split("/")
        ref = _at(params, keys).astype(np.float64) + 2.0 * np.asarray(a, np.float64) @ np.asarray(b, np.float64)
        np.testing.assert_allclose(_at(merged, keys), ref, rtol=1e-5, atol=1e-6)
    bias = ("text", "layer_1", "intermediate", "bias")
    np.testing.assert_array_equal(_at(merged, bias), _at(params, bias))
    with pytest.raises(ValueError, match="rank"):
        lora.merge(params, adapters, alpha=8.0, rank=2)
    with pytest.raises(ValueError, match="fullmatches"):
        lora.init(jax.random.PRNGKey(0), params, rank=4, targets=(r"layer_\d+/query/kernel",))
