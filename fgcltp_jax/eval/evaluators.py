"""The built-in evaluators (registered in ``fgcltp_jax.eval``): linear probes (Fig. 5), MLP regression
(Table II), zero-shot classification from prompts, and cross-sensor transfer (Table III).

The dataset names are those of the paper's data stage (``eval.study.dataset_specs``): ``gelstereo2``
(the source every variant trains on), ``gelstereo2_proxy`` (its real-proxy twin) and ``dmtac``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from fgcltp_jax.eval import Column, Evaluator, Inputs, Needs, Table, at, register, report
from fgcltp_jax.eval import probes as probes_lib
from fgcltp_jax.eval import regression as regression_lib
from fgcltp_jax.eval import zero_shot as zero_shot_lib

PROBE_TASKS = ("shape", "texture", "depth", "area", "position", "slide", "twist")
SOURCE = "gelstereo2"
TARGETS = ("gelstereo2_proxy", "dmtac")
DOMAINS = ((SOURCE, "gelstereo2 (source)"), ("gelstereo2_proxy", "gelstereo2 real-proxy"), ("dmtac", "dmtac (unseen sensor)"))
_SOURCE_SPLITS = ((SOURCE, "train"), (SOURCE, "test"))


def average_accuracy(result: Mapping):
    """The mean accuracy of a probe or zero-shot result (``average`` is a dict in the one, a float in the other)."""
    avg = result.get("average")
    return avg.get("accuracy") if isinstance(avg, Mapping) else avg


ACCURACY = (*(at(task, task, "accuracy") for task in PROBE_TASKS), Column("average", average_accuracy))
"""An accuracy table's columns: one per probe task, then the mean over the evaluated tasks."""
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
        result = probes_lib.probe_all(inputs.features[SOURCE, "train"], inputs.features[SOURCE, "test"], tasks=PROBE_TASKS)
        result.pop("_probes", None)
        return result

    def tables(self, results):
        return [Table.build("fig5_classification", "Contact-state classification, linear-probe accuracy (Fig. 5)",
                            ("method",), ACCURACY, _by_variant(results))]

    def plots(self, results, out: Path) -> None:
        report.plot_bars({v: _accuracies(r) for v, r in results.items()}, out / "fig5_classification.png", "Linear-probe accuracy", "accuracy")
        for variant, result in results.items():
            for task in ("shape", "depth"):
                if "confusion" in result.get(task, {}):
                    report.plot_confusion(np.asarray(result[task]["confusion"]), result[task]["classes"],
                                          out / f"confusion_{variant}_{task}.png", f"{variant}: {task}")


@register
class Regression(Evaluator):
    name = "regression"
    needs = Needs(features=_SOURCE_SPLITS)

    def run(self, inputs: Inputs) -> dict:
        fitted = regression_lib.fit_regressor(inputs.features[SOURCE, "train"], seed=inputs.seed)
        return regression_lib.evaluate_regression(fitted, inputs.features[SOURCE, "test"])

    def tables(self, results):
        return [Table.build("table2_regression", "Contact-state regression on normalised targets (Table II)",
                            ("method",), REGRESSION, _by_variant(results))]

    def plots(self, results, out: Path) -> None:
        for variant, result in results.items():
            pairs = {q: (np.ravel(result[q]["truth"]), np.ravel(result[q]["prediction"]))
                     for q in ("depth", "area") if result.get(q, {}).get("n", 0)}
            if pairs:
                report.plot_scatter(pairs, out / f"regression_{variant}.png", f"{variant}: regression (normalised targets)")


@register
class ZeroShot(Evaluator):
    name = "zero_shot"
    needs = Needs(model=True)

    def run(self, inputs: Inputs) -> dict:
        loader = inputs.loader(SOURCE, "test")
        return zero_shot_lib.zero_shot(inputs.model, inputs.params, loader, inputs.tokenizer, inputs.caption_style)

    def tables(self, results):
        return [Table.build("zero_shot", "Zero-shot classification from text prompts", ("method",), ACCURACY, _by_variant(results))]


@register
class Transfer(Evaluator):
    """Probes fitted on the source, applied unchanged to the real-proxy and dmtac test features, and
    probes fitted on each target for reference."""

    name = "transfer"
    variant = "fgcltp"
    needs = Needs(features=(*_SOURCE_SPLITS, *((target, split) for target in TARGETS for split in ("train", "test"))))

    def run(self, inputs: Inputs) -> dict:
        features = inputs.features
        fitted = probes_lib.fit_probes(features[SOURCE, "train"], tasks=PROBE_TASKS)
        out = {SOURCE: {"transfer": probes_lib.evaluate_probes(fitted, features[SOURCE, "test"])}}
        for target in TARGETS:
            test = features[target, "test"]
            out[target] = {
                "transfer": probes_lib.evaluate_probes(fitted, test),
                "target_fitted": probes_lib.evaluate_probes(probes_lib.fit_probes(features[target, "train"], tasks=PROBE_TASKS), test),
            }
        source = out[SOURCE]["transfer"]["average"]["accuracy"]
        out["sim_to_real_gap"] = source - out["gelstereo2_proxy"]["transfer"]["average"]["accuracy"]
        out["cross_sensor_gap"] = source - out["dmtac"]["transfer"]["average"]["accuracy"]
        return out

    def tables(self, results):
        kinds = (("transfer", "source probes"), ("target_fitted", "target probes"))
        items = [((label, probes), result[domain][kind])
                 for result in results.values() for domain, label in DOMAINS for kind, probes in kinds if kind in result.get(domain, {})]
        return [Table.build("table3_transfer", f"Cross-sensor transfer of the {', '.join(results)} encoder (Table III)",
                            ("domain", "probes"), ACCURACY, items)]

    def plots(self, results, out: Path) -> None:
        for result in results.values():
            report.plot_bars({domain: _accuracies(result[domain]["transfer"]) for domain, _ in DOMAINS},
                             out / "table3_transfer.png", "Source-fitted probes across domains", "accuracy")
