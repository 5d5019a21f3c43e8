"""Objectives (paper IV-C/D) and the partial-fine-tuning optimiser."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from fgcltp_jax.models import text_minilm
from fgcltp_jax.train import losses, optim

# --------------------------------------------------------------------------------------------------
# float64 reference


def _ref_contrastive(a, b, logit_scale, same=None):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    logits = math.exp(logit_scale) * a @ b.T
    n = len(a)

    def one_way(lg, sm):
        total = 0.0
        for i in range(n):
            terms = [lg[i, j] for j in range(n) if j == i or sm is None or not sm[i, j]]
            m = max(terms)
            lse = m + math.log(sum(math.exp(t - m) for t in terms))
            total += lse - lg[i, i]
        return total / n

    same_t = None if same is None else np.asarray(same).T
    return one_way(logits, same), one_way(logits.T, same_t)


def _rand(key, shape):
    return np.array(jax.random.normal(jax.random.PRNGKey(key), shape), np.float32)


@pytest.mark.parametrize("scale", [0.0, losses.LOGIT_SCALE_INIT, losses.LOGIT_SCALE_MAX])
def test_contrastive_matches_reference(scale):
    a, b = _rand(0, (9, 16)), _rand(1, (9, 16))
    got = losses.contrastive_loss(a, b, scale)
    ref = _ref_contrastive(a, b, scale)
    np.testing.assert_allclose(np.array(got, np.float64), ref, atol=1e-5, rtol=1e-5)


def test_contrastive_with_mask_matches_reference():
    ids = np.array([0, 1, 0, 2, 1, 0, 3, 4])
    same = np.asarray(losses.same_text_matrix(ids))
    assert same.dtype == bool and same.diagonal().all() and same[0, 2] and not same[0, 1]
    a, b = _rand(2, (8, 12)), _rand(3, (8, 12))
    got = losses.contrastive_loss(a, b, losses.LOGIT_SCALE_INIT, same_text=same)
    ref = _ref_contrastive(a, b, losses.LOGIT_SCALE_INIT, same)
    np.testing.assert_allclose(np.array(got, np.float64), ref, atol=1e-5, rtol=1e-5)
    # the mask changes the value (duplicates exist)
    plain = losses.contrastive_loss(a, b, losses.LOGIT_SCALE_INIT)
    assert abs(float(plain[0]) - float(got[0])) > 1e-4


def test_mask_removes_duplicate_captions():
    tactile = _rand(4, (6, 10))
    text = _rand(5, (6, 10))
    text[3] = text[1]  # samples 1 and 3 carry the same caption -> identical text embeddings
    ids = np.array([0, 1, 2, 1, 3, 4])
    same = losses.same_text_matrix(ids)
    masked = losses.contrastive_loss(tactile, text, 2.0, same_text=same)
    plain = losses.contrastive_loss(tactile, text, 2.0)
    for m, p in zip(masked, plain):
        assert float(m) < float(p)
    np.testing.assert_allclose(np.array(masked, np.float64), _ref_contrastive(tactile, text, 2.0, np.asarray(same)), atol=1e-5)
    # with all-distinct captions the mask is a no-op
    eye = losses.same_text_matrix(np.arange(6))
    np.testing.assert_allclose(np.array(losses.contrastive_loss(tactile, text, 2.0, same_text=eye)), np.array(plain), atol=1e-7)


def test_contrastive_bf16_and_grad_finite():
    a, b = _rand(6, (8, 32)), _rand(7, (8, 32))
    ids = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    same = losses.same_text_matrix(ids)
    f32 = losses.contrastive_loss(a, b, 3.0, same_text=same)
    bf = losses.contrastive_loss(jnp.asarray(a, jnp.bfloat16), jnp.asarray(b, jnp.bfloat16), 3.0, same_text=same)
    assert all(x.dtype == jnp.float32 for x in bf)
    np.testing.assert_allclose(np.array(bf), np.array(f32), atol=5e-2)

    def f(a, b, s):
        la, lb = losses.contrastive_loss(a, b, s, same_text=same)
        return la + lb

    grads = jax.grad(f, argnums=(0, 1, 2))(jnp.asarray(a), jnp.asarray(b), jnp.float32(3.0))
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


def test_tri_modal_total_is_weighted_sum_and_mask_only_on_text_pairs():
    emb = {"tactile": _rand(8, (7, 8)), "text": _rand(9, (7, 8)), "image": _rand(10, (7, 8))}
    ids = np.array([0, 1, 0, 2, 2, 3, 4])
    same = losses.same_text_matrix(ids)
    weights = {("tactile", "text"): 1.0, ("tactile", "image"): 0.5, ("text", "image"): 0.25}
    total, m = losses.tri_modal_loss(emb, 2.5, weights=weights, same_text=same)
    expect = 0.0
    for (ka, kb), lam in weights.items():
        mask = np.asarray(same) if "text" in (ka, kb) else None
        lab, lba = _ref_contrastive(emb[ka], emb[kb], 2.5, mask)
        np.testing.assert_allclose(float(m[f"loss/{ka}_to_{kb}"]), lab, atol=1e-5)
        np.testing.assert_allclose(float(m[f"loss/{kb}_to_{ka}"]), lba, atol=1e-5)
        np.testing.assert_allclose(float(m[f"loss/{ka}_{kb}"]), 0.5 * (lab + lba), atol=1e-5)
        expect += lam / 2 * (lab + lba)
    np.testing.assert_allclose(float(total), expect, atol=1e-5)
    np.testing.assert_allclose(float(m["loss/align"]), float(total))
    np.testing.assert_allclose(float(m["temperature"]), math.exp(-2.5), rtol=1e-6)
    # the tactile-image pair ignores same_text
    ti = losses.contrastive_loss(emb["tactile"], emb["image"], 2.5)
    np.testing.assert_allclose(float(m["loss/tactile_image"]), float(0.5 * (ti[0] + ti[1])), atol=1e-6)
    # jit-able
    jt, _ = jax.jit(lambda e, s: losses.tri_modal_loss(e, s, weights=weights, same_text=same))(emb, 2.5)
    np.testing.assert_allclose(float(jt), float(total), atol=1e-6)


def test_retrieval_accuracy():
    x = _rand(11, (6, 16))
    emb = {"tactile": x, "text": 3.0 * x, "image": x + 0.0}
    w = dict(losses.DEFAULT_PAIR_WEIGHTS)
    _, m = losses.tri_modal_loss(emb, losses.LOGIT_SCALE_INIT, weights=w)
    for (ka, kb) in w:
        assert float(m[f"acc/{ka}_to_{kb}"]) == 1.0 and float(m[f"acc/{kb}_to_{ka}"]) == 1.0
    # duplicate captions (samples 1 and 3): tactile 1 retrieving text 3 still counts as a hit
    text = _rand(12, (6, 16))
    text[3] = text[1] + 1e-2 * _rand(13, (16,))
    tactile = text.copy()
    tactile[1] = text[3]
    assert int(np.argmax(tactile[1] @ text.T / np.linalg.norm(text, axis=1))) == 3
    same = losses.same_text_matrix(np.array([0, 1, 2, 1, 3, 4]))
    _, m = losses.tri_modal_loss({"tactile": tactile, "text": text}, 1.0, weights={("tactile", "text"): 1.0}, same_text=same)
    assert float(m["acc/tactile_to_text"]) == 1.0 and float(m["acc/text_to_tactile"]) == 1.0
    assert float(losses.retrieval_accuracy(tactile, text)) < 1.0  # without same_text it is a miss
    # a wrong retrieval is counted as a miss
    bad = np.roll(x, 1, axis=0)
    assert float(losses.retrieval_accuracy(x, bad)) == 0.0


def test_regression_loss_masks_invalid():
    pred = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], np.float32)
    target = np.array([[0.0, 2.0, np.nan], [1.0, np.nan, 4.0]], np.float32)
    valid = ~np.isnan(target)
    got = losses.regression_loss(pred, target, valid)
    np.testing.assert_allclose(float(got), (1.0 + 0.0 + 1.0 + 16.0) / 4, rtol=1e-6)
    g = jax.grad(lambda p: losses.regression_loss(p, target, valid))(jnp.asarray(pred))
    assert bool(jnp.all(jnp.isfinite(g))) and float(g[0, 2]) == 0.0 and float(g[1, 1]) == 0.0
    none = np.zeros_like(valid)
    assert float(losses.regression_loss(pred, target, none)) == 0.0
    assert bool(jnp.all(jax.grad(lambda p: losses.regression_loss(p, target, none))(jnp.asarray(pred)) == 0))
    assert float(losses.total_loss(2.0, 3.0, 0.5)) == 3.5


def test_logit_scale_clamp():
    assert losses.LOGIT_SCALE_INIT == pytest.approx(math.log(1 / 0.07))
    assert losses.LOGIT_SCALE_MAX == pytest.approx(math.log(100))
    np.testing.assert_allclose(np.asarray(losses.clamp_logit_scale(jnp.array([-1.0, 2.0, 10.0]))), [0.0, 2.0, math.log(100)], rtol=1e-6)


# --------------------------------------------------------------------------------------------------
# optimiser

_SMALL = text_minilm.MiniLMConfig(vocab_size=50, hidden_size=16, num_layers=2, num_heads=2, intermediate_size=32, max_position=16)


@functools.cache  # one init for the file: the tests read it, never change it
def _model_params():
    _, text = text_minilm.init_random(_SMALL)
    r = lambda k, s: jnp.asarray(_rand(k, s))  # noqa: E731
    return {
        "text": text,
        "point": {"conv_0": {"kernel": r(20, (3, 8)), "bias": jnp.zeros(8)}, "norm": {"scale": jnp.ones(8), "bias": jnp.zeros(8)}},
        "image": {"patch_embed": {"kernel": r(21, (4, 8)), "bias": jnp.zeros(8)}, "pos_embedding": r(22, (5, 8))},
        "proj_tactile": {"kernel": r(23, (8, 8))},
        "proj_text": {"kernel": r(24, (16, 8))},
        "proj_image": {"kernel": r(25, (8, 8))},
        "regression": {"dense_0": {"kernel": r(26, (8, 4)), "bias": jnp.zeros(4)}},
        "logit_scale": jnp.asarray(losses.LOGIT_SCALE_INIT, jnp.float32),
    }


def _paths(tree):
    return {optim.path_string(p): v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_default_frozen_rules_on_realistic_tree():
    params = _model_params()
    labels = _paths(optim.optimizer_labels(params))
    trainable = {k for k, v in labels.items() if v == optim.TRAIN}
    frozen = {k for k, v in labels.items() if v == optim.FROZEN}
    assert "text/word_embeddings/numeric" in trainable
    assert "text/word_embeddings/base" in frozen
    assert "text/layer_0/attention/query/kernel" in frozen and "text/embeddings_ln/scale" in frozen
    assert "text/position_embeddings/embedding" in frozen
    assert {k for k in trainable if k.startswith("text/")} == {"text/word_embeddings/numeric"}
    assert all(not k.startswith("text/") for k in trainable - {"text/word_embeddings/numeric"})
    assert {k for k in labels if not k.startswith("text/")} <= trainable  # every other tower trains
    assert "logit_scale" in trainable and "proj_text/kernel" in trainable
    # the CLIP tower's numeric table is trainable too; a non-text "numeric" is unaffected
    assert optim.param_labels({"text": {"token_embedding": {"numeric": 0, "base": 0}, "numeric_head": {"kernel": 0}}},
                              [(optim.TEXT_FROZEN_REGEX, "frozen")], "train") == \
        {"text": {"token_embedding": {"numeric": "train", "base": "frozen"}, "numeric_head": {"kernel": "frozen"}}}
    # counts
    mask = optim.trainable_mask(params)
    n_numeric = int(np.size(params["text"]["word_embeddings"]["numeric"]))
    n_text = optim.count_params(params["text"])
    assert optim.count_params(params) - optim.count_params(params, mask) == n_text - n_numeric


def test_default_decay_rules():
    d = _paths(optim.decay_mask(_model_params()))
    assert d["text/word_embeddings/numeric"] and d["point/conv_0/kernel"] and d["proj_text/kernel"]
    assert d["regression/dense_0/kernel"]
    assert not d["point/conv_0/bias"] and not d["point/norm/scale"] and not d["logit_scale"]
    assert not d["text/embeddings_ln/scale"] and not d["image/pos_embedding"]


def test_param_labels_first_match_wins():
    tree = {"a": {"kernel": 0, "bias": 0}, "b": {"kernel": 0}, "c": 0}
    rules = [(r"a/bias", "x"), (r"a/.*", "y"), (r".*kernel", "z")]
    assert optim.param_labels(tree, rules, "d") == {"a": {"kernel": "y", "bias": "x"}, "b": {"kernel": "z"}, "c": "d"}
    rules = [(r".*kernel", "z"), (r"a/.*", "y")]
    assert optim.param_labels(tree, rules, "d")["a"] == {"kernel": "z", "bias": "y"}
    # fullmatch: a partial match does not count
    assert optim.param_labels(tree, [(r"kernel", "z")], "d")["b"]["kernel"] == "d"


def _run_steps(params, config, steps=5, zero_grads=False, seed=0):
    tx = optim.make_optimizer(config, params)
    state = tx.init(params)
    key = jax.random.PRNGKey(seed)
    p = params
    for _ in range(steps):
        key, sub = jax.random.split(key)
        leaves, tdef = jax.tree_util.tree_flatten(p)
        ks = jax.random.split(sub, len(leaves))
        grads = jax.tree_util.tree_unflatten(
            tdef, [jnp.zeros_like(x) if zero_grads else jax.random.normal(k, jnp.shape(x)) for k, x in zip(ks, leaves)]
        )
        updates, state = tx.update(grads, state, p)
        p = optax.apply_updates(p, updates)
    return p


@pytest.mark.parametrize("flat", [False, True])
@pytest.mark.parametrize("wd", [0.0, 0.1])
def test_frozen_params_bit_identical(wd, flat):
    params = _model_params()
    cfg = optim.OptimizerConfig(schedule=optim.ScheduleConfig(peak_lr=1e-2, warmup_steps=1, total_steps=100), weight_decay=wd, flat=flat)
    new = _run_steps(params, cfg)
    mask = _paths(optim.trainable_mask(params, cfg))
    old, upd = _paths(params), _paths(new)
    for k in old:
        same = np.array_equal(np.asarray(old[k]), np.asarray(upd[k]))
        if mask[k]:
            assert not same, k
        else:
            assert same, k
    assert not np.array_equal(np.asarray(params["text"]["word_embeddings"]["numeric"]), np.asarray(new["text"]["word_embeddings"]["numeric"]))


@pytest.mark.parametrize("flat", [False, True])
def test_weight_decay_only_where_masked(flat):
    params = {"w": {"kernel": jnp.ones((3, 3))}, "w2": {"bias": jnp.ones(3)}, "text": {"layer_0": {"kernel": jnp.ones((2, 2))}}}
    cfg = optim.OptimizerConfig(schedule=optim.ScheduleConfig(peak_lr=0.1, warmup_steps=1, total_steps=1000), weight_decay=0.5, flat=flat)
    new = _run_steps(params, cfg, steps=4, zero_grads=True)
    assert float(jnp.max(new["w"]["kernel"])) < 1.0  # decayed with zero gradient
    assert np.array_equal(np.asarray(new["w2"]["bias"]), np.ones(3))  # no decay on biases
    assert np.array_equal(np.asarray(new["text"]["layer_0"]["kernel"]), np.ones((2, 2)))  # frozen, decay can't move it
    # with decay switched off nothing moves
    cfg0 = optim.OptimizerConfig(schedule=cfg.schedule, weight_decay=0.0, flat=flat)
    new0 = _run_steps(params, cfg0, steps=4, zero_grads=True)
    assert np.array_equal(np.asarray(new0["w"]["kernel"]), np.ones((3, 3)))
    # custom rules: decay nothing but the bias
    cfg2 = optim.OptimizerConfig(schedule=cfg.schedule, weight_decay=0.5, decay_rules=((r".*bias", "decay"),), frozen_rules=(), flat=flat)
    new2 = _run_steps(params, cfg2, steps=4, zero_grads=True)
    assert float(jnp.max(new2["w2"]["bias"])) < 1.0
    assert np.array_equal(np.asarray(new2["w"]["kernel"]), np.ones((3, 3)))


@pytest.mark.parametrize("clip", [None, 0.5, 1e3])
@pytest.mark.parametrize("traced", [False, True])
def test_the_flat_optimizer_moves_the_params_as_the_tree_one(clip, traced):
    """``OptimizerConfig.flat``: the same updates as optax's tree of transformations, clipped or not, with
    the numbers as constants or traced, over frozen, decayed and undecayed leaves; its state is a few vectors."""
    params = _model_params()
    cfg = optim.OptimizerConfig(schedule=optim.ScheduleConfig(peak_lr=1e-2, warmup_steps=2, total_steps=20, end_lr_ratio=0.1),
                                weight_decay=0.1, grad_clip_norm=clip)
    numbers = jnp.asarray(cfg.numbers()) if traced else None
    trees = {flat: optim.make_optimizer(dataclasses.replace(cfg, flat=flat), params, numbers) for flat in (False, True)}
    states = {flat: tx.init(params) for flat, tx in trees.items()}
    moved = {flat: params for flat in trees}
    leaves, tdef = jax.tree_util.tree_flatten(params)
    for i in range(6):  # gradients growing past the clipping norm
        keys = jax.random.split(jax.random.PRNGKey(i), len(leaves))
        grads = jax.tree_util.tree_unflatten(tdef, [(i + 1) * jax.random.normal(k, jnp.shape(x)) for k, x in zip(keys, leaves)])
        for flat, tx in trees.items():
            updates, states[flat] = tx.update(grads, states[flat], moved[flat])
            moved[flat] = optax.apply_updates(moved[flat], updates)
    a, b = _paths(moved[False]), _paths(moved[True])
    for k in a:
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=1e-5, atol=1e-7, err_msg=k)
    assert len(jax.tree.leaves(states[True])) == 5  # count, and two moments of each weight-decay group
    trainable = optim.count_params(params, optim.trainable_mask(params, cfg))
    assert sum(x.size for x in states[True].mu.values()) == trainable


def test_the_flat_optimizer_refuses_mixed_dtypes():
    params = {"a": {"kernel": jnp.ones((2, 2))}, "b": {"kernel": jnp.ones(2, jnp.bfloat16)}}
    with pytest.raises(ValueError, match="one dtype"):
        optim.make_optimizer(optim.OptimizerConfig(flat=True, frozen_rules=()), params).init(params)


def test_schedule_values():
    s = optim.ScheduleConfig(peak_lr=1e-3, warmup_steps=10, total_steps=110, end_lr_ratio=0.1).create()
    np.testing.assert_allclose(float(s(0)), 0.0, atol=1e-12)
    np.testing.assert_allclose(float(s(5)), 5e-4, rtol=1e-5)
    np.testing.assert_allclose(float(s(10)), 1e-3, rtol=1e-5)
    np.testing.assert_allclose(float(s(60)), 1e-4 + 0.5 * 9e-4, rtol=1e-5)
    np.testing.assert_allclose(float(s(35)), 1e-4 + 9e-4 * 0.5 * (1 + math.cos(math.pi * 0.25)), rtol=1e-5)
    np.testing.assert_allclose(float(s(110)), 1e-4, rtol=1e-5)
    np.testing.assert_allclose(float(s(500)), 1e-4, rtol=1e-5)
    with pytest.raises(ValueError):
        optim.ScheduleConfig(warmup_steps=10, total_steps=10)


@pytest.mark.parametrize("schedule", [optim.ScheduleConfig(), optim.ScheduleConfig(1e-3, 6, 10), optim.ScheduleConfig(2.5e-5, 1000, 20000, 0.1),
                                      optim.ScheduleConfig(1e-5, 0, 400, 1.0), optim.ScheduleConfig(1e-4, 0, 50)])
def test_the_schedule_as_numbers_is_optaxs_warmup_cosine(schedule):
    reference = optax.warmup_cosine_decay_schedule(0.0, schedule.peak_lr, schedule.warmup_steps, schedule.total_steps,
                                                   schedule.peak_lr * schedule.end_lr_ratio)
    counts = jnp.arange(schedule.total_steps + 20)
    ours = jax.jit(optim.warmup_cosine)(counts, jnp.asarray(schedule.numbers()))  # traced numbers
    np.testing.assert_allclose(ours, reference(counts), rtol=0, atol=1e-6 * schedule.peak_lr)
    np.testing.assert_allclose(schedule.create()(counts), reference(counts), rtol=0, atol=1e-6 * schedule.peak_lr)


def test_traced_optimizer_numbers_update_as_the_configs_and_compile_none_in():
    """The optimizer built with its numbers (schedule, AdamW's, the clipping norm) as an argument of the
    step moves the parameters as the config's constants do, and configs that differ only in numbers lower
    to one program (none of them is in it); clipping on or off is the program's own."""
    params = {"w": {"kernel": jnp.linspace(-1.0, 1.0, 12).reshape(4, 3)}, "b": {"bias": jnp.zeros(3)}}
    grads = {"w": {"kernel": jnp.full((4, 3), 0.3)}, "b": {"bias": jnp.asarray([2.0, -0.5, 1e-3])}}

    def three_steps(config, numbers):
        tx = optim.make_optimizer(config, params, numbers)
        state, p = tx.init(params), params
        for _ in range(3):
            updates, state = tx.update(grads, state, p)
            p = optax.apply_updates(p, updates)
        return p

    S = optim.ScheduleConfig
    configs = [optim.OptimizerConfig(schedule=S(peak_lr=1e-2, warmup_steps=2, total_steps=10)),
               optim.OptimizerConfig(schedule=S(3e-3, 1, 500), weight_decay=0.3, b1=0.8, b2=0.9, eps=1e-2, grad_clip_norm=0.5),
               optim.OptimizerConfig(schedule=S(1e-3, 0, 20), weight_decay=0.0, b1=0.95, b2=0.999, eps=1e-8, grad_clip_norm=10.0)]
    texts = set()
    for config in configs:
        plain = three_steps(config, None)
        traced = jax.jit(three_steps, static_argnums=0)
        numbers = jnp.asarray(config.numbers())
        moved = traced(config, numbers)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), moved, plain)
        # One program for every config of the same rules (the numbers' values are not in it).
        texts.add(traced.lower(configs[0], numbers).as_text())
    assert len(texts) == 1
    unclipped = dataclasses.replace(configs[0], grad_clip_norm=None)
    assert unclipped.numbers()[8] == 0.0 and len(configs[0].numbers()) == 9
    np.testing.assert_allclose(three_steps(unclipped, jnp.asarray(unclipped.numbers()))["b"]["bias"], three_steps(unclipped, None)["b"]["bias"], rtol=1e-5)
