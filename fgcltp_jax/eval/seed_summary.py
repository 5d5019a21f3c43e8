"""Tables over pretraining seeds: a variant's mean and spread, and its difference from a reference
variant paired by seed, with a t-interval.

A study with several seeds reports each seed as its own row, ``<variant> s<seed>`` (``eval.study``).
From any evaluator's table of such rows this builds two more:

* ``<stem>_seeds``: per variant, every column's mean +- sample standard deviation over its seeds;
* ``<stem>_vs_<reference>``: per other variant, every column's mean paired difference
  ``variant - reference`` over the seeds both have, with its 95 % t-interval (n - 1 degrees of
  freedom). A difference is marked ``*`` only where the interval excludes zero: the one rule by which
  the report calls a gap between variants.

The interval is over training seeds only (the variation of pretraining); the test-set noise of each
figure is not in it.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np
from scipy import stats

from fgcltp_jax.eval import Table

SEED_ROW = re.compile(r"^(?P<variant>.+) s(?P<seed>\d+)$")
LEVEL = 0.95


def split_row(label: str) -> tuple[str, int] | None:
    """``(variant, seed)`` of a seed row ``"<variant> s<seed>"``; None for any other label."""
    match = SEED_ROW.match(str(label))
    return (match["variant"], int(match["seed"])) if match else None


def paired_interval(differences: Sequence[float], level: float = LEVEL) -> tuple[float, float, float]:
    """``(mean, low, high)`` of the paired ``differences``: a t-interval with n - 1 degrees of freedom
    (low, high NaN below two pairs). NaN differences are an error: a missing figure is not a pair."""
    d = np.asarray(differences, np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError(f"paired_interval: a non-empty 1-D sequence of differences, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"paired_interval: non-finite differences {d.tolist()}")
    mean = float(d.mean())
    if d.size < 2:
        return mean, float("nan"), float("nan")
    half = float(stats.t.ppf(0.5 + level / 2, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
    return mean, mean - half, mean + half


def _numeric(value) -> float | None:
    if isinstance(value, (bool, np.bool_)) or value is None:
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if np.isfinite(value) else None


def by_seed(table: Table) -> dict[str, dict[int, tuple]]:
    """``{variant: {seed: the row's values after its label}}`` of ``table``'s seed rows (its first
    column the row label); empty where a seed has several rows (a table of more labels than one)."""
    groups: dict[str, dict[int, tuple]] = {}
    for row in table.rows:
        split = split_row(row[0])
        if split is not None:
            if split[1] in groups.get(split[0], {}):
                return {}
            groups.setdefault(split[0], {})[split[1]] = tuple(row[1:])
    return groups


def seed_tables(table: Table, reference: str) -> tuple[list[Table], dict]:
    """The two summary tables of ``table`` (module notes) and their numbers as a JSON-able dict; none
    where ``table`` has no variant with two or more seeds."""
    groups = by_seed(table)
    if not any(len(seeds) > 1 for seeds in groups.values()):
        return [], {}
    columns = table.header[1:]
    numbers: dict = {"columns": list(columns), "mean": {}, "std": {}, "seeds": {}, "vs": reference, "difference": {}}
    spread_rows = []
    for variant, seeds in groups.items():
        cells, means, stds = [], [], []
        for j in range(len(columns)):
            values = [v for v in (_numeric(row[j]) for row in seeds.values()) if v is not None]
            mean = float(np.mean(values)) if values else None
            std = float(np.std(values, ddof=1)) if len(values) > 1 else None
            means.append(mean)
            stds.append(std)
            cells.append("-" if mean is None else f"{mean:.3f}" + ("" if std is None else f" ± {std:.3f}"))
        numbers["mean"][variant], numbers["std"][variant], numbers["seeds"][variant] = means, stds, sorted(seeds)
        spread_rows.append((variant, len(seeds), *cells))
    tables = [Table(f"{table.stem}_seeds", f"{table.title}: mean ± sd over pretraining seeds", ("method", "seeds", *columns), tuple(spread_rows))]
    if reference in groups:
        base = groups[reference]
        diff_rows = []
        for variant, seeds in groups.items():
            if variant == reference:
                continue
            paired = sorted(set(seeds) & set(base))
            cells, figures = [], []
            for j in range(len(columns)):
                pairs = [(_numeric(seeds[s][j]), _numeric(base[s][j])) for s in paired]
                pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
                if not pairs:
                    cells.append("-")
                    figures.append(None)
                    continue
                mean, low, high = paired_interval([a - b for a, b in pairs])
                apart = bool(low > 0 or high < 0)
                figures.append({"mean": mean, "low": low, "high": high, "pairs": len(pairs), "apart": apart})
                cells.append(f"{mean:+.3f}" + ("" if not np.isfinite(low) else f" [{low:+.3f}, {high:+.3f}]") + (" *" if apart else ""))
            numbers["difference"][variant] = figures
            diff_rows.append((variant, len(paired), *cells))
        if diff_rows:
            tables.append(Table(f"{table.stem}_vs_{reference.replace(' ', '')}",
                                f"{table.title}: difference from {reference}, paired by seed, with its {LEVEL:.0%} t-interval "
                                f"(* where it excludes zero)", ("method", "pairs", *columns), tuple(diff_rows)))
    return tables, numbers
