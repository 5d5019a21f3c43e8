"""Per-seed stage records of the policy study: a training or evaluation record holds one entry per
training seed (``"seeds"`` and the lists aligned with it), so that the seeds of one arm can run in
separate calls (a GPU call holds about one seed's training) and pool into one file.

* :func:`seeded_stage` ``(path, seeds, fn)``: ``fn(missing)`` for the seeds the file lacks, added to it;
* :func:`merge_seed_records`: two records of disjoint seeds as one;
* :func:`select_seeds`: the part of a record that belongs to some seeds (a study's report reads its own).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from fgcltp_jax.eval import report as eval_report
from fgcltp_jax.eval.stages import read_stage


def seeded_stage(path: Path, seeds: Sequence[int], fn: Callable[[list[int]], dict]) -> dict:
    """:func:`eval.stages.stage` for a record that holds one entry per training seed (``"seeds"``, and
    lists aligned with it): ``fn(missing)`` runs for the seeds of ``seeds`` the file lacks, and its
    result is added to the file, so that seeds trained or evaluated in separate calls pool into one
    record and a seed already there is never run again (or mixed with another's)."""
    held = read_stage(path) if path.exists() else None
    done = [] if held is None else list(held.get("seeds", ()))
    missing = [s for s in seeds if s not in done]
    if not missing:
        print(f"  reusing {path}")
        return held
    if done:
        print(f"  adding seeds {missing} to {path} (holding {done})")
    start = time.perf_counter()
    added = fn(missing)
    if list(added["seeds"]) != missing:
        raise ValueError(f"{path}: asked for seeds {missing}, the stage returned {added['seeds']}")
    merged = added if held is None else merge_seed_records(held, added)
    merged = {**merged, "seconds": round((held or {}).get("seconds", 0.0) + time.perf_counter() - start, 1)}
    eval_report.write_json(merged, path)
    return read_stage(path)


SEED_LISTS = ("success", "unstable", "flagged", "steps", "seed_metrics", "devices")
"""The record fields with one entry per training seed (an evaluation's; a training record's stages hold ``final``)."""


def merge_seed_records(held: dict, added: dict) -> dict:
    """One record of the seeds of ``held`` then of ``added`` (two records of one stage, disjoint seeds)."""
    if set(held["seeds"]) & set(added["seeds"]):
        raise ValueError(f"records of seeds {held['seeds']} and {added['seeds']} overlap")
    n_held, n_added = len(held["seeds"]), len(added["seeds"])
    out = {**{k: v for k, v in held.items() if k != "device"}, "seeds": [*held["seeds"], *added["seeds"]]}  # "device": an older record's
    for key in SEED_LISTS:
        if key in held or key in added:
            out[key] = [*_per_seed(held, key, n_held), *_per_seed(added, key, n_added)]
    for name, value in added.items():
        if name.startswith("stage") and isinstance(value, dict):  # a training record: each stage's final metrics
            out[name] = {**value, "final": [*held[name]["final"], *value["final"]]}
    if "seed_metrics" in out:  # an evaluation's task metrics, the mean over its seeds
        out["metrics"] = mean_metrics(out["seed_metrics"])
    return out


def mean_metrics(per_seed: Sequence[dict]) -> dict:
    """Task metrics over training seeds: each metric's mean of the seeds' means (every seed has as many episodes)."""
    return {k: float(np.mean([m[k] for m in per_seed])) for k in per_seed[0]}


def _per_seed(record: dict, key: str, n: int) -> list:
    if key in record:
        return list(record[key])
    if key == "seed_metrics":  # a record from before per-seed metrics: its mean stands for each of its seeds
        return [record.get("metrics", {})] * n
    if key == "devices":
        return [record.get("device", "unknown")] * n
    raise ValueError(f"a record of seeds {record.get('seeds')} lacks {key!r}")


def select_seeds(result: dict, seeds: Sequence[int]) -> dict | None:
    """The part of an arm's evaluation record that belongs to training ``seeds`` (None if it holds none of
    them); the expert rows, run once, are kept whole."""
    if result.get("arm") in ("expert", "blind") or list(result["seeds"]) == list(seeds):
        return result
    keep = [i for i, s in enumerate(result["seeds"]) if s in seeds]
    if not keep:
        return None
    out = {**result, "seeds": [result["seeds"][i] for i in keep]}
    for key in SEED_LISTS:
        if key in result:
            out[key] = [result[key][i] for i in keep]
    if "seed_metrics" in out:
        out["metrics"] = mean_metrics(out["seed_metrics"])
    return out


__all__ = ["SEED_LISTS", "seeded_stage", "merge_seed_records", "mean_metrics", "select_seeds"]
