"""3D-TLA: a pi0-style tactile-language-action policy with a flow-matching action head.

The prefix (bidirectional) is, in order:

* language: the instruction's ids through MiniLM's embedding block (frozen: :data:`FROZEN_RULES`),
  ``instruction_length`` tokens, padding masked as keys;
* depth: 64 tokens of the 16 x 16 depth image (``vision.DepthEncoder.tokens``);
* touch: 2 tokens, one per pad, from the frozen FG-CLTP pooled feature of that pad (computed outside,
  cached) through an alignment MLP (LN, Linear, GELU, Linear, + learned pad embedding, LN); absent
  with ``use_touch=False`` (the w/o-touch ablation);
* state: 1 token, normalised proprio through an MLP and LN.

The suffix is the noisy chunk ``x_t`` (H, action_dim); ``backbone.MixtureTransformer`` runs both and
returns the velocity ``v``. Training: one joint forward (:meth:`TLA.velocity`); sampling: the prefix
once, then ``flow.euler_sample`` over the suffix alone (:meth:`TLA.sample`). Actions and proprio are
in normalised units throughout.

An observation is a dict of batched arrays::

    instruction_ids  int (B, L)       tokenizer ids, L = instruction_length
    instruction_mask (B, L)           1 for tokens, 0 for padding
    image            (B, 16, 16)      depth in [0, 1], as the scene renders it
    touch            (B, 2, F)        FG-CLTP pooled feature per pad, F = touch_dim (if use_touch)
    proprio          (B, proprio_dim) normalised

Parameter tree: ``language`` (MiniLMEncoder's embedding names), ``depth``, ``touch``, ``state``,
``transformer/{backbone, expert}``; :func:`with_minilm` loads ``text_minilm.load_minilm()`` weights.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from fgcltp_jax.envs.base import ACTION_DIM
from fgcltp_jax.models.text_minilm import MiniLMConfig
from fgcltp_jax.policy.backbone import ExpertConfig, MiniLMEmbed, MixtureTransformer, PrefixCache, split_minilm
from fgcltp_jax.policy.flow import euler_sample
from fgcltp_jax.policy.vision import DepthEncoder
from fgcltp_jax.text import numeric_tokens

FROZEN_RULES: tuple[str, ...] = (r"language/.*", r"transformer/backbone/.*")
"""``train.optim`` frozen rules of 3D-TLA's stage 1 (on the bare params tree): MiniLM's embedding block and
its layers stay frozen; stage 2 trains the layers only through LoRA."""

NUM_PADS = 2


@dataclasses.dataclass(frozen=True)
class TLAConfig:
    width: int = 384
    heads: int = 12
    layers: int = 6
    mlp_dim: int = 1536
    """MiniLM's intermediate size (fixed by the checkpoint)."""
    expert_mlp_dim: int = 1536
    horizon: int = 16
    action_dim: int = ACTION_DIM
    proprio_dim: int = ACTION_DIM
    touch_dim: int = 768
    """Width of the frozen FG-CLTP pooled feature: 2 x the point tower's width (768 base, 128 tiny)."""
    use_touch: bool = True
    instruction_length: int = 24
    image_size: int = 16
    vocab_size: int = 30522
    num_numeric: int = len(numeric_tokens.all_tokens())
    max_position: int = 512
    sample_steps: int = 10

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.instruction_length > self.max_position:
            raise ValueError(f"instruction_length {self.instruction_length} exceeds max_position {self.max_position}")

    @classmethod
    def tiny(cls, **changes) -> "TLAConfig":
        """A CPU-test size: width 32, 4 heads, 2 layers, horizon 4, a small vocabulary."""
        base = dict(width=32, heads=4, layers=2, mlp_dim=64, expert_mlp_dim=64, horizon=4, touch_dim=128,
                    instruction_length=8, vocab_size=64, max_position=32)
        return cls(**{**base, **changes})

    @property
    def text(self) -> MiniLMConfig:
        return MiniLMConfig(vocab_size=self.vocab_size, hidden_size=self.width, num_layers=self.layers, num_heads=self.heads,
                            intermediate_size=self.mlp_dim, max_position=self.max_position, num_numeric=self.num_numeric)

    @property
    def expert(self) -> ExpertConfig:
        return ExpertConfig(width=self.width, heads=self.heads, head_dim=self.width // self.heads, mlp_dim=self.expert_mlp_dim,
                            layers=self.layers, horizon=self.horizon, action_dim=self.action_dim)

    @property
    def prefix_len(self) -> int:
        depth = (self.image_size // 2) ** 2
        return self.instruction_length + depth + (NUM_PADS if self.use_touch else 0) + 1


class TouchAlign(nn.Module):
    """Frozen pooled touch features (B, 2, F) -> (B, 2, width) tokens."""

    width: int

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        x = nn.LayerNorm(name="ln_in")(features)
        x = nn.Dense(self.width, name="fc2")(nn.gelu(nn.Dense(self.width, name="fc1")(x)))
        pad = self.param("pad_embedding", nn.initializers.normal(0.02), (features.shape[-2], self.width))
        return nn.LayerNorm(name="ln_out")(x + pad)


class StateEncoder(nn.Module):
    """Normalised proprio (B, P) -> one token (B, 1, width)."""

    width: int

    @nn.compact
    def __call__(self, proprio: jax.Array) -> jax.Array:
        x = nn.Dense(self.width, name="fc2")(nn.gelu(nn.Dense(self.width, name="fc1")(proprio)))
        return nn.LayerNorm(name="ln")(x)[:, None]


def example_obs(config: TLAConfig, batch: int = 1) -> dict:
    """Zero observations of the right shapes and dtypes (init, shape tests)."""
    obs = {
        "instruction_ids": jnp.zeros((batch, config.instruction_length), jnp.int32),
        "instruction_mask": jnp.ones((batch, config.instruction_length), jnp.int32),
        "image": jnp.zeros((batch, config.image_size, config.image_size)),
        "proprio": jnp.zeros((batch, config.proprio_dim)),
    }
    if config.use_touch:
        obs["touch"] = jnp.zeros((batch, NUM_PADS, config.touch_dim))
    return obs


class TLA(nn.Module):
    """Bound methods (under ``apply``): ``__call__(obs, x_t, t) -> v``, ``embed_prefix``, ``prefix_cache``,
    ``suffix_velocity``. Functional wrappers over params: ``init_params``, ``velocity``, ``sample``."""

    config: TLAConfig

    def setup(self):
        c = self.config
        self.language = MiniLMEmbed(c.text)
        self.depth = DepthEncoder(width=c.width)
        if c.use_touch:
            self.touch = TouchAlign(c.width)
        self.state = StateEncoder(c.width)
        self.transformer = MixtureTransformer(c.text, c.expert)

    def embed_prefix(self, obs: dict) -> tuple[jax.Array, jax.Array]:
        """-> prefix tokens (B, P, width), input mask bool (B, P)."""
        parts = [self.language(obs["instruction_ids"]), self.depth.tokens(obs["image"])]
        if self.config.use_touch:
            parts.append(self.touch(obs["touch"]))
        parts.append(self.state(obs["proprio"]))
        tokens = jnp.concatenate(parts, axis=1)
        b, lang = obs["instruction_ids"].shape
        mask = jnp.concatenate([obs["instruction_mask"] > 0, jnp.ones((b, tokens.shape[1] - lang), bool)], axis=1)
        return tokens, mask

    def __call__(self, obs: dict, x_t: jax.Array, t: jax.Array) -> jax.Array:
        """x_t (B, H, A), t (B,) or scalar -> v (B, H, A): prefix and suffix in one forward."""
        prefix, mask = self.embed_prefix(obs)
        return self.transformer(prefix, mask, x_t, jnp.broadcast_to(t, x_t.shape[:1]))[1]

    def prefix_cache(self, obs: dict) -> PrefixCache:
        return self.transformer.prefix_cache(*self.embed_prefix(obs))

    def suffix_velocity(self, cache: PrefixCache, x_t: jax.Array, t: jax.Array) -> jax.Array:
        return self.transformer.suffix_velocity(cache, x_t, jnp.broadcast_to(t, x_t.shape[:1]))

    @nn.nowrap
    def init_params(self, rng: jax.Array) -> dict:
        c = self.config
        x = jnp.zeros((1, c.horizon, c.action_dim))
        return self.init(rng, example_obs(c), x, jnp.ones((1,)))["params"]

    @nn.nowrap
    def velocity(self, params: dict, obs: dict, x_t: jax.Array, t: jax.Array) -> jax.Array:
        """Training: v (B, H, A) of one joint forward."""
        return self.apply({"params": params}, obs, x_t, t)

    @nn.nowrap
    def sample(self, params: dict, obs: dict, noise: jax.Array) -> jax.Array:
        """noise (B, H, A) at t = 1 -> actions (B, H, A) at t = 0: the prefix once, then Euler steps."""
        cache = self.apply({"params": params}, obs, method=TLA.prefix_cache)
        fn = lambda x, t: self.apply({"params": params}, cache, x, t, method=TLA.suffix_velocity)  # noqa: E731
        return euler_sample(fn, noise, steps=self.config.sample_steps)


def with_minilm(params: dict, minilm_params: dict) -> dict:
    """``params`` with ``language`` and ``transformer/backbone`` replaced by MiniLMEncoder params
    (``text_minilm.load_minilm()[1]``); shapes must match."""
    embed, layers = split_minilm(minilm_params)
    new = {**params, "language": embed, "transformer": {**params["transformer"], "backbone": layers}}
    old_shapes = jax.tree_util.tree_map(jnp.shape, params)
    new_shapes = jax.tree_util.tree_map(jnp.shape, new)
    if old_shapes != new_shapes:
        raise ValueError("MiniLM params do not match this TLAConfig's text shapes")
    return new


__all__ = ["FROZEN_RULES", "NUM_PADS", "TLAConfig", "TouchAlign", "StateEncoder", "example_obs", "TLA", "with_minilm"]
