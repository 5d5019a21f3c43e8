"""A "real-proxy" perturbation of a simulated reading, for sim-to-real and cross-sensor studies.

This is a proxy, not real data: it imitates the ways a physical sensor's output departs from our
linear-elastic simulation, with magnitudes taken from datasheets where they exist:

* marker tracking noise (defaults: 3-5x the Tac3D HDL1 datasheet's 0.97 / 0.97 / 4.36 um, since
  stereo reconstruction, as in GelStereo, is noisier than Tac3D's tracker; ``TAC3D_NOISE`` has the
  datasheet's own values),
* markers lost by the tracker (NaN, with a validity mask) and outliers (wrong matches),
* depth-dependent stiffening of a hyperelastic gel: the force grows faster than linear with depth,
  and in-plane deformation under a given traction shrinks,
* a calibration scale error of the reconstructed geometry and of the force,
* lighting changes in the image: gain, offset, colour cast, vignetting, sensor noise.

The calibration errors belong to a sensor *unit*, not to a frame: a real sensor's calibration is fixed
when it is built, so every frame of one unit shares its :class:`Calibration` (``draw_units``). The
unit measures displacement against its own no-contact frame taken through that calibration
(``seen_rest``: the noise-free rest, the limit of averaging many untouched frames), so the scale
error shrinks or stretches the displacement and never reads as a radial field. Everything else (noise,
lost markers, outliers, force noise, lighting) is drawn for every frame; the stiffening is the gel's
physics, a function of the frame's depth.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fgcltp_jax.sensor.model import Reading
from fgcltp_jax.sensor.profiles import SensorProfile

TAC3D_NOISE = (0.00097, 0.00097, 0.00436)  # mm, Tac3D HDL1 datasheet, marker position std
_UNIT_STREAM = 0xCA1B  # the units' calibrations draw from their own numpy stream, apart from the frames' keys


@dataclasses.dataclass(frozen=True)
class RealProxyConfig:
    marker_std: tuple[float, float, float] = (0.004, 0.004, 0.02)  # mm
    missing_rate: float = 0.02  # fraction of markers the tracker loses
    outlier_rate: float = 0.005  # fraction of markers matched wrongly
    outlier_std: float = 0.3  # mm, size of a wrong match
    stiffening: float = 0.6  # force x (1 + s (d/h)^2), in-plane deformation / (1 + s d/h); d = max indentation
    geometry_scale_std: float = 0.02  # calibration scale error of marker coordinates (relative, per unit)
    force_scale_std: float = 0.05  # calibration scale error of force/torque (relative, per unit)
    force_noise_std: tuple[float, float, float] = (0.003, 0.0025, 0.0255)  # N, Tac3D HDL1 resultant force
    image_gain_std: float = 0.08
    image_offset_std: float = 0.03
    image_color_std: float = 0.04
    vignetting: float = 0.15  # brightness lost at the image corners
    image_noise_std: float = 0.015


@struct.dataclass
class Calibration:
    """A sensor unit's calibration errors, the same for every frame the unit takes. Scalars for one
    unit; arrays (U,) for a table of units (``draw_units``)."""

    geometry_scale: jax.Array  # the reconstructed geometry is this times the true one
    force_scale: jax.Array  # the reported force/torque is this times the true one


def calibration_from_normals(z, config: RealProxyConfig = RealProxyConfig()) -> Calibration:
    """The calibration of standard normals ``z`` (..., 2): each scale is 1 + its std x its normal."""
    return Calibration(geometry_scale=1.0 + config.geometry_scale_std * z[..., 0], force_scale=1.0 + config.force_scale_std * z[..., 1])


def draw_units(seed: int, count: int, config: RealProxyConfig = RealProxyConfig()) -> Calibration:
    """The calibrations of ``count`` sensor units, float32 arrays (count,). Unit ``u`` draws from numpy's
    generator ``[seed, _UNIT_STREAM, u]`` (host-side and platform-independent, as the dataset's
    metadata records them), so a unit's calibration does not depend on how many units there are."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"the number of sensor units must be a positive int, got {count!r}")
    z = np.stack([np.random.default_rng([int(seed), _UNIT_STREAM, u]).standard_normal(2) for u in range(count)])
    calibration = calibration_from_normals(z, config)
    return jax.tree.map(lambda a: np.asarray(a, np.float32), calibration)


def ideal_units(count: int = 1) -> Calibration:
    """``count`` units without calibration error (the simulation's own sensor)."""
    return Calibration(geometry_scale=np.ones(count, np.float32), force_scale=np.ones(count, np.float32))


def seen_rest(rest, calibration: Calibration):
    """The no-contact marker frame ``rest`` (N, 3) mm as a unit of ``calibration`` reconstructs it: its
    own rest frame, against which it measures displacement (noise-free: many untouched frames averaged)."""
    return rest * calibration.geometry_scale


def unit_of_touch(touch, count: int) -> np.ndarray:
    """Which of ``count`` sensor units takes touch ``touch`` (ids, any shape): every frame of a touch is
    one unit's, and the units take turns, so each covers every split and primitive."""
    return np.asarray(touch, np.int64) % int(count)


def unit_records(profile: SensorProfile, units: Calibration) -> list[dict]:
    """The metadata record of each unit of ``units`` (arrays (U,)): its calibration and its rest frame
    (N, 3) mm, ``seen_rest`` of the profile's lattice (rounded as the dataset's ``marker_rest``)."""
    rest = profile.marker_rest()
    return [
        {"geometry_scale": float(g), "force_scale": float(f),
         "marker_rest": seen_rest(rest, Calibration(geometry_scale=float(g), force_scale=float(f))).round(6).tolist()}
        for g, f in zip(np.asarray(units.geometry_scale).tolist(), np.asarray(units.force_scale).tolist())
    ]


@struct.dataclass
class ProxyReading:
    markers: jax.Array  # (N, 3) mm; NaN where the tracker lost a marker
    marker_rest: jax.Array  # (N, 3) mm, the unit's own rest frame (``seen_rest``)
    marker_valid: jax.Array  # (N,) bool
    marker_displacement: jax.Array  # (N, 3) mm, markers - marker_rest; NaN where lost
    wrench: jax.Array  # (6,)
    image: jax.Array  # (H, W, 3)


def perturb(profile: SensorProfile, reading: Reading, rng: jax.Array, config: RealProxyConfig = RealProxyConfig(),
            calibration: Calibration | None = None) -> ProxyReading:
    """One frame of the proxy, taken by a unit of ``calibration`` (None: a unit of its own, drawn from
    ``rng``). Pure in (reading, rng, calibration); its own seed, independent of the simulation's."""
    return perturb_arrays(profile, reading.markers, reading.marker_displacement, reading.depth_map, reading.wrench, reading.image, rng,
                          config, calibration)


def perturb_arrays(profile: SensorProfile, markers: jax.Array, marker_displacement: jax.Array, depth_map: jax.Array,
                   wrench: jax.Array, image: jax.Array, rng: jax.Array, config: RealProxyConfig = RealProxyConfig(),
                   calibration: Calibration | None = None) -> ProxyReading:
    """:func:`perturb` on the arrays it reads, so a stored clean frame can be perturbed again
    (``eval.proxy_ablation``): markers and displacement (N, 3) mm, depth map (ny, nx) mm, wrench (6,),
    image (H, W, 3) in [0, 1]."""
    keys = jax.random.split(rng, 9)
    if calibration is None:
        calibration = calibration_from_normals(jax.random.normal(keys[3], (2,)), config)
    n = markers.shape[0]
    rest = markers - marker_displacement
    depth = jnp.maximum(jnp.max(depth_map), 0.0) / profile.thickness

    disp = marker_displacement
    disp = disp.at[:, :2].divide(1.0 + config.stiffening * depth)
    disp = disp + jax.random.normal(keys[0], disp.shape) * jnp.asarray(config.marker_std, jnp.float32)
    outlier = jax.random.uniform(keys[1], (n,)) < config.outlier_rate
    disp = disp + jnp.where(outlier[:, None], config.outlier_std * jax.random.normal(keys[2], disp.shape), 0.0)
    # Positions and displacements alike come through the unit's calibration; its rest frame too.
    rest_seen = seen_rest(rest, calibration)
    disp = disp * calibration.geometry_scale
    valid = jax.random.uniform(keys[4], (n,)) >= config.missing_rate
    nan = jnp.full_like(disp, jnp.nan)
    disp = jnp.where(valid[:, None], disp, nan)

    force_scale = calibration.force_scale * (1.0 + config.stiffening * depth**2)
    force_noise = jnp.concatenate([jnp.asarray(config.force_noise_std, jnp.float32), jnp.zeros(3)])
    wrench = wrench * force_scale + force_noise * jax.random.normal(keys[5], (6,))

    h, w = image.shape[:2]
    yy, xx = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    vignette = 1.0 - config.vignetting * 0.5 * (xx**2 + yy**2)
    gain = 1.0 + config.image_gain_std * jax.random.normal(keys[6], ())
    color = 1.0 + config.image_color_std * jax.random.normal(keys[7], (3,))
    offset = config.image_offset_std * jax.random.normal(keys[8], ())
    noise_key = jax.random.fold_in(keys[8], 1)
    image = image * gain * color * vignette[..., None] + offset
    image = image + config.image_noise_std * jax.random.normal(noise_key, image.shape)
    return ProxyReading(
        markers=rest_seen + disp,
        marker_rest=rest_seen,
        marker_valid=valid,
        marker_displacement=disp,
        wrench=wrench,
        image=jnp.clip(image, 0.0, 1.0),
    )
