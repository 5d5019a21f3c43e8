"""The pretraining loop: one jitted, donated, data-parallel step; orbax checkpoints; exact resume.

``seeds = S`` trains S seeds as one program: the step vmapped over a leading seed axis of the state
and the batch (``train.seeds``: each seed its own init, data order and augmentation, its own run folder
``WORKDIR/seed<s>``), one compile for all of them.

``train(config)`` starts or resumes the run in ``config.workdir``: it restores the latest checkpoint
when there is one and continues at the same step of the same epoch (the loader's order is a pure
function of (seed, epoch), so a resumed run sees exactly the batches the uninterrupted one would).
A corrupt latest checkpoint stops it (``checkpoints.CorruptCheckpointError``) unless
``resume_from_last_good``. Every step's loss and grad norm are checked (``guards.check_finite``) once the
next step is dispatched, and a step's own before it is logged or saved: a non-finite one stops the run
with ``NonFiniteLossError`` naming that step, and no state after it is saved.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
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
from fgcltp_jax.train import compilation_cache, losses, sharding
from fgcltp_jax.train.checkpoints import Checkpointer
from fgcltp_jax.train.guards import NonFiniteLossError, check_finite
from fgcltp_jax.train.interrupt import DeferredInterrupt
from fgcltp_jax.train.metrics import MetricsWriter
from fgcltp_jax.train.seeds import SeedCheckpoints, claim, per_seed, seed_values, seed_workdirs, stack
from fgcltp_jax.models.fgcltp import FGCLTP, ModelConfig
from fgcltp_jax.train.optim import OptimizerConfig, make_optimizer, numeric_rows_frozen, trainable_mask
from fgcltp_jax.train.packing import Packing, pack_by_default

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
    seeds: int = 1
    """Seeds trained together as one vmapped program: seed, seed + 1, ..., each its own init, data order
    and augmentation, each a run of its own in WORKDIR/seed<s> (1: WORKDIR is the run)."""
    seeds_at_once: int | None = None
    """With several seeds, how many the step program runs at once (vmapped); the others take their turn in the
    same program, that many at a time (``jax.lax.map`` with ``batch_size``): one compile still, the memory of
    that many seeds' steps (5 base seeds of batch 256 do not fit one 80 GB H100; docs/results.md). Where it
    does not divide the seeds, the remainder runs through a second vmapped copy of the step in that program
    (``lax.map``'s remainder): two step bodies to compile. None: all at once. One device only
    (seeds split over devices already run side by side)."""
    pack_state: bool | None = False
    """Pass the train state to the step packed into one vector per dtype (``train.packing``): a GPU call's host
    time grows with the arrays it passes, and the state is about a thousand. Off by default: the loop keeps
    the next step queued, so that host time overlaps the device's step, and then the packed step's copies
    made a base step slower on an H100 (docs/results.md). None: packed unless the default backend is the
    CPU (``train.packing.pack_by_default``, the policies' rule). The same training either way."""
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

    def __post_init__(self):
        seed_values(self.seed, self.seeds)  # a clear error for --seeds 0
        if self.seeds_at_once is not None and (isinstance(self.seeds_at_once, bool) or not isinstance(self.seeds_at_once, int)
                                               or self.seeds_at_once < 1):
            raise ValueError(f"seeds_at_once must be a positive int or None, got {self.seeds_at_once!r}")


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


def optimizer_of(optimizer: OptimizerConfig, config: PretrainConfig) -> OptimizerConfig:
    """The optimizer config a run trains with: ``optimizer``, with the numeric-token rows frozen where
    nothing reads them (captions without numeric tokens and no magnitude-order loss:
    ``optim.numeric_rows_frozen``)."""
    reads_rows = config.model.caption_style == "tokens" or config.magnitude_order_weight > 0
    if "text" not in config.model.modalities or reads_rows:
        return optimizer
    return numeric_rows_frozen(optimizer)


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


class TrainStep:
    """The jitted train step with its optimizer's numbers bound: called (and lowered) as ``step(state,
    batch)``, it passes ``OptimizerConfig.numbers`` (the schedule, AdamW's, the clipping norm) to the
    program as an argument, so runs that differ only in them (a learning-rate or weight-decay sweep,
    another length) share one compiled program."""

    def __init__(self, program, numbers: jax.Array, packing: Packing | None = None, mesh=None):
        self.program, self.numbers = program, numbers  # program: jitted, or compiled by ``compiled``
        self.packing, self.mesh = packing, mesh

    def __call__(self, state, batch):
        return self.program(state, batch, self.numbers)

    def lower(self, state, batch):
        return self.program.lower(state, batch, self.numbers)

    def compiled(self, state, batch, on_lowered=None) -> TrainStep:
        """The step compiled now for the shapes of ``state`` and ``batch``: calls then compile nothing.
        ``on_lowered()`` is called between the tracing and the compile (or the compilation cache's read),
        so that a start-up log can time them apart."""
        lowered = self.lower(state, batch)
        if on_lowered is not None:
            on_lowered()
        return TrainStep(lowered.compile(), self.numbers, self.packing, self.mesh)

    @property
    def packed(self) -> bool:
        return self.packing is not None and self.packing.packed

    def pack(self, state):
        """The state as the step takes it: packed (``PretrainConfig.pack_state``) or as it is."""
        return _conversions(self.packing, self.mesh)[0](state) if self.packed else state

    def unpack(self, state):
        """The train state (a ``TrainState``) from what the step takes and returns (a save, the result)."""
        return _conversions(self.packing, self.mesh)[1](state) if self.packed else state


@functools.lru_cache(maxsize=8)
def _conversions(packing: Packing, mesh):
    where = sharding.state_sharding(mesh)
    # Not donated: XLA cannot write the packed vectors into the tree's buffers; the tree goes when it is dropped.
    return (jax.jit(packing.pack, out_shardings=where), jax.jit(packing.unpack, out_shardings=where))


def state_packing(config: PretrainConfig, state) -> Packing:
    """The packing of ``state`` (arrays or their shapes; a leading seed axis with several seeds), packed as
    ``config.pack_state`` says."""
    return Packing.of(state, lead=1 if config.seeds > 1 else 0, packed=pack_by_default(config.pack_state))


def program_config(config: PretrainConfig) -> PretrainConfig:
    """``config`` with the fields its train step's program does not read normalised (the data and work
    folders, the length, the seed, the loader, logging, checkpoints, the optimizer's numbers, whether the
    text tower starts from MiniLM, ``pack_state``: the step's packing is its own argument, ``seeds_at_once`` where it leaves all the seeds at
    once): runs that differ only in them run one traced step. That a normalised
    field leaves the step's program as it is, is tested (test_pretrain)."""
    return dataclasses.replace(
        config, data="", workdir="", epochs=1, max_steps=None, seed=0, pretrained_text=False, paraphrases=False,
        augment=AugmentConfig(), loader_workers=0, log_every=1, checkpoint_every=1, keep_checkpoints=1,
        resume_from_last_good=False, progress=False, optimizer=config.optimizer.program(), pack_state=None,
        seeds_at_once=config.seeds_at_once if config.seeds_at_once is not None and config.seeds_at_once < config.seeds else None)


def make_train_step(model: FGCLTP, config: PretrainConfig, mesh, packing: Packing | None = None) -> TrainStep:
    """The jitted step: state donated, batch split over the mesh, everything else replicated; with
    several seeds, vmapped over the leading seed axis of state, batch and metrics. The optimizer is
    ``config.optimizer``'s (``make_optimizer``), its numbers an argument of the program. Runs in one
    process with one ``program_config`` (a sweep's, a resumed run's) share the jitted function, so the
    step is traced and compiled (or read from the persistent cache) once. ``packing``: the state as the step
    takes and returns it (``state_packing``; None: the tree)."""
    everywhere = sharding.replicated(mesh)
    return TrainStep(_step_program(model, program_config(config), mesh, packing), jax.device_put(config.optimizer.numbers(), everywhere),
                     packing, mesh)


@functools.lru_cache(maxsize=8)
def _step_program(model: FGCLTP, config: PretrainConfig, mesh, packing: Packing | None = None):
    def step(state: TrainState, batch, numbers):
        grads, metrics = trainable_grads(state.params, batch, model, config)
        optimizer = make_optimizer(config.optimizer, state.params, numbers)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        params = {**params, "logit_scale": losses.clamp_logit_scale(params["logit_scale"])}
        metrics["grad_norm"] = optax.tree.norm(grads)
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

    state_sharding = sharding.state_sharding(mesh)
    data = sharding.data_sharding(mesh)
    everywhere = sharding.replicated(mesh)
    fn = jax.vmap(step, in_axes=(0, 0, None)) if config.seeds > 1 else step
    if config.seeds > 1 and config.seeds_at_once is not None and config.seeds_at_once < config.seeds:
        if mesh.shape.get(sharding.SEED, 1) > 1:
            raise ValueError(f"seeds_at_once={config.seeds_at_once} runs one device's seeds in turns, but the {config.seeds} seeds are "
                             f"split over {mesh.shape[sharding.SEED]} devices: leave it None there")
        seed_step = step

        def step(state, batch, numbers):  # named as the others: the cache's file names say jit_step
            return jax.lax.map(lambda one: seed_step(*one, numbers), (state, batch), batch_size=config.seeds_at_once)

        fn = step
    if packing is not None and packing.packed:
        tree_step = fn

        def step(packed, batch, numbers):  # named as the tree's: the cache's file names say jit_step either way
            state, metrics = tree_step(packing.unpack(packed), batch, numbers)
            return packing.pack(state), metrics

        fn = step

    return jax.jit(fn, in_shardings=(state_sharding, data, everywhere), out_shardings=(state_sharding, state_sharding), donate_argnums=0)


def _model_batch(batch: dict) -> dict:
    return {k: batch[k] for k in MODEL_INPUTS if k in batch}


def _init_program(config: PretrainConfig, model: FGCLTP, sample_batch: dict, traced: bool = False):
    """(the jitted init ``build`` runs, its one-sample batch, whether the text tower is loaded pretrained);
    ``traced``: it runs inside a trace (``jax.eval_shape``), where a nested jit takes no compile options."""
    # Parameters depend on the shapes, not the batch size: initialise on one sample, jitted, which is
    # faster than an eager init on a full batch and gives the same values.
    one = jax.tree.map(lambda x: jnp.asarray(x)[:1], _model_batch(sample_batch))
    pretrained = config.pretrained_text and "text" in config.model.modalities
    # A pretrained text tower is loaded, not initialised: the init leaves it out (FGCLTP's text=False).
    # The init runs once, on the host CPU (``_on_host``): compiled at backend level 0 it compiles in about
    # half the time, to the same values (the tiny and base towers checked; test_pretrain compares a build with a
    # default-compiled init).
    return _jitted_init(model, not pretrained, _host_cpu() is not None and not traced), one, pretrained


@functools.lru_cache(maxsize=8)
def _jitted_init(model: FGCLTP, text: bool, fast: bool):
    """The jitted init, one a model in a process (a sweep's runs trace it once)."""
    options = compilation_cache.FAST_COMPILE_OPTIONS if fast else None
    return jax.jit(functools.partial(model.init, text=text), compiler_options=options)


@functools.lru_cache(maxsize=8)
def _jitted_opt_init(optimizer: OptimizerConfig, tree):
    """The jitted optimizer init for params of structure ``tree``: the state depends on the rules and the
    structure, not the numbers (``OptimizerConfig.program``)."""
    shapes = jax.tree.unflatten(tree, [0.0] * tree.num_leaves)
    return jax.jit(make_optimizer(optimizer, shapes).init)


def build(config: PretrainConfig, sample_batch: dict, traced: bool = False):
    """(model, initial state) for ``config``; the text tower from MiniLM if asked. With
    several seeds the state is stacked on a leading seed axis, seed k initialised exactly as a one-seed
    run of that seed is. ``sample_batch``: a batch of one seed (only its shapes are used); ``traced``: built
    inside ``jax.eval_shape`` (``compile_ahead``)."""
    if config.model.num_targets != NUM_TARGETS:
        raise ValueError(f"model.num_targets is {config.model.num_targets}, but the data has {NUM_TARGETS} regression targets")
    if config.pretrained_text and config.model.text_tower != "minilm":
        raise ValueError(f"no pretrained weights ship for the {config.model.text_tower!r} text tower: set pretrained_text=False (random init)")
    model = FGCLTP(config.model)
    with _on_host():
        return model, _initial_state(config, model, sample_batch, traced)


def _on_host():
    """Where the initial state is made: the host CPU, as uncommitted arrays that the caller's device_put
    moves. A GPU would compile the init's whole forward pass and every eager op of the optimizer's
    init, the bulk of a cold start there. Where the CPU backend is switched off (``JAX_PLATFORMS=cuda``),
    the default device."""
    host = _host_cpu()
    return contextlib.nullcontext() if host is None else jax.default_device(host)


def _host_cpu():
    """The host CPU device, or None where the CPU backend is switched off."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def _initial_state(config: PretrainConfig, model: FGCLTP, sample_batch: dict, traced: bool = False):
    init, one, pretrained = _init_program(config, model, sample_batch, traced)
    every = [jax.tree.map(lambda x: x, init(jax.random.key(s), one)["params"]) for s in seed_values(config.seed, config.seeds)]
    if pretrained:
        from fgcltp_jax.models.text_minilm import load_minilm

        _, text_params, _ = load_minilm()
        shapes = jax.eval_shape(model.init, jax.random.key(0), one)["params"]["text"]
        fits = jax.tree.structure(text_params) == jax.tree.structure(shapes) and all(
            a.shape == b.shape for a, b in zip(jax.tree.leaves(text_params), jax.tree.leaves(shapes)))
        if not fits:
            raise ValueError("the pretrained MiniLM parameters do not fit the model's text tower config")
        every = [{**params, "text": text_params} for params in every]
    # One program: run op by op, the init compiles a small program for each leaf's shape (seconds on a CPU).
    opt_init = _jitted_opt_init(config.optimizer.program(), jax.tree.structure(every[0]))
    states = [TrainState(step=jnp.asarray(0, jnp.int32), params=params, opt_state=opt_init(params)) for params in every]
    return states[0] if config.seeds == 1 else stack(states)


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


def seed_configs(config: PretrainConfig) -> list[PretrainConfig]:
    """The config of each seed of ``config`` as a run of its own (one seed: ``config`` itself): what
    its checkpoints record, so that each seed restores and evaluates alone."""
    if config.seeds == 1:
        return [config]
    seeds = seed_values(config.seed, config.seeds)
    return [dataclasses.replace(config, seed=s, seeds=1, seeds_at_once=None, workdir=str(w)) for s, w in zip(seeds, seed_workdirs(config.workdir, seeds))]


def _step_of(state: TrainState) -> int:
    """The state's step (every seed's: they step together)."""
    return int(np.asarray(state.step).reshape(-1)[0])


def _save(checkpoints: SeedCheckpoints, step: int, state: TrainState, runs: list[PretrainConfig], losses: list[float] | None) -> None:
    """A checkpoint of every seed at ``step``; ``losses``: each seed's loss at that step (or None)."""
    kept = [None if losses is None else {"loss": loss} for loss in losses or [None] * len(runs)]
    checkpoints.save(step, state, [{"config": _record(run), "step": step} for run in runs], kept)


def _check(metrics, step: int, runs: list[PretrainConfig]) -> None:
    check_finite(metrics, step, seeds=[run.seed for run in runs] if len(runs) > 1 else None)


def _save_on_interrupt(checkpoints: SeedCheckpoints, state_of, runs: list[PretrainConfig], start: int, last: list[dict], step_metrics) -> None:
    """A stop request (Ctrl-C, SIGTERM) keeps the work done so far: a checkpoint at the current step, so
    the next run resumes there. A second one can land inside a step (the first only sets ``DeferredInterrupt``'s flag);
    the state passed in was then donated to that step and is gone, and the run resumes from the last
    regular checkpoint. ``state_of()``: the TrainState (unpacked from the step's)."""
    try:
        state = state_of()
        step = _step_of(state)
        if step > start and checkpoints.latest_step() != step:
            if step_metrics is not None:  # never a checkpoint of a non-finite step
                _check(step_metrics, step, runs)
            print(f"interrupted: saving a checkpoint at step {step}", flush=True)
            losses = [m["loss"] for m in last] if last and all("loss" in m for m in last) else None
            _save(checkpoints, step, state, runs, losses)
    except RuntimeError as err:  # a donated (deleted) buffer
        print(f"interrupted inside a step ({err}); resume from checkpoint {checkpoints.latest_step()}", flush=True)
    except NonFiniteLossError as err:
        print(f"interrupted: not saved, {err}; resume from checkpoint {checkpoints.latest_step()}", flush=True)


def log_startup(workdir: str | Path, step: int, seconds: dict[str, float]) -> None:
    """One line of ``workdir/startup.jsonl``: when a start began stepping, from which step, and its parts' seconds."""
    with open(Path(workdir) / "startup.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps({"time": time.time(), "step": int(step), "backend": jax.default_backend(), **{k: round(v, 3) for k, v in seconds.items()}}) + "\n")


def read_startup(workdir: str | Path) -> list[dict]:
    path = Path(workdir) / "startup.jsonl"
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()] if path.exists() else []


def _total_steps(config: PretrainConfig, steps_per_epoch: int) -> int:
    if not config.model.trained:
        return 0  # the untrained control: its run is its initial state
    total = steps_per_epoch * config.epochs
    return total if config.max_steps is None else min(total, config.max_steps)


def finished(config: PretrainConfig) -> bool:
    """Whether the run in ``config.workdir`` has its final checkpoint (every seed's, with several).
    Cheap: no loader workers, model or compilation, so a script can skip a finished stage (``train`` on
    it would build all three to take no step)."""
    directories = [Path(run.workdir) / "checkpoints" for run in seed_configs(config)]
    if not all(d.is_dir() for d in directories):
        return False
    loader = loader_for(dataclasses.replace(config, loader_workers=0))
    total = _total_steps(config, len(loader))
    loader.close()
    for directory in directories:
        checkpointer = Checkpointer(directory, keep=config.keep_checkpoints, create=False)
        try:
            if checkpointer.latest_step() != total:
                return False
        finally:
            checkpointer.close()
    return True


def fitted(config: PretrainConfig, steps_per_epoch: int) -> PretrainConfig:
    """``config`` as ``train`` runs it: its schedule's warm-up and length fitted to the run's steps, and
    the optimizer of ``optimizer_of``."""
    total_steps = _total_steps(config, steps_per_epoch)
    warmup = min(config.optimizer.schedule.warmup_steps, max(total_steps - 1, 0))
    schedule = dataclasses.replace(config.optimizer.schedule, warmup_steps=warmup, total_steps=max(total_steps, warmup + 1))
    return dataclasses.replace(config, optimizer=optimizer_of(dataclasses.replace(config.optimizer, schedule=schedule), config))


def compile_ahead(config: PretrainConfig) -> float:
    """Compile ``config``'s init and train step as ``train(config)`` will, without training or writing to
    its workdir, and return the seconds it took. With JAX's persistent compilation cache on
    (``train.compilation_cache``) the programs are written there and ``train(config)`` reads them back
    instead of compiling: a study compiles its next run while the current one trains (``eval.study``).
    The state is abstract (``jax.eval_shape``): no parameters are made on the device."""
    clock = time.perf_counter()
    mesh = sharding.make_mesh(seeds=config.seeds)
    loader = loader_for(dataclasses.replace(config, loader_workers=0))
    try:
        config = fitted(config, len(loader))
        seeds = seed_values(config.seed, config.seeds)

        def first_batch(**kwargs):
            batches = loader.epoch(0, **kwargs)
            try:
                return next(iter(batches))
            finally:
                if hasattr(batches, "close"):
                    batches.close()

        first = first_batch()
        built = {}

        def initial_state():
            model, state = build(config, first, traced=True)
            built.update(model=model)
            return state

        shapes = jax.eval_shape(initial_state)
        with _on_host():
            init, one, _ = _init_program(config, built["model"], first)
            init.lower(jax.random.key(config.seed), one).compile()
        if _total_steps(config, len(loader)) == 0:  # the untrained control takes no step
            return time.perf_counter() - clock
        where = sharding.state_sharding(mesh)
        packing = state_packing(config, shapes)
        if packing.packed:
            shapes = jax.eval_shape(packing.pack, shapes)
        state = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=where, weak_type=x.weak_type), shapes)
        stacked = first_batch(seeds=seeds) if config.seeds > 1 else first
        batch = sharding.shard_batch(_model_batch(stacked), mesh)
        make_train_step(built["model"], config, mesh, packing).lower(state, batch).compile()
    finally:
        loader.close()
    return time.perf_counter() - clock


def train(config: PretrainConfig, *, stop_after: int | None = None) -> dict:
    """Train (or resume) and return the last logged metrics; checkpoints and metrics in the workdir.

    ``stop_after``: leave after this many steps of this call without a final checkpoint, as a
    preemption would (for time-sliced jobs and tests); the next call resumes from the last checkpoint.
    With several seeds the metrics are lists, one value a seed, and ``params`` is stacked.

    The start-up (loader, first batch, model, restore, the state's packing, the wait for the loop's first
    batch, the step's tracing, its compile or cache read, first step) is timed part by part, printed, and appended to
    ``WORKDIR/startup.jsonl`` (one line a start).
    """
    clock0 = time.perf_counter()
    startup: dict[str, float] = {}
    since = [clock0]

    def mark(name: str) -> None:
        now = time.perf_counter()
        startup[name], since[0] = now - since[0], now

    sharding.initialize_distributed(config.coordinator_address, config.num_processes, config.process_id)
    mesh = sharding.make_mesh(seeds=config.seeds)
    sharding.check_batch_size(config.batch_size, mesh)
    seeds = seed_values(config.seed, config.seeds)
    stacked = config.seeds > 1
    claim(config.workdir, seeds)
    loader = loader_for(config)
    loader.start_workers()  # they start while the model is built and compiled
    steps_per_epoch = len(loader)
    total_steps = _total_steps(config, steps_per_epoch)
    config = fitted(config, steps_per_epoch)
    runs = seed_configs(config)
    mark("loader_s")

    # The model needs a batch's shapes only: one built in this process, not the workers' first.
    first = loader.batch(loader.order(0)[: config.batch_size], 0)
    mark("first_batch_s")
    model, state = build(config, first)
    mark("model_s")
    checkpoints = SeedCheckpoints([Path(run.workdir) for run in runs], keep=config.keep_checkpoints)
    try:
        restored = checkpoints.restore(state, fall_back=config.resume_from_last_good)
    except BaseException:  # close orbax's and the loader's threads, or they outlive the error noisily
        checkpoints.close()
        loader.close()
        raise
    if restored is not None:
        state = restored[1]
    start = _step_of(state)
    state = jax.device_put(state, sharding.state_sharding(mesh))
    mark("restore_s")
    step_fn = make_train_step(model, config, mesh, state_packing(config, state))
    state = step_fn.pack(state)  # from here on, what the step takes: step_fn.unpack gives the TrainState
    jax.block_until_ready(state)
    mark("pack_s")  # the packing's own compile and copy, awaited once
    writers = [MetricsWriter(run.workdir) for run in runs]
    last: list[dict] = []
    bar = tqdm(total=total_steps, initial=start, unit="step", disable=not config.progress, dynamic_ncols=True)
    clock, seen = time.perf_counter(), 0
    await_each = mesh.devices.size > 1 and jax.default_backend() == "cpu"
    in_flight = None
    batches = None
    stop = DeferredInterrupt().install()  # Ctrl-C or SIGTERM from here on stops at a step boundary
    try:
        step = start
        if total_steps == 0 and restored is None:  # nothing to train: the initial state is the run
            _save(checkpoints, 0, step_fn.unpack(state), runs, None)
        for epoch in itertools.count(start // steps_per_epoch):
            if step >= total_steps or (stop_after is not None and step - start >= stop_after):
                break
            batches = loader.epoch(epoch, start=step - epoch * steps_per_epoch, seeds=seeds if stacked else None)
            for batch in batches:
                if step >= total_steps or (stop_after is not None and step - start >= stop_after):
                    break
                if stop.requested:  # a stop request came during the last step or the wait for this batch
                    raise KeyboardInterrupt
                device_batch = sharding.shard_batch(_model_batch(batch), mesh)
                if step == start and isinstance(step_fn, TrainStep):  # compiled ahead: the start-up log tells compiling from stepping
                    mark("batch_wait_s")  # the wait for the workers' first batch, apart from the compile
                    step_fn = step_fn.compiled(state, device_batch, on_lowered=lambda: mark("trace_s"))
                    mark("compile_s")
                state, metrics = step_fn(state, device_batch)
                # Back-to-back sharded steps on many host CPU devices can stall a collective's
                # rendezvous, so there each step is awaited. Elsewhere the previous step is: one
                # step queues behind the running one, and the device never waits for the host.
                jax.block_until_ready(metrics if await_each or step == start else in_flight)
                if step == start:
                    mark("first_step_s")
                    startup["total_s"] = time.perf_counter() - clock0
                    print("start-up: " + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in startup.items()), flush=True)
                    for run in runs:
                        log_startup(run.workdir, start, startup)
                if in_flight is not None:  # the previous step, awaited just now: its exact step, no extra wait
                    _check(in_flight, step, runs)
                in_flight = metrics
                step += 1
                seen += config.batch_size * config.seeds
                if step % config.log_every == 0 or step == total_steps:
                    metrics = jax.device_get(metrics)
                    _check(metrics, step, runs)
                    rate = seen / max(time.perf_counter() - clock, 1e-9)
                    last = [{**per_seed(metrics, k, stacked), "samples_per_s": rate, "epoch": epoch} for k in range(len(runs))]
                    for writer, values in zip(writers, last):
                        writer.write(step, values)
                    acc = np.mean([m.get("acc/tactile_to_text", m.get("acc/image_to_text", 0.0)) for m in last])
                    loss = np.mean([m["loss"] for m in last])
                    bar.set_postfix(loss=f"{loss:.3f}", acc=f"{acc:.2f}", sps=f"{rate:.0f}")
                    clock, seen = time.perf_counter(), 0
                if step % config.checkpoint_every == 0 or step == total_steps:
                    _check(metrics, step, runs)
                    _save(checkpoints, step, step_fn.unpack(state), runs, np.asarray(jax.device_get(metrics["loss"]), np.float64).reshape(-1).tolist())
                bar.update(1)
            if hasattr(batches, "close"):
                batches.close()
    except KeyboardInterrupt:
        _save_on_interrupt(checkpoints, lambda: step_fn.unpack(state), runs, start, last, in_flight)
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
        checkpoints.close()
        for writer in writers:
            writer.close()
    state = step_fn.unpack(state)
    final = _step_of(state)
    if not stacked:
        return {**(last[0] if last else {}), "step": final, "params": state.params}
    merged = {k: [m[k] for m in last] for k in (last[0] if last else {})}
    return {**merged, "step": final, "seeds": list(seeds), "params": state.params}
