"""The built-in evaluators (registered in ``fgcltp_jax.eval``): linear probes (Fig. 5), MLP regression
(Table II; and a ridge readout beside it), zero-shot classification from prompts, zero-shot regression and
text-to-touch retrieval, cross-sensor transfer (Table III), readouts on a share of the labels, probes on
finer bins and touch-to-text decoding scored slot by slot, each of every variant's encoder. The readouts
that fit (probes, regression, transfer, label efficiency, fine probes) fit every row of ``run_many`` (a
variant's seeds) by one program.

The dataset names are those of the paper's data stage (``eval.study.dataset_specs``): ``gelstereo2``
(the source every variant trains on), ``gelstereo2_proxy`` (its real-proxy twin) and ``dmtac``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fgcltp_jax.eval import Column, Evaluator, Inputs, Needs, Table, at, register, report
from fgcltp_jax.eval import bootstrap
from fgcltp_jax.eval import probes as probes_lib
from fgcltp_jax.eval import describe_scores as describe_scores_lib
from fgcltp_jax.eval import fine_probes as fine_probes_lib
from fgcltp_jax.eval import label_efficiency as label_efficiency_lib
from fgcltp_jax.eval import regression as regression_lib
from fgcltp_jax.eval import zero_shot as zero_shot_lib
from fgcltp_jax.eval import zero_shot_regression as zero_shot_regression_lib

PROBE_TASKS = ("shape", "texture", "depth", "area", "position", "slide", "twist")
QUANTITY_TASKS = ("depth", "area", "position", "slide", "twist")
"""The probe tasks that read a contact quantity (reported apart from the shape, object and texture classes)."""
SOURCE = "gelstereo2"
TARGETS = ("gelstereo2_proxy", "dmtac")
DOMAINS = ((SOURCE, "gelstereo2 (source)"), ("gelstereo2_proxy", "gelstereo2 real-proxy"), ("dmtac", "dmtac (unseen sensor)"))
_SOURCE_SPLITS = ((SOURCE, "train"), (SOURCE, "test"))
_SOURCE_TEST = ((SOURCE, "test"),)  # the text evaluators project the probes' test features: no second pass of the tower


def average_accuracy(result: Mapping):
    """The mean accuracy of a probe or zero-shot result (``average`` is a dict in the one, a float in the other)."""
    avg = result.get("average")
    return avg.get("accuracy") if isinstance(avg, Mapping) else avg


def quantity_accuracy(result: Mapping):
    """The mean accuracy over the quantity tasks a result scored (NaN-free; None where it scored none)."""
    values = [result[t].get("accuracy") for t in QUANTITY_TASKS if isinstance(result.get(t), Mapping)]
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else None


ACCURACY = (*(at(task, task, "accuracy") for task in PROBE_TASKS), Column("average", average_accuracy),
            Column("quantity average", quantity_accuracy))
"""An accuracy table's columns: one per probe task, the mean over the evaluated tasks, and the mean over
the five quantity tasks alone (shape and texture, near chance, weigh on the first)."""
_METRICS = (("MAE", "mae"), ("RMSE", "rmse"), ("R2", "r2"))
REGRESSION = (
    *(at(f"{q} {label}", q, key) for q in regression_lib.QUANTITIES for label, key in _METRICS),
    *(at(f"avg {label}", "macro", key) for label, key in _METRICS),
)
"""Table II's columns: MAE, RMSE and R^2 of every quantity, then their macro means."""


def _by_variant(results: Mapping[str, dict]) -> list:
    return [((variant,), result) for variant, result in results.items()]


def _accuracies(result: Mapping) -> dict[str, float]:
    return {task: result.get(task, {}).get("accuracy", np.nan) for task in PROBE_TASKS}


@register
class Probes(Evaluator):
    name = "probes"
    needs = Needs(features=_SOURCE_SPLITS)

    def run(self, inputs: Inputs) -> dict:
        return self.run_many([inputs])[0]

    def run_many(self, inputs: Sequence[Inputs]) -> list[dict]:
        fitted = probes_lib.fit_probes_many([one.features[SOURCE, "train"] for one in inputs], tasks=PROBE_TASKS)
        return [probes_lib.evaluate_probes(probes, one.features[SOURCE, "test"], by_touch=True) for probes, one in zip(fitted, inputs)]

    def tables(self, results):
        return [Table.build("fig5_classification", "Contact-state classification, linear-probe accuracy (Fig. 5)",
                            ("method",), ACCURACY, _by_variant(results))]

    def intervals(self, results, reference):
        table, numbers = bootstrap.paired_table(
            f"fig5_classification_bootstrap_vs_{reference.replace(' ', '')}",
            f"Linear-probe accuracy: difference from {reference}, mean over paired seeds, with the {bootstrap.LEVEL:.0%} interval "
            f"of a bootstrap over test touches (test-set noise; * where it excludes zero)",
            results, PROBE_TASKS, reference, averages={"average": PROBE_TASKS, "quantity average": QUANTITY_TASKS})
        return [(table, numbers)] if table else []

    def plots(self, results, out: Path) -> None:
        report.plot_bars({v: _accuracies(r) for v, r in results.items()}, out / "fig5_classification.png", "Linear-probe accuracy", "accuracy")
        for variant, result in results.items():
            for task in ("shape", "depth"):
                if "confusion" in result.get(task, {}):
                    report.plot_confusion(np.asarray(result[task]["confusion"]), result[task]["classes"],
                                          out / f"confusion_{variant.replace(' ', '_')}_{task}.png", f"{variant}: {task}")


@register
class Regression(Evaluator):
    name = "regression"
    needs = Needs(features=_SOURCE_SPLITS)

    def run(self, inputs: Inputs) -> dict:
        return self.run_many([inputs])[0]

    def run_many(self, inputs: Sequence[Inputs]) -> list[dict]:
        # the MLPs of every row by one program; the ridge (float64 moments, on the host) a row
        trains = [one.features[SOURCE, "train"] for one in inputs]
        out = []
        for train, one, mlp in zip(trains, inputs, regression_lib.fit_regressors(trains, seeds=[one.seed for one in inputs])):
            test = one.features[SOURCE, "test"]
            result = regression_lib.evaluate_regression(mlp, test, by_touch=True)
            ridge = regression_lib.evaluate_regression(regression_lib.fit_ridge(train), test, by_touch=True)
            result["ridge"] = {q: {k: v for k, v in m.items() if k not in ("truth", "prediction", "error")} for q, m in ridge.items()}
            out.append(result)
        return out

    def tables(self, results):
        ridge = [Column(c.header, lambda r, c=c: c.pick(r.get("ridge", {}))) for c in REGRESSION]
        return [Table.build("table2_regression", "Contact-state regression on normalised targets (Table II)",
                            ("method",), REGRESSION, _by_variant(results)),
                Table.build("table2_regression_ridge", "The same with a ridge readout (linear, its penalty by GCV)",
                            ("method",), ridge, _by_variant(results))]

    def intervals(self, results, reference):
        out = []
        for stem, label, rows in (("table2_regression", "MLP readout", results),
                                  ("table2_regression_ridge", "Ridge readout", {v: r.get("ridge", {}) for v, r in results.items()})):
            for metric, better in (("mae", "lower"), ("r2", "higher")):
                table, numbers = bootstrap.paired_table(
                    f"{stem}_{metric}_bootstrap_vs_{reference.replace(' ', '')}",
                    f"{label}, {metric.upper()} on normalised targets ({better} is better): difference from {reference}, mean over "
                    f"paired seeds, with the {bootstrap.LEVEL:.0%} interval of a bootstrap over test touches (* where it excludes zero)",
                    rows, regression_lib.QUANTITIES, reference, averages={"macro": regression_lib.QUANTITIES},
                    statistic=regression_lib.touch_statistic(metric))
                if table:
                    out.append((table, numbers))
        return out

    def plots(self, results, out: Path) -> None:
        for variant, result in results.items():
            pairs = {q: (np.ravel(result[q]["truth"]), np.ravel(result[q]["prediction"]))
                     for q in ("depth", "area") if result.get(q, {}).get("n", 0)}
            if pairs:
                report.plot_scatter(pairs, out / f"regression_{variant.replace(' ', '_')}.png", f"{variant}: regression (normalised targets)")


@register
class ZeroShot(Evaluator):
    name = "zero_shot"
    needs = Needs(features=_SOURCE_TEST, model=True, text=True)

    def run(self, inputs: Inputs) -> dict:
        run = lambda fair: zero_shot_lib.zero_shot(inputs.model, inputs.params, inputs.features[SOURCE, "test"], inputs.tokenizer,  # noqa: E731
                                                   inputs.caption_style, fair=fair)
        result = run(False)
        fair = run(True)
        result["fair"] = {task: ({k: v for k, v in r.items() if k != "prompts"} if isinstance(r, dict) else r) for task, r in fair.items()}
        return result

    def intervals(self, results, reference):
        out = []
        for stem, label, rows in (("zero_shot", "Zero-shot accuracy", results),
                                  ("zero_shot_fair", "Fair zero-shot accuracy", {v: r.get("fair", {}) for v, r in results.items()})):
            table, numbers = bootstrap.paired_table(
                f"{stem}_bootstrap_vs_{reference.replace(' ', '')}",
                f"{label}: difference from {reference}, mean over paired seeds, with the {bootstrap.LEVEL:.0%} interval of a "
                f"bootstrap over test touches (* where it excludes zero)",
                rows, PROBE_TASKS, reference, averages={"average": PROBE_TASKS, "quantity average": QUANTITY_TASKS})
            if table:
                out.append((table, numbers))
        return out

    def tables(self, results):
        fair = [Column(c.header, lambda r, c=c: c.pick(r.get("fair", {}))) for c in ACCURACY]
        return [Table.build("zero_shot", "Zero-shot classification from text prompts", ("method",), ACCURACY, _by_variant(results)),
                Table.build("zero_shot_fair", "Zero-shot classification, each class the mean of its prompts over every value "
                            "its bin holds (numeric captions)", ("method",), fair, _by_variant(results))]


@register
class Transfer(Evaluator):
    """Probes fitted on the source, applied unchanged to the real-proxy and dmtac test features, and
    probes fitted on each target for reference (the paper's Table III is fgcltp's; here every variant's)."""

    name = "transfer"
    needs = Needs(features=(*_SOURCE_SPLITS, *((target, split) for target in TARGETS for split in ("train", "test"))))

    def run(self, inputs: Inputs) -> dict:
        return self.run_many([inputs])[0]

    def run_many(self, inputs: Sequence[Inputs]) -> list[dict]:
        # a domain's probes of every row by one program (a program a domain: their sizes differ)
        fitted = {domain: probes_lib.fit_probes_many([one.features[domain, "train"] for one in inputs], tasks=PROBE_TASKS)
                  for domain in (SOURCE, *TARGETS)}
        outs = []
        for i, one in enumerate(inputs):
            features, source_probes = one.features, fitted[SOURCE][i]
            out = {SOURCE: {"transfer": probes_lib.evaluate_probes(source_probes, features[SOURCE, "test"])}}
            for target in TARGETS:
                test = features[target, "test"]
                out[target] = {"transfer": probes_lib.evaluate_probes(source_probes, test),
                               "target_fitted": probes_lib.evaluate_probes(fitted[target][i], test)}
            source = out[SOURCE]["transfer"]["average"]["accuracy"]
            out["sim_to_real_gap"] = source - out["gelstereo2_proxy"]["transfer"]["average"]["accuracy"]
            out["cross_sensor_gap"] = source - out["dmtac"]["transfer"]["average"]["accuracy"]
            outs.append(out)
        return outs

    def tables(self, results):
        kinds = (("transfer", "source probes"), ("target_fitted", "target probes"))
        items = [((variant, label, probes), result[domain][kind])
                 for variant, result in results.items() for domain, label in DOMAINS for kind, probes in kinds if kind in result.get(domain, {})]
        gaps = [((variant,), result) for variant, result in results.items()]
        return [Table.build("table3_transfer", "Cross-sensor transfer (Table III)", ("method", "domain", "probes"), ACCURACY, items),
                Table.build("table3_gaps", "Transfer gaps: source-probe average on the source minus on the target",
                            ("method",), (at("sim to real", "sim_to_real_gap"), at("cross sensor", "cross_sensor_gap")), gaps)]

    def plots(self, results, out: Path) -> None:
        averages = {variant: {label: average_accuracy(result[domain]["transfer"]) for domain, label in DOMAINS} for variant, result in results.items()}
        report.plot_bars(averages, out / "table3_transfer.png", "Source-fitted probes across domains (average accuracy)", "accuracy")


@register
class LabelEfficiency(Evaluator):
    """Probes and regression readouts fitted on 1 % and 10 % of the training touches, 5 draws each
    (``eval.label_efficiency``), scored on the whole test split."""

    name = "label_efficiency"
    needs = Needs(features=_SOURCE_SPLITS)

    def run(self, inputs: Inputs) -> dict:
        return self.run_many([inputs])[0]

    def run_many(self, inputs: Sequence[Inputs]) -> list[dict]:
        return label_efficiency_lib.label_efficiency_many([one.features[SOURCE, "train"] for one in inputs],
                                                          [one.features[SOURCE, "test"] for one in inputs],
                                                          tasks=PROBE_TASKS, quantities=QUANTITY_TASKS, seeds=[one.seed for one in inputs])

    def tables(self, results):
        shares = list(dict.fromkeys(share for result in results.values() for share in result))
        figures = (("probe avg", "probe_average"), ("quantity avg", "quantity_average"), ("MLP R2", "mlp_r2"), ("ridge R2", "ridge_r2"))
        columns = [Column(f"{label} @{float(share):.0%}", lambda r, s=share, k=key: r.get(s, {}).get(k, {}).get("mean"))
                   for share in shares for label, key in figures]
        return [Table.build("label_efficiency", "Readouts fitted on a share of the training touches (mean of 5 draws)",
                            ("method",), columns, _by_variant(results))]


ESTIMATE_NAMES = {"argmax": "argmax", "expected": "softmax expectation"}


@register
class ZeroShotRegression(Evaluator):
    """Each slot's value read from text alone (``eval.zero_shot_regression``): the softmax over every
    value the variant's captions can write, and text-to-touch retrieval, errors in physical units."""

    name = "zero_shot_regression"
    needs = Needs(features=_SOURCE_TEST, model=True, text=True)

    def run(self, inputs: Inputs) -> dict:
        return zero_shot_regression_lib.zero_shot_regression(inputs.model, inputs.params, inputs.features[SOURCE, "test"], inputs.tokenizer,
                                                             inputs.loader(SOURCE, "test").image_size, inputs.caption_style)

    def tables(self, results):
        slots = zero_shot_lib.SLOTS
        units = {s: zero_shot_regression_lib.UNITS[s] for s in slots}
        regression = [c for s in slots for c in (at(f"{s} error ({units[s]})", s, "expected_error"), at(f"{s} argmax", s, "argmax_error"),
                                                 at(f"{s} rho", s, "spearman"))]
        k = zero_shot_regression_lib.TOP_K
        retrieval = [c for s in slots for c in (at(f"{s} top-{k} ({units[s]})", s, f"retrieval_error@{k}"), at(f"{s} chance", s, "retrieval_chance"))]
        return [Table.build("zero_shot_regression", "Zero-shot regression from text: error of the softmax expectation over every "
                            "value the captions can write, of its argmax (free of the temperature), and Spearman's rho",
                            ("method",), regression, _by_variant(results)),
                Table.build("text_to_touch", f"Text-to-touch retrieval: error of the top {k} touches of a one-value caption, and of "
                            "random touches", ("method",), retrieval, _by_variant(results))]

    def intervals(self, results, reference):
        out = []
        units = ", ".join(f"{s} {zero_shot_regression_lib.UNITS[s]}" for s in zero_shot_lib.SLOTS)
        for estimate in zero_shot_regression_lib.ESTIMATES:
            table, numbers = bootstrap.paired_table(
                f"zero_shot_regression_{estimate}_bootstrap_vs_{reference.replace(' ', '')}",
                f"Zero-shot regression, error of the {ESTIMATE_NAMES[estimate]} ({units}; lower is better): difference from {reference}, mean over "
                f"paired seeds, with the {bootstrap.LEVEL:.0%} interval of a bootstrap over test touches (* where it excludes zero)",
                results, zero_shot_lib.SLOTS, reference, averages={}, statistic=zero_shot_regression_lib.error_statistic(estimate))
            if table:
                out.append((table, numbers))
        return out


@register
class FineProbes(Evaluator):
    """Linear probes on finer bins than the paper's (0.25 mm depth, area deciles, a 5 x 5 grid, 15-degree
    sectors), with the predicted bin's error in physical units (``eval.fine_probes``)."""

    name = "fine_probes"
    needs = Needs(features=_SOURCE_SPLITS)

    def run(self, inputs: Inputs) -> dict:
        return self.run_many([inputs])[0]

    def run_many(self, inputs: Sequence[Inputs]) -> list[dict]:
        return fine_probes_lib.fine_probes_many([one.features[SOURCE, "train"] for one in inputs], [one.features[SOURCE, "test"] for one in inputs],
                                                seeds=[one.seed for one in inputs])

    def tables(self, results):
        units = {t: zero_shot_regression_lib.UNITS[t] for t in fine_probes_lib.FINE_TASKS}
        columns = [c for t in fine_probes_lib.FINE_TASKS for c in (at(f"{t} acc", t, "accuracy"), at(f"{t} error ({units[t]})", t, "error"))]
        return [Table.build("fine_probes", "Linear probes on fine bins: accuracy and the predicted bin's error", ("method",), columns, _by_variant(results))]


@register
class Describe(Evaluator):
    """The touch-to-text decoder over the whole test split, slot by slot (``eval.describe_scores``)."""

    name = "describe"
    needs = Needs(features=_SOURCE_TEST, model=True, text=True)

    def run(self, inputs: Inputs) -> dict:
        return describe_scores_lib.score_descriptions(inputs.model, inputs.params, inputs.features[SOURCE, "test"], inputs.tokenizer,
                                                      inputs.loader(SOURCE, "test").image_size, inputs.caption_style)

    def tables(self, results):
        columns = [at(f"{s} acc", s, "accuracy") for s in describe_scores_lib.CLASS_SLOTS]
        columns += [at(f"{s} stated", s, "presence") for s in describe_scores_lib.PRESENCE_SLOTS]
        columns += [at("depth error (mm)", "depth", "error"), at("position error (% of the face)", "position", "error")]
        return [Table.build("describe", "Touch to text, decoded slot by slot over the test split: class accuracy, whether "
                            "a motion clause is stated when the touch has it, and errors", ("method",), columns, _by_variant(results))]
