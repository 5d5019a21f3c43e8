"""Regression of contact quantities from frozen features (paper Table II).

A light MLP (Dense 256, GELU, Dense K, sigmoid) on standardised frozen features predicts the K
normalised targets of ``data.targets`` (all in [0, 1]); it is trained with a masked MSE (entries
whose ``target_valid`` is False contribute nothing), adam, full-batch or minibatch, the whole
loop one jitted ``lax.scan``, seeded.

API
---
* :func:`fit_regressor` ``(train, *, steps=1000, lr=3e-3, hidden=256, batch_size=None,
  weight_decay=0.0, seed=0, image_size=None) -> Regressor``; ``Regressor.predict(x) -> (N, K)``.
  :func:`fit_regressors` ``(trains, *, seeds, ...)``: several full-batch fits (draws of a split) by one program.
* :func:`evaluate_regression` ``(reg, test, *, image_size=None) -> dict``.
* :func:`fit_ridge` ``(train, *, alphas=RIDGE_ALPHAS, image_size=None) -> Ridge``: the linear readout
  beside the MLP, whose shape is the training regression head's (so for the variants trained with the
  regression loss it partly re-fits that head). Per target, a ridge regression on the standardised
  features over that target's valid samples, with an intercept, its penalty chosen from ``alphas``
  (times the sample count) by generalised cross-validation, predictions clipped to [0, 1]; targets valid
  on the same samples share one eigendecomposition of those samples' features, and every set of samples'
  moments is summed from one pass over the features (float64). ``Ridge`` predicts as
  ``Regressor`` does, so ``evaluate_regression`` scores either.
* :func:`circular_error` ``(pred_deg, true_deg, period) -> normalised error in [0, 1]``.

Targets come from the dict's ``targets`` / ``target_valid`` (as ``eval.features.extract`` stores
them); where absent they are computed with ``targets.targets_from_labels(dict, image_size)``.

Metrics (all on targets normalised to [0, 1]; only valid samples of each quantity count):

* ``depth`` (depth / 4 mm, clipped), ``area`` (as is), ``position`` (u / W and v / H pooled, valid
  where both are): error e = prediction - truth; MAE = mean |e|, RMSE = sqrt(mean e^2),
  R^2 = 1 - sum e^2 / sum (t - mean t)^2. For position the sums run over both coordinates, each
  centred on its own mean (variance-weighted pooled R^2).
* ``axis`` (period 180) and ``slide`` (period 360): the predicted (cos, sin) target pair is decoded
  to an angle (``targets.decode_targets``); the error is circular,
  ``e = min(|d|, P - |d|) / (P / 2)`` with ``d = (pred - truth) mod P``, so e in [0, 1] (axis
  179 vs 1 deg: 2 / 90; slide 359 vs 1 deg: 2 / 180). MAE = mean e, RMSE = sqrt(mean e^2),
  R^2 = 1 - sum e^2 / sum c^2 where c is the same normalised circular distance of each true angle
  from the circular mean of the true angles (for the axis the mean of the doubled angles, halved).
* R^2 is NaN where the truth has no spread; a quantity with no valid sample has ``n = 0`` and NaN
  metrics. ``result["macro"]`` = NaN-ignoring means of MAE, RMSE and R^2 over the five quantities.
* With the frames' ``touch`` ids, each quantity also keeps per test touch the sums its metrics are
  built from (``by_touch``: ``bootstrap.touch_sums`` of |e|, e^2, the truth and its square, or for the
  angles c^2 about the whole split's circular mean), and ``touch_statistic(metric)`` rebuilds MAE,
  RMSE or R^2 from them, for the touch bootstrap of a paired difference (``eval.bootstrap``).

``result[q]`` = ``{"mae", "rmse", "r2", "n", "truth", "prediction", "error"}``: truth / prediction
in normalised units ((n, 2) for position) except the angles, which are in degrees; ``error`` is the
normalised per-sample error (absolute, pooled (n, 2) for position).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from fgcltp_jax.data import targets as targets_lib
from fgcltp_jax.data.targets import NUM_TARGETS, TARGET_INDEX
from fgcltp_jax.eval import bootstrap
from fgcltp_jax.shapes import padded_size

QUANTITIES: tuple[str, ...] = ("depth", "position", "area", "axis", "slide")
_LINEAR = {"depth": ("depth",), "area": ("area",), "position": ("pos_x", "pos_y")}
_ANGULAR = {"axis": ("axis_cos", "axis_sin", "axis_deg", 180.0), "slide": ("slide_cos", "slide_sin", "slide_deg", 360.0)}
_STD_FLOOR = 1e-6


class MLPHead(nn.Module):
    hidden: int = 256
    outputs: int = NUM_TARGETS

    @nn.compact
    def __call__(self, x):
        x = nn.gelu(nn.Dense(self.hidden)(x))
        return nn.sigmoid(nn.Dense(self.outputs)(x))


@dataclasses.dataclass(frozen=True)
class Regressor:
    head: MLPHead
    params: dict
    mean: np.ndarray
    std: np.ndarray

    def predict(self, x) -> np.ndarray:
        x = np.asarray(x, np.float32)
        if x.ndim != 2 or x.shape[1] != self.mean.shape[0]:
            raise ValueError(f"regressor expects features (N, {self.mean.shape[0]}), got {x.shape}")
        return np.asarray(_apply_fn(self.head)(self.params, jnp.asarray((x - self.mean) / self.std)))


@functools.lru_cache(maxsize=8)
def _apply_fn(head: MLPHead):
    return jax.jit(lambda params, x: head.apply({"params": params}, x))


def targets_of(sample: Mapping[str, np.ndarray], image_size: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(targets (N, K), valid (N, K))`` of a feature dict."""
    if "targets" in sample and "target_valid" in sample:
        t = np.asarray(sample["targets"], np.float32)
        v = np.asarray(sample["target_valid"], bool) & np.isfinite(t)
        return np.where(v, t, 0.0).astype(np.float32), v
    if image_size is None:
        raise KeyError("the dict has no 'targets'/'target_valid': pass image_size to compute them from the labels")
    return targets_lib.targets_from_labels(sample, image_size)


@jax.jit
def _standardise(x, mean, std):
    return (x - mean) / std


@functools.lru_cache(maxsize=16)
def _train_fn(head: MLPHead, steps: int, lr: float, weight_decay: float, batch_size: int | None):
    return jax.jit(_train_loop(head, steps, lr, weight_decay, batch_size))


@functools.lru_cache(maxsize=16)
def _train_many_fn(head: MLPHead, steps: int, lr: float, weight_decay: float):
    """The full-batch fit vmapped over stacked fits (their features, targets, masks, inits and keys)."""
    return jax.jit(jax.vmap(_train_loop(head, steps, lr, weight_decay, None)))


def _train_loop(head: MLPHead, steps: int, lr: float, weight_decay: float, batch_size: int | None):
    opt = optax.adamw(lr, weight_decay=weight_decay) if weight_decay > 0 else optax.adam(lr)

    def loss_fn(params, x, t, v):
        p = head.apply({"params": params}, x)
        return jnp.sum(v * (p - t) ** 2) / jnp.maximum(jnp.sum(v), 1.0)

    def train(params, x, t, v, key):
        n = x.shape[0]

        def step(carry, k):
            params, state = carry
            if batch_size is None:
                xb, tb, vb = x, t, v
            else:
                idx = jax.random.randint(k, (batch_size,), 0, n)
                xb, tb, vb = x[idx], t[idx], v[idx]
            loss, grads = jax.value_and_grad(loss_fn)(params, xb, tb, vb)
            updates, state = opt.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), loss

        keys = jax.random.split(key, steps)
        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), keys)
        return params, losses

    return train


def fit_regressor(train: Mapping[str, np.ndarray], *, steps: int = 1000, lr: float = 3e-3, hidden: int = 256,
                  batch_size: int | None = None, weight_decay: float = 0.0, seed: int = 0,
                  image_size: Sequence[int] | None = None) -> Regressor:
    """Fit the MLP head on ``train["features"]`` against its normalised targets (masked MSE); full batch
    (``batch_size`` None or past the rows) is ``fit_regressors`` of this one split."""
    x = np.asarray(train["features"], np.float32)
    bs = None if batch_size is None or batch_size >= len(x) else int(batch_size)
    if bs is None:
        return fit_regressors([train], seeds=[seed], steps=steps, lr=lr, hidden=hidden, weight_decay=weight_decay, image_size=image_size)[0]
    t, v = targets_of(train, image_size)
    if x.ndim != 2 or t.shape != (x.shape[0], NUM_TARGETS):
        raise ValueError(f"fit_regressor: features (N, D) and targets (N, {NUM_TARGETS}), got {x.shape}, {t.shape}")
    mean = x.mean(axis=0).astype(np.float32)
    std = np.maximum(x.std(axis=0), _STD_FLOOR).astype(np.float32)
    head = MLPHead(hidden=hidden)
    init_key, train_key = jax.random.split(jax.random.PRNGKey(seed))
    params = head.init(init_key, jnp.zeros((1, x.shape[1]), jnp.float32))["params"]
    # standardised on the device (the matrix crosses as it is), by a program of its own: inside the loop's, XLA
    # would fuse it into every step's product
    xs = _standardise(jnp.asarray(x), jnp.asarray(mean), jnp.asarray(std))
    fn = _train_fn(head, int(steps), float(lr), float(weight_decay), bs)
    params, _ = fn(params, xs, jnp.asarray(t, jnp.float32), jnp.asarray(v, jnp.float32), train_key)
    return Regressor(head=head, params=jax.device_get(params), mean=mean, std=std)


def fit_regressors(trains: Sequence[Mapping[str, np.ndarray]], *, seeds: Sequence[int], steps: int = 1000, lr: float = 3e-3,
                   hidden: int = 256, weight_decay: float = 0.0, image_size: Sequence[int] | None = None) -> list[Regressor]:
    """``fit_regressor`` (full batch) of each of ``trains`` with its seed, all fitted by one program vmapped
    over the fits (rows padded to the largest's size class with no valid target, so one compile serves a size
    class): the readouts of several draws of a split, or of several seeds' features, in one call."""
    if len(seeds) != len(trains):
        raise ValueError(f"fit_regressors: {len(trains)} training sets and {len(seeds)} seeds")
    if not trains:
        return []
    head = MLPHead(hidden=hidden)
    xs, ts, vs, stats, inits, keys = [], [], [], [], [], []
    rows = padded_size(max(len(train["features"]) for train in trains))
    for train, seed in zip(trains, seeds):
        x = np.asarray(train["features"], np.float32)
        t, v = targets_of(train, image_size)
        if x.ndim != 2 or t.shape != (x.shape[0], NUM_TARGETS):
            raise ValueError(f"fit_regressors: features (N, D) and targets (N, {NUM_TARGETS}), got {x.shape}, {t.shape}")
        mean, std = x.mean(axis=0).astype(np.float32), np.maximum(x.std(axis=0), _STD_FLOOR).astype(np.float32)
        pad = rows - len(x)
        xs.append(_standardise(jnp.concatenate([jnp.asarray(x), jnp.zeros((pad, x.shape[1]), jnp.float32)]), jnp.asarray(mean), jnp.asarray(std)))
        ts.append(np.concatenate([t, np.zeros((pad, NUM_TARGETS), np.float32)]))
        vs.append(np.concatenate([np.asarray(v, np.float32), np.zeros((pad, NUM_TARGETS), np.float32)]))
        init_key, train_key = jax.random.split(jax.random.PRNGKey(seed))
        inits.append(head.init(init_key, jnp.zeros((1, x.shape[1]), jnp.float32))["params"])
        keys.append(train_key)
        stats.append((mean, std))
    params, _ = _train_many_fn(head, int(steps), float(lr), float(weight_decay))(
        jax.tree.map(lambda *a: jnp.stack(a), *inits), jnp.stack(xs), jnp.asarray(np.stack(ts)), jnp.asarray(np.stack(vs)), jnp.stack(keys))
    params = jax.device_get(params)
    return [Regressor(head=head, params=jax.tree.map(lambda a, i=i: a[i], params), mean=mean, std=std) for i, (mean, std) in enumerate(stats)]


RIDGE_ALPHAS = tuple(float(a) for a in np.logspace(-6, 2, 17))
"""Ridge penalties tried, as multiples of the sample count (features standardised)."""


@dataclasses.dataclass(frozen=True)
class Ridge:
    weights: np.ndarray  # (D, K) on standardised features
    bias: np.ndarray  # (K,)
    mean: np.ndarray
    std: np.ndarray
    alphas: np.ndarray  # (K,) the penalty chosen for each target (times its sample count)

    def predict(self, x) -> np.ndarray:
        x = np.asarray(x, np.float32)
        if x.ndim != 2 or x.shape[1] != self.mean.shape[0]:
            raise ValueError(f"ridge readout expects features (N, {self.mean.shape[0]}), got {x.shape}")
        return np.clip(((x - self.mean) / self.std) @ self.weights + self.bias, 0.0, 1.0).astype(np.float32)


def _ridge_columns(xx: np.ndarray, xt: np.ndarray, tt: np.ndarray, n: int, alphas: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """``(weights (D, K), alphas (K,))`` of ridge fits of centred targets on centred features, from their
    moments: ``xx = xc^T xc`` (D, D), ``xt = xc^T tc`` (D, K), ``tt = tc^T tc`` (K,) over ``n`` samples;
    alpha by GCV: with ``xc^T xc = V diag(s^2) V^T`` the residual and the trace of the hat matrix have
    closed forms. The decomposition is the columns' common part, done once for all of them."""
    s2, v = np.linalg.eigh(xx)
    s2 = np.maximum(s2, 0.0)
    kept = s2 > 1e-9 * max(s2.max(), 1e-30)
    weights, chosen = np.zeros(xt.shape), np.zeros(xt.shape[1])
    for k in range(xt.shape[1]):
        z = v.T @ xt[:, k]  # = S U^T t
        total = float(tt[k])
        explained = np.where(kept, z ** 2 / np.maximum(s2, 1e-30), 0.0)  # (U^T t)^2
        best = None
        for a in alphas:
            lam = a * n
            shrink = s2 / (s2 + lam)
            residual = total - float(np.sum(explained * (1 - (1 - shrink) ** 2)))
            gcv = n * max(residual, 0.0) / max(n - float(shrink.sum()), 1e-9) ** 2
            if best is None or gcv < best[0]:
                best = (gcv, a)
        weights[:, k], chosen[k] = v @ (z / (s2 + best[1] * n)), best[1]
    return weights, chosen


def fit_ridge(train: Mapping[str, np.ndarray], *, alphas: Sequence[float] = RIDGE_ALPHAS,
              image_size: Sequence[int] | None = None) -> Ridge:
    """The ridge readout of ``train["features"]`` (module notes); a target with no valid sample predicts 0.5."""
    x = np.asarray(train["features"], np.float32)
    t, v = targets_of(train, image_size)
    if x.ndim != 2 or t.shape != (x.shape[0], NUM_TARGETS):
        raise ValueError(f"fit_ridge: features (N, D) and targets (N, {NUM_TARGETS}), got {x.shape}, {t.shape}")
    if not alphas or min(alphas) <= 0:
        raise ValueError(f"fit_ridge: alphas must be positive, got {tuple(alphas)}")
    n, d = x.shape
    weights = np.zeros((d, NUM_TARGETS))
    bias, chosen = np.full(NUM_TARGETS, 0.5), np.full(NUM_TARGETS, np.nan)
    # Targets valid on the same samples (a position's two coordinates, an angle's sine and cosine) form a group
    # fitted on one decomposition. Every moment a group needs is a sum over the rows of one validity pattern (which
    # groups a row is valid for), so each pattern's rows are read once, in float64: one Gram matrix for all groups.
    masks: dict[bytes, list[int]] = {}
    for k in range(NUM_TARGETS):
        if v[:, k].sum() >= 2:
            masks.setdefault(np.packbits(v[:, k]).tobytes(), []).append(k)
    groups = list(masks.values())
    valid_for = np.stack([v[:, g[0]] for g in groups], axis=1) if groups else np.ones((n, 1), bool)
    patterns, of_row = np.unique(valid_for, axis=0, return_inverse=True)
    t64 = t.astype(np.float64) * v  # invalid entries never enter a sum
    moments = []
    for p in range(len(patterns)):
        rows = np.flatnonzero(of_row.reshape(-1) == p)
        xp, tp = x[rows].astype(np.float64), t64[rows]
        moments.append((len(rows), xp.sum(axis=0), xp.T @ xp, xp.T @ tp, tp.sum(axis=0), (tp * tp).sum(axis=0)))
    count, total, gram = n, sum(m[1] for m in moments), sum(m[2] for m in moments)
    mean = total / count
    std = np.maximum(np.sqrt(np.maximum(np.diag(gram) / count - mean ** 2, 0.0)), _STD_FLOOR)
    for j, columns in enumerate(groups):
        chosen_rows = [m for p, m in enumerate(moments) if patterns[p, j]]
        m = sum(c[0] for c in chosen_rows)
        sx, xx = sum(c[1] for c in chosen_rows), sum(c[2] for c in chosen_rows)
        xt = sum(c[3] for c in chosen_rows)[:, columns]
        st, st2 = sum(c[4] for c in chosen_rows)[columns], sum(c[5] for c in chosen_rows)[columns]
        # centred on the group's means, in the units of the features standardised over all samples
        cov = (xx - np.outer(sx, sx) / m) / np.outer(std, std)
        cross = (xt - np.outer(sx, st) / m) / std[:, None]
        w, chosen[columns] = _ridge_columns(cov, cross, st2 - st ** 2 / m, m, alphas)
        weights[:, columns] = w
        bias[columns] = st / m - ((sx / m - mean) / std) @ w
    return Ridge(weights=weights.astype(np.float32), bias=bias.astype(np.float32), mean=mean.astype(np.float32),
                 std=std.astype(np.float32), alphas=chosen)


def circular_error(pred_deg, true_deg, period: float) -> np.ndarray:
    """``min(|d|, P - |d|) / (P / 2)`` with ``d = (pred - true) mod P``: in [0, 1]."""
    d = np.mod(np.asarray(pred_deg, np.float64) - np.asarray(true_deg, np.float64), period)
    return np.minimum(d, period - d) / (period / 2.0)


def circular_mean(deg, period: float) -> float:
    """Circular mean (degrees, in [0, period)) of angles of the given period."""
    a = np.deg2rad(np.asarray(deg, np.float64)) * (360.0 / period)
    return float(np.mod(np.rad2deg(np.arctan2(np.sin(a).mean(), np.cos(a).mean())) * (period / 360.0), period))


def _metrics(err_sq_sum: float, abs_err: np.ndarray, ss_tot: float) -> dict:
    n = abs_err.size
    mae = float(abs_err.mean())
    rmse = float(np.sqrt(err_sq_sum / n))
    r2 = float(1.0 - err_sq_sum / ss_tot) if ss_tot > 1e-12 else float("nan")
    return {"mae": mae, "rmse": rmse, "r2": r2}


def _empty(shape_tail=()) -> dict:
    z = np.zeros((0, *shape_tail))
    return {"mae": float("nan"), "rmse": float("nan"), "r2": float("nan"), "n": 0, "truth": z, "prediction": z.copy(),
            "error": z.copy()}


def regression_metrics(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray, touch: np.ndarray | None = None) -> dict:
    """Table II metrics from predicted and true target arrays (N, K) and the validity mask (N, K);
    ``touch`` (N,): the frames' touch ids, to keep each quantity's per-touch sums (module notes)."""
    pred = np.asarray(pred, np.float64)
    truth = np.asarray(truth, np.float64)
    valid = np.asarray(valid, bool)
    if touch is not None and np.shape(touch) != (len(pred),):
        raise ValueError(f"regression_metrics: touch must be ({len(pred)},) ids, got {np.shape(touch)}")
    out: dict = {}
    for q in QUANTITIES:
        if q in _LINEAR:
            cols = [TARGET_INDEX[c] for c in _LINEAR[q]]
            ok = valid[:, cols].all(axis=1)
            tail = (len(cols),) if len(cols) > 1 else ()
            if not ok.any():
                out[q] = _empty(tail)
                continue
            t, p = truth[ok][:, cols], pred[ok][:, cols]
            e = p - t
            ss_tot = float(np.sum((t - t.mean(axis=0)) ** 2))
            m = _metrics(float(np.sum(e ** 2)), np.abs(e), ss_tot)
            shape = (-1, *tail)
            out[q] = {**m, "n": int(ok.sum()), "truth": t.reshape(shape), "prediction": p.reshape(shape),
                      "error": np.abs(e).reshape(shape)}
            if touch is not None:
                out[q]["by_touch"] = bootstrap.touch_sums(
                    np.asarray(touch)[ok], abs=np.abs(e).sum(axis=1), sq=(e ** 2).sum(axis=1), entries=np.full(len(e), len(cols)),
                    truth_sq=(t ** 2).sum(axis=1), **{f"truth_{j}": t[:, j] for j in range(len(cols))})
        else:
            cos_name, sin_name, key, period = _ANGULAR[q]
            ok = valid[:, TARGET_INDEX[cos_name]] & valid[:, TARGET_INDEX[sin_name]]
            if not ok.any():
                out[q] = _empty()
                continue
            t_deg = targets_lib.decode_targets(truth[ok])[key]
            p_deg = targets_lib.decode_targets(pred[ok])[key]
            e = circular_error(p_deg, t_deg, period)
            c = circular_error(t_deg, circular_mean(t_deg, period), period)
            m = _metrics(float(np.sum(e ** 2)), e, float(np.sum(c ** 2)))
            out[q] = {**m, "n": int(ok.sum()), "truth": t_deg, "prediction": p_deg, "error": e}
            if touch is not None:
                out[q]["by_touch"] = bootstrap.touch_sums(np.asarray(touch)[ok], abs=e, sq=e ** 2, entries=np.ones(len(e)), c2=c ** 2)
    out["macro"] = {
        k: float(np.nanmean(vals)) if np.isfinite(vals := np.array([out[q][k] for q in QUANTITIES])).any() else float("nan")
        for k in ("mae", "rmse", "r2")
    }
    return out


def evaluate_regression(reg: Regressor | Ridge, test: Mapping[str, np.ndarray], *, image_size: Sequence[int] | None = None,
                        by_touch: bool = False) -> dict:
    """Table II metrics of ``reg`` on ``test`` (see the module notes); ``by_touch``: with each quantity's
    per-touch sums, from ``test["touch"]``."""
    if by_touch and "touch" not in test:
        raise ValueError("evaluate_regression(by_touch=True): the test split has no 'touch' field (the touch id of each frame)")
    t, v = targets_of(test, image_size)
    return regression_metrics(reg.predict(test["features"]), t, v, touch=np.asarray(test["touch"]) if by_touch else None)


def touch_statistic(metric: str) -> bootstrap.Statistic:
    """``statistic(quantity, sums)`` of ``metric`` (``mae``, ``rmse`` or ``r2``) from the per-touch sums
    ``regression_metrics`` keeps, for ``bootstrap.paired_difference``: on the whole split it equals the
    metric as ``regression_metrics`` computes it."""
    def mae(task, s):
        return s["abs"] / s["entries"]

    def rmse(task, s):
        return np.sqrt(s["sq"] / s["entries"])

    def r2(task, s):
        if "c2" in s:  # an angle: the spread about the whole split's circular mean
            total = s["c2"]
        else:
            total = s["truth_sq"] - sum(s[k] ** 2 for k in s if k.startswith("truth_") and k[6:].isdigit()) / s["count"]
        return 1.0 - s["sq"] / np.where(total > 1e-12, total, np.nan)

    statistics = {"mae": mae, "rmse": rmse, "r2": r2}
    if metric not in statistics:
        raise ValueError(f"touch_statistic: unknown metric {metric!r}; one of {sorted(statistics)}")
    return statistics[metric]
