"""The report of a study: every evaluator's tables (markdown, CSV) and plots, and ``results.json``.
Where a table's rows are pretraining seeds, its summaries over seeds follow it (``eval.seed_summary``),
each with a plot of its error bars; an evaluator's own intervals (``Evaluator.intervals``: the probes'
bootstrap over test touches) follow its tables, plotted the same way.

``results`` is laid out as the stages store it: ``{"variants": {variant: {evaluator: result, ...}},
<evaluator of one variant>: result, "not_evaluated": [...]}``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fgcltp_jax.eval import Evaluator, Table, report
from fgcltp_jax.eval.seed_summary import seed_tables


def results_of(evaluator: Evaluator, results: dict, variants: Sequence[str]) -> dict[str, dict]:
    """``{variant: result}`` of ``evaluator`` over the evaluated ``variants``, in their order."""
    if evaluator.variant is not None:
        return {evaluator.variant: results[evaluator.name]} if evaluator.name in results else {}
    evaluated = results["variants"]
    return {v: evaluated[v][evaluator.name] for v in variants if evaluator.name in evaluated.get(v, {})}


def write_table(table: Table, folder: Path) -> str:
    """``folder/<stem>.md`` and ``.csv``; returns the markdown."""
    return report.write_table([list(row) for row in table.rows], list(table.header), folder / table.stem, table.title)


def plot_seed_summary(table: Table, numbers: dict, folder: Path) -> None:
    """Two plots of a table over seeds: every variant's mean with its sd over seeds
    (``<stem>_seeds.png``) and, where there is a reference, its paired difference with the t-interval
    (``<stem>_vs_<reference>.png``)."""
    columns = numbers["columns"]
    keep = lambda row: {c: v for c, v in zip(columns, row) if v is not None}  # noqa: E731
    means = {v: keep(row) for v, row in numbers["mean"].items()}
    sds = {v: {c: s for c, s in zip(columns, row) if s is not None} for v, row in numbers["std"].items()}
    report.plot_bars(means, folder / f"{table.stem}_seeds.png", f"{table.title}: mean ± sd over seeds", "value", errors=sds)
    if numbers["difference"]:
        diffs = {v: {c: f["mean"] for c, f in zip(columns, row) if f} for v, row in numbers["difference"].items()}
        ends = {v: {c: (f["low"], f["high"]) for c, f in zip(columns, row) if f and np.isfinite(f["low"])} for v, row in numbers["difference"].items()}
        reference = numbers["vs"].replace(" ", "")
        report.plot_bars(diffs, folder / f"{table.stem}_vs_{reference}.png", f"{table.title}: difference from {numbers['vs']} (t-interval)",
                         "difference", errors=ends)


def write_report(folder: Path, results: dict, evaluators: Sequence[Evaluator], variants: Sequence[str],
                 reference: str = "fgcltp") -> tuple[str, dict]:
    """Every evaluator's tables and plots in ``folder``, then ``results.json``; returns the tables'
    markdown and the results as written (``over_seeds``: the seed summaries' numbers; ``intervals``:
    the evaluators' own, by table).
    ``reference``: the variant the seed-paired differences are taken against."""
    texts, summaries, intervals = [], {}, {}
    for evaluator in evaluators:
        evaluated = results_of(evaluator, results, variants)
        if not evaluated:
            continue
        for table in evaluator.tables(evaluated):
            texts.append(write_table(table, folder))
            extra, numbers = seed_tables(table, reference)
            texts += [write_table(t, folder) for t in extra]
            if numbers:
                summaries[table.stem] = numbers
                plot_seed_summary(table, numbers, folder)
        for t, numbers in evaluator.intervals(evaluated, reference):
            texts.append(write_table(t, folder))
            intervals[t.stem] = numbers
            differences = {v: {c: got[c]["mean"] for c in t.header[2:] if c in got} for v, got in numbers.items()}
            ends = {v: {c: (got[c]["low"], got[c]["high"]) for c in t.header[2:] if c in got} for v, got in numbers.items()}
            report.plot_bars(differences, folder / f"{t.stem}.png", t.title, f"difference from {reference}", errors=ends)
        evaluator.plots(evaluated, folder)
    written = {**results, **({"over_seeds": summaries} if summaries else {}), **({"intervals": intervals} if intervals else {})}
    report.write_json(written, folder / "results.json")
    return "\n".join(texts), json.loads((folder / "results.json").read_text())
