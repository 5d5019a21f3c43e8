"""The MiniLM text tower (all-MiniLM-L6-v2) in Flax Linen, with trainable numeric tokens (paper IV-B/C).

:class:`MiniLMEncoder` is Hugging Face ``BertModel`` layer for layer (post-LN transformer, exact-erf
GELU, word + position + token-type embeddings, LayerNorm eps 1e-12, the attention mask as an additive
large-negative bias) followed by sentence-transformers' mean pooling over the attention mask and L2
normalisation (``normalize=True``; all-MiniLM-L6-v2's ``modules.json`` ends with ``Normalize``).
Word embeddings are a :class:`~fgcltp_jax.models.numeric_embedding.NumericExtendedEmbed`: the
pretrained table (``base``, frozen) plus one row per numeric token (``numeric``, trainable), ids
``>= vocab_size`` selecting the latter, as :class:`~fgcltp_jax.text.tokenizer.TextTokenizer` assigns.

Parameter tree (``params`` collection)::

    word_embeddings/{base, numeric}   position_embeddings/embedding   token_type_embeddings/embedding
    embeddings_ln/{scale, bias}
    layer_{i}/attention/{query, key, value, output}/{kernel, bias}    layer_{i}/attention_ln
    layer_{i}/intermediate/{kernel, bias}   layer_{i}/output/{kernel, bias}   layer_{i}/output_ln

Training (paper: "the original tokens are frozen, while the newly added tokens are learnable"): the
freezing rules are ``train.optim``'s, the one place they live.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.models.numeric_embedding import BASE, NUMERIC, NumericExtendedEmbed

WORD_EMBEDDINGS = "word_embeddings"


@dataclasses.dataclass(frozen=True)
class MiniLMConfig:
    vocab_size: int = 30522
    hidden_size: int = 384
    num_layers: int = 6
    num_heads: int = 12
    intermediate_size: int = 1536
    max_position: int = 512
    type_vocab_size: int = 2
    layer_norm_eps: float = 1e-12
    num_numeric: int = len(numeric_tokens.all_tokens())

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "MiniLMConfig":
        """From a Hugging Face BERT ``config.json`` (or its parsed dict)."""
        cfg = path if isinstance(path, dict) else json.loads(Path(path).read_text())
        if cfg.get("hidden_act", "gelu") != "gelu":
            raise ValueError(f"hidden_act {cfg['hidden_act']!r} unsupported (exact GELU only)")
        if cfg.get("position_embedding_type", "absolute") != "absolute":
            raise ValueError("only absolute position embeddings are supported")
        return cls(
            vocab_size=cfg["vocab_size"],
            hidden_size=cfg["hidden_size"],
            num_layers=cfg["num_hidden_layers"],
            num_heads=cfg["num_attention_heads"],
            intermediate_size=cfg["intermediate_size"],
            max_position=cfg["max_position_embeddings"],
            type_vocab_size=cfg.get("type_vocab_size", 2),
            layer_norm_eps=cfg.get("layer_norm_eps", 1e-12),
        )


def _gelu(x):
    return nn.gelu(x, approximate=False)


class BertSelfAttention(nn.Module):
    config: MiniLMConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, bias):
        c = self.config
        head = c.hidden_size // c.num_heads
        dense = lambda name: nn.Dense(c.hidden_size, dtype=self.dtype, name=name)  # noqa: E731
        split = lambda t: t.reshape(*t.shape[:-1], c.num_heads, head)  # noqa: E731  (B, L, H, D)
        q, k, v = split(dense("query")(x)), split(dense("key")(x)), split(dense("value")(x))
        scores = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / np.sqrt(head)
        probs = jax.nn.softmax(scores + bias, axis=-1).astype(self.dtype)
        ctx = jnp.einsum("bhqk,bkhd->bqhd", probs, v).reshape(x.shape)
        return dense("output")(ctx)


class BertLayer(nn.Module):
    config: MiniLMConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, bias):
        c = self.config
        ln = lambda name: nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=self.dtype, name=name)  # noqa: E731
        x = ln("attention_ln")(x + BertSelfAttention(c, self.dtype, name="attention")(x, bias))
        h = _gelu(nn.Dense(c.intermediate_size, dtype=self.dtype, name="intermediate")(x))
        return ln("output_ln")(x + nn.Dense(c.hidden_size, dtype=self.dtype, name="output")(h))


class MiniLMEncoder(nn.Module):
    """BERT encoder + masked mean pooling (+ L2 normalisation).

    ``__call__(input_ids, attention_mask, token_type_ids=None, return_hidden=False)``: (B, hidden)
    sentence embeddings, or ``(embeddings, last_hidden_state)`` with ``return_hidden``.
    """

    config: MiniLMConfig = MiniLMConfig()
    normalize: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, input_ids, attention_mask, token_type_ids=None, return_hidden: bool = False):
        c = self.config
        input_ids = jnp.asarray(input_ids, jnp.int32)
        mask = jnp.asarray(attention_mask)
        length = input_ids.shape[-1]
        if length > c.max_position:
            raise ValueError(f"sequence length {length} exceeds max_position {c.max_position}")
        if token_type_ids is None:
            token_type_ids = jnp.zeros_like(input_ids)
        words = NumericExtendedEmbed(c.vocab_size, c.num_numeric, c.hidden_size, dtype=jnp.float32, name=WORD_EMBEDDINGS)(input_ids)
        pos = nn.Embed(c.max_position, c.hidden_size, name="position_embeddings")(jnp.arange(length)[None])
        types = nn.Embed(c.type_vocab_size, c.hidden_size, name="token_type_embeddings")(token_type_ids)
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, dtype=self.dtype, name="embeddings_ln")(words + pos + types)
        # HF BERT: (1 - mask) * finfo.min added to every query's scores.
        bias = jnp.where(mask[:, None, None, :] > 0, 0.0, jnp.finfo(jnp.float32).min).astype(jnp.float32)
        for i in range(c.num_layers):
            x = BertLayer(c, self.dtype, name=f"layer_{i}")(x, bias)
        hidden = x.astype(jnp.float32)
        m = mask.astype(jnp.float32)[..., None]
        pooled = (hidden * m).sum(axis=-2) / jnp.maximum(m.sum(axis=-2), 1e-9)
        if self.normalize:
            pooled = pooled / jnp.maximum(jnp.linalg.norm(pooled, axis=-1, keepdims=True), 1e-12)
        return (pooled, hidden) if return_hidden else pooled


# --------------------------------------------------------------------------------------------------
# Weight conversion


def _strip_prefix(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drop a ``bert.`` / ``model.`` / ``0.auto_model.`` style prefix so keys start at ``embeddings.``."""
    key = next((k for k in state if k.endswith("embeddings.word_embeddings.weight")), None)
    if key is None:
        raise KeyError("state dict has no embeddings.word_embeddings.weight: not a BERT checkpoint")
    prefix = key[: -len("embeddings.word_embeddings.weight")]
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def config_from_state_dict(state: dict[str, np.ndarray], num_heads: int) -> MiniLMConfig:
    """A config inferred from tensor shapes (the head count is not recoverable, so it is passed)."""
    s = _strip_prefix(state)
    vocab, hidden = s["embeddings.word_embeddings.weight"].shape
    layers = 1 + max(int(k.split(".")[2]) for k in s if k.startswith("encoder.layer."))
    return MiniLMConfig(
        vocab_size=vocab,
        hidden_size=hidden,
        num_layers=layers,
        num_heads=num_heads,
        intermediate_size=s["encoder.layer.0.intermediate.dense.weight"].shape[0],
        max_position=s["embeddings.position_embeddings.weight"].shape[0],
        type_vocab_size=s["embeddings.token_type_embeddings.weight"].shape[0],
    )


def convert_bert_state_dict(state: dict[str, np.ndarray], config: MiniLMConfig, numeric: np.ndarray | None = None) -> dict:
    """Hugging Face ``BertModel`` tensors (numpy, names as in ``model.safetensors`` or a torch
    ``state_dict``, with or without a ``bert.`` prefix) -> the ``params`` collection of :class:`MiniLMEncoder`.

    Linear weights are transposed (torch stores (out, in)); the pooler and ``position_ids`` are
    ignored. ``numeric`` is the (num_numeric, hidden) numeric table; when None every row is the mean
    of the pretrained table (use :func:`numeric_rows_from_words` for the per-token word init).
    """
    s = _strip_prefix(state)
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
    lin = lambda p: {"kernel": f32(s[p + ".weight"]).T, "bias": f32(s[p + ".bias"])}  # noqa: E731
    ln = lambda p: {"scale": f32(s[p + ".weight"]), "bias": f32(s[p + ".bias"])}  # noqa: E731
    base = f32(s["embeddings.word_embeddings.weight"])
    if base.shape != (config.vocab_size, config.hidden_size):
        raise ValueError(f"word embeddings {base.shape} do not match config ({config.vocab_size}, {config.hidden_size})")
    if numeric is None:
        numeric = np.broadcast_to(base.mean(axis=0), (config.num_numeric, config.hidden_size))
    numeric = f32(numeric)
    if numeric.shape != (config.num_numeric, config.hidden_size):
        raise ValueError(f"numeric table {numeric.shape}, expected ({config.num_numeric}, {config.hidden_size})")
    params = {
        WORD_EMBEDDINGS: {BASE: base, NUMERIC: numeric.copy()},
        "position_embeddings": {"embedding": f32(s["embeddings.position_embeddings.weight"])},
        "token_type_embeddings": {"embedding": f32(s["embeddings.token_type_embeddings.weight"])},
        "embeddings_ln": ln("embeddings.LayerNorm"),
    }
    for i in range(config.num_layers):
        p = f"encoder.layer.{i}."
        params[f"layer_{i}"] = {
            "attention": {
                "query": lin(p + "attention.self.query"),
                "key": lin(p + "attention.self.key"),
                "value": lin(p + "attention.self.value"),
                "output": lin(p + "attention.output.dense"),
            },
            "attention_ln": ln(p + "attention.output.LayerNorm"),
            "intermediate": lin(p + "intermediate.dense"),
            "output": lin(p + "output.dense"),
            "output_ln": ln(p + "output.LayerNorm"),
        }
    if f"encoder.layer.{config.num_layers}.attention.self.query.weight" in s:
        raise ValueError(f"checkpoint has more than config.num_layers={config.num_layers} layers")
    return params


def numeric_rows_from_words(base_table: np.ndarray, tokenizer) -> np.ndarray:
    """Row ``i`` = mean pretrained embedding of the word pieces of ``numeric_tokens.words(t_i)``
    (e.g. ``<depth_2.1>`` -> "depth 2.1 mm" -> depth, 2, ., 1, mm), tokenised without special tokens."""
    rows = []
    for t in numeric_tokens.all_tokens():
        ids = tokenizer.word_ids(numeric_tokens.words(t))
        if not ids or max(ids) >= base_table.shape[0]:
            raise ValueError(f"cannot initialise {t}: its words tokenise to {ids}")
        rows.append(np.asarray(base_table)[ids].mean(axis=0))
    return np.stack(rows).astype(np.float32)


def load_minilm(path: str | os.PathLike | None = None, normalize: bool = True, dtype=jnp.float32):
    """``(module, params, tokenizer)`` for all-MiniLM-L6-v2 from local files (never downloads).

    ``params`` is the ``params`` collection (call ``module.apply({"params": params}, ids, mask)``), with
    the numeric rows initialised from their words (:func:`numeric_rows_from_words`).
    """
    from fgcltp_jax.text.pretrained import find_minilm, load_safetensors
    from fgcltp_jax.text.tokenizer import TextTokenizer

    folder = find_minilm(path)
    tokenizer = TextTokenizer.from_pretrained(folder)
    config = MiniLMConfig.from_json(folder / "config.json") if (folder / "config.json").is_file() else MiniLMConfig()
    if config.vocab_size != tokenizer.base_vocab_size or config.num_numeric != tokenizer.num_numeric:
        raise ValueError(f"{folder}: config vocab {config.vocab_size} != tokenizer vocab {tokenizer.base_vocab_size}")
    state = load_safetensors(folder / "model.safetensors")
    base = _strip_prefix(state)["embeddings.word_embeddings.weight"]
    params = convert_bert_state_dict(state, config, numeric_rows_from_words(base, tokenizer))
    params = jax.tree_util.tree_map(jnp.asarray, params)
    return MiniLMEncoder(config, normalize=normalize, dtype=dtype), params, tokenizer


# --------------------------------------------------------------------------------------------------
# Optimiser masks and the optional regulariser


def init_random(config: MiniLMConfig = MiniLMConfig(), seed: int = 0, normalize: bool = True, dtype=jnp.float32):
    """``(module, params)`` with random weights (benchmarks, shape tests)."""
    module = MiniLMEncoder(config, normalize=normalize, dtype=dtype)
    ids = jnp.zeros((1, 8), jnp.int32)
    params = module.init(jax.random.PRNGKey(seed), ids, jnp.ones_like(ids))["params"]
    return module, params


__all__: list[str] = [
    "MiniLMConfig",
    "MiniLMEncoder",
    "convert_bert_state_dict",
    "config_from_state_dict",
    "numeric_rows_from_words",
    "load_minilm",
    "init_random",
]
