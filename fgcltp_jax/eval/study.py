"""The paper's study as library code: its config and presets, its three datasets, and the run over
stages (data; per variant, pretraining and its evaluation stages; the report), each stage reused
from ``OUT`` when it is there (``eval.stages``). ``experiments.paper`` is its command line.

The evaluations are those of ``PaperConfig.evals``, by name from the registry (``fgcltp_jax.eval``).
The evaluators of every variant share a stage, ``OUT/eval/<variant>.json`` ``{name: result}`` (one a
seed with several: ``OUT/eval/<variant>.s<seed>.json``, each evaluator run once over all of them and
written into each before the next); an evaluator of the text alignment is skipped
for a variant trained without one (``touch_image``). An evaluator of one variant's encoder alone
(``Evaluator.variant``; none is built in) has its own, ``OUT/eval/<name>.json``, run right after that
variant's, on the same cached features.
"""

from __future__ import annotations

import dataclasses
import json
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

from fgcltp_jax import eval as registry
from fgcltp_jax.data.generate import GeneratorConfig, generate, proxy_twin
from fgcltp_jax.eval import paper_report
from fgcltp_jax.eval.features import EvalBatches
from fgcltp_jax.io_utils import atomic_path
from fgcltp_jax.eval.stages import FeatureCache, SeedFeatures, add_to_stage, missing_from, read_stage, stage
from fgcltp_jax.models.fgcltp import PAPER_VARIANTS, VARIANTS, ModelConfig
from fgcltp_jax.train import compilation_cache, restore
from fgcltp_jax.train.runs import config_of
from fgcltp_jax.train.loop import PretrainConfig, compile_ahead, finished, seed_configs, train
from fgcltp_jax.train.seeds import seed_values
from fgcltp_jax.train.presets import PRETRAIN_PRESETS

EVALS = ("probes", "regression", "zero_shot", "zero_shot_regression", "transfer")


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    out: Path = Path("outputs/paper/cpu-small")
    source_samples: int = 2304
    """Frames of the gelstereo2 source dataset (and of its real-proxy twin)."""
    target_samples: int = 768
    """Frames of the dmtac dataset."""
    touches_per_shard: int = 32
    variants: tuple[str, ...] = PAPER_VARIANTS
    """The variants trained and evaluated (``models.fgcltp.VARIANTS``: the paper's four, the captions x
    regression factorial's other cells and two controls)."""
    evals: tuple[str, ...] = EVALS
    """The evaluations, by name from ``fgcltp_jax.eval``'s registry (probes, regression, zero_shot,
    zero_shot_regression, transfer, label_efficiency, fine_probes, describe)."""
    pretrain: PretrainConfig = dataclasses.replace(PRETRAIN_PRESETS["cpu-small"], epochs=1, log_every=10, checkpoint_every=100)
    """The pretraining of every variant (its data and workdir are set per run)."""
    eval_batch: int = 64
    displacement_channels: bool = False
    """Feed the point towers the marker displacement beside xyz (529 x 6), a labelled extension: its rows
    are ``<variant> disp`` and its runs ``runs/<variant>_disp``. The paper's encoder sees xyz alone
    (529 x 3), the default."""
    data_seed: int = 0
    """The seed of the three datasets, apart from the pretraining seeds: paired seeds train on one data."""
    split_by_object: bool = False
    """Hold out whole objects for the test splits (``GeneratorConfig.split_by_object``) instead of the
    paper's split by touch: a test of objects never touched in training. Run it into its own ``--out``."""
    seed: int = 0
    seeds: int = 1
    """Pretraining seeds of every variant (seed, seed + 1, ...), trained as one program (``train.seeds``);
    each seed is evaluated (its features from one pass for all seeds) and reported as its own row,
    ``<variant> s<seed>``. An evaluator of one variant's encoder alone runs on the first seed."""
    compilation_cache: bool = True
    """Keep compiled programs in ``OUT/jax_cache`` (``train.compilation_cache``): variants of one kind of
    caption text (numeric tokens, or none) and one regression setting share a train step, and a resumed
    stage compiles nothing it compiled before."""
    compile_ahead: bool = False
    """While a variant trains, compile the next one's init and train step in a background thread into
    that cache (``train.loop.compile_ahead``), so its start-up reads them rather than compiling. For a
    GPU, whose host is idle while it trains; on a 2-core CPU the compile takes the training's cores."""
    report_only: bool = False
    """Write the report from the ``OUT/eval`` JSON files alone: no data, no training, no evaluation.
    For results brought back from another machine; variants not yet evaluated are left out, and named."""


_GPU_FULL = PaperConfig(
    out=Path("outputs/paper/gpu-full"),
    source_samples=100_000,
    target_samples=20_000,
    touches_per_shard=512,
    variants=VARIANTS,
    evals=(*EVALS, "label_efficiency", "fine_probes", "describe"),
    pretrain=PRETRAIN_PRESETS["gpu-full"],
    eval_batch=512,
)

PAPER_PRESETS = {
    "cpu-small": PaperConfig(),
    "gpu-full": _GPU_FULL,
    # The 3-seed pilot of the paper's three point variants at gpu-full's data and towers, in 3 epochs
    # rather than 10: the seed spread to plan the 5-seed study by, within one GPU half hour. Its
    # ordering stands only where gpu-full's one run per variant shows the same.
    "gpu-seeds": dataclasses.replace(
        _GPU_FULL, out=Path("outputs/paper/gpu-seeds"), variants=("fgcltp", "fgcltp_notoken", "cltp"), evals=EVALS, seeds=3,
        pretrain=dataclasses.replace(PRETRAIN_PRESETS["gpu-full"], epochs=3),
    ),
}


def dataset_specs(config: PaperConfig) -> dict[str, GeneratorConfig]:
    """The three datasets of the data stage, by name (their folders are ``OUT/data/<name>``)."""
    common = {"touches_per_shard": config.touches_per_shard, "split_by_object": config.split_by_object}
    source = GeneratorConfig(profile="gelstereo2", num_samples=config.source_samples, seed=config.data_seed, **common)
    return {
        "gelstereo2": source,
        "gelstereo2_proxy": proxy_twin(source),
        "dmtac": GeneratorConfig(profile="dmtac", num_samples=config.target_samples, seed=config.data_seed + 1, **common),
    }


_RESULT_FIELDS = ("model", "optimizer", "batch_size", "epochs", "max_steps", "lambda_tactile_text", "lambda_tactile_image",
                  "lambda_text_image", "regression_weight", "magnitude_order_weight", "pretrained_text", "paraphrases", "augment")
"""The pretraining fields that shape a study's figures (not the machine's: workers, progress, logging)."""


def identity(config: PaperConfig) -> dict:
    """What a study's figures depend on: its data, its pretraining (the variant aside) and the code's
    data version. ``OUT/eval/study.json`` records it; a study resumed on another is refused."""
    from fgcltp_jax.data.version import GENERATOR_VERSION

    run = dataclasses.asdict(run_config(config, "fgcltp", Path()))
    run["model"].pop("variant")
    return json.loads(json.dumps({
        "generator_version": GENERATOR_VERSION, "data_seed": config.data_seed, "split_by_object": config.split_by_object,
        "source_samples": config.source_samples,
        "target_samples": config.target_samples, "touches_per_shard": config.touches_per_shard,
        "pretrain": {k: run[k] for k in _RESULT_FIELDS},
    }, default=str))


def check_identity(config: PaperConfig, *, write: bool) -> None:
    """Refuse an ``OUT`` whose evaluations came from a study of another config (``identity``), naming
    what differs; ``write``: record this one where none is."""
    path = config.out / "eval" / "study.json"
    mine = identity(config)
    if path.exists():
        theirs = json.loads(path.read_text(encoding="utf-8"))
        if theirs != mine:
            differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            if "pretrain" in differ:
                differ.remove("pretrain")
                a, b = mine["pretrain"], theirs.get("pretrain", {})
                differ += [f"pretrain.{k}" for k in a if a.get(k) != b.get(k)]
            raise ValueError(f"{config.out} holds the evaluations of a study of another config (differs in {', '.join(differ)}): "
                             f"pass another --out, or move {config.out / 'eval'} away")
    elif write:
        if (config.out / "eval").is_dir() and any((config.out / "eval").glob("*.json")):
            raise ValueError(f"{config.out / 'eval'} holds evaluations without a record of their study's config "
                             "(an older version's): pass another --out, or move it away")
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(mine, indent=1), encoding="utf-8")


def datasets(config: PaperConfig) -> dict[str, Path]:
    root = config.out / "data"
    specs = dataset_specs(config)
    # The real-proxy twin comes out of the clean dataset's simulation (dataset_specs makes it proxy_twin's).
    print(f"[data] gelstereo2: {specs['gelstereo2'].num_samples} samples, and its twin gelstereo2_proxy")
    generate(specs["gelstereo2"], root / "gelstereo2", proxy_root=root / "gelstereo2_proxy")  # resumes; done returns at once
    print(f"[data] dmtac: {specs['dmtac'].num_samples} samples")
    generate(specs["dmtac"], root / "dmtac")
    return {name: root / name for name in specs}


def _suffix(config: PaperConfig) -> str:
    return "disp" if config.displacement_channels else ""


def run_config(config: PaperConfig, variant: str, data: Path) -> PretrainConfig:
    model = dataclasses.replace(config.pretrain.model, variant=variant, displacement_channels=config.displacement_channels)
    return dataclasses.replace(config.pretrain, data=str(data), workdir=str(config.out / "runs" / "_".join(filter(None, (variant, _suffix(config))))), model=model,
                               seed=config.seed, seeds=config.seeds)


def check_reused(run: PretrainConfig) -> None:
    """A clear error where a finished run in ``run.workdir`` was trained with another model config (an
    older study's folder, say): its rows would be reported under this config's name."""
    for one in seed_configs(run):
        recorded = config_of(one.workdir).model
        if recorded != one.model:
            fields = [f.name for f in dataclasses.fields(recorded) if getattr(recorded, f.name) != getattr(one.model, f.name)]
            raise ValueError(f"{one.workdir} holds a run of another model config (differs in {', '.join(fields)}): "
                             f"move it away or pass another --out")


def features_of(config: PaperConfig, variant: str, data: dict[str, Path], batches: EvalBatches | None = None) -> FeatureCache:
    """The feature cache of ``variant``'s trained encoder (its first seed's) over the ``data`` folders;
    ``batches``: the eval batches the study's variants share (``features.EvalBatches``)."""
    return FeatureCache(seed_configs(run_config(config, variant, data["gelstereo2"]))[0], data, config.eval_batch, batches=batches)


def rows(config: PaperConfig, variant: str) -> list[str]:
    """The report rows of ``variant``: the variant itself, or one a seed, ``<variant> s<seed>``."""
    name = f"{variant} {_suffix(config)}".rstrip()
    if config.seeds == 1:
        return [name]
    return [f"{name} s{s}" for s in seed_values(config.seed, config.seeds)]


def row_features(config: PaperConfig, variant: str, data: dict[str, Path], batches: EvalBatches | None = None) -> dict[str, FeatureCache]:
    """``{row: feature cache}`` of ``variant``; several seeds share one pass over each split, and every
    variant the ``batches`` it is given."""
    if config.seeds == 1:
        return {variant: features_of(config, variant, data, batches)}
    caches = SeedFeatures(run_config(config, variant, data["gelstereo2"]), data, config.eval_batch, batches=batches).caches()
    return dict(zip(rows(config, variant), caches))


def stages(config: PaperConfig, variant: str) -> list[tuple[str, tuple[registry.Evaluator, ...]]]:
    """``(stage name, its evaluators)`` of ``variant``: its rows' own (every-variant evaluators, when any
    is selected; the stage is named as its row), then one per evaluator of its encoder alone. A stage's
    file is ``OUT/eval/<name>.json`` (a row's spaces as dots)."""
    evaluators = [registry.get(name) for name in config.evals]
    aligned_with_text = "text" in ModelConfig(variant=variant).modalities
    shared = tuple(e for e in evaluators if e.variant is None and (aligned_with_text or not e.needs.text))
    own = [(row, shared) for row in rows(config, variant)] if shared else []
    return own + [(e.name, (e,)) for e in evaluators if e.variant == variant]


def _path(config: PaperConfig, name: str) -> Path:
    return config.out / "eval" / f"{name.replace(' ', '.')}.json"


def _done(config: PaperConfig, variant: str, name: str, evaluators) -> bool:
    if name not in rows(config, variant):
        return _path(config, name).exists()
    return not missing_from(_path(config, name), [e.name for e in evaluators])


def _pending(config: PaperConfig, variant: str) -> bool:
    """Whether a stage of ``variant`` still needs its trained encoder. Once its evaluations are written
    the checkpoints can go: a run resumed elsewhere from the ``eval/`` JSON files alone trains nothing again."""
    return not all(_done(config, variant, name, evaluators) for name, evaluators in stages(config, variant))


def _evaluate_rows(config: PaperConfig, own: list[tuple[str, tuple[registry.Evaluator, ...]]], features: dict[str, FeatureCache]) -> None:
    """The every-variant evaluators of a variant's rows (its seeds): each evaluator runs once over every row
    still lacking it (``Evaluator.run_many``: a readout fits all rows by one program) and is written into
    each row's stage before the next starts, so a stopped evaluation resumes at its first missing
    evaluator. Timed part by part: a row's inputs, then each evaluator's seconds over its rows, a row's
    share in each row's ``timing``."""
    missing = {row: missing_from(_path(config, row), [e.name for e in evaluators]) for row, evaluators in own}
    for row, evaluators in own:
        print(f"[evaluate] {row}")
        path = _path(config, row)
        if not missing[row]:
            print(f"  reusing {path}")
        elif len(missing[row]) < len(evaluators):
            print(f"  reusing {path}; adding {', '.join(missing[row])} to it")
    todo = [(row, evaluators) for row, evaluators in own if missing[row]]
    inputs, pending = {}, {}  # pending: each row's timing parts not written yet
    for row, evaluators in todo:
        began = time.perf_counter()
        chosen = [e for e in evaluators if e.name in missing[row]]
        inputs[row] = features[row].inputs(registry.Needs.union(e.needs for e in chosen), seed=config.seed)
        pending[row] = {"inputs": round(time.perf_counter() - began, 2)}
    if todo:  # each part as it ends: a long evaluation shows where it is
        print(f"  inputs: {sum(t['inputs'] for t in pending.values()):.1f} s for {len(todo)} row(s)", flush=True)
    for evaluator in dict.fromkeys(e for _, evaluators in todo for e in evaluators):
        chosen = [row for row, _ in todo if evaluator.name in missing[row]]
        if not chosen:
            continue
        began = time.perf_counter()
        out = evaluator.run_many([inputs[row] for row in chosen])
        seconds = time.perf_counter() - began
        print(f"  {evaluator.name}: {seconds:.1f} s for {len(chosen)} row(s)", flush=True)
        for row, result in zip(chosen, out, strict=True):
            add_to_stage(_path(config, row), {evaluator.name: result}, {**pending.pop(row, {}), evaluator.name: round(seconds / len(chosen), 2)})


def evaluate(config: PaperConfig, variant: str, features: dict[str, FeatureCache], results: dict) -> None:
    """Run (or reuse) ``variant``'s evaluation stages into ``results``; ``features``: ``{row: cache}``
    (``row_features``)."""
    first = features[rows(config, variant)[0]]
    own = [(name, evaluators) for name, evaluators in stages(config, variant) if name in features]
    _evaluate_rows(config, own, features)
    for name, _ in own:
        results["variants"][name] = read_stage(_path(config, name))
    for name, evaluators in stages(config, variant):
        if name not in features:
            (evaluator,) = evaluators
            print(f"[{name}] {variant}")
            results[name] = stage(_path(config, name), lambda: evaluator.run(first.inputs(evaluator.needs, seed=config.seed)))


def saved_results(config: PaperConfig) -> dict:
    """The results of the finished evaluation stages in ``OUT/eval``, for ``report_only``; the stages
    not yet run are listed under ``not_evaluated``."""
    results: dict = {"variants": {}}
    missing = []
    for variant in config.variants:
        for name, _ in stages(config, variant):
            path = _path(config, name)
            if not path.exists():
                missing.append(name)
            elif name in rows(config, variant):
                results["variants"][name] = read_stage(path)
            else:
                results[name] = read_stage(path)
    if not results["variants"] and len(results) == 1:  # not one stage's result
        raise FileNotFoundError(f"--report-only: no evaluation results in {config.out / 'eval'} for {', '.join(config.variants)}")
    if missing:
        results["not_evaluated"] = missing  # in results.json too, so a reader sees the gap
    return results


def write_report(config: PaperConfig, results: dict) -> tuple[str, dict]:
    """The report's markdown and the results as ``OUT/report/results.json`` holds them."""
    evaluators = [registry.get(name) for name in config.evals]
    return paper_report.write_report(config.out / "report", results, evaluators, [row for v in config.variants for row in rows(config, v)],
                                     reference=f"fgcltp {_suffix(config)}".rstrip())


def describe_one(config: PaperConfig, data: dict[str, Path]) -> str:
    from fgcltp_jax.data import language, store
    from fgcltp_jax.eval import features as feats
    from fgcltp_jax.eval.describe import describe_touch
    from fgcltp_jax.text.tokenizer import TextTokenizer

    run = seed_configs(run_config(config, "fgcltp", data["gelstereo2"]))[0]
    model, params, _ = restore(run.workdir)
    loader = feats.eval_loader(run, str(data["gelstereo2"]), "test", batch_size=8, workers=0)
    batch = next(iter(loader.epoch(0)))
    sentence, _ = describe_touch(model, params, TextTokenizer.from_pretrained(), {k: v[:1] for k, v in batch.items()})
    dataset = store.open_dataset(data["gelstereo2"])
    truth = language.describe_sample(dataset[int(batch["index"][0])], "tokens", tuple(dataset.metadata["profile"]["image_size"]))
    return f"touch {int(batch['index'][0])}:\n  decoded: {sentence}\n  truth:   {truth}"


def _await_ahead(future: Future | None, variant: str) -> None:
    """Wait for ``variant``'s programs compiled ahead; a failure there only means its run compiles them."""
    if future is None:
        return
    try:
        print(f"  compiled ahead in {future.result():.1f} s")
    except Exception as e:  # noqa: BLE001 (any failure: the run compiles as it would have)
        print(f"  compiling {variant} ahead failed ({type(e).__name__}: {e}); its run compiles it")


def run(config: PaperConfig) -> dict:
    for name in config.evals:
        registry.get(name)  # an unknown name fails before any stage runs
    check_identity(config, write=not config.report_only)
    if config.report_only:
        text, results = write_report(config, saved_results(config))
        print(text)
        if results.get("not_evaluated"):
            print(f"not evaluated yet, left out of the report: {', '.join(results['not_evaluated'])}")
        print(f"report: {config.out / 'report'}")
        return results
    config.out.mkdir(parents=True, exist_ok=True)
    if config.compilation_cache:
        compilation_cache.enable(config.out / "jax_cache")
    data = datasets(config)
    results: dict = {"variants": {}}
    batches = EvalBatches()  # each split's clouds built once, for every variant
    to_train = [v for v in config.variants if _pending(config, v) and not finished(run_config(config, v, data["gelstereo2"]))]
    ahead: dict[str, Future] = {}
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="compile-ahead") as compiler:
        for variant in config.variants:
            print(f"[pretrain] {variant}")
            run_cfg = run_config(config, variant, data["gelstereo2"])
            if not _pending(config, variant):
                print(f"  not needed: {variant}'s evaluation stages are done")
            elif finished(run_cfg):
                check_reused(run_cfg)
                print(f"  reusing {run_cfg.workdir}")
            else:
                _await_ahead(ahead.pop(variant, None), variant)
                later = to_train[to_train.index(variant) + 1:]
                if config.compile_ahead and compilation_cache.active() and later:
                    ahead[later[0]] = compiler.submit(compile_ahead, run_config(config, later[0], data["gelstereo2"]))
                train(run_cfg)
            features = row_features(config, variant, data, batches)
            evaluate(config, variant, features, results)
            del features  # a variant's features are not kept past its stages
            if all(f.done() for f in ahead.values()):  # never while a compile runs ahead
                compilation_cache.release_programs()  # a study's compiled programs would outgrow the process
    text, results = write_report(config, results)
    print(text)
    if "fgcltp" in config.variants:
        if finished(run_config(config, "fgcltp", data["gelstereo2"])):
            print(describe_one(config, data))
        else:
            print(f"no trained fgcltp in {config.out / 'runs' / 'fgcltp'} (its evaluations were reused without it): no touch to describe")
    print(f"report: {config.out / 'report'}")
    return results
