"""Point / image encoders and heads: grouping against numpy references, shapes, order, scale, jit / vmap."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.models.fgcltp import ModelConfig
from fgcltp_jax.models.heads import ProjectionHead, RegressionHead
from fgcltp_jax.models.image_encoder import IMAGE_PRESETS, ImageEncoder, ImageEncoderConfig
from fgcltp_jax.models.point_encoder import (
    POINT_PRESETS,
    PointEncoder,
    PointEncoderConfig,
    farthest_point_sample,
    group_points,
    knn_group,
    max_pool,
)

N = 529


def _count(params) -> int:
    return sum(x.size for x in jax.tree_util.tree_leaves(params))


def _cloud(seed: int, n: int = N) -> np.ndarray:
    """A unified-like cloud: jittered 23 x 23 grid over [-1, 1]^2 with a Gaussian indentation in z."""
    r = np.random.default_rng(seed)
    g = np.linspace(-1.0, 1.0, 23)
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)[:n] + r.normal(0, 1e-3, (n, 2))
    cx, cy = r.uniform(-0.6, 0.6, 2)
    z = -r.uniform(0.02, 0.2) * np.exp(-((xy[:, 0] - cx) ** 2 + (xy[:, 1] - cy) ** 2) / 0.1) + r.normal(0, 1e-3, n)
    return np.concatenate([xy, z[:, None]], 1).astype(np.float32)


def _fps_numpy(points: np.ndarray, k: int) -> np.ndarray:
    xyz = points[:, :3].astype(np.float64)
    idx = [0]
    dist = np.full(len(xyz), np.inf)
    for _ in range(k - 1):
        dist = np.minimum(dist, ((xyz - xyz[idx[-1]]) ** 2).sum(-1))
        idx.append(int(np.argmax(dist)))
    return np.asarray(idx)


@pytest.fixture(scope="module")
def tiny():
    model = PointEncoder(POINT_PRESETS["tiny"])
    x = jnp.asarray(np.stack([_cloud(0), _cloud(1)]))
    return model, jax.jit(model.init)(jax.random.key(0), x), jax.jit(model.apply), x  # jitted: one compile, not one an op


# --- grouping ---------------------------------------------------------------------------------------


def test_fps_matches_numpy_loop():
    pts = np.random.default_rng(0).uniform(-1, 1, (60, 3)).astype(np.float32)
    idx = np.asarray(farthest_point_sample(jnp.asarray(pts), 20))
    assert idx.dtype == np.int32 and idx.shape == (20,)
    assert idx[0] == 0
    assert len(set(idx.tolist())) == 20
    np.testing.assert_array_equal(idx, _fps_numpy(pts, 20))
    # Small hand example on a line: 0 first, then the far end, then the middle.
    line = jnp.asarray([[0.0, 0, 0], [1.0, 0, 0], [4.0, 0, 0], [10.0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(farthest_point_sample(line, 3)), [0, 3, 2])


def test_fps_distinct_on_grid_cloud_and_rejects_too_many():
    idx = np.asarray(farthest_point_sample(jnp.asarray(_cloud(3)), 64))
    assert idx[0] == 0 and len(set(idx.tolist())) == 64
    with pytest.raises(ValueError):
        farthest_point_sample(jnp.zeros((5, 3)), 6)


def test_knn_group_is_true_k_nearest():
    r = np.random.default_rng(1)
    pts = r.uniform(-1, 1, (100, 6)).astype(np.float32)  # extra channels must not enter the distance
    centers = pts[[0, 7, 42], :3]
    idx = np.asarray(knn_group(jnp.asarray(pts), jnp.asarray(centers), 8))
    assert idx.shape == (3, 8) and idx.dtype == np.int32
    d = ((centers[:, None] - pts[None, :, :3]) ** 2).sum(-1)
    ref = np.argsort(d, axis=1, kind="stable")[:, :8]
    np.testing.assert_array_equal(idx, ref)  # nearest first, no ties in random data
    np.testing.assert_array_equal(idx[:, 0], [0, 7, 42])  # each centre is its own nearest point


def test_group_points_relative_xyz_extra_channels_kept():
    pts = np.concatenate([_cloud(2), np.random.default_rng(2).normal(size=(N, 3))], 1).astype(np.float32)
    groups, centers = group_points(jnp.asarray(pts), 16, 8)
    assert groups.shape == (16, 8, 6) and centers.shape == (16, 3)
    np.testing.assert_allclose(np.asarray(groups[:, 0, :3]), 0.0, atol=1e-7)  # centre is its own 1st nn
    idx = np.asarray(knn_group(jnp.asarray(pts), centers, 8))
    np.testing.assert_array_equal(np.asarray(groups[..., 3:]), pts[idx, 3:])
    np.testing.assert_allclose(np.asarray(groups[..., :3]), pts[idx, :3] - np.asarray(centers)[:, None], atol=1e-6)


def test_grouping_jit_and_vmap():
    x = jnp.asarray(np.stack([_cloud(4), _cloud(5)]))
    fps = jax.jit(jax.vmap(lambda p: farthest_point_sample(p, 32)))(x)
    for b in range(2):
        np.testing.assert_array_equal(np.asarray(fps[b]), np.asarray(farthest_point_sample(x[b], 32)))
    centers = jax.vmap(lambda p, i: p[i])(x, fps)
    knn = jax.jit(jax.vmap(lambda p, c: knn_group(p, c, 16)))(x, centers)
    assert knn.shape == (2, 32, 16)
    np.testing.assert_array_equal(np.asarray(knn[1]), np.asarray(knn_group(x[1], centers[1], 16)))


# --- point encoder ----------------------------------------------------------------------------------


def test_point_encoder_tiny_shape_and_channels(tiny):
    model, params, apply, x = tiny
    out = apply(params, x)
    assert out.shape == (2, 2 * POINT_PRESETS["tiny"].width) and out.dtype == jnp.float32
    assert np.isfinite(np.asarray(out)).all()
    cfg6 = PointEncoderConfig(num_groups=16, group_size=8, width=32, depth=1, heads=2, in_channels=6)
    x6 = jnp.concatenate([x, 0.1 * x], axis=-1)
    m6 = PointEncoder(cfg6)
    assert jax.eval_shape(lambda k: m6.apply(m6.init(k, x6), x6), jax.random.key(1)).shape == (2, 64)
    with pytest.raises(ValueError):
        model.apply(params, x6)  # wrong channel count


def test_point_encoder_deterministic_same_order(tiny):
    _, params, apply, x = tiny
    np.testing.assert_array_equal(np.asarray(apply(params, x)), np.asarray(apply(params, x)))


def test_point_encoder_order(tiny):
    """Honest order behaviour: invariant while point 0 stays first; moving point 0 changes the features."""
    _, params, apply, x = tiny
    ref = np.asarray(apply(params, x))
    r = np.random.default_rng(7)
    keep0 = np.concatenate([[0], 1 + r.permutation(N - 1)])
    np.testing.assert_allclose(np.asarray(apply(params, x[:, keep0])), ref, atol=1e-4)
    moved = r.permutation(N)
    assert moved[0] != 0
    delta = np.linalg.norm(np.asarray(apply(params, x[:, moved])) - ref, axis=-1)
    between = np.linalg.norm(ref[0] - ref[1])
    print(f"\n  permutation moving point 0: feature change {delta.mean():.3f} vs {between:.3f} between two clouds")
    assert (delta > 1e-3).all()  # NOT invariant: the FPS start (index 0) moved


def test_point_encoder_keeps_absolute_z(tiny):
    _, params, apply, x = tiny
    ref = np.asarray(apply(params, x))
    shifted = np.asarray(apply(params, x.at[..., 2].add(0.05)))
    assert np.abs(shifted - ref).max() > 1e-2  # no per-sample centring: depth reaches the features


def test_point_encoder_jit_vmap(tiny):
    model, params, apply, x = tiny
    single = jax.jit(jax.vmap(lambda p: model.apply(params, p[None])[0]))(x)
    np.testing.assert_allclose(np.asarray(single), np.asarray(apply(params, x)), atol=1e-5)


def test_max_pool_equals_jnp_max_and_its_gradient_without_ties():
    x = jnp.asarray(np.random.default_rng(3).normal(size=(4, 7, 5)).astype(np.float32))
    w = jnp.asarray(np.random.default_rng(4).normal(size=(4, 5)).astype(np.float32))
    for axis, keepdims in ((1, False), (-2, True), (0, False)):
        np.testing.assert_array_equal(np.asarray(max_pool(x, axis, keepdims)), np.asarray(x.max(axis=axis, keepdims=keepdims)))

        def loss(v, pool):
            return jnp.sum(jnp.sin(pool(v)) * (w if axis == 1 or axis == -2 else 1.0))

        ours = jax.jit(jax.grad(lambda v: loss(v, lambda u: max_pool(u, axis, keepdims))))(x)
        ref = jax.jit(jax.grad(lambda v: loss(v, lambda u: u.max(axis=axis, keepdims=keepdims))))(x)
        np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), rtol=1e-6, atol=0)
    batched = jax.vmap(jax.grad(lambda v: max_pool(v, 0).sum()))(x)  # per row: one-hot at each column's max
    np.testing.assert_array_equal(np.asarray(batched), np.asarray(x == x.max(axis=1, keepdims=True), np.float32))


def test_max_pool_gives_a_tie_to_the_first_maximum():
    x = jnp.asarray([[1.0, 3.0, 3.0, 0.0], [2.0, 2.0, 2.0, 2.0]])
    grad = np.asarray(jax.grad(lambda v: max_pool(v, 1).sum())(x))
    np.testing.assert_array_equal(grad, [[0, 1, 0, 0], [1, 0, 0, 0]])


def test_point_tower_gradients_are_finite_at_backend_optimisation_level_0(tiny):
    """Compiled at backend optimisation level 0, where ``jnp.max``'s derivative turned NaN by step 3 of a
    tiny pretraining run, the tower's gradients are finite and equal the default compile's."""
    model, params, _, x = tiny
    grad = jax.grad(lambda p: jnp.sum(model.apply(p, x) ** 2))
    fast = jax.jit(grad, compiler_options={"xla_backend_optimization_level": 0})(params)
    leaves = jax.tree.leaves(fast)
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-5), fast, jax.jit(grad)(params))


def test_point_encoder_base_preset_runs():
    cfg = POINT_PRESETS["base"]
    assert (cfg.num_groups, cfg.group_size, cfg.width, cfg.depth, cfg.heads) == (64, 32, 384, 12, 6)
    model = PointEncoder(cfg)
    x = jnp.asarray(np.stack([_cloud(8), _cloud(9)]))
    params = model.init(jax.random.key(0), x)
    apply = jax.jit(model.apply)
    apply(params, x).block_until_ready()
    t = time.perf_counter()
    out = apply(params, x).block_until_ready()
    dt = time.perf_counter() - t
    assert out.shape == (2, 768) and np.isfinite(np.asarray(out)).all()
    print(f"\n  base point encoder: {_count(params):,} params, forward B=2 x {N} points {dt * 1e3:.0f} ms")


# --- image encoder ----------------------------------------------------------------------------------


def test_image_encoder_shapes_and_base_count():
    cfg = IMAGE_PRESETS["tiny"]
    model = ImageEncoder(cfg)
    imgs = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (3, *cfg.image_size, 3)), jnp.float32)
    params = jax.jit(model.init)(jax.random.key(0), imgs)
    out = jax.jit(model.apply)(params, imgs)
    assert out.shape == (3, cfg.width) and np.isfinite(np.asarray(out)).all()
    assert params["params"]["pos_embed"].shape == (1, 1 + cfg.num_patches, cfg.width)
    base = IMAGE_PRESETS["base"]
    shapes = jax.eval_shape(ImageEncoder(base).init, jax.random.key(0), jnp.zeros((1, *base.image_size, 3)))
    print(f"\n  base image encoder: {_count(shapes):,} params, image {base.image_size}, patch {base.patch}")
    assert jax.eval_shape(ImageEncoder(base).apply, shapes, jnp.zeros((2, *base.image_size, 3))).shape == (2, 384)


def test_image_encoder_size_errors():
    with pytest.raises(ValueError, match="divisible"):
        ImageEncoderConfig(image_size=(120, 160), patch=16)
    cfg = IMAGE_PRESETS["tiny"]
    model = ImageEncoder(cfg)
    params = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, *cfg.image_size, 3)))  # the checks run while tracing
    with pytest.raises(ValueError, match="divisible"):
        jax.eval_shape(model.apply, params, jnp.zeros((1, 40, 32, 3)))
    with pytest.raises(ValueError):
        jax.eval_shape(model.apply, params, jnp.zeros((1, 48, 32, 3)))  # divisible but not the configured size


# --- heads ------------------------------------------------------------------------------------------


def test_heads():
    x = jnp.asarray(np.random.default_rng(0).normal(0, 10, (4, 768)), jnp.float32)
    for head in (ProjectionHead(512), ProjectionHead(512, hidden=1024)):
        p = head.init(jax.random.key(0), x)
        assert head.apply(p, x).shape == (4, 512)
    assert "bias" not in ProjectionHead(512).init(jax.random.key(0), x)["params"]["proj"]
    reg = RegressionHead(5)
    y = np.asarray(reg.apply(reg.init(jax.random.key(0), x), x))
    assert y.shape == (4, 5) and (y >= 0).all() and (y <= 1).all()


# --- transformer block options ----------------------------------------------------------------------


def test_attention_matches_references_and_bad_options_fail():
    from fgcltp_jax.models.transformer import attention, check_gelu

    r = np.random.default_rng(0)
    q, k, v = (jnp.asarray(r.normal(size=(3, 65, 6, 64)), jnp.float32) for _ in range(3))
    ours = np.asarray(attention(q, k, v))
    np.testing.assert_allclose(ours, np.asarray(jax.nn.dot_product_attention(q, k, v)), atol=1e-4)
    np.testing.assert_allclose(ours, np_attention(q, k, v), atol=1e-4)
    with pytest.raises(ValueError, match="gelu"):
        check_gelu("relu")
    with pytest.raises(ValueError, match="gelu"):
        PointEncoderConfig(gelu="relu")
    with pytest.raises(ValueError, match="gelu"):
        ImageEncoderConfig(gelu="swish")
    with pytest.raises(ValueError, match="attention"):
        PointEncoderConfig(attention="flash")
    with pytest.raises(ValueError, match="bf16"):
        ModelConfig(attention="cudnn")


def test_padded_attention_equals_unpadded_with_gradients():
    """The cuDNN form's padding (65 -> 72 tokens, padded keys masked by length, padded rows dropped),
    run through XLA's kernel here: the same outputs and input gradients as the plain form."""
    from fgcltp_jax.models.transformer import attention, padded_attention

    r = np.random.default_rng(2)
    q, k, v = (jnp.asarray(r.normal(size=(2, 3, 65, 4, 16)), jnp.float32) for _ in range(3))
    padded = lambda q, k, v: padded_attention(q, k, v, implementation="xla")  # noqa: E731
    np.testing.assert_allclose(np.asarray(padded(q, k, v)), np.asarray(attention(q, k, v)), atol=1e-5)
    loss = lambda f: lambda *a: jnp.sum(jnp.sin(f(*a)))  # noqa: E731
    for ours, plain in zip(jax.grad(loss(padded), (0, 1, 2))(q, k, v), jax.grad(loss(attention), (0, 1, 2))(q, k, v)):
        np.testing.assert_allclose(np.asarray(ours), np.asarray(plain), atol=1e-5)


def test_auto_attention_takes_cudnn_only_where_it_runs(monkeypatch):
    """``attention="auto"`` (the gpu-full preset's): cuDNN's kernel on a GPU for half-precision inputs, XLA's
    elsewhere; on this CPU an auto-attention model is the XLA model, parameters and outputs alike."""
    from fgcltp_jax.models.transformer import TransformerBlock, attention_kernel
    from fgcltp_jax.train.presets import PRETRAIN_PRESETS

    assert attention_kernel("auto", jnp.bfloat16, "gpu") == "cudnn"
    assert attention_kernel("auto", jnp.float16, "gpu") == "cudnn"
    assert attention_kernel("auto", jnp.float32, "gpu") == "xla"
    assert attention_kernel("auto", jnp.bfloat16, "cpu") == "xla"
    assert attention_kernel("auto", jnp.bfloat16, "tpu") == "xla"
    assert attention_kernel("cudnn", jnp.float32, "cpu") == "cudnn"  # named forms are kept (ModelConfig checks bf16)
    # With no backend named, where the traced program goes decides: a GPU machine's default backend, unless a
    # CPU device is in effect (its initialisation on the host CPU).
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert attention_kernel("auto", jnp.bfloat16) == "cudnn"
    with jax.default_device(jax.devices("cpu")[0]):
        assert attention_kernel("auto", jnp.bfloat16) == "xla"
    with jax.default_device("cpu"):
        assert attention_kernel("auto", jnp.bfloat16) == "xla"
    monkeypatch.undo()
    with pytest.raises(ValueError, match="attention"):
        attention_kernel("flash", jnp.bfloat16)
    assert PRETRAIN_PRESETS["gpu-full"].model.attention == "auto"
    ModelConfig(attention="auto")  # no bf16 needed: it falls back to XLA's

    x = jnp.asarray(np.random.default_rng(3).normal(size=(2, 65, 32)), jnp.bfloat16)
    blocks = {form: TransformerBlock(32, 4, dtype=jnp.bfloat16, attention=form) for form in ("xla", "auto")}
    params = blocks["xla"].init(jax.random.key(0), x)
    assert jax.tree.structure(params) == jax.tree.structure(blocks["auto"].init(jax.random.key(0), x))
    np.testing.assert_array_equal(np.asarray(blocks["auto"].apply(params, x), np.float32),
                                  np.asarray(blocks["xla"].apply(params, x), np.float32))


def test_block_qkv_layout_and_gelu_forms():
    from fgcltp_jax.models.transformer import TransformerBlock

    x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 9, 32)), jnp.float32)
    block = TransformerBlock(32, 4)
    params = block.init(jax.random.key(0), x)
    attn = params["params"]["attn"]
    assert set(attn) == {"qkv", "out"} and attn["qkv"]["kernel"].shape == (32, 96)
    # the fused projection is q | k | v along the output axis, heads inside each, as timm's qkv Linear
    p = params["params"]
    h = np.asarray(nn_layer_norm(x, p["ln1"]))
    qkv = h @ np.asarray(attn["qkv"]["kernel"]) + np.asarray(attn["qkv"]["bias"])
    q, k, v = (qkv[..., i * 32:(i + 1) * 32].reshape(2, 9, 4, 8) for i in range(3))
    a = np_attention(q, k, v).reshape(2, 9, 32) @ np.asarray(attn["out"]["kernel"]) + np.asarray(attn["out"]["bias"])
    y = np.asarray(x) + a
    hidden = np.asarray(nn_layer_norm(jnp.asarray(y), p["ln2"])) @ np.asarray(p["mlp"]["fc1"]["kernel"]) + np.asarray(p["mlp"]["fc1"]["bias"])
    from scipy.special import erf

    gelu = 0.5 * hidden * (1 + erf(hidden / np.sqrt(2)))
    expected = y + gelu @ np.asarray(p["mlp"]["fc2"]["kernel"]) + np.asarray(p["mlp"]["fc2"]["bias"])
    np.testing.assert_allclose(np.asarray(block.apply(params, x)), expected, atol=1e-4)
    tanh = np.asarray(TransformerBlock(32, 4, gelu="tanh").apply(params, x))
    assert 0 < np.abs(tanh - expected).max() < 1e-2  # a different, close function; same parameters


def np_attention(q, k, v):
    """float64 softmax(q k^T / sqrt(d)) v over (B, L, heads, head) arrays."""
    q, k, v = (np.asarray(t, np.float64) for t in (q, k, v))
    logits = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return np.einsum("bhqk,bkhd->bqhd", w, v)


def nn_layer_norm(x, p, eps=1e-6):
    x = np.asarray(x, np.float64)
    mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * np.asarray(p["scale"]) + np.asarray(p["bias"])


def test_tokenizer_split_product_equals_concatenation():
    from fgcltp_jax.models.point_encoder import ConcatDense

    r = np.random.default_rng(2)
    a, b = jnp.asarray(r.normal(size=(4, 5, 1, 6)), jnp.float32), jnp.asarray(r.normal(size=(4, 5, 7, 10)), jnp.float32)
    layer = ConcatDense(12)
    params = layer.init(jax.random.key(0), a, b)
    p = params["params"]
    assert p["kernel"].shape == (16, 12) and p["bias"].shape == (12,)
    p = {"kernel": p["kernel"], "bias": p["bias"] + 0.3}
    cat = np.concatenate([np.broadcast_to(np.asarray(a), (4, 5, 7, 6)), np.asarray(b)], -1)
    np.testing.assert_allclose(np.asarray(layer.apply({"params": p}, a, b)), cat @ np.asarray(p["kernel"]) + np.asarray(p["bias"]), atol=1e-5)
