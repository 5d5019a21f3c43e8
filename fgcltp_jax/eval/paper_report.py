"""The report of a study: every evaluator's tables (markdown, CSV) and plots, and ``results.json``.
Where a table's rows are pretraining seeds, its summaries over seeds follow it (``eval.seed_summary``).

``results`` is laid out as the stages store it: ``{"variants": {variant: {evaluator: result, ...}},
<evaluator of one variant>: result, "not_evaluated": [...]}``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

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


def write_report(folder: Path, results: dict, evaluators: Sequence[Evaluator], variants: Sequence[str],
                 reference: str = "fgcltp") -> str:
    """Every evaluator's tables and plots in ``folder``, then ``results.json``; returns the tables' markdown.
    ``reference``: the variant the seed-paired differences are taken against."""
    texts, summaries = [], {}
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
        evaluator.plots(evaluated, folder)
    report.write_json({**results, "over_seeds": summaries} if summaries else results, folder / "results.json")
    return "\n".join(texts)
