"""Contact labels: the rules of fgcltp_jax.data.labels on touches whose answers are known."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgcltp_jax import sensor
from fgcltp_jax.data import labels
from fgcltp_jax.objects import analytic

GS2 = sensor.get_profile("gelstereo2")


# Jitted once a batch shape (eagerly, every op of the rules would compile on its own).
_labels_of = jax.jit(functools.partial(labels.compute, GS2))
_labels_of_batch = jax.jit(jax.vmap(functools.partial(labels.compute, GS2)))


def label(height, motion):
    r = sensor.simulate(GS2, height, motion)
    return _labels_of(r.marker_displacement, r.contact_mask, r.wrench)


def test_sphere_press_is_round_with_no_axis():
    lab = label(analytic.sphere(GS2, 8.0), sensor.Motion.make(depth=1.0))
    assert not bool(lab.axis_valid) and np.isnan(float(lab.axis_deg))
    assert float(lab.axis_ratio) < 1.2  # circular contact
    assert float(lab.depth) == pytest.approx(1.0, abs=0.02)
    np.testing.assert_allclose(lab.position_px, [64.0, 64.0], atol=0.5)
    assert int(lab.position_region) == 4
    assert not bool(lab.slide_valid) and not bool(lab.twist_valid) and int(lab.twist_sign) == 0


@pytest.mark.parametrize("angle", [0.0, 30.0, 75.0, 135.0])
def test_long_cylinder_axis_within_two_degrees(angle):
    lab = label(analytic.cylinder(GS2, 5.0, np.deg2rad(angle), center=(0.7, -0.3)), sensor.Motion.make(depth=1.0))
    assert bool(lab.axis_valid)
    assert abs((float(lab.axis_deg) - angle + 90) % 180 - 90) < 2.0


def test_slide_along_x_is_zero_degrees_and_twist_sign():
    slide = label(analytic.sphere(GS2, 8.0), sensor.Motion.make(depth=1.0, slide=(0.5, 0.0)))
    assert bool(slide.slide_valid) and abs((float(slide.slide_deg) + 180) % 360 - 180) < 1.0
    ccw = label(analytic.flat_punch(GS2, 4.0, (2.0, 1.0)), sensor.Motion.make(depth=0.6, twist=0.1, twist_center=(2.0, 1.0)))
    cw = label(analytic.flat_punch(GS2, 4.0, (2.0, 1.0)), sensor.Motion.make(depth=0.6, twist=-0.1, twist_center=(2.0, 1.0)))
    assert bool(ccw.twist_valid) and int(ccw.twist_sign) == 1 and float(ccw.twist_rad) > 0
    assert bool(cw.twist_valid) and int(cw.twist_sign) == -1


def test_no_contact_labels_are_masked():
    lab = label(analytic.sphere(GS2, 8.0), sensor.Motion.make(depth=0.0))
    assert float(lab.depth) == 0.0 and float(lab.area) == 0.0
    assert not bool(lab.position_valid) and int(lab.position_region) == -1
    assert np.isnan(np.asarray(lab.position_px)).all()


def test_regions_follow_the_image():
    # +x is image right, +y is image up: a contact at the upper left of the face is region 0.
    upper_left = label(analytic.sphere(GS2, 6.0, (-8.0, 8.0)), sensor.Motion.make(depth=0.8))
    lower_right = label(analytic.sphere(GS2, 6.0, (8.0, -8.0)), sensor.Motion.make(depth=0.8))
    assert int(upper_left.position_region) == 0 and int(lower_right.position_region) == 8
    u, v = np.asarray(upper_left.position_px)
    assert u < 40 and v < 40


@settings(max_examples=6, deadline=None)
@given(phi=st.floats(0.0, 2 * np.pi), axis=st.floats(0.0, np.pi))
def test_rotating_a_touch_rotates_slide_and_axis(phi, axis):
    """Rotating the whole touch in the sensor plane by phi: slide direction and axis turn by phi, depth and
    area stay (tolerances: 3 degrees, 0.03 mm, 5 % area: the marker lattice and the grid do not rotate)."""
    slide = np.array([0.5, 0.0])
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    heights = np.stack([analytic.capsule(GS2, 5.0, 12.0, axis), analytic.capsule(GS2, 5.0, 12.0, axis + phi)])
    motion = sensor.Motion.make(depth=[1.0, 1.0], slide=np.stack([slide, rot @ slide]))
    r = sensor.simulate(GS2, heights, motion)
    lab = _labels_of_batch(r.marker_displacement, r.contact_mask, r.wrench)
    assert np.asarray(lab.slide_valid).all() and np.asarray(lab.axis_valid).all()
    d_slide = (float(lab.slide_deg[1] - lab.slide_deg[0]) - np.rad2deg(phi) + 180) % 360 - 180
    d_axis = (float(lab.axis_deg[1] - lab.axis_deg[0]) - np.rad2deg(phi) + 90) % 180 - 90
    assert abs(d_slide) < 3.0 and abs(d_axis) < 3.0
    assert float(lab.depth[1]) == pytest.approx(float(lab.depth[0]), abs=0.03)
    assert float(lab.area[1]) == pytest.approx(float(lab.area[0]), rel=0.05)


def test_texture_resolvability_follows_the_sensor():
    from fgcltp_jax.objects.textures import Texture

    m3_thread = Texture("threaded", amplitude=0.1, wavelength=0.5)
    coarse_ribs = Texture("ribbed", amplitude=0.1, wavelength=2.5)
    assert not labels.texture_resolvable(GS2, m3_thread)  # 0.5 mm pitch < 2 x 0.41 mm grid
    assert labels.texture_resolvable(GS2, coarse_ribs)
    assert labels.texture_resolvable(GS2, Texture("smooth"))
    assert not labels.texture_resolvable(GS2, Texture("unknown"))
    fine = GS2.replace(grid=(128, 128), cell_size=GS2.cell_size / 2, image_size=(256, 256))
    assert labels.texture_resolvable(fine, m3_thread)


def test_region_index_is_numpy_on_host_values_and_jax_under_jit():
    """Host values (decoded slots, a whole split at once) take numpy, never a device call a value;
    the label pass's traced values take jax; both give the same regions."""
    u = np.array([0.0, 0.2, 0.34, 0.5, 0.99, 1.0, -0.1, 1.3])
    v = np.array([0.0, 0.9, 0.5, 0.7, 0.1, 1.0, 0.5, 0.4])
    host = labels.region_index(u, v)
    assert isinstance(host, np.ndarray) and host.dtype == np.int32
    np.testing.assert_array_equal(host, [0, 6, 4, 7, 2, 8, 3, 5])
    traced = jax.jit(labels.region_index)(jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32))
    assert isinstance(traced, jax.Array)
    np.testing.assert_array_equal(np.asarray(traced), host)
    assert labels.region_index(0.5, 0.5) == 4 and isinstance(labels.region_index(0.5, 0.5), np.integer)
