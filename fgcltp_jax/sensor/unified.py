"""The unified 3D tactile representation: any sensor's marker cloud on one canonical 23 x 23 grid.

Following the paper (section IV-A), a touch is the deformed marker set M_t = M_rest + dM. To compare
sensors, each cloud is resampled to ``UNIFIED_POINTS`` = 529 points:

* rest positions are normalised per sensor to [-1, 1] along x and y (the marker lattice's bounding
  box), and the canonical nodes form a regular 23 x 23 grid over that square;
* displacements are interpolated onto the nodes (inverse-distance weights of the k nearest valid
  markers, so lost markers and scattered layouts work) and kept in absolute units: one unit is
  ``DISPLACEMENT_UNIT_MM`` = 10 mm for every sensor. There is no per-sample centring or radius
  normalisation, which would erase the indentation depth the labels measure.

The unified point is ``(x_hat, y_hat, 0) + dM / DISPLACEMENT_UNIT_MM``; the displacement in mm comes with
it for encoders that take displacement channels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

CANONICAL_SIDE = 23
UNIFIED_POINTS = CANONICAL_SIDE * CANONICAL_SIDE
DISPLACEMENT_UNIT_MM = 10.0
_NEIGHBOURS = 4


def canonical_xy() -> jax.Array:
    """(529, 2) canonical node positions in [-1, 1]^2, row-major from (-1, -1)."""
    t = np.linspace(-1.0, 1.0, CANONICAL_SIDE)
    xx, yy = np.meshgrid(t, t)
    return jnp.asarray(np.stack([xx.ravel(), yy.ravel()], axis=-1), jnp.float32)


@struct.dataclass
class UnifiedCloud:
    points: jax.Array  # (529, 3) unified coordinates
    displacement: jax.Array  # (529, 3) mm


def unify(rest: jax.Array, deformed: jax.Array, valid: jax.Array | None = None) -> UnifiedCloud:
    """Resample one cloud: ``rest`` and ``deformed`` (N, 3) mm in the sensor frame (any N >= 4).

    ``valid`` (N,) marks tracked markers; NaN rows are treated as lost too.
    """
    disp = deformed - rest
    ok = jnp.all(jnp.isfinite(disp), axis=-1) & jnp.all(jnp.isfinite(rest), axis=-1)
    if valid is not None:
        ok = ok & valid
    # The normalising box comes from the whole rest layout (a calibration), never from which markers
    # happened to be tracked in this frame.
    rest_ok = jnp.all(jnp.isfinite(rest), axis=-1)
    xy = jnp.where(rest_ok[:, None], rest[:, :2], 0.0)
    lo = jnp.min(jnp.where(rest_ok[:, None], xy, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(rest_ok[:, None], xy, -jnp.inf), axis=0)
    center, half = 0.5 * (lo + hi), jnp.maximum(0.5 * (hi - lo), 1e-6)
    xy_hat = (xy - center) / half
    nodes = canonical_xy()
    d2 = jnp.sum((nodes[:, None, :] - xy_hat[None, :, :]) ** 2, axis=-1)
    d2 = jnp.where(ok[None, :], d2, jnp.inf)
    neg, idx = jax.lax.top_k(-d2, _NEIGHBOURS)
    weights = 1.0 / (-neg + 1e-12)
    weights = jnp.where(jnp.isfinite(neg), weights, 0.0)
    weights = weights / jnp.sum(weights, axis=-1, keepdims=True)
    safe_disp = jnp.where(ok[:, None], disp, 0.0)
    node_disp = jnp.einsum("pk,pkc->pc", weights, safe_disp[idx])
    points = jnp.concatenate([nodes, jnp.zeros((UNIFIED_POINTS, 1))], axis=-1) + node_disp / DISPLACEMENT_UNIT_MM
    return UnifiedCloud(points=points, displacement=node_disp)
