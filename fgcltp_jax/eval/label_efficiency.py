"""Readouts trained on a small share of the training labels: where a better representation should show
when frozen-feature probes on all labels saturate.

For each share (1 % and 10 % by default) and each of ``draws`` draws, whole touches are sampled from the
training split (every frame of a drawn touch, none of the others: frames of one touch are near
copies, so sampling frames would leak), the linear probes and both regression readouts (the MLP and
the ridge) are fitted on those frames alone and scored on the whole test split (a share's draws fitted
together, by one program for the probes and one for the MLPs; with ``label_efficiency_many``, those of
several seeds' rows too). A draw is seeded by
``(seed, share, draw)``, so every variant is read on the same touches: the draws pair across
variants. Results keep each draw's figures and their mean and standard deviation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fgcltp_jax.eval import probes as probes_lib
from fgcltp_jax.eval import regression as regression_lib

SHARES = (0.01, 0.1)
DRAWS = 5


def sample_touches(touch: np.ndarray, share: float, rng: np.random.Generator) -> np.ndarray:
    """A boolean mask of the frames of ``round(share * touches)`` (at least 2) touches drawn without
    replacement from the distinct ids in ``touch``."""
    if not 0 < share <= 1:
        raise ValueError(f"a label share must be in (0, 1], got {share}")
    touch = np.asarray(touch)
    ids = np.unique(touch)
    if ids.size < 2:
        raise ValueError(f"label efficiency needs at least 2 training touches, got {ids.size}")
    count = min(ids.size, max(2, round(share * ids.size)))
    return np.isin(touch, rng.choice(ids, size=count, replace=False))


def _subset(features: Mapping[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    n = mask.shape[0]
    return {k: (v[mask] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == n else v) for k, v in features.items()}


def _summary(values: Sequence[float]) -> dict:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], np.float64)
    if not values.size:
        return {"mean": float("nan"), "std": float("nan")}
    return {"mean": float(values.mean()), "std": float(values.std(ddof=1)) if values.size > 1 else float("nan")}


def label_efficiency(train: Mapping[str, np.ndarray], test: Mapping[str, np.ndarray], *, tasks: Sequence[str],
                     quantities: Sequence[str], shares: Sequence[float] = SHARES, draws: int = DRAWS, seed: int = 0) -> dict:
    """``{"<share>": {"draws": [...], <figure>: {"mean", "std"}}}`` (module notes). Figures of a draw:
    the probe average over ``tasks`` evaluated, the probe average over ``quantities`` (those of
    ``tasks`` that are contact quantities), the regression macro R^2 and MAE of the MLP and the ridge."""
    return label_efficiency_many([train], [test], tasks=tasks, quantities=quantities, shares=shares, draws=draws, seeds=[seed])[0]


def label_efficiency_many(trains: Sequence[Mapping[str, np.ndarray]], tests: Sequence[Mapping[str, np.ndarray]], *,
                          tasks: Sequence[str], quantities: Sequence[str], shares: Sequence[float] = SHARES, draws: int = DRAWS,
                          seeds: Sequence[int]) -> list[dict]:
    """``label_efficiency`` of each ``(trains[i], tests[i], seeds[i])`` (the rows of several seeds of one
    variant), a share's draws of every row fitted together: one probe program and one MLP program a share."""
    if not len(trains) == len(tests) == len(seeds):
        raise ValueError(f"label efficiency: {len(trains)} training splits, {len(tests)} test splits and {len(seeds)} seeds")
    if any("touch" not in train for train in trains):
        raise KeyError("label efficiency samples by touch: the training features have no 'touch' field")
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    outs: list[dict] = [{} for _ in trains]
    for share in shares:
        masks = [[sample_touches(train["touch"], share, np.random.default_rng([seed, round(share * 1e6), draw])) for draw in range(draws)]
                 for train, seed in zip(trains, seeds)]
        parts = [_subset(train, mask) for train, row in zip(trains, masks) for mask in row]
        fitted = probes_lib.fit_probes_many(parts, tasks=tasks)
        mlps = regression_lib.fit_regressors(parts, seeds=[seed + draw for seed in seeds for draw in range(draws)])
        for i, (train, test, row) in enumerate(zip(trains, tests, masks)):
            rows = []
            for draw, mask in enumerate(row):
                k = i * draws + draw
                probes = probes_lib.evaluate_probes(fitted[k], test)
                scored = [t for t in quantities if probes.get(t, {}).get("accuracy") is not None]
                mlp = regression_lib.evaluate_regression(mlps[k], test)["macro"]
                ridge = regression_lib.evaluate_regression(regression_lib.fit_ridge(parts[k]), test)["macro"]
                rows.append({
                    "frames": int(mask.sum()), "touches": int(np.unique(np.asarray(train["touch"])[mask]).size),
                    "probe_average": probes["average"]["accuracy"],
                    "quantity_average": float(np.mean([probes[t]["accuracy"] for t in scored])) if scored else float("nan"),
                    "mlp_r2": mlp["r2"], "mlp_mae": mlp["mae"], "ridge_r2": ridge["r2"], "ridge_mae": ridge["mae"],
                })
            figures = [k for k in rows[0] if k not in ("frames", "touches")]
            outs[i][f"{share:g}"] = {"draws": rows, **{k: _summary([r[k] for r in rows]) for k in figures}}
    return outs
