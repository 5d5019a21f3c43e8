"""Linear probes on frozen features (paper section V-A, Fig. 5).

A probe is a multinomial logistic regression on standardised features, trained full-batch with
optax adam (jitted, the whole loop one ``lax.scan``; samples and classes padded to powers of two, so
one compiled fit serves every task and split of a size class). Class bins come only from
``data.labels.classes`` (one place for the rules); only valid samples of each task count.

API
---
* :func:`fit_linear_probe` ``(x, y, num_classes, *, l2, steps, lr, seed) -> LinearProbe``; the
  probe stores the TRAIN mean / std, so it applies unchanged to any other features.
* :meth:`LinearProbe.predict` ``(x) -> (N,) int``, :meth:`LinearProbe.predict_proba` ``(x) -> (N, C)``.
* :func:`fit_probes` ``(train, *, tasks=None, **fit_kwargs) -> dict[task] = LinearProbe | Skipped``;
  ``tasks=None`` is every task of ``labels.classes``, the object's class (``object``) included (the
  paper's figures are ``labels.PAPER_TASKS``).
* :func:`evaluate_probes` ``(probes, test) -> results`` (alias :func:`apply_probes`): the probes of
  one domain applied unchanged to another (cross-sensor transfer).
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
def _train_fn(steps: int, lr: float):
    opt = optax.adam(lr)

    def loss_fn(params, x, y, weight, class_mask, l2):
        logits = jnp.where(class_mask, x @ params["w"] + params["b"], -1e9)  # padded classes never win
        nll = optax.softmax_cross_entropy_with_integer_labels(logits, y)
        return jnp.sum(weight * nll) / jnp.sum(weight) + l2 * jnp.sum(jnp.where(class_mask, params["w"], 0.0) ** 2)

    @jax.jit
    def train(params, x, y, weight, class_mask, l2):
        def step(carry, _):
            params, state = carry
            loss, grads = jax.value_and_grad(loss_fn)(params, x, y, weight, class_mask, l2)
            updates, state = opt.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), loss

        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), None, length=steps)
        return params, losses

    return train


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
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), _STD_FLOOR).astype(np.float32)
    n, d = x.shape
    rows, classes = padded_size(n), padded_size(num_classes)
    xs = np.zeros((rows, d), np.float32)
    xs[:n] = (x - mean) / std
    ys = np.zeros(rows, np.int32)
    ys[:n] = y
    weight = (np.arange(rows) < n).astype(np.float32)
    init = np.random.default_rng(seed).standard_normal((d, classes)).astype(np.float32)
    params = {"w": jnp.asarray(0.01 * init), "b": jnp.zeros((classes,), jnp.float32)}
    params, _ = _train_fn(int(steps), float(lr))(params, jnp.asarray(xs), jnp.asarray(ys), jnp.asarray(weight),
                                                 jnp.asarray(np.arange(classes) < num_classes), jnp.float32(l2))
    return LinearProbe(mean=mean.astype(np.float32), std=std, w=np.asarray(params["w"])[:, :num_classes],
                       b=np.asarray(params["b"])[:num_classes], num_classes=int(num_classes), num_train=int(n))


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
    x = np.asarray(train["features"], np.float32)
    per_task = labels_lib.classes(train)
    out: dict[str, LinearProbe | Skipped] = {}
    for task in _task_list(tuple(per_task), tasks):
        y, valid, names = per_task[task]
        n = int(valid.sum())
        present = np.unique(y[valid]).size
        if present < 2:
            out[task] = Skipped(f"{present} class(es) among {n} valid train samples", n, tuple(names))
            continue
        out[task] = fit_linear_probe(x[valid], y[valid], len(names), **fit_kwargs)
    return out


def evaluate_probes(probes: Mapping[str, LinearProbe | Skipped], test: Mapping[str, np.ndarray], *, by_touch: bool = False) -> dict:
    """Accuracy, confusion, ... of fitted probes on ``test`` (any domain with the same feature size).
    ``by_touch``: each task also keeps its right and scored frames per test touch
    (``bootstrap.touch_counts``, from ``test["touch"]``), for the interval of the test-set noise."""
    if by_touch and "touch" not in test:
        raise ValueError("evaluate_probes(by_touch=True): the test split has no 'touch' field (the touch id of each frame)")
    x = np.asarray(test["features"], np.float32)
    per_task = labels_lib.classes(test)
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
        pred = probe.predict(x[valid])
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
