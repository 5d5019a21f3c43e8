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
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from fgcltp_jax.sensor.model import Reading
from fgcltp_jax.sensor.profiles import SensorProfile

TAC3D_NOISE = (0.00097, 0.00097, 0.00436)  # mm, Tac3D HDL1 datasheet, marker position std


@dataclasses.dataclass(frozen=True)
class RealProxyConfig:
    marker_std: tuple[float, float, float] = (0.004, 0.004, 0.02)  # mm
    missing_rate: float = 0.02  # fraction of markers the tracker loses
    outlier_rate: float = 0.005  # fraction of markers matched wrongly
    outlier_std: float = 0.3  # mm, size of a wrong match
    stiffening: float = 0.6  # force x (1 + s (d/h)^2), in-plane deformation / (1 + s d/h); d = max indentation
    geometry_scale_std: float = 0.02  # calibration scale error of marker coordinates (relative)
    force_scale_std: float = 0.05  # calibration scale error of force/torque (relative)
    force_noise_std: tuple[float, float, float] = (0.003, 0.0025, 0.0255)  # N, Tac3D HDL1 resultant force
    image_gain_std: float = 0.08
    image_offset_std: float = 0.03
    image_color_std: float = 0.04
    vignetting: float = 0.15  # brightness lost at the image corners
    image_noise_std: float = 0.015


@struct.dataclass
class ProxyReading:
    markers: jax.Array  # (N, 3) mm; NaN where the tracker lost a marker
    marker_rest: jax.Array  # (N, 3) mm, the rest frame as the (miscalibrated) sensor sees it
    marker_valid: jax.Array  # (N,) bool
    marker_displacement: jax.Array  # (N, 3) mm; NaN where lost
    wrench: jax.Array  # (6,)
    image: jax.Array  # (H, W, 3)


def perturb(profile: SensorProfile, reading: Reading, rng: jax.Array, config: RealProxyConfig = RealProxyConfig()) -> ProxyReading:
    """One frame of the proxy. Pure in (reading, rng); its own seed, independent of the simulation's."""
    return perturb_arrays(profile, reading.markers, reading.marker_displacement, reading.depth_map, reading.wrench, reading.image, rng, config)


def perturb_arrays(profile: SensorProfile, markers: jax.Array, marker_displacement: jax.Array, depth_map: jax.Array,
                   wrench: jax.Array, image: jax.Array, rng: jax.Array, config: RealProxyConfig = RealProxyConfig()) -> ProxyReading:
    """:func:`perturb` on the arrays it reads, so a stored clean frame can be perturbed again
    (``eval.proxy_ablation``): markers and displacement (N, 3) mm, depth map (ny, nx) mm, wrench (6,),
    image (H, W, 3) in [0, 1]."""
    keys = jax.random.split(rng, 10)
    n = markers.shape[0]
    rest = markers - marker_displacement
    depth = jnp.maximum(jnp.max(depth_map), 0.0) / profile.thickness

    disp = marker_displacement
    disp = disp.at[:, :2].divide(1.0 + config.stiffening * depth)
    disp = disp + jax.random.normal(keys[0], disp.shape) * jnp.asarray(config.marker_std, jnp.float32)
    outlier = jax.random.uniform(keys[1], (n,)) < config.outlier_rate
    disp = disp + jnp.where(outlier[:, None], config.outlier_std * jax.random.normal(keys[2], disp.shape), 0.0)
    scale = 1.0 + config.geometry_scale_std * jax.random.normal(keys[3], ())
    rest_seen = rest * scale
    disp = disp * scale
    valid = jax.random.uniform(keys[4], (n,)) >= config.missing_rate
    nan = jnp.full_like(disp, jnp.nan)
    disp = jnp.where(valid[:, None], disp, nan)

    force_scale = (1.0 + config.force_scale_std * jax.random.normal(keys[5], ())) * (1.0 + config.stiffening * depth**2)
    force_noise = jnp.concatenate([jnp.asarray(config.force_noise_std, jnp.float32), jnp.zeros(3)])
    wrench = wrench * force_scale + force_noise * jax.random.normal(keys[6], (6,))

    h, w = image.shape[:2]
    yy, xx = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    vignette = 1.0 - config.vignetting * 0.5 * (xx**2 + yy**2)
    gain = 1.0 + config.image_gain_std * jax.random.normal(keys[7], ())
    color = 1.0 + config.image_color_std * jax.random.normal(keys[8], (3,))
    offset = config.image_offset_std * jax.random.normal(keys[9], ())
    noise_key = jax.random.fold_in(keys[9], 1)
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
