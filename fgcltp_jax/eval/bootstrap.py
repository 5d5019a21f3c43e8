"""Test-set noise of a paired difference: a bootstrap over test touches.

The frames of one touch (its press, slide and twist frames, the same object and place) are not
independent draws, so the resampling unit is the touch (the loader's ``touch`` field), not the frame.
An evaluator stores, per task, sums over the scored frames of every test touch: its correct and scored
counts (``touch_counts``) for an accuracy, or any per-frame quantities (``touch_sums``: an error, its
square) for a statistic built from sums (``statistic``: the regression readouts' MAE and R^2).
``paired_difference`` then draws the test touches with replacement, ``DRAWS`` times, the same draw for
every variant and seed (they are scored on the one test split), and recomputes each figure on every
draw from the drawn touches' sums:

    difference(draw) = mean over the paired seeds of (statistic of the variant - statistic of the reference)

Its 2.5 and 97.5 percentiles are the interval of the test-set noise, with the seeds averaged over;
the seed-paired t-interval (``eval.seed_summary``) is the interval of the pretraining noise, on a fixed
test set. A gap is called only where both exclude zero. An average over tasks is recomputed per draw
from the tasks' own figures, as the tables average them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from fgcltp_jax.eval import Table
from fgcltp_jax.eval.seed_summary import split_row

DRAWS = 2000
LEVEL = 0.95


def touch_counts(correct, touch) -> dict[str, list[int]]:
    """``{"touch": ids, "correct": ..., "count": ...}``: per test touch (sorted ids) the number of its
    scored frames that are right and the number scored, from per-frame ``correct`` (N,) bools and
    ``touch`` (N,) ids of the scored frames."""
    sums = touch_sums(touch, correct=np.asarray(correct, bool))
    return {"touch": sums["touch"], "correct": [round(x) for x in sums["correct"]], "count": sums["count"]}


def touch_sums(touch, **values) -> dict[str, list]:
    """``{"touch": ids, "count": frames, <name>: sums}``: per test touch (sorted ids) its number of frames
    and the sum over them of each per-frame ``values[name]`` (N,), from the frames' ``touch`` (N,) ids."""
    touch = np.asarray(touch).reshape(-1)
    ids, inverse = np.unique(touch, return_inverse=True)
    out: dict[str, list] = {"touch": ids.astype(np.int64).tolist(), "count": np.bincount(inverse, minlength=len(ids)).astype(np.int64).tolist()}
    for name, value in values.items():
        value = np.asarray(value, np.float64).reshape(-1)
        if value.shape != touch.shape:
            raise ValueError(f"touch_sums: {name} {value.shape} and touch {touch.shape} differ in length")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"touch_sums: {name} holds NaN or inf")
        out[name] = np.bincount(inverse, weights=value, minlength=len(ids)).tolist()
    return out


def accuracy(task: str, sums: Mapping[str, np.ndarray]) -> np.ndarray:
    """The statistic of ``touch_counts``: right frames over scored frames."""
    return sums["correct"] / sums["count"]


def _matrix(counts: Sequence[Mapping], universe: np.ndarray) -> dict[str, np.ndarray]:
    """``{field: (S, T)}`` of several seeds' per-touch sums on the touch ids ``universe`` (0 where a
    seed scored none of a touch's frames)."""
    fields = [k for k in counts[0] if k != "touch"]
    if any(sorted(k for k in c if k != "touch") != sorted(fields) for c in counts):
        raise ValueError(f"paired_difference: the seeds' per-touch sums hold other fields ({[sorted(c) for c in counts]})")
    out = {k: np.zeros((len(counts), len(universe))) for k in fields}
    for s, c in enumerate(counts):
        where = np.searchsorted(universe, np.asarray(c["touch"], np.int64))
        for k in fields:
            out[k][s, where] = c[k]
    return out


Statistic = Callable[[str, Mapping[str, np.ndarray]], np.ndarray]
"""``statistic(task, sums)``: a task's figure from its weighted per-touch sums (``{field: (B, S)}``), (B, S)."""


def paired_difference(variant: Sequence[Mapping[str, Mapping]], reference: Sequence[Mapping[str, Mapping]], tasks: Sequence[str], *,
                      averages: Mapping[str, Sequence[str]] | None = None, statistic: Statistic = accuracy, draws: int = DRAWS,
                      seed: int = 0, level: float = LEVEL) -> dict[str, dict]:
    """Per task of ``tasks`` and per average of ``averages`` (name -> its tasks; default ``{"average":
    tasks}``, ``{}`` for none): the mean paired difference of ``statistic`` (default: accuracy)
    ``variant - reference`` over seeds and its touch-bootstrap interval (module notes),
    ``{"mean", "low", "high", "apart"}``.

    ``variant`` and ``reference``: per paired seed (the same order), ``{task: touch_counts(...)}`` or
    ``touch_sums(...)``. A task missing from any seed is left out (its absence is not a pair), and so
    from the averages."""
    if len(variant) != len(reference) or not variant:
        raise ValueError(f"paired_difference: the same non-zero number of paired seeds on both sides, got {len(variant)} and {len(reference)}")
    if draws < 100:
        raise ValueError(f"paired_difference: draws must be >= 100 for a {level:.0%} percentile interval, got {draws}")
    scored = [t for t in tasks if all(t in side for side in (*variant, *reference))]
    if not scored:
        return {}
    universe = np.unique(np.concatenate([np.asarray(side[t]["touch"], np.int64) for t in scored for side in (*variant, *reference)]))
    weights = np.random.default_rng(seed).multinomial(len(universe), np.full(len(universe), 1.0 / len(universe)), size=draws)  # (B, T)
    weights = np.vstack([np.ones(len(universe)), weights])  # row 0: the test split as it is
    out: dict[str, dict] = {}
    per_task = {}
    for task in scored:
        a = _matrix([v[task] for v in variant], universe)
        b = _matrix([r[task] for r in reference], universe)
        if not np.array_equal(a["count"], b["count"]):
            raise ValueError(f"paired_difference: task {task!r} scores other test frames for the variant than for the reference")
        with np.errstate(invalid="ignore", divide="ignore"):
            figure = lambda sums: statistic(task, {k: weights @ m.T for k, m in sums.items()})  # noqa: E731  (B + 1, S)
            d = figure(a) - figure(b)
        scored_seeds = np.isfinite(d)  # a draw that holds none of a seed's scored frames scores no pair
        diff = np.where(scored_seeds.any(axis=1), np.where(scored_seeds, d, 0.0).sum(axis=1) / np.maximum(scored_seeds.sum(axis=1), 1), np.nan)
        per_task[task] = diff
        out[task] = _summary(diff, level)
    for name, members in ({"average": tasks} if averages is None else averages).items():
        members = [t for t in members if t in per_task]
        if members:
            out[name] = _summary(np.mean([per_task[t] for t in members], axis=0), level)
    return out


def _summary(diff: np.ndarray, level: float) -> dict:
    drawn = diff[1:][np.isfinite(diff[1:])]
    low, high = (np.percentile(drawn, [50 * (1 - level), 50 * (1 + level)]) if drawn.size else (np.nan, np.nan))
    return {"mean": float(diff[0]), "low": float(low), "high": float(high), "apart": bool(low > 0 or high < 0)}


def _by_variant(results: Mapping[str, Mapping]) -> dict[str, dict[int, Mapping]]:
    """``{variant: {seed: result}}`` of a table's rows: ``"<variant> s<k>"`` rows by seed, a plain
    variant row as its one seed."""
    groups: dict[str, dict[int, Mapping]] = {}
    for label, result in results.items():
        variant, seed = split_row(label) or (label, -1)
        groups.setdefault(variant, {})[seed] = result
    return groups


def paired_table(stem: str, title: str, results: Mapping[str, Mapping], tasks: Sequence[str], reference: str, *,
                 averages: Mapping[str, Sequence[str]] | None = None, statistic: Statistic = accuracy, draws: int = DRAWS):
    """``(Table, numbers)`` of every variant's paired difference of ``statistic`` from ``reference`` with
    its touch-bootstrap interval, per task and average (``results``: a table's rows, ``{row label: {task:
    {"by_touch": ...}}}``); ``(None, {})`` where the reference or the per-touch sums are missing."""
    groups = _by_variant(results)
    counts = lambda result: {t: result[t]["by_touch"] for t in tasks if isinstance(result.get(t), Mapping) and "by_touch" in result[t]}  # noqa: E731
    if reference not in groups:
        return None, {}
    base = groups[reference]
    columns = [*tasks, *({"average": tasks} if averages is None else averages)]
    rows, numbers = [], {}
    for variant, seeds in groups.items():
        paired = sorted(set(seeds) & set(base))
        if variant == reference or not paired:
            continue
        got = paired_difference([counts(seeds[s]) for s in paired], [counts(base[s]) for s in paired], tasks, averages=averages,
                                statistic=statistic, draws=draws)
        if not got:
            continue
        numbers[variant] = {"pairs": len(paired), **got}
        cells = [f"{got[c]['mean']:+.3f} [{got[c]['low']:+.3f}, {got[c]['high']:+.3f}]" + (" *" if got[c]["apart"] else "")
                 if c in got else "-" for c in columns]
        rows.append((variant, len(paired), *cells))
    if not rows:
        return None, {}
    return Table(stem, title, ("method", "pairs", *columns), tuple(rows)), numbers
