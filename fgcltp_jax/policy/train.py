"""Training 3D-TLA, DP and ACT (and DP+T, ACT+T) on a task's demonstrations, all seeds in one program.

The N seeds of a method train as one vmapped, jitted step: params, optimizer state, EMA and the data
key carry a leading seed axis (each seed its own init and batch order), the episodes live on the device
(``data.PolicyData``) and each step gathers its batch from its seed's key. The host only calls the step
and, every ``log_every`` steps, reads the losses back.

What trains (freezing is ``train.optim`` rules over the tree ``{"params": ..., ["lora": ...]}``):

* 3D-TLA stage 1: the depth encoder, touch and state projectors and the action expert (with its action
  and time MLPs); MiniLM's embedding block and layers are frozen; FG-CLTP is not in the tree at all
  (its features are inputs). Stage 2 starts from stage 1's checkpoint and adds LoRA on the MiniLM
  kernels (``policy.lora``, merged before apply); LoRA and the stage-1 set train, base weights stay.
* DP / DP+T: everything, with an EMA of the weights that inference uses.
* ACT / ACT+T: everything; loss = L1 over non-padded steps + ``kl_weight`` KL.

Each seed's run folder ``OUT/runs/<task>/<method>/seed<k>/`` (3D-TLA: ``.../stage<s>/``) holds
``config.json``, ``normalizer.json``, ``metrics.jsonl`` and ``checkpoints/``; a rerun resumes there.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fgcltp_jax import cli
from fgcltp_jax.io_utils import atomic_path
from fgcltp_jax.policy import act_loss, diffusion, flow, lora
from fgcltp_jax.policy.act import ACT, ACTConfig
from fgcltp_jax.policy.data import (
    METHODS, NORMALIZER_KIND, PolicyData, TaskDemos, act_batch, dp_batch, fit_normalizers, longest_horizon, normalizers_from_json,
    normalizers_to_json, policy_data, sample_frames, split_episodes, tla_batch,
)
from fgcltp_jax.policy.dp import DiffusionPolicy, DPConfig
from fgcltp_jax.policy.normalize import Normalizer
from fgcltp_jax.policy import tla as tla_model
from fgcltp_jax.policy.tla import TLA, TLAConfig, with_minilm
from fgcltp_jax.train import compilation_cache, guards
from fgcltp_jax.train.checkpoints import Checkpointer
from fgcltp_jax.train.interrupt import DeferredInterrupt
from fgcltp_jax.train.metrics import MetricsWriter
from fgcltp_jax.train.flat_adamw import flat_global_norm
from fgcltp_jax.train.packing import Packing, pack_by_default
from fgcltp_jax.train.optim import OptimizerConfig, ScheduleConfig, count_params, make_optimizer, trainable_mask

TLA_FROZEN = tuple(f"params/{rule}" for rule in tla_model.FROZEN_RULES)
"""MiniLM's embedding block and base layers: frozen in both 3D-TLA stages."""


@dataclasses.dataclass(frozen=True)
class PolicyTrainConfig:
    """One method's training; :func:`preset` gives the issue's settings per method and size."""

    method: str = "tla"
    task: str = "insert_tube"
    seeds: tuple[int, ...] = (0, 1, 2)
    stage: int = 1
    """3D-TLA: 1 (backbone frozen) or 2 (LoRA on the backbone, from stage 1); 1 for the others."""
    from_stage1: bool = True
    """3D-TLA stage 2: start from the finished stage-1 run of the same seed, or (False, the no-stage-1
    ablation) from a fresh init, the language and backbone from MiniLM as stage 1 starts."""
    steps: int = 5_000
    batch_size: int = 64
    peak_lr: float = 1e-4
    warmup_steps: int = 500
    end_lr_ratio: float = 0.1
    """Cosine floor as a fraction of ``peak_lr``; with no warm-up, 1.0 is a constant rate."""
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-10
    grad_clip: float | None = 1.0
    ema: bool = False
    kl_weight: float = 10.0
    clock: int = 0
    """Append the episode clock ``t / clock`` to proprio (``data.append_clock``), ``clock`` the task's
    horizon; 0: no clock (the default, as the paper's policies)."""
    lora_rank: int = 16
    lora_alpha: float = 16.0
    pretrained_text: bool = True
    """3D-TLA: start language and backbone from the installed MiniLM (else random: tiny sizes)."""
    tla: TLAConfig = TLAConfig()
    dp: DPConfig = DPConfig()
    act: ACTConfig = ACTConfig()
    log_every: int = 50
    val_batches: int = 4
    """Batches (of ``batch_size``, fixed draws) of the validation episodes' loss logged every ``log_every``
    steps, when the demonstrations have validation seeds; 0: none."""
    checkpoint_every: int = 1_000
    keep_checkpoints: int = 2
    compile_fast: bool = False
    """Compile with XLA's backend at optimisation level 0: faster to compile, slower to run. For tiny
    networks on a CPU (cpu-small, tests), where compiling is most of a run."""
    steps_per_call: int = 1
    """Steps one jitted call runs (a ``lax.scan`` of the step), so that the host dispatches a call every
    this many steps; ``log_every`` and ``checkpoint_every`` are multiples of it. The same steps, and the
    same losses to rounding, whatever its value."""
    pack_state: bool | None = None
    """Pass the train state to the step packed into one vector per dtype (``train.packing``): on a GPU a call's
    host time grows with the arrays it passes, and a state is hundreds; on XLA's CPU backend packing's copies cost
    more than they save. None: packed unless the default backend is the CPU. The same training either way."""
    flat_optimizer: bool = False
    """Clip and AdamW on one vector per weight-decay group (``OptimizerConfig.flat``): the same training to
    rounding in a few operations instead of several per parameter array. Another checkpoint layout: a run
    resumes only with the value it was started with."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose from {METHODS}")
        if self.stage not in ((1, 2) if self.method == "tla" else (1,)):
            raise ValueError(f"{self.method} has no stage {self.stage}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {self.seeds}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps and batch_size must be positive, got {self.steps}, {self.batch_size}")
        if self.clock < 0:
            raise ValueError(f"clock is a horizon in steps (0: none), got {self.clock}")
        if self.steps_per_call < 1 or self.log_every % self.steps_per_call or self.checkpoint_every % self.steps_per_call:
            raise ValueError(f"steps_per_call must be positive and divide log_every and checkpoint_every, got {self.steps_per_call} "
                             f"for {self.log_every} and {self.checkpoint_every}")

    @property
    def family(self) -> str:
        return self.method.removesuffix("_t")

    @property
    def use_touch(self) -> bool:
        return self.tla.use_touch if self.method == "tla" else self.method.endswith("_t")

    def model_config(self, touch_dim: int | None = None):
        """The network's config, touch switched by the method and its width taken from the features."""
        if self.family == "tla":
            # The clock is one more proprio column; DP and ACT take their input widths from the data.
            tla = dataclasses.replace(self.tla, proprio_dim=self.tla.proprio_dim + 1) if self.clock else self.tla
            return tla if touch_dim is None else dataclasses.replace(tla, touch_dim=touch_dim)
        return dataclasses.replace(self.dp if self.family == "dp" else self.act, use_touch=self.use_touch)


def _tiny_models() -> dict:
    trunk = (8, 8, 16)
    return dict(
        # The tokenizer's full vocabulary: the instruction's ids come from the real tokenizer.
        tla=TLAConfig.tiny(vocab_size=TLAConfig().vocab_size, instruction_length=16), pretrained_text=False,
        dp=DPConfig(keypoints=8, image_features=16, touch_features=8, down_dims=(16, 32, 32), step_embed_dim=16,
                    trunk_channels=trunk),
        act=ACTConfig(width=32, heads=2, ff_dim=64, encoder_layers=1, decoder_layers=1, vae_layers=1, latent_dim=4,
                      trunk_channels=trunk),
    )


def preset(method: str, stage: int = 1, size: str = "full", **changes) -> PolicyTrainConfig:
    """The issue's settings of ``method`` (``size``: ``full``, or ``cpu-small``: tiny networks, few steps)."""
    family = method.removesuffix("_t")
    if family == "tla":
        base = dict(stage=stage) if stage == 1 else dict(stage=2, steps=20_000, warmup_steps=1_000, peak_lr=2.5e-5)
    elif family == "dp":
        base = dict(steps=50_000, b1=0.95, b2=0.999, weight_decay=1e-6, end_lr_ratio=0.0, grad_clip=None, ema=True)
    elif family == "act":
        base = dict(steps=40_000, batch_size=8, peak_lr=1e-5, warmup_steps=0, end_lr_ratio=1.0, b2=0.999, weight_decay=1e-4,
                    grad_clip=10.0)
    else:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    if size == "cpu-small":
        base.update(_tiny_models(), steps=300 if stage == 1 else 100, warmup_steps=0 if family == "act" else 20,
                    batch_size=8 if family == "act" else 16, log_every=10, checkpoint_every=100, compile_fast=True)
    elif size != "full":
        raise ValueError(f"unknown size {size!r}; choose from ('full', 'cpu-small')")
    return PolicyTrainConfig(method=method, **{**base, **changes})


def optimizer_config(config: PolicyTrainConfig) -> OptimizerConfig:
    warmup = min(config.warmup_steps, config.steps - 1)
    schedule = ScheduleConfig(peak_lr=config.peak_lr, warmup_steps=warmup, total_steps=config.steps,
                              end_lr_ratio=config.end_lr_ratio)
    return OptimizerConfig(schedule=schedule, weight_decay=config.weight_decay, b1=config.b1, b2=config.b2, eps=config.eps,
                           grad_clip_norm=config.grad_clip, frozen_rules=TLA_FROZEN if config.family == "tla" else (),
                           flat=config.flat_optimizer)


def run_dir(out: str | Path, config: PolicyTrainConfig, seed: int) -> Path:
    path = Path(out) / "runs" / config.task / config.method / f"seed{seed}"
    return path / f"stage{config.stage}" if config.method == "tla" else path


def make_model(config: PolicyTrainConfig, touch_dim: int | None = None):
    c = config.model_config(touch_dim)
    return {"tla": TLA, "dp": DiffusionPolicy, "act": ACT}[config.family](c)


def instruction_tokens(text: str, config: TLAConfig, tokenizer=None) -> tuple[np.ndarray, np.ndarray]:
    """(ids (L,), mask (L,)) int32 of the instruction, L = ``config.instruction_length``."""
    if tokenizer is None:
        from fgcltp_jax.text.tokenizer import TextTokenizer

        tokenizer = TextTokenizer.from_pretrained()
    enc = tokenizer.encode_batch([text], max_length=config.instruction_length)
    ids, mask = enc["input_ids"][0], enc["attention_mask"][0]
    if ids.max() >= config.vocab_size + config.num_numeric:
        raise ValueError(f"token id {ids.max()} is past the TLA vocabulary ({config.vocab_size} + {config.num_numeric})")
    return ids, mask


def episode_instructions(demos: TaskDemos, config: TLAConfig, tokenizer=None) -> tuple[np.ndarray, np.ndarray]:
    """The instruction tokens of ``demos``: (L,) ids and mask where every episode has one instruction
    (one task), else (E, L), each episode's own (several tasks, ``data.merge_demos``)."""
    texts = demos.instructions
    if len(set(texts)) == 1:
        return instruction_tokens(texts[0], config, tokenizer)
    tokens = {text: instruction_tokens(text, config, tokenizer) for text in dict.fromkeys(texts)}
    return tuple(np.stack([tokens[text][i] for text in texts]) for i in (0, 1))


# ------------------------------------------------------------------------------ parameters


def merged(config: PolicyTrainConfig, tree: dict) -> dict:
    """The network params of a tree ``{"params", ["lora"]}``: LoRA, if any, merged into the backbone."""
    params = tree["params"]
    if "lora" not in tree:
        return params
    transformer = params["transformer"]
    backbone = lora.merge(transformer["backbone"], tree["lora"], config.lora_alpha, config.lora_rank)
    return {**params, "transformer": {**transformer, "backbone": backbone}}


def inference_params(config: PolicyTrainConfig, state: dict) -> dict:
    """The network params to act with from one seed's train state: DP's EMA, 3D-TLA's LoRA merged."""
    return merged(config, state["ema"] if config.ema else state["params"])


def trainable_count(config: PolicyTrainConfig, tree: dict) -> int:
    """Scalars that train in ``tree`` (``{"params", ["lora"]}``) under this config's freezing rules."""
    return count_params(tree, trainable_mask(tree, optimizer_config(config)))


def _stage1_params(config: PolicyTrainConfig, out: Path, seed: int) -> dict:
    """The finished stage-1 TLA params of ``seed``."""
    stage1 = dataclasses.replace(config, stage=1)
    directory = run_dir(out, stage1, seed) / "checkpoints"
    checkpointer = Checkpointer(directory, create=False)
    try:
        step = checkpointer.latest_step()
        if step is None:
            raise FileNotFoundError(f"no stage-1 checkpoint in {directory}: train stage 1 first")
        state, record = checkpointer.restore(step)
    finally:
        checkpointer.close()
    _check_record(record, stage1, directory)
    if step != record["config"]["steps"]:
        raise ValueError(f"{directory} stopped at step {step} of {record['config']['steps']}: finish stage 1 first")
    return state["params"]["params"]


def stack(trees: list):
    """Per-seed trees -> one tree with a leading seed axis, stacked on the host (no per-shape compile)."""
    return jax.tree.map(lambda *x: np.stack([np.asarray(a) for a in x]), *trees)


def seed_slice(tree, i: int):
    """Seed ``i`` of a stacked tree (numpy leaves stay on the host)."""
    return jax.tree.map(lambda x: np.asarray(x[i]) if isinstance(x, np.ndarray) else x[i], tree)  # 0-d arrays, not numpy scalars


def _touch_dim(data: PolicyData) -> int | None:
    return None if data.touch is None else data.touch.shape[-1]


def _static(config: PolicyTrainConfig) -> PolicyTrainConfig:
    """``config`` with the fields that do not change the compiled programs normalised, so that runs
    differing only in them (other seeds, the task, logging, checkpoints, the optimizer's numbers: an
    argument of the step) share one compile. Whether the gradient is clipped stays: it is the program's."""
    numbers = optimizer_config(config).program()  # which optimizer fields are data: OptimizerConfig's rule
    return dataclasses.replace(config, task=PolicyTrainConfig.task, seeds=tuple(range(len(config.seeds))), log_every=1, checkpoint_every=1,
                               keep_checkpoints=1, steps_per_call=1,
                               from_stage1=True, steps=numbers.schedule.total_steps, warmup_steps=numbers.schedule.warmup_steps,
                               peak_lr=numbers.schedule.peak_lr, end_lr_ratio=numbers.schedule.end_lr_ratio, b1=numbers.b1, b2=numbers.b2,
                               eps=numbers.eps, weight_decay=numbers.weight_decay, grad_clip=numbers.grad_clip_norm)


def optimizer_numbers(config: PolicyTrainConfig) -> np.ndarray:
    """The optimizer's numbers the step takes (``OptimizerConfig.numbers``: schedule, AdamW's, clip)."""
    return optimizer_config(config).numbers()


def _jit(fun, **kwargs) -> dict:
    """``{compile_fast: jitted fun}``."""
    return {False: jax.jit(fun, **kwargs), True: jax.jit(fun, compiler_options=compilation_cache.FAST_COMPILE_OPTIONS, **kwargs)}


def _init_params_one(family: str, model_config, key: jax.Array, data: PolicyData) -> dict:
    """One seed's network params; static on the network alone, so that one compile serves every
    run of the same network, whatever its seeds or schedule."""
    if family == "tla":
        return TLA(model_config).init_params(key)
    model = (DiffusionPolicy if family == "dp" else ACT)(model_config)
    e = t = jnp.zeros(1, jnp.int32)
    if family == "dp":
        obs, actions = dp_batch(data, e, t, model_config.obs_horizon, model_config.horizon)
        return model.init(key, obs, actions, jnp.zeros(1, jnp.int32))["params"]
    return model.init(key, act_batch(data, e, t, model_config.chunk)[0])["params"]


_init_params = _jit(_init_params_one, static_argnums=(0, 1))


def _init_trees(config: PolicyTrainConfig, data: PolicyData, out: Path) -> dict:
    """``{"params": (S, ...), ["lora": (S, ...)]}``, one init per seed."""
    if config.family == "tla" and config.stage == 2:
        if config.from_stage1:
            start = [_stage1_params(config, out, s) for s in config.seeds]
        else:
            fresh = _init_trees(dataclasses.replace(config, stage=1), data, out)["params"]
            start = [seed_slice(fresh, i) for i in range(len(config.seeds))]
        adapters = [lora.init(jax.random.fold_in(jax.random.PRNGKey(s), 2), p["transformer"]["backbone"], config.lora_rank)
                    for s, p in zip(config.seeds, start)]
        return {"params": stack(start), "lora": stack(adapters)}
    network = config.model_config(_touch_dim(data))
    # Init runs per seed, unbatched, so its keys need not be vmap-invariant: rbg compiles far faster.
    init_keys = [jax.random.key(s, impl="rbg") for s in config.seeds]
    params = stack([_init_params[config.compile_fast](config.family, network, k, data) for k in init_keys])
    if config.family == "tla" and config.pretrained_text:
        from fgcltp_jax.models.text_minilm import load_minilm

        one = with_minilm(seed_slice(params, 0), load_minilm()[1])
        shared = stack([(one["language"], one["transformer"]["backbone"])] * len(config.seeds))
        params = {**params, "language": shared[0], "transformer": {**params["transformer"], "backbone": shared[1]}}
    return {"params": params}


# ------------------------------------------------------------------------------ the step


def loss_fn(config: PolicyTrainConfig, model, tree: dict, data: PolicyData, key: jax.Array,
            deterministic: bool = False) -> tuple[jax.Array, dict]:
    """One seed's scalar loss and metrics on a batch drawn from ``data`` with ``key`` (``deterministic``:
    ACT without dropout, for validation)."""
    k_frames, k_noise, k_time, k_drop = jax.random.split(key, 4)
    b = config.batch_size
    e, t = sample_frames(data, k_frames, b)
    c = model.config
    if config.family == "tla":
        obs, actions = tla_batch(data, e, t, c.horizon)
        noise = jax.random.normal(k_noise, actions.shape)
        time = flow.sample_time(k_time, (b,))
        x_t, _ = flow.interpolate(noise, actions, time)
        v = model.velocity(merged(config, tree), obs, x_t, time)
        loss = flow.flow_loss(v, noise, actions)
        return loss, {"loss": loss}
    if config.family == "dp":
        obs, actions = dp_batch(data, e, t, c.obs_horizon, c.horizon)
        noise = jax.random.normal(k_noise, actions.shape)
        steps = diffusion.sample_timesteps(k_time, (b,))
        eps = model.apply({"params": tree["params"]}, obs, diffusion.add_noise(actions, noise, steps), steps)
        loss = diffusion.epsilon_loss(eps, noise)
        return loss, {"loss": loss}
    obs, actions, is_pad = act_batch(data, e, t, c.chunk)
    pred, mu, logvar = model.apply({"params": tree["params"]}, obs, actions, is_pad, deterministic=deterministic,
                                   rngs={"latent": k_noise, "dropout": k_drop})
    l1 = act_loss.l1_chunk_loss(pred, actions, is_pad)
    kl = act_loss.kl_divergence(mu, logvar)
    loss = l1 + config.kl_weight * kl
    return loss, {"loss": loss, "l1": l1, "kl": kl}


def _one_step(config: PolicyTrainConfig, state: dict, data: PolicyData, numbers: jax.Array) -> tuple[dict, dict]:
    """One seed's optimizer step; model and optimizer are rebuilt from the (static) config and the
    tree's paths, the learning rate and AdamW's numbers from ``numbers`` (``optimizer_numbers``), so
    the compiled step depends on nothing else."""
    model = make_model(config, _touch_dim(data))
    opt_config = optimizer_config(config)
    optimizer = make_optimizer(opt_config, state["params"], numbers)
    trainable = trainable_mask(state["params"], opt_config)
    key, sub = jax.random.split(state["key"])

    def loss_of(tree):
        # Frozen leaves behind stop_gradient: XLA then skips their weight gradients (known zeros).
        tree = jax.tree.map(lambda x, train: x if train else jax.lax.stop_gradient(x), tree, trainable)
        return loss_fn(config, model, tree, data, sub)

    grads, metrics = jax.grad(loss_of, has_aux=True)(state["params"])
    updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
    params = optax.apply_updates(state["params"], updates)
    new = {"step": state["step"] + 1, "params": params, "opt_state": opt_state, "key": key}
    if "ema" in state:
        new["ema"] = diffusion.ema_update(state["ema"], params, state["step"])
    # Frozen leaves' gradients are zeros: the norm over the trainable ones is the same.
    norm = flat_global_norm(grads, trainable) if opt_config.flat else optax.tree.norm(grads)
    return new, {**metrics, "grad_norm": norm}


def _opt_init_all(config: PolicyTrainConfig, trees: dict):
    """The optimizer state (S, ...) of stacked trees; the optimizer is rebuilt from the tree's paths."""
    return jax.vmap(make_optimizer(optimizer_config(config), seed_slice(trees, 0)).init)(trees)


def _step_all(config: PolicyTrainConfig, state: dict, data: PolicyData, numbers: jax.Array) -> tuple[dict, dict]:
    return jax.vmap(functools.partial(_one_step, config), in_axes=(0, None, None))(state, data, numbers)


def _steps_all(config: PolicyTrainConfig, state: dict, data: PolicyData, numbers: jax.Array, count: int) -> tuple[dict, dict]:
    """``count`` steps of ``_step_all`` in one program: metrics (count, S)."""
    return jax.lax.scan(lambda s, _: _step_all(config, s, data, numbers), state, None, length=count)


def _val_loss_all(config: PolicyTrainConfig, trees: dict, data: PolicyData) -> jax.Array:
    """(S,) every seed's mean loss over ``val_batches`` fixed batches of ``data`` (the validation episodes)."""
    model = make_model(config, _touch_dim(data))
    keys = jax.random.split(jax.random.PRNGKey(0), config.val_batches)

    def one(tree):
        return jnp.mean(jax.vmap(lambda k: loss_fn(config, model, tree, data, k, deterministic=True)[0])(keys))

    return jax.vmap(one)(trees)


def _packed_step_all(config: PolicyTrainConfig, packing: Packing, packed: dict, data: PolicyData,
                     numbers: jax.Array) -> tuple[dict, dict]:
    state, metrics = _step_all(config, packing.unpack(packed), data, numbers)
    return packing.pack(state), metrics


def _packed_steps_all(config: PolicyTrainConfig, packing: Packing, packed: dict, data: PolicyData, numbers: jax.Array,
                      count: int) -> tuple[dict, dict]:
    state, metrics = _steps_all(config, packing.unpack(packed), data, numbers, count)
    return packing.pack(state), metrics


def _packed_val_loss(config: PolicyTrainConfig, packing: Packing, packed: dict, data: PolicyData) -> jax.Array:
    state = packing.unpack(packed)
    return _val_loss_all(config, state["ema"] if config.ema else state["params"], data)


_opt_init = _jit(_opt_init_all, static_argnums=0)
_val_loss = _jit(_packed_val_loss, static_argnums=(0, 1))
_train_step = _jit(_packed_step_all, static_argnums=(0, 1), donate_argnums=2)
_train_steps = _jit(_packed_steps_all, static_argnums=(0, 1, 5), donate_argnums=2)


def train_step(config: PolicyTrainConfig, packing: Packing, packed: dict, data: PolicyData, numbers) -> tuple[dict, dict]:
    """Every seed's step at once, jitted: the state (S, ...) packed by ``packing`` (``train.packing``: a few
    arrays to pass instead of hundreds), donated -> (packed state, metrics (S,)); the data and the optimizer's
    numbers (``optimizer_numbers`` of the run's config) are shared. ``config`` is static: pass
    ``_static(config)`` so that runs share compiles."""
    return _train_step[config.compile_fast](config, packing, packed, data, numbers)


def train_steps(config: PolicyTrainConfig, packing: Packing, packed: dict, data: PolicyData, numbers,
                count: int) -> tuple[dict, dict]:
    """``count`` of :func:`train_step` as one jitted call: (packed state, metrics (count, S)); ``count`` is static."""
    return _train_steps[config.compile_fast](config, packing, packed, data, numbers, count)


# ------------------------------------------------------------------------------ run folders


def _record(config: PolicyTrainConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def _check_record(record: dict, config: PolicyTrainConfig, where: Path) -> None:
    held = (record.get("method"), record.get("stage"))
    if held != (config.method, config.stage):
        raise ValueError(f"{where} holds a {held[0]} (stage {held[1]}) checkpoint, not {config.method} (stage {config.stage})")
    clock = record.get("config", {}).get("clock", 0)
    if clock != config.clock:
        raise ValueError(f"{where} was trained with clock {clock}, this config has clock {config.clock} (0: none): "
                         "train it into another folder")
    flat = record.get("config", {}).get("flat_optimizer", False)
    if flat != config.flat_optimizer:
        raise ValueError(f"{where} was trained with flat_optimizer={flat}, this config has {config.flat_optimizer}: the optimizer "
                         f"states differ in layout; resume with {'--flat-optimizer' if flat else '--no-flat-optimizer'} or train into another folder")


def _prepare(directory: Path, config: PolicyTrainConfig, normalizers: dict[str, Normalizer], start: int) -> MetricsWriter:
    """Write config and normalisers, keep the metrics up to ``start``."""
    with atomic_path(directory / "config.json") as tmp:
        tmp.write_text(json.dumps({"method": config.method, "stage": config.stage, "config": _record(config)}, indent=1))
    with atomic_path(directory / "normalizer.json") as tmp:
        tmp.write_text(normalizers_to_json(normalizers))
    metrics = directory / "metrics.jsonl"
    if metrics.exists():  # lines past the checkpoint resumed from would be logged twice
        kept = [line for line in metrics.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= start]
        with atomic_path(metrics) as tmp:
            tmp.write_text("".join(line + "\n" for line in kept))
    return MetricsWriter(directory, tensorboard=False)


def _resume(checkpointers: list[Checkpointer], state: dict, config: PolicyTrainConfig) -> tuple[dict, int]:
    """The seeds' state at their latest common checkpoint, or ``state`` at step 0 when none has one."""
    held = [set(c.all_steps()) for c in checkpointers]
    if not any(held):
        return state, 0
    state = jax.device_get(state)  # restore targets on the host: slicing device arrays compiles per shape
    common = set.intersection(*held)
    if not common:
        raise ValueError(f"the seeds {config.seeds} share no checkpoint step ({[sorted(h) for h in held]}): "
                         "rerun with the seeds they were trained with")
    step = max(common)
    restored = []
    for i, c in enumerate(checkpointers):
        _check_record(c.restore_record(step), config, c.directory)
        restored.append(_from_saved(c.restore(step, _to_saved(seed_slice(state, i)))[0], state))
    return stack(restored), step


def _to_saved(state: dict) -> dict:
    """The optimizer state as its list of leaves: its NamedTuples would come back as dicts from a
    checkpoint read without a target (``load_policy``), whose checksum then names other paths."""
    return {**state, "opt_state": jax.tree.leaves(state["opt_state"])}


def _from_saved(saved: dict, like: dict) -> dict:
    return {**saved, "opt_state": jax.tree.unflatten(jax.tree.structure(seed_slice(like["opt_state"], 0)), saved["opt_state"])}


def _last_logged(directory: Path) -> dict:
    lines = [json.loads(line) for line in (directory / "metrics.jsonl").read_text().splitlines() if line.strip()]
    lines = [line for line in lines if line.get("split", "train") == "train"]
    return {k: v for k, v in lines[-1].items() if k not in ("step", "split", "time")} if lines else {}


def check_finite(values: list[dict], first_step: int, seeds: tuple[int, ...]) -> None:
    """``guards.check_finite`` on every step's metrics (``values[k]``: arrays (S,) of step
    ``first_step + k``) and every seed; the error names the step, and the seed in a note."""
    for k, metrics in enumerate(values):
        for i, seed in enumerate(seeds):
            try:
                guards.check_finite({name: metrics[name][i] for name in guards.GUARDED if name in metrics}, first_step + k)
            except guards.NonFiniteLossError as err:
                err.add_note(f"seed {seed} of {seeds}")
                raise


@dataclasses.dataclass
class TrainResult:
    params: list[dict]  # per seed, the inference params (EMA for DP, LoRA merged for 3D-TLA)
    metrics: list[dict]  # per seed, the last logged metrics
    state: dict  # the stacked train state (S, ...), on the host
    normalizers: dict[str, Normalizer]
    trainable: int  # scalars trained per seed
    step: int


def train_seeds(config: PolicyTrainConfig, demos: TaskDemos, features: np.ndarray | None, out: str | Path, *,
                tokenizer=None, stop_after: int | None = None) -> TrainResult:
    """Train (or resume) every seed of ``config`` on ``demos``' training episodes; ``features``
    (E, T, 2, F) are the frozen touch features (``tactile.TouchCache``), unused without touch.

    ``stop_after``: leave after this many steps of this call without a checkpoint, as a preemption would."""
    if demos.task != config.task:
        raise ValueError(f"the demonstrations are of task {demos.task!r}, the config trains {config.task!r}")
    dirs = [run_dir(out, config, s) for s in config.seeds]
    for d in dirs:  # refuse another method's folder before anything is built or written
        if (d / "config.json").exists():
            _check_record(json.loads((d / "config.json").read_text()), config, d)
    train_idx, val_idx = split_episodes(demos.seeds)
    normalizers = fit_normalizers(demos, train_idx, NORMALIZER_KIND[config.method], config.clock)
    touch = None
    if config.use_touch:
        if features is None or features.shape[:3] != (*demos.action.shape[:2], 2):
            raise ValueError(f"{config.method} needs touch features (E, T, 2, F) for actions {demos.action.shape}")
        touch = features
    instruction = episode_instructions(demos, config.tla, tokenizer) if config.family == "tla" else None
    # Every task's data padded to one horizon: one method's arms of every task share one compiled step.
    steps = max(demos.action.shape[1], longest_horizon())
    data = policy_data(demos, train_idx, normalizers, touch, instruction, config.clock, steps)
    val_data = policy_data(demos, val_idx, normalizers, touch, instruction, config.clock, steps) if len(val_idx) and config.val_batches else None

    trees = _init_trees(config, data, Path(out))
    one_tree = seed_slice(trees, 0)
    trainable = trainable_count(config, one_tree)
    state = {
        "step": np.zeros(len(config.seeds), np.int32), "params": trees,
        "opt_state": _opt_init[config.compile_fast](_static(config), trees),
        # Each seed's own batch order, and another in each stage.
        "key": stack([jax.random.fold_in(jax.random.PRNGKey(s), 100 + config.stage) for s in config.seeds]),
    }
    if config.ema:
        state["ema"] = jax.tree.map(np.copy, trees)

    checkpointers = [Checkpointer(d / "checkpoints", keep=config.keep_checkpoints) for d in dirs]
    writers = []
    last = [{} for _ in config.seeds]
    stop = DeferredInterrupt()
    try:
        state, start = _resume(checkpointers, state, config)
        # Packed on the host (no compile) and committed to one device, whether fresh or restored (orbax commits).
        host = jax.device_get(state)
        packing = Packing.of(host, lead=1, packed=pack_by_default(config.pack_state))
        packed = jax.device_put(packing.pack(host, np), jax.devices()[0])
        del host, state
        writers = [_prepare(d, config, normalizers, start) for d in dirs]
        last = [_last_logged(d) for d in dirs]
        static, numbers = _static(config), jax.device_put(optimizer_numbers(config), jax.devices()[0])

        def write(window):
            """Check and write one logging window: (its first step, its last, its calls' metrics, the validation
            losses); a call of several steps gave its metrics with a leading step axis."""
            start_step, end_step, calls, val = jax.device_get(window)
            metrics = [m for n, c in calls for m in ([c] if n == 1 else [{k: v[j] for k, v in c.items()} for j in range(n)])]
            check_finite(metrics, start_step, config.seeds)
            for i, writer in enumerate(writers):
                last[i] = {k: float(np.mean([v[k][i] for v in metrics])) for k in metrics[0]}
                writer.write(end_step, last[i])
                if val is not None:
                    writer.write(end_step, {"loss": float(val[i])}, prefix="val")

        # A window is read back one window late, so that reading it never waits on the steps the device
        # is still running; a checkpoint first writes every window up to its step.
        # A call never runs past a logging or checkpoint step; a shorter stretch (the run's or this call's end)
        # runs one step a call.
        pending, first, in_flight = [], start + 1, None
        end = config.steps if stop_after is None else min(config.steps, start + stop_after)
        step, k = start, config.steps_per_call
        stop.install()  # Ctrl-C or SIGTERM from here on: a checkpoint at the step reached, then KeyboardInterrupt
        while step < end:
            count = min(k - step % k, end - step)
            if count == k and k > 1:
                packed, metrics = train_steps(static, packing, packed, data, numbers, k)
            else:
                count = 1
                packed, metrics = train_step(static, packing, packed, data, numbers)
            pending.append((count, metrics))
            step += count
            stopping = stop.requested  # read once: a signal may come while this step is written
            save = stopping or step % config.checkpoint_every == 0 or step == config.steps
            if save or step % config.log_every == 0:
                val = None
                if val_data is not None:  # the weights inference uses: DP's EMA, 3D-TLA's LoRA in the tree
                    val = _val_loss[config.compile_fast](static, packing, packed, val_data)
                window = (first, step, pending, val)
                jax.tree.map(lambda x: x.copy_to_host_async(), ([m for _, m in pending], val))
                if in_flight is not None:
                    write(in_flight)
                in_flight, pending, first = window, [], step + 1
            if save:
                if stopping:
                    print(f"interrupted: saving a checkpoint at step {step}", flush=True)
                write(in_flight)
                in_flight = None
                record = {"method": config.method, "stage": config.stage, "step": step, "config": _record(config),
                          "normalizers": json.loads(normalizers_to_json(normalizers))}
                host = packing.unpack(jax.device_get(packed), np)
                for i, c in enumerate(checkpointers):
                    c.save(step, _to_saved(seed_slice(host, i)), {**record, "seed": config.seeds[i]}, {"loss": last[i]["loss"]})
                if stopping:
                    raise KeyboardInterrupt
        if in_flight is not None:  # a call stopped early (``stop_after``) still writes what it logged
            write(in_flight)
    finally:
        stop.restore()
        for c in checkpointers:
            c.close()
        for w in writers:
            w.close()
    host = packing.unpack(jax.device_get(packed), np)
    per_seed = [seed_slice(host, i) for i in range(len(config.seeds))]
    return TrainResult(
        params=[inference_params(config, s) for s in per_seed], metrics=last, state=host, normalizers=normalizers,
        trainable=trainable, step=int(host["step"][0]),
    )


def load_policy(directory: str | Path, method: str | None = None) -> tuple[Any, dict, dict[str, Normalizer], PolicyTrainConfig]:
    """``(model, inference params, normalisers, config)`` of one seed's run folder at its latest
    checkpoint; ``method`` given and different from the checkpoint's is an error."""
    directory = Path(directory)
    checkpointer = Checkpointer(directory / "checkpoints", create=False)
    try:
        step = checkpointer.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {directory / 'checkpoints'}")
        held = checkpointer.restore_record(step)["method"]
        if method is not None and method != held:
            raise ValueError(f"{directory} holds a {held} checkpoint, not {method}")
        state, record = checkpointer.restore(step)
    finally:
        checkpointer.close()
    config = cli.from_dict(PolicyTrainConfig, record["config"])
    params = inference_params(config, state)
    touch_dim = params["touch"]["ln_in"]["scale"].shape[-1] if config.family == "tla" and config.use_touch else None
    normalizers = normalizers_from_json(json.dumps(record["normalizers"]))
    return make_model(config, touch_dim), params, normalizers, config


__all__ = [
    "TLA_FROZEN", "PolicyTrainConfig", "preset", "optimizer_config", "run_dir", "make_model", "instruction_tokens", "episode_instructions", "stack",
    "seed_slice", "merged", "inference_params", "trainable_count", "loss_fn", "train_step", "train_steps", "optimizer_numbers", "check_finite", "TrainResult",
    "train_seeds", "load_policy",
]
