"""The pre-flight probe: can the policies' observations tell what a task hides in them?

Before any policy trains, ridge regressions from the demonstrations' observations to the privileged
values the scene drew for each episode (rebuilt from its seed: ``env.reset(...).params``):

* depth image (first frame) -> the hole's (x, y) (insert_tube), the board's height and tilt (wipe_board,
  handwriting): what the camera must resolve;
* frozen touch features (both pads, at ``touch_step``, once the object is gripped) -> the in-hand offset
  (along, across the grasp, tilt): what touch carries and the grasp-blind expert lacks.

Errors are out-of-fold (k-fold over episodes), in mm and degrees, next to the always-the-mean error of
the same folds. A 16 x 16 depth pixel spans about 2.7 cm at the rack: a hole error above the tube's
2.5 mm clearance says the camera cannot place the hole well enough to insert.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

ALPHAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)


def episode_params(env, seeds) -> dict[str, np.ndarray]:
    """The privileged randomisation (E, ...) of the episodes ``seeds``, as ``envs.evaluate`` reset them."""
    keys = jax.vmap(jax.random.key)(jnp.asarray(np.asarray(seeds), jnp.uint32))
    # evaluate._run resets a world with split(key)[0], and reset draws its params with split(that)[0].
    draw = jax.jit(jax.vmap(lambda k: env.sample_params(jax.random.split(jax.random.split(k)[0])[0])))
    return {name: np.asarray(v) for name, v in draw(keys).items()}


def _ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    mu, sd = x.mean(0), x.std(0) + 1e-8
    z = (x - mu) / sd
    w = np.linalg.solve(z.T @ z + alpha * np.eye(z.shape[1]), z.T @ (y - y.mean(0)))
    return mu, sd, w, y.mean(0)


def cross_validated(x: np.ndarray, y: np.ndarray, folds: int = 5, seed: int = 0) -> dict:
    """Out-of-fold ridge predictions of y (E, D) from x (E, F), the ridge strength picked per fold on
    its own training part (an inner split); returns ``{"mae": (D,), "baseline_mae": (D,), "alpha": [...]}``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    n = x.shape[0]
    if n < 2 * folds:
        folds = max(2, n // 2)
    order = np.random.default_rng(seed).permutation(n)
    parts = np.array_split(order, folds)
    pred, base, alphas = np.zeros_like(y), np.zeros_like(y), []
    for k, test in enumerate(parts):
        train = np.concatenate([p for j, p in enumerate(parts) if j != k])
        inner_val, inner_fit = train[: max(1, len(train) // 4)], train[max(1, len(train) // 4):]

        def err(alpha):
            mu, sd, w, b = _ridge_fit(x[inner_fit], y[inner_fit], alpha)
            return np.abs((x[inner_val] - mu) / sd @ w + b - y[inner_val]).mean()

        alpha = min(ALPHAS, key=err)
        alphas.append(alpha)
        mu, sd, w, b = _ridge_fit(x[train], y[train], alpha)
        pred[test] = (x[test] - mu) / sd @ w + b
        base[test] = y[train].mean(0)
    return {"mae": np.abs(pred - y).mean(0), "baseline_mae": np.abs(base - y).mean(0), "alpha": alphas}


def probe(env, demos, touch: np.ndarray | None, touch_step: int = 40) -> dict:
    """The probe of one task's demonstrations (``data.TaskDemos``) and their touch features (E, T, 2, F)."""
    params = episode_params(env, demos.seeds)
    image = np.asarray(demos.image[:, 0], np.float32).reshape(len(demos.seeds), -1) / 255.0
    targets = {}
    if "hole_xy" in params:
        targets["hole_xy_mm"] = (image, params["hole_xy"] * 1e3)
    if "board_height" in params:
        targets["board_height_mm"] = (image, params["board_height"][:, None] * 1e3)
        targets["board_tilt_deg"] = (image, np.rad2deg(params["board_tilt"]))
    if touch is not None:
        step = min(touch_step, int(demos.length.min()) - 1)
        offset = params["offset"] * np.array([1e3, 1e3, 180 / np.pi])
        targets["in_hand_offset_mm_mm_deg"] = (np.asarray(touch[:, step]).reshape(len(demos.seeds), -1), offset)
    out = {"episodes": len(demos.seeds), "touch_step": touch_step}
    for name, (x, y) in targets.items():
        r = cross_validated(x, y)
        out[name] = {"mae": r["mae"].tolist(), "baseline_mae": r["baseline_mae"].tolist()}
    return out


__all__ = ["episode_params", "cross_validated", "probe"]
