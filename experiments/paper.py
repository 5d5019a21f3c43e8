"""The paper's evaluation, end to end: data, the four pretrained variants, every evaluation, tables.

    python -m experiments.paper [cpu-small | gpu-full] [--out DIR] [--pretrain.batch-size 64] ...

Stages, each written to OUT and reused when run again (delete a stage's output to redo it; a variant
whose evaluation JSON files are in ``OUT/eval`` is not trained again, so a run can move machines with
the data stage and that folder alone):
1. data: a gelstereo2 dataset (the source), its real-proxy twin (the same touches, perturbed
   observations) and a dmtac dataset (another sensor, never seen in training);
2. pretraining of fgcltp, fgcltp_notoken, cltp and image2d on the source;
3. per variant: linear probes (Fig. 5), MLP regression (Table II), zero-shot classification;
4. cross-sensor transfer of the fgcltp encoder (Table III), right after fgcltp's evaluation and with
   its source features: probes fitted on the source and applied unchanged to the real-proxy and
   dmtac test sets, probes fitted on each target for reference;
5. the report: markdown and CSV tables, PNG plots, ``results.json`` with every number; it ends by
   printing the tables and describing one touch. ``--report-only`` writes it from ``OUT/eval`` alone
   (no data, no training), for results brought back from another machine.

The variants are independent stages, so on one large GPU they can share it once the data stage is
done: two processes with disjoint ``--variants`` (``XLA_PYTHON_CLIENT_MEM_FRACTION=0.45`` each and
half the loader workers each, ``--pretrain.loader-workers 7`` on 16 cores), then one run with every
variant, which reuses all their stages and writes the whole report. One process trains while the
other compiles, starts its loader or fits probes: on one H200, two variants trained in about 7
minutes side by side against about 12 one after the other. Run the data stage alone first: two
processes generating one dataset would write the same shards.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from experiments.pretrain import PRESETS as PRETRAIN_PRESETS
from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.data.generate import GeneratorConfig, generate
from fgcltp_jax.eval import features as feats
from fgcltp_jax.eval import report
from fgcltp_jax.train import compilation_cache, restore
from fgcltp_jax.train.loop import PretrainConfig, finished, train
from fgcltp_jax.models.fgcltp import VARIANTS

PROBE_TASKS = ("shape", "texture", "depth", "area", "position", "slide", "twist")
REGRESSION_QUANTITIES = ("depth", "position", "area", "axis", "slide")


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    out: Path = Path("outputs/paper/cpu-small")
    source_samples: int = 2304
    """Frames of the gelstereo2 source dataset (and of its real-proxy twin)."""
    target_samples: int = 768
    """Frames of the dmtac dataset."""
    touches_per_shard: int = 32
    variants: tuple[str, ...] = VARIANTS
    pretrain: PretrainConfig = dataclasses.replace(PRETRAIN_PRESETS["cpu-small"], epochs=1, log_every=10, checkpoint_every=100)
    """The pretraining of every variant (its data and workdir are set per run)."""
    eval_batch: int = 64
    seed: int = 0
    compilation_cache: bool = True
    """Keep compiled programs in ``OUT/jax_cache`` (``train.compilation_cache``): the two regression
    variants share a train step, and a resumed stage compiles nothing it compiled before."""
    report_only: bool = False
    """Write the report from the ``OUT/eval`` JSON files alone: no data, no training, no evaluation.
    For results brought back from another machine; variants not yet evaluated are left out, and named."""


PRESETS = {
    "cpu-small": PaperConfig(),
    "gpu-full": PaperConfig(
        out=Path("outputs/paper/gpu-full"),
        source_samples=100_000,
        target_samples=20_000,
        touches_per_shard=512,
        pretrain=PRETRAIN_PRESETS["gpu-full"],
        eval_batch=512,
    ),
}


def stage(path: Path, fn):
    """Run ``fn`` unless ``path`` (its JSON result) exists; return the result."""
    if path.exists():
        print(f"  reusing {path}")
        return read_stage(path)
    start = time.perf_counter()
    result = fn()
    result = {**result, "seconds": round(time.perf_counter() - start, 1)}
    report.write_json(result, path)
    return json.loads(path.read_text())


def read_stage(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not a readable stage result ({err}); delete it to run that stage again") from err


def dataset_specs(config: PaperConfig) -> dict[str, GeneratorConfig]:
    """The three datasets of the data stage, by name (their folders are ``OUT/data/<name>``)."""
    return {
        "gelstereo2": GeneratorConfig(profile="gelstereo2", num_samples=config.source_samples, touches_per_shard=config.touches_per_shard, seed=config.seed),
        "gelstereo2_proxy": GeneratorConfig(profile="gelstereo2", num_samples=config.source_samples, touches_per_shard=config.touches_per_shard, seed=config.seed, real_proxy=True),
        "dmtac": GeneratorConfig(profile="dmtac", num_samples=config.target_samples, touches_per_shard=config.touches_per_shard, seed=config.seed + 1),
    }


def datasets(config: PaperConfig) -> dict[str, Path]:
    root = config.out / "data"
    specs = dataset_specs(config)
    for name, spec in specs.items():
        print(f"[data] {name}: {spec.num_samples} samples")
        generate(spec, root / name)  # resumes; a finished dataset returns at once
    return {name: root / name for name in specs}


def run_config(config: PaperConfig, variant: str, data: Path) -> PretrainConfig:
    model = dataclasses.replace(config.pretrain.model, variant=variant)
    return dataclasses.replace(config.pretrain, data=str(data), workdir=str(config.out / "runs" / variant), model=model, seed=config.seed)


class FeatureCache:
    """Features of one trained variant, computed once per (dataset, split) in this process: the
    transfer stage reuses the source features of fgcltp's own evaluation. The trained parameters are
    read on first use, so a run whose evaluation stages are all done reads nothing."""

    def __init__(self, config: PaperConfig, variant: str, data: dict[str, Path]):
        self.config, self.data = config, data
        self.run = run_config(config, variant, data["gelstereo2"])
        self._trained = None
        self._done: dict[tuple[str, str], dict] = {}

    @property
    def model(self):
        return self.trained[0]

    @property
    def params(self):
        return self.trained[1]

    @property
    def trained(self):
        if self._trained is None:
            self._trained = restore(self.run.workdir)[:2]
        return self._trained

    def __call__(self, dataset: str, split: str) -> dict:
        if (dataset, split) not in self._done:
            loader = feats.eval_loader(self.run, str(self.data[dataset]), split, batch_size=self.config.eval_batch)
            self._done[dataset, split] = feats.extract(self.model, self.params, loader)
        return self._done[dataset, split]


def evaluate_variant(config: PaperConfig, variant: str, data: dict[str, Path], features: FeatureCache | None = None) -> dict:
    from fgcltp_jax.eval import probes, regression, zero_shot
    from fgcltp_jax.text.tokenizer import TextTokenizer

    features = features or FeatureCache(config, variant, data)
    run, model, params = features.run, features.model, features.params
    train_f = features("gelstereo2", "train")
    test_f = features("gelstereo2", "test")
    probe = probes.probe_all(train_f, test_f, tasks=PROBE_TASKS)
    probe.pop("_probes", None)
    reg = regression.evaluate_regression(regression.fit_regressor(train_f, seed=config.seed), test_f)
    loader = feats.eval_loader(run, str(data["gelstereo2"]), "test", batch_size=config.eval_batch)
    zs = zero_shot.zero_shot(model, params, loader, TextTokenizer.from_pretrained(), run.model.caption_style)
    return {"probes": probe, "regression": reg, "zero_shot": zs}


def evaluate_transfer(config: PaperConfig, data: dict[str, Path], features: FeatureCache | None = None) -> dict:
    from fgcltp_jax.eval import probes

    features = features or FeatureCache(config, "fgcltp", data)
    fitted = probes.fit_probes(features("gelstereo2", "train"), tasks=PROBE_TASKS)
    out = {"gelstereo2": {"transfer": probes.evaluate_probes(fitted, features("gelstereo2", "test"))}}
    for target in ("gelstereo2_proxy", "dmtac"):
        t_train = features(target, "train")
        t_test = features(target, "test")
        out[target] = {
            "transfer": probes.evaluate_probes(fitted, t_test),
            "target_fitted": probes.evaluate_probes(probes.fit_probes(t_train, tasks=PROBE_TASKS), t_test),
        }
    src = out["gelstereo2"]["transfer"]["average"]["accuracy"]
    out["sim_to_real_gap"] = src - out["gelstereo2_proxy"]["transfer"]["average"]["accuracy"]
    out["cross_sensor_gap"] = src - out["dmtac"]["transfer"]["average"]["accuracy"]
    return out


def average_accuracy(result: dict):
    avg = result.get("average")
    return avg.get("accuracy") if isinstance(avg, dict) else avg


def write_report(config: PaperConfig, results: dict) -> str:
    out = config.out / "report"
    variants = [v for v in config.variants if v in results["variants"]]
    texts = []
    # Fig. 5: probe accuracy per task and method.
    rows = [[v, *[results["variants"][v]["probes"].get(t, {}).get("accuracy") for t in PROBE_TASKS], average_accuracy(results["variants"][v]["probes"])] for v in variants]
    texts.append(report.write_table(rows, ["method", *PROBE_TASKS, "average"], out / "fig5_classification", "Contact-state classification, linear-probe accuracy (Fig. 5)"))
    report.plot_bars({v: {t: results["variants"][v]["probes"].get(t, {}).get("accuracy", np.nan) for t in PROBE_TASKS} for v in variants}, out / "fig5_classification.png", "Linear-probe accuracy", "accuracy")
    # Table II: regression.
    header = ["method"] + [f"{q} {m}" for q in REGRESSION_QUANTITIES for m in ("MAE", "RMSE", "R2")] + ["avg MAE", "avg RMSE", "avg R2"]
    rows = []
    for v in variants:
        r = results["variants"][v]["regression"]
        rows.append([v, *[r.get(q, {}).get(m.lower() if m != "R2" else "r2") for q in REGRESSION_QUANTITIES for m in ("MAE", "RMSE", "R2")],
                     r.get("macro", {}).get("mae"), r.get("macro", {}).get("rmse"), r.get("macro", {}).get("r2")])
    texts.append(report.write_table(rows, header, out / "table2_regression", "Contact-state regression on normalised targets (Table II)"))
    # Zero-shot.
    rows = [[v, *[results["variants"][v]["zero_shot"].get(t, {}).get("accuracy") for t in PROBE_TASKS], average_accuracy(results["variants"][v]["zero_shot"])] for v in variants]
    texts.append(report.write_table(rows, ["method", *PROBE_TASKS, "average"], out / "zero_shot", "Zero-shot classification from text prompts"))
    # Table III: transfer.
    if "transfer" in results:
        tr = results["transfer"]
        rows = []
        for domain, label in (("gelstereo2", "gelstereo2 (source)"), ("gelstereo2_proxy", "gelstereo2 real-proxy"), ("dmtac", "dmtac (unseen sensor)")):
            for kind in ("transfer", "target_fitted"):
                if kind in tr.get(domain, {}):
                    res = tr[domain][kind]
                    rows.append([label, "source probes" if kind == "transfer" else "target probes", *[res.get(t, {}).get("accuracy") for t in PROBE_TASKS], average_accuracy(res)])
        texts.append(report.write_table(rows, ["domain", "probes", *PROBE_TASKS, "average"], out / "table3_transfer", "Cross-sensor transfer of the fgcltp encoder (Table III)"))
        report.plot_bars({d: {t: tr[d]["transfer"].get(t, {}).get("accuracy", np.nan) for t in PROBE_TASKS} for d in ("gelstereo2", "gelstereo2_proxy", "dmtac")}, out / "table3_transfer.png", "Source-fitted probes across domains", "accuracy")
    for v in variants:
        p = results["variants"][v]["probes"]
        for task in ("shape", "depth"):
            if "confusion" in p.get(task, {}):
                report.plot_confusion(np.asarray(p[task]["confusion"]), p[task]["classes"], out / f"confusion_{v}_{task}.png", f"{v}: {task}")
        reg = results["variants"][v]["regression"]
        pairs = {q: (np.ravel(reg[q]["truth"]), np.ravel(reg[q]["prediction"])) for q in ("depth", "area") if reg.get(q, {}).get("n", 0)}
        if pairs:
            report.plot_scatter(pairs, out / f"regression_{v}.png", f"{v}: regression (normalised targets)")
    report.write_json(results, out / "results.json")
    return "\n".join(texts)


def describe_one(config: PaperConfig, data: dict[str, Path]) -> str:
    from fgcltp_jax.data import language, store
    from fgcltp_jax.eval.describe import describe_touch
    from fgcltp_jax.text.tokenizer import TextTokenizer

    run = run_config(config, "fgcltp", data["gelstereo2"])
    model, params, _ = restore(run.workdir)
    loader = feats.eval_loader(run, str(data["gelstereo2"]), "test", batch_size=8, workers=0)
    batch = next(iter(loader.epoch(0)))
    sentence, _ = describe_touch(model, params, TextTokenizer.from_pretrained(), {k: v[:1] for k, v in batch.items()})
    dataset = store.open_dataset(data["gelstereo2"])
    truth = language.describe_sample(dataset[int(batch["index"][0])], "tokens", tuple(dataset.metadata["profile"]["image_size"]))
    return f"touch {int(batch['index'][0])}:\n  decoded: {sentence}\n  truth:   {truth}"


def _evaluations(variant: str) -> tuple[str, ...]:
    return (variant, "transfer") if variant == "fgcltp" else (variant,)


def _needs_model(config: PaperConfig, variant: str) -> bool:
    """Whether a stage still needs the variant's trained encoder. Once its evaluations are written the
    checkpoints can go: a run resumed elsewhere from the ``eval/`` JSON files alone trains nothing again."""
    return not all((config.out / "eval" / f"{name}.json").exists() for name in _evaluations(variant))


def saved_results(config: PaperConfig) -> dict:
    """The results of the finished evaluation stages in ``OUT/eval``, for ``report_only``; the stages
    not yet run are listed under ``not_evaluated``."""
    results: dict = {"variants": {}}
    missing = []
    for variant in config.variants:
        for name in _evaluations(variant):
            path = config.out / "eval" / f"{name}.json"
            if not path.exists():
                missing.append(name)
            elif name == "transfer":
                results["transfer"] = read_stage(path)
            else:
                results["variants"][name] = read_stage(path)
    if not results["variants"]:
        raise FileNotFoundError(f"--report-only: no evaluation results in {config.out / 'eval'} for {', '.join(config.variants)}")
    if missing:
        results["not_evaluated"] = missing  # in results.json too, so a reader sees the gap
    return results


def run(config: PaperConfig) -> dict:
    if config.report_only:
        results = saved_results(config)
        print(write_report(config, results))
        if results.get("not_evaluated"):
            print(f"not evaluated yet, left out of the report: {', '.join(results['not_evaluated'])}")
        print(f"report: {config.out / 'report'}")
        return results
    config.out.mkdir(parents=True, exist_ok=True)
    if config.compilation_cache:
        compilation_cache.enable(config.out / "jax_cache")
    data = datasets(config)
    results: dict = {"variants": {}}
    for variant in config.variants:
        print(f"[pretrain] {variant}")
        run_cfg = run_config(config, variant, data["gelstereo2"])
        if not _needs_model(config, variant):
            print(f"  not needed: {variant}'s evaluation stages are done")
        elif finished(run_cfg):
            print(f"  reusing {run_cfg.workdir}")
        else:
            train(run_cfg)
        print(f"[evaluate] {variant}")
        features = FeatureCache(config, variant, data)
        results["variants"][variant] = stage(config.out / "eval" / f"{variant}.json", lambda: evaluate_variant(config, variant, data, features))
        if variant == "fgcltp":
            # Table III right after its encoder: it needs only fgcltp, and shares its source features.
            print("[transfer] fgcltp")
            results["transfer"] = stage(config.out / "eval" / "transfer.json", lambda: evaluate_transfer(config, data, features))
        del features  # a variant's features are not kept past its stages
    tables = write_report(config, results)
    print(tables)
    if "fgcltp" in config.variants:
        if finished(run_config(config, "fgcltp", data["gelstereo2"])):
            print(describe_one(config, data))
        else:
            print(f"no trained fgcltp in {config.out / 'runs' / 'fgcltp'} (its evaluations were reused without it): no touch to describe")
    print(f"report: {config.out / 'report'}")
    return results


def main(argv: list[str] | None = None) -> None:
    run(parse_with_presets(PaperConfig, PRESETS, "cpu-small", argv, __doc__))


if __name__ == "__main__":
    main()
