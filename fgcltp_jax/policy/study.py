"""The policy study as library code: the paper's Table IV (3D-TLA against DP and ACT on the three MJX
tasks), DP+T / ACT+T, the touch ablations, the expert and the grasp-blind expert, all on the same
held-out evaluation seeds. ``experiments.policy`` is its command line.

Stages, each reused from ``OUT`` when it is there (``eval.stages.stage``):

1. demos: the scripted expert's demonstrations, ``OUT/demos/<task>`` (seeds 0 .. demos-1; 0-149
   train, 150-165 validate);
2. probe: the pre-flight probe (``policy.probe``), ``OUT/probe/<task>.json``;
3. encoders: the frozen FG-CLTP runs of the paper's study (``<paper out>/runs/<variant>``), trained
   there by ``eval.study``'s own config when missing; the random encoder is a seeded init;
4. touch features, once per (encoder, task): ``OUT/touch/`` (``policy.tactile.TouchCache``);
5. train: all training seeds of an arm as one vmapped program, ``OUT/runs/<task>/<method>/seed<k>/``
   (ablations under ``OUT/ablations/<name>/``; the multi-task arm once, on every task's demonstrations,
   as task ``multitask``); ``OUT/train/<task>/<arm>.json`` when done;
6. evaluate: each seed's checkpoint in ``episodes`` batched MJX worlds, ``OUT/eval/<task>/<arm>.json``
   (every episode's success, so that arms can be paired);
   both records hold one entry per training seed (``policy.records``): seeds run in separate calls pool
   into them, and the report reads the seeds of its own config;
7. report: ``OUT/report/table_iv.md``, ``results.json``.

``shard = "K/N"`` takes every N-th job from the K-th (jobs: each task's expert rows, then every
(task, arm)), so several processes or calls can share a study; ``report_only`` writes the report from
the ``OUT/eval`` files alone.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs import TASKS, demos as demo_files, evaluate, experts, make, render
from fgcltp_jax.eval import report as eval_report
from fgcltp_jax.eval.stages import read_stage, stage
from fgcltp_jax.policy import report, runtime
from fgcltp_jax.policy import train as ptrain
from fgcltp_jax.policy.data import METHODS, MULTITASK, TRAIN_SEEDS, TaskDemos, load_task_demos, merge_demos, pad_steps
from fgcltp_jax.policy.probe import probe
from fgcltp_jax.policy.records import mean_metrics, seeded_stage, select_seeds
from fgcltp_jax.policy.tactile import TouchCache, TouchEncoder
from fgcltp_jax.policy.tla import TLAConfig
from fgcltp_jax.train import compilation_cache

ABLATIONS = {
    "no_touch": {"use_touch": False},  # the touch tokens removed
    "cltp": {"encoder": "cltp"},  # the CLTP encoder's features instead of FG-CLTP's
    "notoken": {"encoder": "fgcltp_notoken"},  # FG-CLTP w/o numeric tokens
    "random": {"encoder": "random"},  # a random, untrained point tower of FG-CLTP's shape
    # Both stages' steps in one: stage 1 alone (the backbone never adapts), or stage 2 alone from a fresh init.
    "stage1_only": {"stages": (1,)},
    "no_stage1": {"stages": (2,)},
    # One 3D-TLA trained on every task of the study: the one case where the instruction carries information.
    "multitask": {"multitask": True},
}
"""3D-TLA ablations (ours: the paper has none), by name; arm ``tla_<name>``."""
RANDOM_ENCODER_SEED = 12345


def parse_shard(text: str) -> tuple[int, int]:
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"shard must read K/N (e.g. 2/4), got {text!r}") from None
    return k, n


@dataclasses.dataclass(frozen=True)
class Observations:
    """What every policy observes beyond the paper's inputs (the same for every method)."""

    clock: bool = False
    """Give every method the episode clock ``t / horizon`` as one more proprio input, for rollouts that
    stall in the expert's state-ambiguous dwells. Off by default, as the paper; a study with it goes into
    its own ``--out`` (``OUT/study.json`` refuses a mix)."""


@dataclasses.dataclass(frozen=True)
class PolicyStudyConfig:
    out: Path = Path("outputs/policy/cpu-small")
    tasks: tuple[str, ...] = tuple(TASKS)
    methods: tuple[str, ...] = ("tla", "dp", "act")
    """Main-table methods, of tla, dp, act, dp_t, act_t."""
    ablations: tuple[str, ...] = ("no_touch",)
    """3D-TLA ablations, of no_touch, cltp, notoken, random, stage1_only, no_stage1, multitask (trained on
    every task of ``tasks``, evaluated on each of ``ablation_tasks``)."""
    ablation_tasks: tuple[str, ...] = ("insert_tube",)
    seeds: tuple[int, ...] = (0,)
    """Training seeds of every main-table arm."""
    ablation_seeds: tuple[int, ...] = (0,)
    episodes: int = 16
    """Held-out evaluation episodes per training seed (seeds eval_seed, eval_seed + 1, ...)."""
    eval_seed: int = 100_000
    demos: int = 16
    """Demonstrations per task (seeds 0 .. demos-1: 0-149 train, 150-165 validate)."""
    demo_batch: int = 16
    """Worlds per batch of the demonstration rollouts (a short last batch is padded). Equal to ``episodes``,
    the reference rows evaluated with paths (``trajectories``) reuse the demonstrations' compiled rollout."""
    networks: str = "cpu-small"
    """DP and ACT sizes and schedules (``policy.train.preset``): cpu-small (tiny) or full."""
    tla_networks: str = "full"
    """3D-TLA: full (MiniLM-sized, from the installed all-MiniLM-L6-v2) or tiny (random text, width 32)."""
    tla_steps: tuple[int, int] = (100, 100)
    """3D-TLA stage-1 and stage-2 (LoRA) steps."""
    tla_batch: int = 16
    tla_lr: float | None = None
    """3D-TLA's peak learning rate of stage 1 (None: the issue's 1e-4)."""
    dp_steps: int = 300
    act_steps: int = 300
    paper: str = "cpu-small"
    """The ``experiments.paper`` preset whose encoders the touch methods use (trained there if missing)."""
    paper_out: Path | None = None
    """That study's folder (default: the preset's own)."""
    references: tuple[str, ...] = ("expert", "blind")
    """Reference rows on the same seeds: the scripted expert and the grasp-blind expert."""
    probe: bool = True
    shard: str = "1/1"
    report_only: bool = False
    compilation_cache: bool = True
    checkpoint_every: int | None = None
    """Steps between the checkpoints of every arm (None: each method's own, 1,000 at full size). A full DP
    seed's train state (weights, EMA, Adam) is about 1 GB, and a save of it takes seconds (docs/results.md)."""
    steps_per_call: int = 1
    """Train steps one jitted call of every arm runs (``PolicyTrainConfig.steps_per_call``); it divides the
    arms' logging and checkpoint intervals. The same training whatever its value."""
    flat_optimizer: bool = False
    """Every arm's optimizer on one vector per weight-decay group (``PolicyTrainConfig.flat_optimizer``): the
    same training to rounding; its checkpoints resume only with the same value."""
    trajectories: int = 0
    """Draw this many evaluation worlds of 3D-TLA (seed 0), the expert and the blind expert on the first task."""
    obs: Observations = Observations()
    shift: bool = False
    """Also evaluate every arm and reference row, on the same seeds, in the shifted scenes
    (``Task.shifted``: a wider hole range, board height and tilt than the demonstrations'), into
    ``OUT/eval_shift/`` and the report's "Under shift" table."""

    def __post_init__(self):
        for m in self.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r}; choose from {METHODS}")
        for a in self.ablations:
            if a not in ABLATIONS:
                raise ValueError(f"unknown ablation {a!r}; choose from {tuple(ABLATIONS)}")
        for r in self.references:
            if r not in ("expert", "blind"):
                raise ValueError(f"unknown reference row {r!r}; choose from ('expert', 'blind')")
        for t in (*self.tasks, *self.ablation_tasks):
            if t not in TASKS:
                raise ValueError(f"unknown task {t!r}; choose from {tuple(TASKS)}")
        if "multitask" in self.ablations and len(self.tasks) < 2:
            raise ValueError(f"the multitask ablation trains on every task of the study: give two or more, got {self.tasks}")
        if self.episodes < 1 or self.demos < 1 or self.demo_batch < 1:
            raise ValueError(f"episodes, demos and demo_batch must be positive, got {self.episodes}, {self.demos}, {self.demo_batch}")
        shard_index, shard_count = parse_shard(self.shard)
        if not 1 <= shard_index <= shard_count:
            raise ValueError(f"shard {self.shard!r}: K must be in 1..N")
        if self.steps_per_call < 1:
            raise ValueError(f"steps_per_call must be positive, got {self.steps_per_call}")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be positive (or None: each method's own), got {self.checkpoint_every}")


POLICY_PRESETS = {
    "cpu-small": PolicyStudyConfig(),
    "gpu-full": PolicyStudyConfig(
        out=Path("outputs/policy/gpu-full"), ablations=tuple(ABLATIONS), seeds=(0, 1, 2), ablation_seeds=(0, 1, 2),
        episodes=1024, demos=166, demo_batch=166, networks="full", tla_steps=(5_000, 20_000), tla_batch=64,
        dp_steps=50_000, act_steps=40_000, paper="gpu-full", checkpoint_every=5_000,
    ),
    # The README's main command: a tiny 3D-TLA on a few insert_tube demonstrations against the blind expert
    # (no probe, no expert row: the whole command stays short on a 2-core CPU).
    "main": PolicyStudyConfig(
        out=Path("outputs/main/policy"), tasks=("insert_tube",), methods=("tla",), ablations=(), references=("blind",),
        episodes=16, demos=8, demo_batch=16, tla_networks="tiny", tla_steps=(600, 0), tla_lr=1e-3, probe=False,
        paper_out=Path("outputs/main/paper"), trajectories=4,
    ),
}


def paper_out(config: PolicyStudyConfig) -> Path:
    from fgcltp_jax.eval.study import PAPER_PRESETS

    if config.paper not in PAPER_PRESETS:
        raise ValueError(f"unknown paper preset {config.paper!r}; choose from {sorted(PAPER_PRESETS)}")
    return config.paper_out or PAPER_PRESETS[config.paper].out


# ------------------------------------------------------------------------------ arms and jobs


def arms(config: PolicyStudyConfig, task: str) -> list[str]:
    out = list(config.methods)
    if task in config.ablation_tasks:
        out += [f"tla_{a}" for a in config.ablations]
    return out


def jobs(config: PolicyStudyConfig) -> list[tuple[str, str]]:
    """This shard's (task, arm) jobs, the expert rows first."""
    every = [(t, a) for t in config.tasks for a in config.references]
    every += [(t, a) for t in config.tasks for a in arms(config, t)]
    k, n = parse_shard(config.shard)
    return every[k - 1::n]


def arm_encoder(arm: str) -> str | None:
    """The encoder variant an arm reads touch through (None: no touch)."""
    if arm in ("dp", "act"):
        return None
    if arm.startswith("tla_"):
        spec = ABLATIONS[arm.removeprefix("tla_")]
        return None if spec.get("use_touch", True) is False else spec.get("encoder", "fgcltp")
    return "fgcltp"


def is_multitask(arm: str) -> bool:
    """Whether ``arm`` is trained on every task of the study (the multi-task 3D-TLA)."""
    return arm.startswith("tla_") and ABLATIONS.get(arm.removeprefix("tla_"), {}).get("multitask", False)


def trained_tasks(config: PolicyStudyConfig, task: str, arm: str) -> tuple[str, ...]:
    """The tasks whose demonstrations train ``arm`` for evaluation on ``task``: every task of the study for
    the multi-task 3D-TLA, else ``task``."""
    return tuple(config.tasks) if is_multitask(arm) else (task,)


def arm_config(config: PolicyStudyConfig, task: str, arm: str, stage: int = 1) -> ptrain.PolicyTrainConfig:
    """The training config of one arm's ``stage`` (3D-TLA: 1 or 2)."""
    method = "tla" if arm.startswith("tla") else arm
    seeds = config.ablation_seeds if arm.startswith("tla_") else config.seeds
    # With several tasks the clock counts in the longest horizon's units, alike in training and at test.
    clock = max(TASKS[t]().horizon for t in trained_tasks(config, task, arm)) if config.obs.clock else 0
    changes: dict = {"task": MULTITASK if is_multitask(arm) else task, "seeds": tuple(seeds), "clock": clock}
    if method == "tla":
        size = "cpu-small" if config.tla_networks == "tiny" else "full"
        single = _single_stage(arm)
        changes.update(steps=sum(config.tla_steps) if single else config.tla_steps[stage - 1], batch_size=config.tla_batch)
        if single and stage == 2:
            changes["from_stage1"] = False
        if config.tla_networks == "full" and config.networks == "cpu-small":
            # Full networks on a short schedule: the warm-ups (500, 1,000) would outlast it.
            changes.update(log_every=10, checkpoint_every=changes["steps"], warmup_steps=max(1, changes["steps"] // 10))
        if stage == 1 and size == "cpu-small":
            changes["warmup_steps"] = min(20, changes["steps"] // 5)
        if stage == 1 and config.tla_lr is not None:
            changes["peak_lr"] = config.tla_lr
        # The tiny network keeps the chunking (H = 16, E = 8); only its width and depth shrink.
        tla = TLAConfig() if size == "full" else dataclasses.replace(ptrain.preset("tla", size="cpu-small").tla, horizon=16)
        changes["tla"] = dataclasses.replace(tla, use_touch=arm_encoder(arm) is not None)
    else:
        size = "full" if config.networks == "full" else "cpu-small"
        changes["steps"] = config.dp_steps if method.startswith("dp") else config.act_steps
    if config.checkpoint_every is not None:
        changes["checkpoint_every"] = config.checkpoint_every
    return ptrain.preset(method, stage, size, steps_per_call=config.steps_per_call, flat_optimizer=config.flat_optimizer, **changes)


def arm_root(config: PolicyStudyConfig, arm: str) -> Path:
    """The folder whose ``runs/`` holds the arm's run folders."""
    return config.out / "ablations" / arm.removeprefix("tla_") if arm.startswith("tla_") else config.out


def _single_stage(arm: str) -> bool:
    """Whether ``arm`` is a 3D-TLA ablation that trains one stage for both stages' steps."""
    return arm.startswith("tla_") and "stages" in ABLATIONS[arm.removeprefix("tla_")]


def stages_of(config: PolicyStudyConfig, arm: str) -> tuple[int, ...]:
    """The 3D-TLA stages an arm trains, in order (DP and ACT: one)."""
    if _single_stage(arm):
        return ABLATIONS[arm.removeprefix("tla_")]["stages"]
    return (1, 2) if arm.startswith("tla") and config.tla_steps[1] > 0 else (1,)


# ------------------------------------------------------------------------------ stages


def demos_for(config: PolicyStudyConfig, task: str) -> TaskDemos:
    root = config.out / "demos" / task

    def collect() -> dict:
        env = make(task)
        # The expert as the reference rows run it (a blind expert that sees the whole offset, the same
        # actions bit for bit): at the evaluation's batch size, a row drawn with paths reuses this compile.
        expert = experts.Blind(experts.expert_for(env.task), seen=jnp.ones((), jnp.float32))
        demo_files.collect(env, expert, root, config.demos, config.demo_batch)
        manifest = json.loads((root / "manifest.json").read_text())
        return {"episodes": len(manifest["seeds"]), "expert_success": float(np.mean(manifest["success"]))}

    print(f"[demos] {task}")
    stage(config.out / "demos" / f"{task}.json", collect)
    demos = load_task_demos(root, task)
    if not np.isin(demos.seeds, np.asarray(TRAIN_SEEDS)).any():
        raise ValueError(f"{root} has no training seed")
    return demos


def encoder_run(config: PolicyStudyConfig, variant: str) -> Path:
    """The run folder of a frozen encoder ``variant``, trained by the paper's study when missing."""
    if variant == "random":
        return random_encoder(config)
    from fgcltp_jax.eval import study as paper_study
    from fgcltp_jax.train.loop import finished, train

    base = paper_study.PAPER_PRESETS[config.paper]
    paper = dataclasses.replace(base, out=paper_out(config))
    workdir = paper.out / "runs" / variant
    source = paper.out / "data" / "gelstereo2"
    if source.exists():
        if finished(paper_study.run_config(paper, variant, source)):
            return workdir
    elif (workdir / "checkpoints").is_dir() and any((workdir / "checkpoints").iterdir()):
        return workdir  # carried here without its dataset: take its latest checkpoint
    print(f"[encoder] training {variant} in {workdir} (the paper's {config.paper} config)")
    data = paper_study.datasets(paper)
    train(paper_study.run_config(paper, variant, data["gelstereo2"]))
    return workdir


def random_encoder(config: PolicyStudyConfig) -> Path:
    """A run folder holding a seeded, untrained point tower of FG-CLTP's configuration."""
    import jax.numpy as jnp

    from fgcltp_jax.models.fgcltp import FGCLTP
    from fgcltp_jax.train.checkpoints import Checkpointer
    from fgcltp_jax.train.runs import config_of

    workdir = config.out / "encoders" / "random"
    if (workdir / "checkpoints").is_dir() and any((workdir / "checkpoints").iterdir()):
        return workdir
    source = config_of(encoder_run(config, "fgcltp"))
    channels = 6 if source.model.displacement_channels else 3
    model = FGCLTP(source.model)
    params = jax.jit(lambda k: model.init(k, {"points": jnp.zeros((1, 529, channels))}, method=FGCLTP.encode))(
        jax.random.PRNGKey(RANDOM_ENCODER_SEED))["params"]
    record = json.loads(json.dumps(dataclasses.asdict(dataclasses.replace(source, workdir=str(workdir))), default=str))
    checkpointer = Checkpointer(workdir / "checkpoints")
    try:
        checkpointer.save(0, {"step": 0, "params": params}, {"config": record, "step": 0, "random_init_seed": RANDOM_ENCODER_SEED})
    finally:
        checkpointer.close()
    return workdir


def touch_of(config: PolicyStudyConfig, variant: str | None, demos: TaskDemos) -> np.ndarray | None:
    if variant is None:
        return None
    return TouchCache(config.out / "touch").get(encoder_run(config, variant), demos)


def probe_stage(config: PolicyStudyConfig, task: str, demos: TaskDemos) -> dict:
    def run() -> dict:
        features = touch_of(config, "fgcltp", demos)
        return probe(make(task), demos, features)

    print(f"[probe] {task}")
    return stage(config.out / "probe" / f"{task}.json", run)


def arm_seeds(config: PolicyStudyConfig, arm: str) -> tuple[int, ...]:
    """The training seeds of ``arm`` in this study (the ablations' own, or the main table's)."""
    return tuple(config.ablation_seeds if arm.startswith("tla_") else config.seeds)


def train_stage(config: PolicyStudyConfig, task: str, arm: str, demos: TaskDemos) -> dict:
    def run(seeds: list[int]) -> dict:
        parts = [demos if t == task else demos_for(config, t) for t in trained_tasks(config, task, arm)]
        features = [touch_of(config, arm_encoder(arm), p) for p in parts]
        data, touch = parts[0], features[0]
        if len(parts) > 1:
            data = merge_demos(parts, markers=False)
            touch = None if touch is None else np.concatenate([pad_steps(f, data.action.shape[1]) for f in features])
        out = {}
        for s in stages_of(config, arm):
            cfg = dataclasses.replace(arm_config(config, task, arm, s), seeds=tuple(seeds))
            print(f"[train] {cfg.task} {arm} stage {s}: {cfg.steps} steps, seeds {cfg.seeds}")
            result = ptrain.train_seeds(cfg, data, touch, arm_root(config, arm))
            out[f"stage{s}"] = {"steps": result.step, "trainable": result.trainable, "final": result.metrics}
        return {**out, "seeds": list(seeds), "devices": [device()] * len(seeds)}

    # The multi-task arm trains once, whichever task's job comes first.
    path = config.out / "train" / (MULTITASK if is_multitask(arm) else task) / f"{arm}.json"
    if path.exists() and "seeds" not in (held := read_stage(path)):  # a record from before per-seed records
        counts = {len(v["final"]) for k, v in held.items() if k.startswith("stage")}
        if counts != {len(arm_seeds(config, arm))}:
            raise ValueError(f"{path} records {counts} seeds but not which; this study trains seeds {arm_seeds(config, arm)}: "
                             "delete it to train again")
        eval_report.write_json({**held, "seeds": list(arm_seeds(config, arm))}, path)
    print(f"[train] {task} {arm}")
    return seeded_stage(path, arm_seeds(config, arm), run)


def device() -> str:
    """The accelerator a stage ran on, for the record (``"cpu"`` or e.g. ``"NVIDIA H200"``)."""
    d = jax.devices()[0]
    return d.platform if d.platform == "cpu" else f"{d.device_kind} x{jax.device_count()}"


def _episode_record(ev: evaluate.Evaluation) -> dict:
    return {
        "success": ev.success.tolist(), "unstable": ev.unstable.tolist(), "flagged": ev.flagged.tolist(),
        "steps": ev.steps.tolist(), "metrics": {k: float(np.mean(v)) for k, v in ev.metrics.items() if np.ndim(v) == 1},
    }


def eval_seeds(config: PolicyStudyConfig) -> list[int]:
    return list(range(config.eval_seed, config.eval_seed + config.episodes))


def eval_dir(config: PolicyStudyConfig, shifted: bool = False) -> Path:
    """Where the evaluations' JSON go: ``OUT/eval``, or ``OUT/eval_shift`` for the shifted scenes."""
    return config.out / ("eval_shift" if shifted else "eval")


def evaluate_stage(config: PolicyStudyConfig, task: str, arm: str, demos: TaskDemos | None, shifted: bool = False) -> dict:
    seeds = eval_seeds(config)

    def run(training_seeds: list[int]) -> dict:
        env = make(task, shift=shifted)
        paths = {}
        want_paths = config.trajectories > 0 and task == config.tasks[0] and not shifted
        if arm in ("expert", "blind"):
            expert = experts.expert_for(env.task)
            # The expert as a blind expert that sees the whole offset: both rows run one compiled rollout.
            believer = experts.Blind(expert, seen=jnp.asarray(float(arm == "expert"), jnp.float32))
            ev = evaluate.evaluate(env, believer, seeds, paths=want_paths)
            per_seed = [_episode_record(ev)]
            if want_paths:
                paths[arm] = ev.paths
        else:
            variant = arm_encoder(arm)
            profile = demos.manifest.get("profile", "dmtac")
            encoder = None if variant is None else TouchEncoder.load(encoder_run(config, variant), profile)
            last = arm_config(config, task, arm, stages_of(config, arm)[-1])
            if 0 < last.clock < env.horizon:
                raise ValueError(f"{arm} reads a clock of {last.clock} steps; the {task} scene runs {env.horizon}")
            per_seed = []
            for s in training_seeds:
                policy = runtime.load(ptrain.run_dir(arm_root(config, arm), last, s), encoder=encoder,
                                      instruction_text=env.instruction, method=last.method)
                ev = evaluate.evaluate(env, policy, seeds, paths=want_paths and s == training_seeds[0] and arm == "tla")
                per_seed.append(_episode_record(ev))
                if ev.paths is not None:
                    paths[arm] = ev.paths
            del encoder
        if paths:
            _save_paths(config, task, arm, paths[arm])
        result = {"task": task, "arm": arm, "seeds": list(training_seeds), "eval_seeds": [seeds[0], seeds[-1]], "shifted": shifted,
                  "devices": [device()] * len(training_seeds)}
        for key in ("success", "unstable", "flagged", "steps"):
            result[key] = [r[key] for r in per_seed]
        result["seed_metrics"] = [r["metrics"] for r in per_seed]
        result["metrics"] = mean_metrics(result["seed_metrics"])
        s = report.summarize(result)
        lo, hi = s["wilson_95"]
        print(f"  {task} {arm}: {100 * s['pooled']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] over {s['episodes']} episodes")
        return result

    print(f"[evaluate{' shifted' if shifted else ''}] {task} {arm}")
    path = eval_dir(config, shifted) / task / f"{arm}.json"
    if path.exists():  # the evaluation seeds must be the ones the file holds: arms are paired by episode
        held = read_stage(path)
        if held.get("eval_seeds") != [seeds[0], seeds[-1]]:
            raise ValueError(f"{path} holds evaluation seeds {held.get('eval_seeds')}, this study's are {[seeds[0], seeds[-1]]}: "
                             "run it into another --out")
    return seeded_stage(path, [0] if arm in ("expert", "blind") else arm_seeds(config, arm), run)


def _save_paths(config: PolicyStudyConfig, task: str, arm: str, paths) -> None:
    n = config.trajectories
    pos, active = paths
    directory = config.out / "eval" / task
    directory.mkdir(parents=True, exist_ok=True)
    np.savez(directory / f"{arm}_paths.npz", positions=pos[:, :n], active=active[:, :n])


def trajectory_plot(config: PolicyStudyConfig) -> Path | None:
    task = config.tasks[0]
    directory = config.out / "eval" / task
    paths = {}
    for arm in ("tla", "expert", "blind"):
        file = directory / f"{arm}_paths.npz"
        if file.exists():
            data = np.load(file)
            paths[report.LABELS[arm]] = (data["positions"], data["active"])
    if not paths:
        return None
    return render.trajectory_plot(paths, config.out / "report" / f"{task}_trajectories.png", f"{task}: hand trajectories")


# ------------------------------------------------------------------------------ report


def saved_results(config: PolicyStudyConfig, shifted: bool = False) -> dict[str, dict[str, dict]]:
    results: dict[str, dict[str, dict]] = {}
    for task in config.tasks:
        for arm in ("expert", "blind", *arms(config, task)):
            path = eval_dir(config, shifted) / task / f"{arm}.json"
            if path.exists() and (result := select_seeds(read_stage(path), arm_seeds(config, arm))) is not None:
                results.setdefault(task, {})[arm] = result
    return results


def write_report(config: PolicyStudyConfig) -> str:
    results = saved_results(config)
    main = {t: main_arms for t, arms_ in results.items() if (main_arms := {a: r for a, r in arms_.items() if not a.startswith("tla_")})}
    ablations = {t: {a: r for a, r in arms_.items() if a.startswith("tla") or a in ("blind",)} for t, arms_ in results.items()
                 if any(a.startswith("tla_") for a in arms_)}
    # The seeds the evaluation files hold (a report-only run's config may not say them).
    ranges = {tuple(r["eval_seeds"]) for arms_ in results.values() for r in arms_.values() if "eval_seeds" in r}
    first, last = ranges.pop() if len(ranges) == 1 else (config.eval_seed, config.eval_seed + config.episodes - 1)
    text = ["# 3D-TLA and baselines: Table IV", "",
            f"Held-out evaluation seeds {first}-{last} for every arm; "
            "cells: pooled success % [Wilson 95 %], then mean +- std over training seeds.", "",
            report.table_iv(main) if main else "No main-table arm or reference row has been evaluated yet."]
    if ablations:
        text += ["", "## Ablations (ours; the paper has none)", "", ablation_table(ablations)]
    shifted = saved_results(config, shifted=True)
    if shifted:
        text += ["", "## Under shift (ours: hole range, board height and tilt beyond the demonstrations'; the same seeds)", "",
                 report.table_iv(shifted)]
    probes = {t: read_stage(p) for t in config.tasks if (p := config.out / "probe" / f"{t}.json").exists()}
    if probes:
        text += ["", "## Pre-flight probe (out-of-fold ridge MAE; always-the-mean in brackets)", "", probe_table(probes)]
    markdown = "\n".join(text) + "\n"
    out = config.out / "report"
    out.mkdir(parents=True, exist_ok=True)
    (out / "table_iv.md").write_text(markdown)
    summary = {t: {a: report.summarize(r) for a, r in arms_.items()} for t, arms_ in results.items()}
    tests = {t: report.compare(arms_) for t, arms_ in results.items()}
    shift_summary = {t: {a: report.summarize(r) for a, r in arms_.items()} for t, arms_ in shifted.items()}
    eval_report.write_json({"summary": summary, "vs_tla": tests, "verdict": report.verdict(results), "probe": probes,
                            "shift": {"summary": shift_summary, "vs_tla": {t: report.compare(a) for t, a in shifted.items()}},
                            "obs": dataclasses.asdict(config.obs)}, out / "results.json")
    return markdown


def ablation_table(results: dict[str, dict[str, dict]]) -> str:
    lines = ["| task | arm | success % [Wilson 95 %] | vs 3D-TLA: p (only arm / only 3D-TLA) |", "|---|---|---|---|"]
    for task, arms_ in results.items():
        tests = report.compare(arms_)
        for arm, r in arms_.items():
            s = report.summarize(r)
            t = tests.get(arm)
            lines.append(f"| {task} | {report.LABELS.get(arm, arm)} | {report.cell(s)} | "
                         + (f"{t['p']:.3g} ({t['only_first']} / {t['only_second']})" if t else "") + " |")
    return "\n".join(lines)


def probe_table(probes: dict[str, dict]) -> str:
    lines = ["| task | target | MAE | baseline | episodes |", "|---|---|---|---|---|"]
    for task, p in probes.items():
        for name, v in p.items():
            if isinstance(v, dict):
                mae = " / ".join(f"{x:.2f}" for x in v["mae"])
                base = " / ".join(f"{x:.2f}" for x in v["baseline_mae"])
                lines.append(f"| {task} | {name} | {mae} | [{base}] | {p['episodes']} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ run


def check_identity(config: PolicyStudyConfig, *, write: bool) -> None:
    """Refuse an ``OUT`` whose runs saw other observations (``OUT/study.json``): its stages would be reused."""
    path = config.out / "study.json"
    mine = {"obs": dataclasses.asdict(config.obs)}
    held = read_stage(path) if path.exists() else None
    if held is None and any((config.out / d).is_dir() for d in ("runs", "eval", "eval_shift")):
        held = {"obs": dataclasses.asdict(Observations())}  # a study from before this file: the default observations
    if held is not None and held.get("obs") != mine["obs"]:
        raise ValueError(f"{config.out} holds a study whose policies observe {held.get('obs')}, this one {mine['obs']}: "
                         "run it into another --out")
    if write and not path.exists():
        eval_report.write_json(mine, path)


def run(config: PolicyStudyConfig) -> str:
    check_identity(config, write=not config.report_only)
    if config.report_only:
        markdown = write_report(config)
        print(markdown)
        return markdown
    config.out.mkdir(parents=True, exist_ok=True)
    if config.compilation_cache:
        compilation_cache.enable(config.out / "jax_cache")
    mine = jobs(config)
    demos = {}
    for task in dict.fromkeys(t for t, a in mine if a not in ("expert", "blind")):
        demos[task] = demos_for(config, task)
        if config.probe:
            probe_stage(config, task, demos[task])
    for task, arm in mine:
        if arm not in ("expert", "blind"):
            train_stage(config, task, arm, demos[task])
        evaluate_stage(config, task, arm, demos.get(task))
        if config.shift:
            evaluate_stage(config, task, arm, demos.get(task), shifted=True)
        compilation_cache.release_programs()  # a study's compiled programs would outgrow the process
    if config.trajectories:
        path = trajectory_plot(config)
        if path is not None:
            print(f"wrote {path}")
    markdown = write_report(config)
    print(markdown)
    print(f"report: {config.out / 'report'}")
    return markdown


__all__ = ["ABLATIONS", "Observations", "PolicyStudyConfig", "POLICY_PRESETS", "parse_shard", "arms", "jobs", "arm_encoder", "arm_config",
           "arm_root", "encoder_run", "eval_dir", "check_identity", "saved_results", "write_report", "run"]
