"""The pretraining loop: one jitted, donated, data-parallel step; orbax checkpoints; exact resume.

``train(config)`` starts or resumes the run in ``config.workdir``: it restores the latest checkpoint
when there is one and continues at the same step of the same epoch (the loader's order is a pure
function of (seed, epoch), so a resumed run sees exactly the batches the uninterrupted one would).
A corrupt latest checkpoint stops it (``checkpoints.CorruptCheckpointError``) unless
``resume_from_last_good``. Every step's loss and grad norm are checked (``guards.check_finite``) once the
next step is dispatched, and a step's own before it is logged or saved: a non-finite one stops the run
with ``NonFiniteLossError`` naming that step, and no state after it is saved.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm import tqdm

from fgcltp_jax.data.augment import AugmentConfig
from fgcltp_jax.data.loader import LoaderConfig, TactileLoader
from fgcltp_jax.data.targets import NUM_TARGETS
from fgcltp_jax.text.tokenizer import TextTokenizer
from fgcltp_jax.train import losses, sharding
from fgcltp_jax.train.checkpoints import Checkpointer
from fgcltp_jax.train.guards import NonFiniteLossError, check_finite
from fgcltp_jax.train.interrupt import DeferredInterrupt
from fgcltp_jax.train.metrics import MetricsWriter
from fgcltp_jax.models.fgcltp import FGCLTP, ModelConfig
from fgcltp_jax.train.optim import OptimizerConfig, ScheduleConfig, make_optimizer, trainable_mask

MODEL_INPUTS = ("points", "image", "input_ids", "attention_mask", "caption_id", "targets", "target_valid")


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    data: str = "outputs/contact3d"
    """Dataset folder (data_tools.generate)."""
    workdir: str = "outputs/pretrain/fgcltp"
    model: ModelConfig = ModelConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    batch_size: int = 32
    epochs: int = 2
    max_steps: int | None = None
    """Stop after this many steps in all (None: the epochs decide)."""
    seed: int = 0
    lambda_tactile_text: float = 1.0
    lambda_tactile_image: float = 1.0
    lambda_text_image: float = 1.0
    regression_weight: float = 1.0
    magnitude_order_weight: float = 0.0
    """Weight of the optional magnitude-ordering regulariser of the numeric-token rows (0 = off)."""
    pretrained_text: bool = True
    """Start the text tower from the MiniLM weights (else random: tests, benchmarks and the CLIP tower)."""
    paraphrases: bool = True
    augment: AugmentConfig = AugmentConfig()
    """Marker dropout and in-plane rotations (labels rotated to match) of training batches."""
    loader_workers: int = 0
    """Processes that build training batches (``LoaderConfig.workers``; -1: all cores but two)."""
    log_every: int = 10
    checkpoint_every: int = 100
    keep_checkpoints: int = 3
    resume_from_last_good: bool = False
    """When the latest checkpoint is corrupt, move it to WORKDIR/checkpoints.corrupt and resume from the
    newest good one (otherwise the run stops with CorruptCheckpointError)."""
    progress: bool = True
    coordinator_address: str | None = None
    """Multi-host: jax.distributed coordinator host:port (with num_processes and process_id)."""
    num_processes: int | None = None
    process_id: int | None = None


class TrainState(struct.PyTreeNode):
    step: jax.Array
    params: dict
    opt_state: optax.OptState


def align_weights(config: PretrainConfig) -> dict[tuple[str, str], float]:
    weights = {
        ("tactile", "text"): config.lambda_tactile_text,
        ("tactile", "image"): config.lambda_tactile_image,
        ("text", "image"): config.lambda_text_image,
    }
    present = set(config.model.modalities)
    return {pair: w for pair, w in weights.items() if set(pair) <= present and w > 0}


def loss_fn(params, batch, model: FGCLTP, config: PretrainConfig):
    out = model.apply({"params": params}, batch)
    same_text = losses.same_text_matrix(batch["caption_id"])
    embeddings = {k: out[k] for k in config.model.modalities}
    align, metrics = losses.tri_modal_loss(embeddings, out["logit_scale"], weights=align_weights(config), same_text=same_text)
    total = align
    if config.model.regression:
        regression = losses.regression_loss(out["regression"], batch["targets"], batch["target_valid"])
        metrics["regression"] = regression
        total = losses.total_loss(align, regression, config.regression_weight)
    if config.magnitude_order_weight > 0:
        order = losses.magnitude_order_loss(params["text"]["word_embeddings"]["numeric"])
        metrics["magnitude_order"] = order
        total = total + config.magnitude_order_weight * order
    metrics["align"] = align
    metrics["loss"] = total
    return total, metrics


def trainable_grads(params, batch, model: FGCLTP, config: PretrainConfig):
    """(gradients, metrics) of ``loss_fn``, with frozen parameters behind stop_gradient: their
    gradients are known zeros, so XLA drops the weight-gradient products of the frozen text tower (the
    gradient still flows through its activations to the numeric-token rows). The update is the same,
    since the optimizer zeroes frozen updates anyway, and the step is cheaper (docs/results.md)."""
    trainable = trainable_mask(params, config.optimizer)

    def loss_of_trainable(p):
        p = jax.tree.map(lambda x, t: x if t else jax.lax.stop_gradient(x), p, trainable)
        return loss_fn(p, batch, model, config)

    return jax.grad(loss_of_trainable, has_aux=True)(params)


def make_train_step(model: FGCLTP, optimizer: optax.GradientTransformation, config: PretrainConfig, mesh):
    """The jitted step: state donated, batch split over the mesh, everything else replicated."""

    def step(state: TrainState, batch):
        grads, metrics = trainable_grads(state.params, batch, model, config)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        params = {**params, "logit_scale": losses.clamp_logit_scale(params["logit_scale"])}
        metrics["grad_norm"] = optax.tree.norm(grads)
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

    replicated = sharding.replicated(mesh)
    data = sharding.data_sharding(mesh)
    return jax.jit(step, in_shardings=(replicated, data), out_shardings=(replicated, replicated), donate_argnums=0)


def _model_batch(batch: dict) -> dict:
    return {k: batch[k] for k in MODEL_INPUTS if k in batch}


def build(config: PretrainConfig, sample_batch: dict):
    """(model, optimizer, initial state) for ``config``; the text tower from MiniLM if asked."""
    if config.model.num_targets != NUM_TARGETS:
        raise ValueError(f"model.num_targets is {config.model.num_targets}, but the data has {NUM_TARGETS} regression targets")
    if config.pretrained_text and config.model.text_tower != "minilm":
        raise ValueError(f"no pretrained weights ship for the {config.model.text_tower!r} text tower: set pretrained_text=False (random init)")
    model = FGCLTP(config.model)
    # Parameters depend on the shapes, not the batch size: initialise on one sample, jitted, which is
    # faster than an eager init on a full batch and gives the same values.
    one = jax.tree.map(lambda x: jnp.asarray(x)[:1], _model_batch(sample_batch))
    params = jax.jit(model.init)(jax.random.key(config.seed), one)["params"]
    params = jax.tree.map(lambda x: x, params)  # plain dict
    if config.pretrained_text:
        from fgcltp_jax.models.text_minilm import load_minilm

        _, text_params, _ = load_minilm()
        if jax.tree.structure(text_params) != jax.tree.structure(params["text"]):
            raise ValueError("the pretrained MiniLM parameters do not fit the model's text tower config")
        params = {**params, "text": text_params}
    optimizer = make_optimizer(config.optimizer, params)
    state = TrainState(step=jnp.asarray(0, jnp.int32), params=params, opt_state=optimizer.init(params))
    return model, optimizer, state


def loader_for(config: PretrainConfig, split: str = "train", tokenizer=None) -> TactileLoader:
    """The loader of ``split`` as the run trains on it (shuffled and augmented only for "train"); the
    captions are tokenised by ``tokenizer`` (default: ``TextTokenizer.from_pretrained()``, the
    installed MiniLM's WordPiece and the numeric tokens, which both text towers read)."""
    loader_config = LoaderConfig(
        batch_size=config.batch_size,
        split=split,
        seed=config.seed,
        shuffle=split == "train",
        caption_style=config.model.caption_style,
        paraphrases=config.paraphrases and split == "train",
        displacement_channels=config.model.displacement_channels,
        augment=config.augment if split == "train" else AugmentConfig(),
        workers=config.loader_workers if split == "train" else 0,
    )
    return TactileLoader(config.data, loader_config, tokenizer=tokenizer or TextTokenizer.from_pretrained())


def _record(config: PretrainConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def _save_on_interrupt(checkpointer: Checkpointer, state: TrainState, config: PretrainConfig, start: int, last: dict, step_metrics) -> None:
    """Ctrl-C keeps the work done so far: a checkpoint at the current step, so the next run resumes
    there. A second Ctrl-C can land inside a step (the first only sets ``DeferredInterrupt``'s flag);
    the state passed in was then donated to that step and is gone, and the run resumes from the last
    regular checkpoint."""
    try:
        step = int(state.step)
        if step > start and checkpointer.latest_step() != step:
            if step_metrics is not None:  # never a checkpoint of a non-finite step
                check_finite(step_metrics, step)
            print(f"interrupted: saving a checkpoint at step {step}", flush=True)
            metrics = {"loss": last["loss"]} if "loss" in last else None
            checkpointer.save(step, state, {"config": _record(config), "step": step}, metrics)
    except RuntimeError as err:  # a donated (deleted) buffer
        print(f"interrupted inside a step ({err}); resume from checkpoint {checkpointer.latest_step()}", flush=True)
    except NonFiniteLossError as err:
        print(f"interrupted: not saved, {err}; resume from checkpoint {checkpointer.latest_step()}", flush=True)


def _total_steps(config: PretrainConfig, steps_per_epoch: int) -> int:
    total = steps_per_epoch * config.epochs
    return total if config.max_steps is None else min(total, config.max_steps)


def finished(config: PretrainConfig) -> bool:
    """Whether the run in ``config.workdir`` has its final checkpoint. Cheap: no loader workers, model or
    compilation, so a script can skip a finished stage (``train`` on it would build all three to
    take no step)."""
    directory = Path(config.workdir) / "checkpoints"
    if not directory.is_dir():
        return False
    loader = loader_for(dataclasses.replace(config, loader_workers=0))
    total = _total_steps(config, len(loader))
    loader.close()
    checkpointer = Checkpointer(directory, keep=config.keep_checkpoints, create=False)
    try:
        return checkpointer.latest_step() == total
    finally:
        checkpointer.close()


def train(config: PretrainConfig, *, stop_after: int | None = None) -> dict:
    """Train (or resume) and return the last logged metrics; checkpoints and metrics in the workdir.

    ``stop_after``: leave after this many steps of this call without a final checkpoint, as a
    preemption would (for time-sliced jobs and tests); the next call resumes from the last checkpoint.
    """
    sharding.initialize_distributed(config.coordinator_address, config.num_processes, config.process_id)
    mesh = sharding.make_mesh()
    sharding.check_batch_size(config.batch_size, mesh)
    workdir = Path(config.workdir)
    loader = loader_for(config)
    steps_per_epoch = len(loader)
    total_steps = _total_steps(config, steps_per_epoch)
    warmup = min(config.optimizer.schedule.warmup_steps, max(total_steps - 1, 0))
    schedule = dataclasses.replace(config.optimizer.schedule, warmup_steps=warmup, total_steps=max(total_steps, warmup + 1))
    config = dataclasses.replace(config, optimizer=dataclasses.replace(config.optimizer, schedule=schedule))

    first = next(iter(loader.epoch(0)))
    model, optimizer, state = build(config, first)
    checkpointer = Checkpointer(workdir / "checkpoints", keep=config.keep_checkpoints)
    try:
        restored = checkpointer.restore_latest(state, fall_back=config.resume_from_last_good)
    except BaseException:  # close orbax's and the loader's threads, or they outlive the error noisily
        checkpointer.close()
        loader.close()
        raise
    if restored is not None:
        state = restored[1]
    start = int(state.step)
    state = jax.device_put(state, sharding.replicated(mesh))
    step_fn = make_train_step(model, optimizer, config, mesh)
    writer = MetricsWriter(workdir)
    last: dict = {}
    bar = tqdm(total=total_steps, initial=start, unit="step", disable=not config.progress, dynamic_ncols=True)
    clock, seen = time.perf_counter(), 0
    await_each = mesh.devices.size > 1 and jax.default_backend() == "cpu"
    in_flight = None
    batches = None
    stop = DeferredInterrupt().install()  # Ctrl-C from here on stops at a step boundary
    try:
        step = start
        for epoch in itertools.count(start // steps_per_epoch):
            if step >= total_steps or (stop_after is not None and step - start >= stop_after):
                break
            batches = loader.epoch(epoch, start=step - epoch * steps_per_epoch)
            for batch in batches:
                if step >= total_steps or (stop_after is not None and step - start >= stop_after):
                    break
                if stop.requested:  # Ctrl-C came during the last step or the wait for this batch
                    raise KeyboardInterrupt
                state, metrics = step_fn(state, sharding.shard_batch(_model_batch(batch), mesh))
                # Back-to-back sharded steps on many host CPU devices can stall a collective's
                # rendezvous, so there each step is awaited. Elsewhere the previous step is: one
                # step queues behind the running one, and the device never waits for the host.
                jax.block_until_ready(metrics if await_each else in_flight)
                if in_flight is not None:  # the previous step, awaited just now: its exact step, no extra wait
                    check_finite(in_flight, step)
                in_flight = metrics
                step += 1
                seen += config.batch_size
                if step % config.log_every == 0 or step == total_steps:
                    metrics = jax.device_get(metrics)
                    check_finite(metrics, step)
                    rate = seen / max(time.perf_counter() - clock, 1e-9)
                    last = {**{k: float(v) for k, v in metrics.items()}, "samples_per_s": rate, "epoch": epoch}
                    writer.write(step, last)
                    acc = last.get("acc/tactile_to_text", last.get("acc/image_to_text", 0.0))
                    bar.set_postfix(loss=f"{last['loss']:.3f}", acc=f"{acc:.2f}", sps=f"{rate:.0f}")
                    clock, seen = time.perf_counter(), 0
                if step % config.checkpoint_every == 0 or step == total_steps:
                    check_finite(metrics, step)
                    checkpointer.save(step, state, {"config": _record(config), "step": step}, {"loss": float(metrics["loss"])})
                bar.update(1)
            if hasattr(batches, "close"):
                batches.close()
    except KeyboardInterrupt:
        _save_on_interrupt(checkpointer, state, config, start, last, in_flight)
        raise
    finally:
        stop.restore()
        bar.close()
        # The epoch's prefetch thread first: left running, it keeps using the worker pool while the
        # pool shuts down, which can deadlock in CPython's ProcessPoolExecutor before 3.12.8
        # (gh-125451); seen as a hang after Ctrl-C.
        if hasattr(batches, "close"):
            batches.close()
        loader.close()
        checkpointer.close()
        writer.close()
    return {**last, "step": int(state.step), "params": state.params}
