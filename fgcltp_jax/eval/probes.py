"""Linear probes on frozen features (paper section V-A, Fig. 5).

A probe is a multinomial logistic regression on standardised features, trained full-batch with
optax adam (jitted, the whole loop one ``lax.scan``; samples and classes padded to powers of two, so
one compiled fit serves every task and split of a size class; a split's tasks are fitted together). Class bins come only from
``data.labels.classes`` (one place for the rules); only valid samples of each task count.

API
---
* :func:`fit_linear_probe` ``(x, y, num_classes, *, l2, steps, lr, seed) -> LinearProbe``; the
  probe stores the TRAIN mean / std, so it applies unchanged to any other features.
* :func:`fit_linear_probes` ``(x, [(y, valid, num_classes), ...], ...) -> [LinearProbe, ...]``: several
  probes on the valid rows of one feature matrix, fitted together by one program (the matrix crosses
  to the device once and is never copied a task); each the probe ``fit_linear_probe`` fits alone.
* :meth:`LinearProbe.predict` ``(x) -> (N,) int``, :meth:`LinearProbe.predict_proba` ``(x) -> (N, C)``.
* :func:`fit_probes` ``(train, *, tasks=None, **fit_kwargs) -> dict[task] = LinearProbe | Skipped``
  (:func:`fit_probes_many` ``(trains, ...)``: those of several splits or draws, by one program;
  :func:`fit_linear_probes_many` the same for bare matrices);
  ``tasks=None`` is every task of ``labels.classes``, the object's class (``object``) included (the
  paper's figures are ``labels.PAPER_TASKS``).
* :func:`evaluate_probes` ``(probes, test) -> results`` (alias :func:`apply_probes`): the probes of
  one domain applied unchanged to another (cross-sensor transfer); :func:`predict_all` ``(probes, x)``:
  their predictions from one product.
* :func:`probe_all` ``(train, test, *, tasks=None, **fit_kwargs)`` = ``fit_probes`` + ``evaluate_probes``;
  the fitted probes are returned under ``result["_probes"]``.

Results: ``result[task]`` is either
``{"accuracy", "balanced_accuracy", "majority", "num_train", "num_test", "confusion" (C, C) int
(rows = truth, columns = prediction), "classes": names, "skipped": False}`` or, for a task that
cannot be evaluated (fewer than 2 classes present among the valid train samples, or no valid test
sample), ``{"skipped": True, "reason": str, "num_train", "num_test", "classes"}``.
``result["average"] = {"accuracy", "balanced_accuracy", "tasks": (evaluated task names,)}`` — the
plain mean over the evaluated tasks (NaN when none).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fgcltp_jax.data import labels as labels_lib
from fgcltp_jax.eval import bootstrap
from fgcltp_jax.shapes import padded_size

_STD_FLOOR = 1e-6


@dataclasses.dataclass(frozen=True)
class LinearProbe:
    """Multinomial logistic regression ``softmax(((x - mean) / std) @ w + b)``."""

    mean: np.ndarray  # (D,)
    std: np.ndarray  # (D,)
    w: np.ndarray  # (D, C)
    b: np.ndarray  # (C,)
    num_classes: int
    num_train: int = 0  # samples it was fitted on

    def logits(self, x) -> np.ndarray:
        x = np.asarray(x, np.float32)
        if x.ndim != 2 or x.shape[1] != self.mean.shape[0]:
            raise ValueError(f"probe expects features (N, {self.mean.shape[0]}), got {x.shape}")
        return ((x - self.mean) / self.std) @ self.w + self.b

    def predict_proba(self, x) -> np.ndarray:
        z = self.logits(x)
        z = z - z.max(axis=-1, keepdims=True)
        e = np.exp(z)
        return e / e.sum(axis=-1, keepdims=True)

    def predict(self, x) -> np.ndarray:
        return np.argmax(self.logits(x), axis=-1).astype(np.int64)


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A task that could not be probed, and why."""

    reason: str
    num_train: int
    classes: tuple[str, ...]


@functools.lru_cache(maxsize=32)
def _fit_fn(steps: int, lr: float):
    """The jitted fit of T probes on each of S feature matrices: ``(xg (S, N, D), mean (S, D), std (S, D), y (S, T, N),
    weight (S, T, N), class_mask (S, T, C), init (S, T, D, C), l2) -> (w, b, mean, std)``, the whole adam loop one
    ``lax.scan``, vmapped over the matrices.

    The features come standardised once over the real rows (``_standardise``: ``xg``, ``mean``, ``std``); each
    probe's own standardisation (over its valid rows) is then an affine map of that, folded into its
    weights, so the matrix is never copied a probe. Each probe's loss is its own and the probes share
    no parameter: adam, elementwise, fits each as if alone."""
    opt = optax.adam(lr)
    exact = jax.lax.Precision.HIGHEST  # the statistics are matrix products: never TF32 / bf16 passes

    def logits_of(params, xg, shift, scale, class_mask):
        # ((xg - shift) / scale) @ w + b, with xg standardised over all rows, without forming that matrix
        w = params["w"] / scale[:, :, None]
        bias = params["b"] - jnp.einsum("td,tdc->tc", shift, w, precision=exact)
        z = jnp.einsum("nd,tdc->tnc", xg, w) + bias[:, None, :]
        return jnp.where(class_mask[:, None, :], z, -1e9)  # padded classes never win

    def loss_fn(params, xg, shift, scale, y, weight, class_mask, l2):
        nll = optax.softmax_cross_entropy_with_integer_labels(logits_of(params, xg, shift, scale, class_mask), y)
        fit = jnp.sum(weight * nll, axis=1) / jnp.sum(weight, axis=1)
        return jnp.sum(fit + l2 * jnp.sum(jnp.where(class_mask[:, None, :], params["w"], 0.0) ** 2, axis=(1, 2)))

    def fit(xg, mean, std, y, weight, class_mask, init, l2):
        count = jnp.sum(weight, axis=1, keepdims=True)
        shift = jnp.einsum("tn,nd->td", weight, xg, precision=exact) / count  # each probe's mean, in xg's units
        spread = jnp.einsum("tn,nd->td", weight, xg * xg, precision=exact) / count - shift**2
        scale = jnp.maximum(jnp.sqrt(jnp.maximum(spread, 0.0)) * std, _STD_FLOOR) / std

        def step(carry, _):
            params, state = carry
            grads = jax.grad(loss_fn)(params, xg, shift, scale, y, weight, class_mask, l2)
            updates, state = opt.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), None

        params = {"w": init, "b": jnp.zeros(class_mask.shape, xg.dtype)}
        (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=steps)
        return params["w"], params["b"], mean + shift * std, scale * std

    return jax.jit(jax.vmap(fit, in_axes=(0, 0, 0, 0, 0, 0, 0, None)))


@jax.jit
@jax.vmap
def _standardise(x, rows):
    """``((x - mean) / std, mean, std)`` over the first ``rows`` rows of ``x`` (the rest is padding), vmapped over
    stacked matrices. A program
    of its own: inside the fit's, XLA would fuse the standardisation into every step's product."""
    real = (jnp.arange(x.shape[0]) < rows).astype(x.dtype)
    mean = jnp.sum(x * real[:, None], axis=0) / rows
    std = jnp.maximum(jnp.sqrt(jnp.sum(((x - mean) * real[:, None]) ** 2, axis=0) / rows), _STD_FLOOR)
    return (x - mean) / std, mean, std


def fit_linear_probes_many(xs: Sequence, tasks: Sequence[Sequence[tuple[np.ndarray, np.ndarray, int]]], *, l2: float = 1e-3,
                           steps: int = 300, lr: float = 1e-2, seed: int | Sequence[int] = 0) -> list[list[LinearProbe]]:
    """``fit_linear_probes`` of each feature matrix ``xs[s]`` (N_s, D) with its ``tasks[s]``, all fitted by one
    program (vmapped over the matrices, rows padded to the largest's size class): the readouts of several
    draws of a split, or of several seeds' features, in one call rather than one call each. ``seed``: the
    inits' seed, one for all or one a matrix."""
    if len(xs) != len(tasks):
        raise ValueError(f"fit_linear_probes_many: {len(xs)} feature matrices and {len(tasks)} task lists")
    seeds = [int(seed)] * len(xs) if np.ndim(seed) == 0 else [int(s) for s in seed]
    if len(seeds) != len(xs):
        raise ValueError(f"fit_linear_probes_many: {len(xs)} feature matrices and {len(seeds)} seeds")
    xs = [np.asarray(x, np.float32) for x in xs]
    for x in xs:
        if x.ndim != 2 or x.shape[1] != xs[0].shape[1]:
            raise ValueError(f"fit_linear_probes: x must be (N, D) with one D for all, got {[x.shape for x in xs]}")
    if not any(tasks):
        return [[] for _ in xs]
    d = xs[0].shape[1]
    rows = padded_size(max(len(x) for x in xs))
    width, classes = max(len(ts) for ts in tasks), padded_size(max(int(c) for ts in tasks for _, _, c in ts))
    ys, weights = np.zeros((len(xs), width, rows), np.int32), np.zeros((len(xs), width, rows), np.float32)
    class_mask, init = np.zeros((len(xs), width, classes), bool), np.zeros((len(xs), width, d, classes), np.float32)
    weights[:, :, 0], class_mask[:, :, 0] = 1.0, True  # a matrix's unused task slots: a one-row, one-class fit, dropped
    for i, (x, specs) in enumerate(zip(xs, tasks)):
        n = len(x)
        for t, (y, valid, num_classes) in enumerate(specs):
            y, valid = np.asarray(y, np.int64), np.asarray(valid, bool)
            if y.shape != (n,) or valid.shape != (n,):
                raise ValueError(f"fit_linear_probes: task {t}: y and valid must be ({n},), got {y.shape} and {valid.shape}")
            if not valid.any():
                raise ValueError(f"fit_linear_probes: task {t} has no valid sample")
            if y[valid].min() < 0 or y[valid].max() >= num_classes:
                raise ValueError(f"fit_linear_probes: task {t}: classes must lie in [0, {num_classes}), got [{y[valid].min()}, {y[valid].max()}]")
            ys[i, t, :n], weights[i, t], class_mask[i, t] = np.where(valid, y, 0), 0.0, False
            weights[i, t, :n], class_mask[i, t, :num_classes] = valid, True
            # the init a probe fitted alone draws (its classes padded on their own), so a task's fit does not depend on the others
            init[i, t, :, :num_classes] = 0.01 * np.random.default_rng(seeds[i]).standard_normal((d, padded_size(num_classes)))[:, :num_classes]
    # padded on the device: each matrix crosses once, as it is
    device_x = jnp.stack([jnp.concatenate([jnp.asarray(x), jnp.zeros((rows - len(x), d), jnp.float32)]) for x in xs])
    w, b, mean, std = jax.device_get(_fit_fn(int(steps), float(lr))(
        *_standardise(device_x, jnp.asarray([len(x) for x in xs], jnp.float32)), jnp.asarray(ys), jnp.asarray(weights),
        jnp.asarray(class_mask), jnp.asarray(init), jnp.float32(l2)))
    return [[LinearProbe(mean=mean[i, t], std=std[i, t], w=w[i, t, :, :c], b=b[i, t, :c], num_classes=int(c), num_train=int(np.sum(valid)))
             for t, (_, valid, c) in enumerate(specs)] for i, specs in enumerate(tasks)]


def fit_linear_probes(x, tasks: Sequence[tuple[np.ndarray, np.ndarray, int]], *, l2: float = 1e-3, steps: int = 300,
                      lr: float = 1e-2, seed: int = 0) -> list[LinearProbe]:
    """One probe per ``(y (N,), valid (N,) bool, num_classes)`` of ``tasks`` on the rows of ``x`` (N, D) it
    marks valid, all fitted by one program on the device: each as ``fit_linear_probe`` of its valid rows.
    Rows and classes are padded to ``padded_size`` (weight 0, masked logits), so one compiled fit serves
    every task list and split of a size class."""
    x = np.asarray(x, np.float32)
    if x.ndim != 2:
        raise ValueError(f"fit_linear_probes: x must be (N, D), got {x.shape}")
    return fit_linear_probes_many([x], [tasks], l2=l2, steps=steps, lr=lr, seed=seed)[0]


def fit_linear_probe(x, y, num_classes: int, *, l2: float = 1e-3, steps: int = 300, lr: float = 1e-2,
                     seed: int = 0) -> LinearProbe:
    """Fit a probe on features ``x`` (N, D) and integer classes ``y`` (N,) in ``[0, num_classes)``.
    Samples and classes are padded to ``padded_size`` (weight 0, masked logits): the same fit."""
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.int64)
    if x.ndim != 2 or y.shape != (x.shape[0],):
        raise ValueError(f"fit_linear_probe: x (N, D) and y (N,), got {x.shape} and {y.shape}")
    if x.shape[0] == 0:
        raise ValueError("fit_linear_probe: no samples")
    if y.min() < 0 or y.max() >= num_classes:
        raise ValueError(f"fit_linear_probe: classes must lie in [0, {num_classes}), got [{y.min()}, {y.max()}]")
    (probe,) = fit_linear_probes(x, [(y, np.ones(len(y), bool), num_classes)], l2=l2, steps=steps, lr=lr, seed=seed)
    return probe


def predict_all(probes: Sequence[LinearProbe], x) -> list[np.ndarray]:
    """Each probe's ``predict(x)``, from one product for all of them: ``x`` is standardised once with the
    first probe's statistics and every probe's own standardisation folded into its weights (a small
    affine correction, as in the fit), so the features are read once, not once a probe."""
    if not probes:
        return []
    x = np.asarray(x, np.float32)
    mean, std = probes[0].mean, probes[0].std
    if x.ndim != 2 or x.shape[1] != mean.shape[0]:
        raise ValueError(f"probe expects features (N, {mean.shape[0]}), got {x.shape}")
    weights = [p.w * (std / p.std)[:, None] for p in probes]
    biases = [p.b - ((p.mean - mean) / p.std) @ p.w for p in probes]
    logits = ((x - mean) / std) @ np.concatenate(weights, axis=1) + np.concatenate(biases)
    ends = np.cumsum([p.num_classes for p in probes])
    return [np.argmax(z, axis=-1).astype(np.int64) for z in np.split(logits, ends[:-1], axis=1)]


def _task_list(available: Sequence[str], tasks: Sequence[str] | None) -> list[str]:
    if tasks is None:
        return list(available)
    unknown = [t for t in tasks if t not in available]
    if unknown:
        raise KeyError(f"unknown probe task(s) {unknown}; known: {list(available)}")
    return list(tasks)


def fit_probes(train: Mapping[str, np.ndarray], *, tasks: Sequence[str] | None = None,
               **fit_kwargs) -> dict[str, LinearProbe | Skipped]:
    """One probe per task on the valid train samples (a :class:`Skipped` where < 2 classes are present)."""
    return fit_probes_many([train], tasks=tasks, **fit_kwargs)[0]


def fit_probes_many(trains: Sequence[Mapping[str, np.ndarray]], *, tasks: Sequence[str] | None = None,
                    **fit_kwargs) -> list[dict[str, LinearProbe | Skipped]]:
    """``fit_probes`` of each of ``trains`` (e.g. several draws of a split), all fitted by one program."""
    outs, fitted = [], []
    for train in trains:
        per_task = labels_lib.classes(train)
        out: dict[str, LinearProbe | Skipped] = {}
        specs = []
        for task in _task_list(tuple(per_task), tasks):
            y, valid, names = per_task[task]
            n = int(valid.sum())
            present = np.unique(y[valid]).size
            if present < 2:
                out[task] = Skipped(f"{present} class(es) among {n} valid train samples", n, tuple(names))
                continue
            out[task] = None  # the task order kept
            specs.append((task, (y, valid, len(names))))
        outs.append(out)
        fitted.append(specs)
    probes = fit_linear_probes_many([train["features"] for train in trains], [[spec for _, spec in specs] for specs in fitted], **fit_kwargs)
    for out, specs, fits in zip(outs, fitted, probes):
        out.update({task: probe for (task, _), probe in zip(specs, fits)})
    return outs


def evaluate_probes(probes: Mapping[str, LinearProbe | Skipped], test: Mapping[str, np.ndarray], *, by_touch: bool = False) -> dict:
    """Accuracy, confusion, ... of fitted probes on ``test`` (any domain with the same feature size).
    ``by_touch``: each task also keeps its right and scored frames per test touch
    (``bootstrap.touch_counts``, from ``test["touch"]``), for the interval of the test-set noise."""
    if by_touch and "touch" not in test:
        raise ValueError("evaluate_probes(by_touch=True): the test split has no 'touch' field (the touch id of each frame)")
    per_task = labels_lib.classes(test)
    scored = {task: probe for task, probe in probes.items() if isinstance(probe, LinearProbe) and per_task[task][1].any()}
    predictions = dict(zip(scored, predict_all(list(scored.values()), test["features"])))
    result: dict = {}
    evaluated = []
    for task, probe in probes.items():
        y, valid, names = per_task[task]
        n_test = int(valid.sum())
        if isinstance(probe, Skipped):
            result[task] = {"skipped": True, "reason": probe.reason, "num_train": probe.num_train,
                            "num_test": n_test, "classes": tuple(names)}
            continue
        if n_test == 0:
            result[task] = {"skipped": True, "reason": "no valid test samples", "num_train": probe.num_train,
                            "num_test": 0, "classes": tuple(names)}
            continue
        c = len(names)
        truth = y[valid]
        pred = predictions[task][valid]
        confusion = np.zeros((c, c), np.int64)
        np.add.at(confusion, (truth, pred), 1)
        support = confusion.sum(axis=1)
        recall = np.diag(confusion)[support > 0] / support[support > 0]
        result[task] = {
            "skipped": False,
            "accuracy": float(np.mean(pred == truth)),
            "balanced_accuracy": float(recall.mean()),
            "majority": float(support.max() / n_test),
            "num_train": probe.num_train,
            "num_test": n_test,
            "confusion": confusion,
            "classes": tuple(names),
        }
        if by_touch:
            result[task]["by_touch"] = bootstrap.touch_counts(pred == truth, np.asarray(test["touch"])[valid])
        evaluated.append(task)
    result["average"] = {
        "accuracy": float(np.mean([result[t]["accuracy"] for t in evaluated])) if evaluated else float("nan"),
        "balanced_accuracy": float(np.mean([result[t]["balanced_accuracy"] for t in evaluated])) if evaluated else float("nan"),
        "tasks": tuple(evaluated),
    }
    return result


apply_probes = evaluate_probes


def probe_all(train: Mapping[str, np.ndarray], test: Mapping[str, np.ndarray], *, tasks: Sequence[str] | None = None,
              by_touch: bool = False, **fit_kwargs) -> dict:
    """Fit on ``train``, evaluate on ``test``; the fitted probes are under ``result["_probes"]``."""
    probes = fit_probes(train, tasks=tasks, **fit_kwargs)
    result = evaluate_probes(probes, test, by_touch=by_touch)
    result["_probes"] = probes
    return result
