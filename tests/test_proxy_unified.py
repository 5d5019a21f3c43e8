"""The real-proxy perturbation and the unified 529-point representation."""

import dataclasses

import jax
import numpy as np
import pytest

from fgcltp_jax import sensor
from fgcltp_jax.objects import analytic
from fgcltp_jax.sensor import real_proxy, unified

GS2 = sensor.get_profile("gelstereo2")
DMTAC = sensor.get_profile("dmtac")


@pytest.fixture(scope="module")
def reading():
    return sensor.simulate(GS2, analytic.sphere(GS2, 8.0), sensor.Motion.make(depth=1.5, slide=(0.3, 0.0)))


def test_proxy_is_its_own_seeded_function(reading):
    a = real_proxy.perturb(GS2, reading, jax.random.key(3))
    b = real_proxy.perturb(GS2, reading, jax.random.key(3))
    c = real_proxy.perturb(GS2, reading, jax.random.key(4))
    np.testing.assert_array_equal(np.asarray(a.markers), np.asarray(b.markers))
    assert not np.allclose(np.nan_to_num(np.asarray(a.markers)), np.nan_to_num(np.asarray(c.markers)))


def test_proxy_statistics(reading):
    config = real_proxy.RealProxyConfig(missing_rate=0.1, outlier_rate=0.0, stiffening=0.0, geometry_scale_std=0.0, force_scale_std=0.0)
    keys = jax.random.split(jax.random.key(0), 64)
    out = jax.vmap(lambda k: real_proxy.perturb(GS2, reading, k, config))(keys)
    valid = np.asarray(out.marker_valid)
    assert valid.mean() == pytest.approx(0.9, abs=0.01)
    markers = np.asarray(out.markers)
    assert np.isnan(markers[~valid]).all() and np.isfinite(markers[valid]).all()
    err = markers - np.asarray(reading.markers)[None]
    std = np.nanstd(err.reshape(-1, 3), axis=0)
    np.testing.assert_allclose(std, config.marker_std, rtol=0.1)


def test_proxy_stiffening_raises_force(reading):
    config = real_proxy.RealProxyConfig(force_scale_std=0.0, force_noise_std=(0.0, 0.0, 0.0))
    out = real_proxy.perturb(GS2, reading, jax.random.key(0), config)
    ratio = float(out.wrench[2] / reading.wrench[2])
    depth = 1.5 / GS2.thickness
    assert ratio == pytest.approx(1 + config.stiffening * depth**2, rel=1e-3)
    # A unit's force calibration multiplies it; its geometry scale stretches positions and displacements alike.
    unit = real_proxy.Calibration(geometry_scale=1.02, force_scale=1.1)
    out = real_proxy.perturb(GS2, reading, jax.random.key(0), dataclasses.replace(config, marker_std=(0.0, 0.0, 0.0), outlier_rate=0.0,
                                                                                  stiffening=0.0), calibration=unit)
    assert float(out.wrench[2] / reading.wrench[2]) == pytest.approx(1.1, rel=1e-5)
    np.testing.assert_allclose(np.asarray(out.marker_rest), GS2.marker_rest() * 1.02, atol=1e-5)
    ok = np.asarray(out.marker_valid)
    np.testing.assert_allclose(np.asarray(out.marker_displacement)[ok], 1.02 * np.asarray(reading.marker_displacement)[ok], atol=1e-6)


def test_unified_cloud_of_the_23x23_sensor_is_its_own_markers(reading):
    cloud = unified.unify(reading.markers - reading.marker_displacement, reading.markers)
    assert cloud.points.shape == (unified.UNIFIED_POINTS, 3)
    np.testing.assert_allclose(np.asarray(cloud.displacement), np.asarray(reading.marker_displacement), atol=1e-5)
    # Absolute indentation survives: z in units of DISPLACEMENT_UNIT_MM, no per-sample rescaling.
    zmin = float(np.asarray(cloud.points)[:, 2].min()) * unified.DISPLACEMENT_UNIT_MM
    assert zmin == pytest.approx(float(np.asarray(reading.markers)[:, 2].min()), abs=1e-4)
    np.testing.assert_allclose(np.asarray(cloud.points)[:, :2].min(0), -1.0, atol=0.05)


def test_unified_cloud_of_another_sensor_keeps_depth_and_handles_lost_markers():
    r = sensor.simulate(DMTAC, analytic.sphere(DMTAC, 8.0), sensor.Motion.make(depth=1.2))
    proxy = real_proxy.perturb(DMTAC, r, jax.random.key(0), real_proxy.RealProxyConfig(missing_rate=0.1))
    cloud = unified.unify(proxy.marker_rest, proxy.markers, proxy.marker_valid)
    points = np.asarray(cloud.points)
    assert points.shape == (529, 3) and np.isfinite(points).all()
    depth = -points[:, 2].min() * unified.DISPLACEMENT_UNIT_MM
    assert depth == pytest.approx(-float(np.asarray(r.markers)[:, 2].min()), rel=0.1)
