"""Linear probes at a finer resolution than the paper's classes, with errors in physical units: where
the coarse bins (four depth words, a 3 x 3 grid) saturate and numeric text could still help.

=========  ==========================================================  =========================
task       classes                                                     valid when
=========  ==========================================================  =========================
depth      0.25 mm bins from 0 (the last open above 3.75 mm): 16       in contact
area       deciles of the training split's contact areas: 10           in contact
position   5 x 5 grid of the normalised image coordinates: 25          in contact
slide      24 sectors of 15 degrees centred on 0, 15, ...              slide valid
axis       12 sectors of 15 degrees centred on 0, 15, ... (of 180)     axis valid
=========  ==========================================================  =========================

Each probe is ``probes.fit_linear_probe`` on the training split's valid frames (the five fitted together). Besides its accuracy
(and the majority class's), the predicted class's centre is read as a value and its error against the
true value reported in the slot's physical unit (``zero_shot_regression.distance``: mm, percentage
points or % of the face, degrees), so a near miss counts less than a far one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fgcltp_jax.data.targets import TARGET_INDEX
from fgcltp_jax.eval import probes as probes_lib
from fgcltp_jax.eval.zero_shot_regression import UNITS, distance

DEPTH_STEP_MM = 0.25
DEPTH_BINS = 16
POSITION_GRID = 5
SECTOR_DEG = 15.0
FINE_TASKS = ("depth", "area", "position", "slide", "axis")


def _values(sample: Mapping[str, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{task: (true value, valid)}`` (position: normalised (u, v) from the regression targets)."""
    contact = np.asarray(sample["position_valid"], bool)
    targets = np.asarray(sample["targets"], np.float64)
    position = targets[:, [TARGET_INDEX["pos_x"], TARGET_INDEX["pos_y"]]]
    return {
        "depth": (np.asarray(sample["depth"], np.float64), contact),
        "area": (np.asarray(sample["area"], np.float64), contact),
        "position": (position, contact & np.all(np.isfinite(position), axis=1)),
        "slide": (np.nan_to_num(np.asarray(sample["slide_deg"], np.float64)), contact & np.asarray(sample["slide_valid"], bool)),
        "axis": (np.nan_to_num(np.asarray(sample["axis_deg"], np.float64)), contact & np.asarray(sample["axis_valid"], bool)),
    }


def _sector(angle: np.ndarray, period: float) -> np.ndarray:
    count = round(period / SECTOR_DEG)
    return np.floor(np.mod(angle + SECTOR_DEG / 2, period) / SECTOR_DEG).astype(np.int64) % count


def binning(train: Mapping[str, np.ndarray]) -> dict[str, dict]:
    """Each task's bins, the area deciles from ``train``'s contact frames: ``{task: {"centres", ...}}``."""
    area, contact = _values(train)["area"]
    areas = area[contact]
    if areas.size < 10:
        raise ValueError(f"fine probes need at least 10 training frames in contact for the area deciles, got {areas.size}")
    edges = np.quantile(areas, np.linspace(0, 1, 11))
    grid = (np.arange(POSITION_GRID) + 0.5) / POSITION_GRID
    return {
        "depth": {"centres": (np.arange(DEPTH_BINS) + 0.5) * DEPTH_STEP_MM},
        "area": {"edges": edges[1:-1], "centres": 0.5 * (edges[:-1] + edges[1:])},
        "position": {"centres": np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2)},  # row-major: v rows, u columns
        "slide": {"centres": np.arange(24) * SECTOR_DEG},
        "axis": {"centres": np.arange(12) * SECTOR_DEG},
    }


def fine_classes(sample: Mapping[str, np.ndarray], bins: dict[str, dict]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``{task: (class (N,), valid (N,), true value)}`` under ``bins`` (``binning``)."""
    out = {}
    for task, (value, valid) in _values(sample).items():
        if task == "depth":
            y = np.clip(np.floor(value / DEPTH_STEP_MM), 0, DEPTH_BINS - 1)
        elif task == "area":
            y = np.searchsorted(bins["area"]["edges"], value, side="right")
        elif task == "position":
            cell = np.clip(np.floor(np.nan_to_num(value) * POSITION_GRID), 0, POSITION_GRID - 1)
            y = cell[:, 1] * POSITION_GRID + cell[:, 0]
        else:
            y = _sector(value, 360.0 if task == "slide" else 180.0)
        out[task] = (np.where(valid, y, -1).astype(np.int64), valid, value)
    return out


def fine_probes(train: Mapping[str, np.ndarray], test: Mapping[str, np.ndarray], *, seed: int = 0) -> dict:
    """Per task ``{"accuracy", "majority", "error", "unit", "classes", "num_train", "num_test"}``
    (``error``: the mean physical error of the predicted class's centre); tasks without two classes
    in the training frames are skipped with a reason."""
    return fine_probes_many([train], [test], seeds=[seed])[0]


def fine_probes_many(trains: Sequence[Mapping[str, np.ndarray]], tests: Sequence[Mapping[str, np.ndarray]], *,
                     seeds: Sequence[int]) -> list[dict]:
    """``fine_probes`` of each ``(trains[i], tests[i], seeds[i])`` (the rows of several seeds), every row's
    probes fitted by one program."""
    if not len(trains) == len(tests) == len(seeds):
        raise ValueError(f"fine probes: {len(trains)} training splits, {len(tests)} test splits and {len(seeds)} seeds")
    outs, rows = [], []
    for train, test in zip(trains, tests):
        bins = binning(train)
        fit_on, score_on = fine_classes(train, bins), fine_classes(test, bins)
        out: dict = {}
        fitted = []
        for task in FINE_TASKS:
            y, valid, _ = fit_on[task]
            if np.unique(y[valid]).size < 2 or not score_on[task][1].any():
                out[task] = {"skipped": "fewer than two classes in the training frames or no valid test frame"}
                continue
            out[task] = None  # the task order kept
            fitted.append(task)
        outs.append(out)
        rows.append((bins, fit_on, score_on, fitted))
    specs = [[(fit_on[task][0], fit_on[task][1], len(bins[task]["centres"])) for task in fitted] for bins, fit_on, _, fitted in rows]
    probes = probes_lib.fit_linear_probes_many([train["features"] for train in trains], specs, seed=list(seeds))
    for out, test, (bins, fit_on, score_on, fitted), row_probes in zip(outs, tests, rows, probes):
        for task, predicted in zip(fitted, probes_lib.predict_all(row_probes, test["features"])):  # one product for the row's probes
            y, valid, _ = fit_on[task]
            yt, vt, truth = score_on[task]
            centres = bins[task]["centres"]
            pred = predicted[vt]
            majority = np.bincount(y[valid], minlength=len(centres)).argmax()
            out[task] = {
                "accuracy": float(np.mean(pred == yt[vt])), "majority": float(np.mean(yt[vt] == majority)),
                "error": float(distance(task, centres[pred], truth[vt]).mean()),
                "majority_error": float(distance(task, centres[majority], truth[vt]).mean()),
                "unit": UNITS[task], "classes": len(centres), "num_train": int(valid.sum()), "num_test": int(vt.sum()),
            }
    return outs
