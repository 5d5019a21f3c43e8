"""CLIP text tower (models.text_clip) and its HF / open_clip weight converter (models.clip_convert)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.models import text_clip
from fgcltp_jax.models.clip_convert import (
    convert_clip_text_state_dict,
    detect_scheme,
    infer_clip_text_config,
    init_numeric_from_words,
    load_clip_text,
)
from fgcltp_jax.models.text_clip import CLIPTextConfig, CLIPTextTransformer

CFG = text_clip.tiny()
EOT = CFG.eos_token_id  # 99
SOT = 98


def _ids(rows, length=CFG.max_position, pad=0):
    out = np.full((len(rows), length), pad, dtype=np.int32)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return jnp.asarray(out)


def _apply(params, ids, cfg=CFG, mask=None):
    return CLIPTextTransformer(cfg).apply({"params": params}, ids, mask)


@pytest.fixture(scope="module")
def params():
    return text_clip.init_params(CFG, 0)


def test_config_presets():
    b32 = text_clip.vit_b_32_text()
    assert (b32.vocab_size, b32.hidden_size, b32.num_layers, b32.num_heads) == (49408, 512, 12, 8)
    assert (b32.intermediate_size, b32.max_position, b32.eos_token_id, b32.projection_dim) == (2048, 77, 49407, 512)
    assert b32.hidden_act == "quick_gelu" and b32.layer_norm_eps == 1e-5
    assert b32.num_numeric == len(numeric_tokens.all_tokens())
    assert b32.numeric_id(0) == 49408
    with pytest.raises(ValueError):
        CLIPTextConfig(hidden_act="relu")


def test_shapes_and_param_tree(params):
    ids = _ids([[SOT, 5, 6, EOT], [SOT, 7, EOT]])
    out = _apply(params, ids)
    assert out.last_hidden_state.shape == (2, CFG.max_position, CFG.hidden_size)
    assert out.pooler_output.shape == (2, CFG.hidden_size)
    assert out.text_embeds.shape == (2, CFG.projection_dim)
    emb = params["token_embedding"]
    assert emb["base"].shape == (CFG.vocab_size, CFG.hidden_size)
    assert emb["numeric"].shape == (CFG.num_numeric, CFG.hidden_size)
    assert params["text_projection"]["kernel"].shape == (CFG.hidden_size, CFG.projection_dim)
    assert "bias" not in params["text_projection"]
    # shorter sequences are fine; no projection -> text_embeds None
    cfg = dataclasses.replace(CFG, projection_dim=None)
    out2 = jax.eval_shape(lambda: _apply(text_clip.init_params(cfg, 1), ids[:, :6], cfg))  # shapes alone
    assert out2.text_embeds is None and out2.last_hidden_state.shape == (2, 6, CFG.hidden_size)


def test_pooled_is_hidden_state_at_eot(params):
    ids = _ids([[SOT, 5, 6, EOT], [SOT, 7, EOT]])
    out = _apply(params, ids)
    np.testing.assert_array_equal(np.asarray(out.pool_positions), [3, 2])
    np.testing.assert_array_equal(out.pooler_output[0], out.last_hidden_state[0, 3])
    np.testing.assert_array_equal(out.pooler_output[1], out.last_hidden_state[1, 2])
    kernel = params["text_projection"]["kernel"]
    np.testing.assert_allclose(out.text_embeds, out.pooler_output @ kernel, rtol=1e-5, atol=1e-6)


def test_numeric_tokens_do_not_move_pooling(params):
    """Numeric ids (> EOT) before the EOT: pooling stays at the EOT, where argmax(ids) would not."""
    num = [CFG.numeric_id(numeric_tokens.token_index("<depth_2.1>")), CFG.numeric_id(5)]
    ids = _ids([[SOT, 5, num[0], 6, num[1], EOT]])
    assert int(jnp.argmax(ids[0])) == 2  # old argmax pooling would pick a numeric token
    out = _apply(params, ids)
    assert int(out.pool_positions[0]) == 5
    np.testing.assert_array_equal(out.pooler_output[0], out.last_hidden_state[0, 5])
    # the numeric rows are used: changing one changes the output
    p2 = jax.tree.map(lambda x: x, params)
    p2["token_embedding"] = dict(params["token_embedding"])
    p2["token_embedding"]["numeric"] = params["token_embedding"]["numeric"].at[5].add(1.0)
    assert not np.allclose(_apply(p2, ids).pooler_output, out.pooler_output)
    # with a mask: the last attended position
    mask = (np.arange(CFG.max_position) < 6)[None].astype(np.int32)
    out_m = _apply(params, ids, mask=jnp.asarray(mask))
    assert int(out_m.pool_positions[0]) == 5
    np.testing.assert_allclose(out_m.pooler_output, out.pooler_output, atol=1e-6)


def test_no_eot_pools_at_last_position(params):
    ids = _ids([[SOT, 5, 6, 7]], length=4)
    assert int(_apply(params, ids).pool_positions[0]) == 3


def test_causal_mask(params):
    a = _ids([[SOT, 5, 6, 7, 8, EOT]])
    b = a.at[0, 4].set(40)
    ha = _apply(params, a).last_hidden_state
    hb = _apply(params, b).last_hidden_state
    np.testing.assert_array_equal(ha[0, :4], hb[0, :4])
    assert not np.allclose(ha[0, 4:], hb[0, 4:])


def test_padding_after_eot_does_not_change_pooled(params):
    short = _ids([[SOT, 5, 6, EOT]], length=4)
    long = _ids([[SOT, 5, 6, EOT, 0, 0, 0, 0, 0, 0]], length=10)
    long_eotpad = _ids([[SOT, 5, 6, EOT]], length=10, pad=EOT)  # HF pads with EOT for OpenAI vocabs
    mask = jnp.asarray((np.arange(10) < 4)[None].astype(np.int32))
    ref = _apply(params, short).pooler_output
    for ids, m in ((long, None), (long, mask), (long_eotpad, None), (long_eotpad, mask)):
        np.testing.assert_allclose(_apply(params, ids, mask=m).pooler_output, ref, atol=1e-5)


# ----------------------------------------------------------------------------- converter


def _random_hf_state_dict(cfg: CLIPTextConfig, seed=0, prefix="text_model.") -> dict:
    rng = np.random.default_rng(seed)
    w, inter = cfg.hidden_size, cfg.intermediate_size
    r = lambda *s: rng.normal(0, 0.1, s).astype(np.float32)  # noqa: E731
    sd = {
        prefix + "embeddings.token_embedding.weight": r(cfg.vocab_size, w),
        prefix + "embeddings.position_embedding.weight": r(cfg.max_position, w),
        prefix + "final_layer_norm.weight": 1 + r(w),
        prefix + "final_layer_norm.bias": r(w),
    }
    for i in range(cfg.num_layers):
        lp = f"{prefix}encoder.layers.{i}."
        for ln in ("layer_norm1", "layer_norm2"):
            sd[lp + ln + ".weight"] = 1 + r(w)
            sd[lp + ln + ".bias"] = r(w)
        for p in ("q_proj", "k_proj", "v_proj", "out_proj"):
            sd[lp + f"self_attn.{p}.weight"] = r(w, w)
            sd[lp + f"self_attn.{p}.bias"] = r(w)
        sd[lp + "mlp.fc1.weight"] = r(inter, w)
        sd[lp + "mlp.fc1.bias"] = r(inter)
        sd[lp + "mlp.fc2.weight"] = r(w, inter)
        sd[lp + "mlp.fc2.bias"] = r(w)
    if cfg.projection_dim:
        sd["text_projection.weight"] = r(cfg.projection_dim, w)
    return sd


@pytest.fixture(scope="module")
def hf_sd():
    return _random_hf_state_dict(CFG)


def test_converter_round_trip_both_schemes(hf_sd):
    oa = _hf_to_openai(hf_sd)  # the SAME arrays, renamed; q, k, v stacked into in_proj
    assert detect_scheme(hf_sd)[0] == "hf" and detect_scheme(oa)[0] == "openai"

    p_hf = convert_clip_text_state_dict(hf_sd, CFG)
    p_oa = convert_clip_text_state_dict(oa, CFG)
    jax.tree.map(np.testing.assert_array_equal, p_hf, p_oa)
    # the converted tree has the model's structure and shapes
    ref = text_clip.init_params(CFG, 0)
    assert jax.tree.structure(ref) == jax.tree.structure(p_hf)
    jax.tree.map(lambda a, b: np.testing.assert_equal(np.shape(a), np.shape(b)), ref, p_hf)

    ids = _ids([[SOT, 5, CFG.numeric_id(3), 6, EOT], [SOT, 9, EOT]])
    a, b = _apply(p_hf, ids), _apply(p_oa, ids)
    np.testing.assert_array_equal(a.last_hidden_state, b.last_hidden_state)
    np.testing.assert_array_equal(a.text_embeds, b.text_embeds)
    # without the text_model. prefix (recent transformers' CLIPTextModel) and with DDP's module.
    bare = {k.removeprefix("text_model."): v for k, v in hf_sd.items() if k != "text_projection.weight"}
    cfg_np = dataclasses.replace(CFG, projection_dim=None)
    p_bare = convert_clip_text_state_dict(bare, cfg_np)
    np.testing.assert_array_equal(_apply(p_bare, ids, cfg_np).last_hidden_state, a.last_hidden_state)
    p_mod = convert_clip_text_state_dict({"module." + k: v for k, v in oa.items()}, CFG)
    jax.tree.map(np.testing.assert_array_equal, p_mod, p_oa)


def _hf_to_openai(sd):
    out = {
        "token_embedding.weight": sd["text_model.embeddings.token_embedding.weight"],
        "positional_embedding": sd["text_model.embeddings.position_embedding.weight"],
        "ln_final.weight": sd["text_model.final_layer_norm.weight"],
        "ln_final.bias": sd["text_model.final_layer_norm.bias"],
        "text_projection": np.ascontiguousarray(sd["text_projection.weight"].T),
        "visual.conv1.weight": np.zeros((4, 3, 2, 2), np.float32),
        "visual.positional_embedding": np.zeros((5, 4), np.float32),
        "logit_scale": np.array(4.6, np.float32),
    }
    for i in range(CFG.num_layers):
        s, d = f"text_model.encoder.layers.{i}.", f"transformer.resblocks.{i}."
        out[d + "attn.out_proj.weight"] = sd[s + "self_attn.out_proj.weight"]
        out[d + "attn.out_proj.bias"] = sd[s + "self_attn.out_proj.bias"]
        for a, b in (("ln_1", "layer_norm1"), ("ln_2", "layer_norm2"), ("mlp.c_fc", "mlp.fc1"), ("mlp.c_proj", "mlp.fc2")):
            out[d + a + ".weight"] = sd[s + b + ".weight"]
            out[d + a + ".bias"] = sd[s + b + ".bias"]
        out[d + "attn.in_proj_weight"] = np.concatenate([sd[s + f"self_attn.{p}_proj.weight"] for p in "qkv"], 0)
        out[d + "attn.in_proj_bias"] = np.concatenate([sd[s + f"self_attn.{p}_proj.bias"] for p in "qkv"], 0)
    return out


def test_missing_and_bad_keys_raise(hf_sd):
    sd = dict(hf_sd)
    del sd["text_model.encoder.layers.1.mlp.fc2.bias"]
    with pytest.raises(ValueError, match=r"missing keys.*layers\.1\.mlp\.fc2\.bias"):
        convert_clip_text_state_dict(sd, CFG)
    sd = dict(hf_sd)
    sd["text_model.final_layer_norm.weight"] = np.ones(7, np.float32)
    with pytest.raises(ValueError, match=r"unexpected shapes.*final_layer_norm\.weight: got \(7,\)"):
        convert_clip_text_state_dict(sd, CFG)
    # a checkpoint with more layers than the config: its extra keys are reported
    with pytest.raises(ValueError, match=r"unexpected keys.*layers\.1\."):
        convert_clip_text_state_dict(hf_sd, dataclasses.replace(CFG, num_layers=1))
    convert_clip_text_state_dict(hf_sd, dataclasses.replace(CFG, num_layers=1), strict=False)
    with pytest.raises(ValueError, match="token_embedding.weight"):
        convert_clip_text_state_dict({"visual.conv1.weight": np.zeros(3)}, CFG)


def test_infer_config_from_shapes(hf_sd):
    got = infer_clip_text_config(hf_sd)
    want = dataclasses.replace(CFG, num_heads=1)  # heads = width // 64, at least 1
    assert got == want
    oa = _hf_to_openai(hf_sd)
    assert infer_clip_text_config(oa, num_heads=4, hidden_act="gelu") == dataclasses.replace(CFG, hidden_act="gelu")
    # ViT-B/32 sized shapes (no arrays needed beyond shapes: use broadcast views)
    z = lambda *s: np.broadcast_to(np.float32(0), s)  # noqa: E731
    big = {"token_embedding.weight": z(49408, 512), "positional_embedding": z(77, 512), "text_projection": z(512, 512)}
    for i in range(12):
        big[f"transformer.resblocks.{i}.mlp.c_fc.weight"] = z(2048, 512)
    assert infer_clip_text_config(big) == text_clip.vit_b_32_text()


def test_load_safetensors_and_numeric_init(hf_sd, tmp_path):
    safetensors_numpy = pytest.importorskip("safetensors.numpy")
    path = tmp_path / "clip.safetensors"
    safetensors_numpy.save_file(_hf_to_openai(hf_sd), str(path))
    cfg, p = load_clip_text(path, numeric_init=jax.nn.initializers.zeros)
    assert cfg == dataclasses.replace(CFG, num_heads=1)
    assert not np.any(p["token_embedding"]["numeric"])
    np.testing.assert_array_equal(p["token_embedding"]["base"], hf_sd["text_model.embeddings.token_embedding.weight"])

    # numeric rows start at the mean of their words' base rows
    encode = lambda text: [len(w) % CFG.vocab_size for w in text.split()]  # noqa: E731
    p2 = init_numeric_from_words(p, encode)
    base = p["token_embedding"]["base"]
    tok = "<depth_2.1>"
    i = numeric_tokens.token_index(tok)
    want = base[encode(numeric_tokens.words(tok))].mean(0)
    np.testing.assert_allclose(p2["token_embedding"]["numeric"][i], want, rtol=1e-6)
    assert not np.any(p["token_embedding"]["numeric"])  # input untouched
    wrapped = init_numeric_from_words({"params": p}, encode)
    np.testing.assert_array_equal(wrapped["params"]["token_embedding"]["numeric"], p2["token_embedding"]["numeric"])
    with pytest.raises(ValueError, match="no usable"):
        init_numeric_from_words(p, lambda text: [])


def test_torch_file_without_torch_gives_clear_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "torch":
            raise ImportError("no torch")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    path = tmp_path / "model.bin"
    path.write_bytes(b"")
    with pytest.raises(ImportError, match="safetensors"):
        load_clip_text(path)


# ----------------------------------------------------------------------------- PyTorch parity

def _hf_models(eos_token_id, act="quick_gelu"):
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    hcfg = transformers.CLIPTextConfig(
        vocab_size=CFG.vocab_size,
        hidden_size=CFG.hidden_size,
        intermediate_size=CFG.intermediate_size,
        num_hidden_layers=CFG.num_layers,
        num_attention_heads=CFG.num_heads,
        max_position_embeddings=CFG.max_position,
        projection_dim=CFG.projection_dim,
        hidden_act=act,
        layer_norm_eps=1e-5,
        bos_token_id=SOT,
        eos_token_id=eos_token_id,
        pad_token_id=0,
        attn_implementation="eager",
    )
    model = transformers.CLIPTextModelWithProjection(hcfg).eval()
    with torch.no_grad():  # non-trivial LayerNorm params (HF initialises them to 1 / 0)
        for name, prm in model.named_parameters():
            if "layer_norm" in name:
                prm.add_(0.1 * torch.randn_like(prm))
    return torch, model


def _hf_run(torch, model, ids, mask=None):
    with torch.no_grad():
        t_ids = torch.as_tensor(np.array(ids), dtype=torch.long)
        t_mask = None if mask is None else torch.as_tensor(np.array(mask), dtype=torch.long)
        out = model(input_ids=t_ids, attention_mask=t_mask)
        pooled = model.text_model(input_ids=t_ids, attention_mask=t_mask).pooler_output
    return out.last_hidden_state.numpy(), pooled.numpy(), out.text_embeds.numpy()


PARITY_MAX_ABS: dict[str, float] = {}


def _compare(name, jx, hf, tol=1e-4):
    d = float(np.max(np.abs(np.asarray(jx) - hf)))
    PARITY_MAX_ABS[name] = max(d, PARITY_MAX_ABS.get(name, 0.0))
    print(f"parity {name}: max abs diff {d:.3e}")
    assert d < tol, (name, d)


@pytest.mark.parametrize("act", ["quick_gelu", "gelu"])
def test_parity_hf_argmax_pooling(act):
    """HF config with the legacy eos_token_id=2: HF pools at argmax(ids); EOT is the max id here."""
    torch, model = _hf_models(eos_token_id=2, act=act)
    cfg = dataclasses.replace(CFG, hidden_act=act)
    params = convert_clip_text_state_dict({k: v.numpy() for k, v in model.state_dict().items()}, cfg)
    rng = np.random.default_rng(1)
    rows = [[SOT, *rng.integers(1, 90, n), EOT] for n in (3, 7, 14)]
    ids = _ids(rows)
    h, pooled, emb = _hf_run(torch, model, ids)
    out = _apply(params, ids, cfg)
    _compare(f"last_hidden_state[{act}]", out.last_hidden_state, h)
    _compare(f"pooler_output[{act}]", out.pooler_output, pooled)
    _compare(f"text_embeds[{act}]", out.text_embeds, emb)


def test_parity_hf_eos_pooling_and_mask():
    """HF config with a real eos_token_id (here 50, NOT the max id): HF pools at the first EOS."""
    eos = 50
    torch, model = _hf_models(eos_token_id=eos)
    cfg = dataclasses.replace(CFG, eos_token_id=eos)
    params = convert_clip_text_state_dict({k: v.numpy() for k, v in model.state_dict().items()}, cfg)
    rows = [[SOT, 60, 97, 70, eos], [SOT, 80, eos], [SOT, 3, 4, 5, 96, 91, 92, eos]]
    ids = _ids(rows)
    assert not np.array_equal(np.argmax(np.asarray(ids), -1), [4, 2, 7])  # argmax pooling would differ
    lengths = np.array([len(r) for r in rows])
    mask = (np.arange(CFG.max_position)[None] < lengths[:, None]).astype(np.int32)
    for m in (None, mask):
        h, pooled, emb = _hf_run(torch, model, ids, m)
        out = _apply(params, ids, cfg, None if m is None else jnp.asarray(m))
        np.testing.assert_array_equal(np.asarray(out.pool_positions), lengths - 1)
        valid = mask.astype(bool)  # padded positions' states are not compared
        _compare("last_hidden_state[eos]", np.asarray(out.last_hidden_state)[valid], h[valid])
        _compare("pooler_output[eos]", out.pooler_output, pooled)
        _compare("text_embeds[eos]", out.text_embeds, emb)


def test_parity_openai_style_torch_tower_and_torch_file(tmp_path):
    """An open_clip / OpenAI-layout tower in plain torch (nn.MultiheadAttention, argmax pooling,
    ``x @ text_projection``), saved with torch.save: load_clip_text reproduces it."""
    torch = pytest.importorskip("torch")
    nn = torch.nn
    torch.manual_seed(0)
    w, heads, ctx = CFG.hidden_size, CFG.num_heads, CFG.max_position

    class QuickGELU(nn.Module):
        def forward(self, x):
            return x * torch.sigmoid(1.702 * x)

    class Block(nn.Module):
        def __init__(self):
            super().__init__()
            self.ln_1, self.ln_2 = nn.LayerNorm(w), nn.LayerNorm(w)
            self.attn = nn.MultiheadAttention(w, heads, batch_first=True)
            self.mlp = nn.Sequential()
            self.mlp.add_module("c_fc", nn.Linear(w, CFG.intermediate_size))
            self.mlp.add_module("gelu", QuickGELU())
            self.mlp.add_module("c_proj", nn.Linear(CFG.intermediate_size, w))

        def forward(self, x, mask):
            h = self.ln_1(x)
            x = x + self.attn(h, h, h, need_weights=False, attn_mask=mask)[0]
            return x + self.mlp(self.ln_2(x))

    class Tower(nn.Module):
        def __init__(self):
            super().__init__()
            self.token_embedding = nn.Embedding(CFG.vocab_size, w)
            self.positional_embedding = nn.Parameter(0.1 * torch.randn(ctx, w))
            self.transformer = nn.Module()
            self.transformer.resblocks = nn.ModuleList([Block() for _ in range(CFG.num_layers)])
            self.ln_final = nn.LayerNorm(w)
            self.text_projection = nn.Parameter(0.1 * torch.randn(w, CFG.projection_dim))

        def forward(self, ids):
            n = ids.shape[1]
            x = self.token_embedding(ids) + self.positional_embedding[:n]
            mask = torch.full((n, n), float("-inf")).triu(1)
            for blk in self.transformer.resblocks:
                x = blk(x, mask)
            x = self.ln_final(x)
            return x, x[torch.arange(x.shape[0]), ids.argmax(-1)] @ self.text_projection

    tower = Tower().eval()
    with torch.no_grad():
        for name, prm in tower.named_parameters():
            if "ln_" in name or "bias" in name:
                prm.add_(0.1 * torch.randn_like(prm))
    path = tmp_path / "openai_text.pt"
    torch.save(tower.state_dict(), path)
    cfg, params = load_clip_text(path, CFG)
    assert infer_clip_text_config(tower.state_dict(), num_heads=heads) == CFG

    ids = _ids([[SOT, 5, 6, EOT], [SOT, *range(10, 22), EOT]])
    with torch.no_grad():
        h, emb = tower(torch.as_tensor(np.array(ids), dtype=torch.long))
    out = _apply(params, ids, cfg)
    _compare("last_hidden_state[openai-torch]", out.last_hidden_state, h.numpy())
    _compare("text_embeds[openai-torch]", out.text_embeds, emb.numpy())
