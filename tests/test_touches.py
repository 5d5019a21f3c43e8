"""Touch planning and the JAX height-field splat."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax import sensor
from fgcltp_jax.data.touches import TouchConfig, plan_touch, touch_points
from fgcltp_jax.objects import surface
from fgcltp_jax.objects import analytic
from fgcltp_jax.objects.library import get_object, object_names
from fgcltp_jax.sensor import heightfield

GS2 = sensor.get_profile("gelstereo2")


def sphere_points(radius, n, rng, center=(0.0, 0.0)):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return (v * radius + np.array([center[0], center[1], radius])).astype(np.float32)


def test_splat_of_a_sampled_sphere_matches_the_analytic_height_field():
    rng = np.random.default_rng(0)
    pts = sphere_points(8.0, 200_000, rng)
    h = np.asarray(heightfield.splat(GS2, jnp.asarray(pts), jnp.ones(len(pts), bool)))
    ref = analytic.sphere(GS2, 8.0)
    inner = ref < 3.0  # away from the silhouette, where the surface is steep
    # A cell holds the mean height of its samples on the near side, close to the centre's value.
    assert np.abs(h[inner] - ref[inner]).max() < 0.05
    assert np.abs(h[inner] - ref[inner]).mean() < 0.01
    assert h.min() == 0.0
    # Empty beyond the silhouette (cells that overlap it by part of a cell may hold surface).
    r = np.hypot(*np.meshgrid(*GS2.cell_centers()))
    assert (h[r > 8.0 + GS2.cell_size] >= sensor.NO_SURFACE).all()


def test_splat_fills_sampling_holes_but_not_the_outside():
    rng = np.random.default_rng(1)
    pts = sphere_points(8.0, 12_000, rng)  # sparse: many empty cells inside the footprint
    h = np.asarray(heightfield.splat(GS2, jnp.asarray(pts), jnp.ones(len(pts), bool)))
    ref = analytic.sphere(GS2, 8.0)
    inner = ref < 2.0
    assert (h[inner] < sensor.NO_SURFACE).mean() > 0.97
    far = np.hypot(*np.meshgrid(*GS2.cell_centers())) > 9.5
    assert (h[far] >= sensor.NO_SURFACE).all()


def test_splat_margin_and_invalid_points():
    rng = np.random.default_rng(2)
    pts = jnp.asarray(sphere_points(8.0, 50_000, rng, center=(14.0, 0.0)))  # beyond the +x edge
    valid = jnp.ones(pts.shape[0], bool)
    with_margin = heightfield.splat(GS2, pts, valid, margin=10)
    assert with_margin.shape == (84, 84)
    assert (np.asarray(with_margin)[:, -12:] < sensor.NO_SURFACE).any()
    none = heightfield.splat(GS2, pts, jnp.zeros(pts.shape[0], bool))
    assert (np.asarray(none) >= sensor.NO_SURFACE).all()


def test_a_margin_brings_surface_in_during_a_slide():
    # A flat plate under the whole face, slid by 2 mm: with a margin, the trailing edge stays in contact.
    m = 6
    flat = np.zeros((GS2.grid[0] + 2 * m, GS2.grid[1] + 2 * m), np.float32)
    r = sensor.simulate(GS2, flat, sensor.Motion.make(depth=0.3, slide=(2.0, 0.0)))
    assert np.asarray(r.contact_mask).all()
    with pytest.raises(ValueError, match="margin"):
        sensor.simulate(GS2, flat[:-1], sensor.Motion.make(depth=0.3))


def test_plan_touch_is_deterministic_and_in_the_cone():
    obj = get_object(object_names()[0])
    config = TouchConfig(points=4096)
    a = plan_touch(obj, GS2, config, np.random.default_rng(5))
    b = plan_touch(obj, GS2, config, np.random.default_rng(5))
    table = surface.build_table((obj,))
    np.testing.assert_array_equal(touch_points(table, 0, a, GS2, config), touch_points(table, 0, b, GS2, config))
    # the sensor frame: the touched point sits at (offset, 0), the frame is orthonormal
    np.testing.assert_allclose(a.frame @ a.frame.T, np.eye(3), atol=1e-6)
    assert a.approach_tilt_deg <= config.cone_deg
    assert a.motion.depth.shape == (config.frames,)
    assert float(a.motion.depth[-1]) <= min(config.depth_range[1], GS2.max_depth)
    tilts = [plan_touch(obj, GS2, config, np.random.default_rng(s)).approach_tilt_deg for s in range(40)]
    assert max(tilts) <= 15.0 and max(tilts) > 8.0


def test_planned_touches_make_contact():
    config = TouchConfig(points=30_000)
    rng = np.random.default_rng(0)
    names = object_names()
    margin = config.margin_cells(GS2)
    for name in names[:: len(names) // 6][:6]:
        obj = get_object(name)
        plan = plan_touch(obj, GS2, config, rng)
        points = touch_points(surface.build_table((obj,)), 0, plan, GS2, config)
        near = np.linalg.norm(np.asarray(points)[:, :2] - plan.contact_offset, axis=1) < 0.5
        assert np.abs(np.asarray(points)[near, 2]).min() < 0.1, name  # the touched point is at z = 0
        h = heightfield.splat(GS2, points, jnp.ones(len(points), bool), margin)
        last = jax.tree.map(lambda x: x[-1], plan.motion)
        r = sensor.simulate(GS2, np.asarray(h), last)
        assert np.asarray(r.contact_mask).any(), name
        assert float(r.wrench[2]) < 0, name


def test_touch_config_is_checked():
    with pytest.raises(ValueError, match="press_frames"):
        TouchConfig(frames=3, press_frames=3)
    with pytest.raises(ValueError, match="cone"):
        TouchConfig(cone_deg=95.0)
