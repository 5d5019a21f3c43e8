"""Trained policies acting in the batched scenes: ``envs.evaluate``'s batched protocol for 3D-TLA, DP
and ACT (and DP+T, ACT+T), inside the rollout's jitted scan.

Each policy is a pytree (its weights, normaliser arrays, instruction ids and frozen touch encoder are
leaves; its network config is static), so one compiled rollout serves every training seed of a
method. It sees what the demonstrations stored and nothing privileged: the depth image (quantised by
the encoders), the pads' markers (through float16, then the frozen FG-CLTP encoder, here in the scan)
and proprio. Chunking, as trained:

* 3D-TLA: every ``execute`` (E = 8) steps, the prefix once and 10 Euler steps give H = 16 actions
  from t; it executes the first E. The replan is ``lax.cond(t % E == 0)`` on the scan's scalar step.
* DP, DP+T: the frames (t-1, t) (t = 0 repeats), DDIM 10 steps, 16 actions predicted from t-1; it
  executes indices 1 .. E (Diffusion Policy's ``pred[1:9]``), replanning every E steps.
* ACT, ACT+T: a chunk of 100 every step, z = 0, combined by temporal ensembling (w_i = exp(-0.01 i)).

A policy trained with the episode clock (``PolicyTrainConfig.clock``) appends ``t / clock`` to proprio
from the scan's step, as its training data did.

An observation with a NaN or inf makes that world's action NaN: the scene holds the last target and
``evaluate`` flags the episode, which then never counts as a success.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from flax.traverse_util import flatten_dict

from fgcltp_jax.policy import diffusion
from fgcltp_jax.policy.act import ACT, ACTConfig
from fgcltp_jax.policy.data import append_clock
from fgcltp_jax.policy.dp import DiffusionPolicy, DPConfig
from fgcltp_jax.policy.normalize import Normalizer
from fgcltp_jax.policy.tactile import TouchEncoder
from fgcltp_jax.policy.temporal_ensemble import EnsembleState, ensemble_init, ensemble_step
from fgcltp_jax.policy.tla import TLA, TLAConfig

EXECUTE = 8
"""Actions executed from each 3D-TLA and DP chunk (0.27 s at 30 Hz), as Diffusion Policy."""


@struct.dataclass
class Affine:
    """A :class:`~fgcltp_jax.policy.normalize.Normalizer` as arrays (pytree leaves)."""

    offset: jax.Array
    scale: jax.Array
    inv_scale: jax.Array

    @classmethod
    def of(cls, normalizer: Normalizer) -> "Affine":
        return cls(jnp.asarray(normalizer.offset), jnp.asarray(normalizer.scale), jnp.asarray(normalizer.inv_scale))

    def encode(self, x: jax.Array) -> jax.Array:
        return (x - self.offset) * self.inv_scale

    def decode(self, z: jax.Array) -> jax.Array:
        return z * self.scale + self.offset


def _finite(obs: dict) -> jax.Array:
    """(B,) bool: every observation of the world finite."""
    b = obs["proprio"].shape[0]
    return jnp.stack([jnp.isfinite(v.reshape(b, -1)).all(axis=-1) for v in obs.values()]).all(axis=0)


def _flag(actions: jax.Array, obs: dict) -> jax.Array:
    """NaN actions for the worlds whose observations are not finite (the scene holds, evaluate flags)."""
    return jnp.where(_finite(obs)[:, None], actions, jnp.nan)


def _noise(keys: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 1), shape))(keys)


def _clocked(obs: dict, t, clock: int) -> dict:
    """``obs`` with the clock column on proprio at step ``t`` (unchanged when ``clock`` is 0)."""
    return {**obs, "proprio": append_clock(obs["proprio"], t, clock)} if clock else obs


def _touch(encoder: TouchEncoder | None, markers: jax.Array) -> jax.Array | None:
    return None if encoder is None else encoder(markers)


@struct.dataclass
class TLAPolicy:
    params: dict
    action: Affine
    proprio: Affine
    instruction_ids: jax.Array  # (L,) int32
    instruction_mask: jax.Array  # (L,) int32
    encoder: TouchEncoder | None
    config: TLAConfig = struct.field(pytree_node=False)
    execute: int = struct.field(pytree_node=False, default=EXECUTE)
    clock: int = struct.field(pytree_node=False, default=0)

    def init_batch(self, obs: dict) -> dict:
        c = self.config
        return {"chunk": jnp.zeros((obs["proprio"].shape[0], c.horizon, c.action_dim))}

    def chunk(self, obs: dict, keys: jax.Array) -> jax.Array:
        """Decoded actions (B, H, A) from t of the scene's observations ``obs`` (B, ...)."""
        b = obs["proprio"].shape[0]
        model_obs = {
            "instruction_ids": jnp.broadcast_to(self.instruction_ids, (b,) + self.instruction_ids.shape),
            "instruction_mask": jnp.broadcast_to(self.instruction_mask, (b,) + self.instruction_mask.shape),
            "image": obs["image"], "proprio": self.proprio.encode(obs["proprio"]),
        }
        if self.config.use_touch:
            model_obs["touch"] = _touch(self.encoder, obs["tactile_markers"])
        c = self.config
        z = TLA(c).sample(self.params, model_obs, _noise(keys, (c.horizon, c.action_dim)))
        return self.action.decode(z)

    def act_batch(self, carry: dict, obs: dict, t: jax.Array, keys: jax.Array) -> tuple[dict, jax.Array]:
        obs = _clocked(obs, t, self.clock)
        carry = jax.lax.cond(t % self.execute == 0, lambda c: {"chunk": self.chunk(obs, keys)}, lambda c: c, carry)
        return carry, _flag(carry["chunk"][:, t % self.execute], obs)


@struct.dataclass
class DPPolicy:
    params: dict
    action: Affine
    proprio: Affine
    encoder: TouchEncoder | None
    config: DPConfig = struct.field(pytree_node=False)
    execute: int = struct.field(pytree_node=False, default=EXECUTE)
    clock: int = struct.field(pytree_node=False, default=0)

    def _frame(self, obs: dict) -> dict:
        frame = {"image": obs["image"], "proprio": obs["proprio"]}
        if self.config.use_touch:
            frame["tactile_markers"] = obs["tactile_markers"]
        return frame

    def init_batch(self, obs: dict) -> dict:
        c = self.config
        # The frame before the first is the first (Diffusion Policy's padding at t = 0).
        return {"previous": self._frame(_clocked(obs, 0, self.clock)), "chunk": jnp.zeros((obs["proprio"].shape[0], c.horizon, c.action_dim))}

    def chunk(self, previous: dict, obs: dict, keys: jax.Array) -> jax.Array:
        """Decoded actions (B, H, A) from t-1, given the frames t-1 and t (B, ...)."""
        c = self.config
        window = jax.tree.map(lambda a, b: jnp.stack([a, b], axis=1), previous, self._frame(obs))
        model_obs = {"image": window["image"], "proprio": self.proprio.encode(window["proprio"])}
        if c.use_touch:
            model_obs["touch"] = _touch(self.encoder, window["tactile_markers"])
        model = DiffusionPolicy(c)
        variables = {"params": self.params}
        cond = model.apply(variables, model_obs, method=DiffusionPolicy.encode)
        eps = lambda x, step: model.apply(variables, x, step, cond, method=DiffusionPolicy.denoise)  # noqa: E731
        return self.action.decode(diffusion.ddim_sample(eps, _noise(keys, (c.horizon, c.action_dim))))

    def act_batch(self, carry: dict, obs: dict, t: jax.Array, keys: jax.Array) -> tuple[dict, jax.Array]:
        obs = _clocked(obs, t, self.clock)
        replan = lambda c: {**c, "chunk": self.chunk(c["previous"], obs, keys)}  # noqa: E731
        carry = jax.lax.cond(t % self.execute == 0, replan, lambda c: c, carry)
        actions = carry["chunk"][:, 1 + t % self.execute]
        return {**carry, "previous": self._frame(obs)}, _flag(actions, obs)


@struct.dataclass
class ACTPolicy:
    params: dict
    action: Affine
    proprio: Affine
    encoder: TouchEncoder | None
    config: ACTConfig = struct.field(pytree_node=False)
    clock: int = struct.field(pytree_node=False, default=0)

    def init_batch(self, obs: dict) -> EnsembleState:
        c = self.config
        return ensemble_init(obs["proprio"].shape[0], c.chunk, c.action_dim)

    def chunk(self, obs: dict) -> jax.Array:
        model_obs = {"image": obs["image"], "proprio": self.proprio.encode(obs["proprio"])}
        if self.config.use_touch:
            model_obs["touch"] = _touch(self.encoder, obs["tactile_markers"])
        pred, _, _ = ACT(self.config).apply({"params": self.params}, model_obs)
        return self.action.decode(pred)

    def act_batch(self, carry: EnsembleState, obs: dict, t: jax.Array, keys: jax.Array) -> tuple[EnsembleState, jax.Array]:
        obs = _clocked(obs, t, self.clock)
        carry, action = ensemble_step(carry, self.chunk(obs))
        return carry, _flag(action, obs)


def touch_width(params: dict) -> int | None:
    """The touch feature width F a policy's params take (its touch projection's input LayerNorm), or None."""
    for path, leaf in flatten_dict(params).items():
        if "touch" in path and path[-1] == "scale" and path[-2] in ("ln_in", "ln"):
            return int(leaf.shape[-1])
    return None


def make_policy(config, params: dict, normalizers: dict[str, Normalizer], encoder: TouchEncoder | None = None,
                instruction: tuple[np.ndarray, np.ndarray] | None = None, execute: int = EXECUTE):
    """The batched policy of a trained method: ``config`` is its ``train.PolicyTrainConfig``, ``params``
    the inference params (``train.inference_params``), ``encoder`` the frozen touch encoder (touch
    methods), ``instruction`` the (ids, mask) of the task's instruction (3D-TLA)."""
    network = config.model_config(touch_width(params))
    if config.use_touch:
        if encoder is None:
            raise ValueError(f"{config.method} reads touch: pass the frozen touch encoder it was trained with")
        if encoder.dim != touch_width(params):
            raise ValueError(f"the touch encoder gives {encoder.dim}-wide features; this {config.method} policy was "
                             f"trained on {touch_width(params)}-wide ones (another encoder run)")
    else:
        encoder = None
    action, proprio = Affine.of(normalizers["action"]), Affine.of(normalizers["proprio"])
    if config.family == "tla":
        if instruction is None:
            raise ValueError("3D-TLA needs the instruction's (ids, mask)")
        if not 1 <= execute <= network.horizon:
            raise ValueError(f"3D-TLA executes {execute} actions of each chunk, but its chunks hold {network.horizon}")
        ids, mask = (jnp.asarray(x, jnp.int32) for x in instruction)
        if ids.shape != (network.instruction_length,):
            raise ValueError(f"instruction ids must be ({network.instruction_length},), got {ids.shape}")
        return TLAPolicy(params, action, proprio, ids, mask, encoder, network, execute, config.clock)
    if config.family == "dp":
        if network.obs_horizon != 2:
            raise ValueError(f"the rollout keeps one past frame: DP's obs_horizon must be 2, got {network.obs_horizon}")
        if not 1 <= execute <= network.horizon - 1:
            raise ValueError(f"DP executes indices 1..{execute} of a {network.horizon}-step chunk: too many")
        return DPPolicy(params, action, proprio, encoder, network, execute, config.clock)
    return ACTPolicy(params, action, proprio, encoder, network, config.clock)


def load(directory: str | Path, *, encoder: TouchEncoder | None = None, instruction_text: str | None = None,
         tokenizer=None, method: str | None = None, execute: int = EXECUTE) -> Any:
    """The batched policy of one seed's run folder (``train.run_dir``) at its latest checkpoint."""
    from fgcltp_jax.policy.train import instruction_tokens, load_policy

    _, params, normalizers, config = load_policy(directory, method)
    instruction = None
    if config.family == "tla":
        if instruction_text is None:
            raise ValueError("3D-TLA needs the task's instruction text")
        instruction = instruction_tokens(instruction_text, config.tla, tokenizer)
    return make_policy(config, params, normalizers, encoder, instruction, execute)


__all__ = ["EXECUTE", "Affine", "TLAPolicy", "DPPolicy", "ACTPolicy", "touch_width", "make_policy", "load"]
