"""The composed sensor: batching, outputs, conventions and input checks."""

import jax
import numpy as np
import pytest

from fgcltp_jax import sensor
from fgcltp_jax.objects import analytic
from fgcltp_jax.sensor import noise

GS2 = sensor.get_profile("gelstereo2")


def test_jitted_vmapped_batch_equals_per_sample():
    heights = np.stack([analytic.sphere(GS2, 6.0, (1.0, -2.0)), analytic.cylinder(GS2, 5.0, 0.4), analytic.box_edge(GS2, 0.3)])
    motion = sensor.Motion.make(depth=[0.8, 1.2, 0.5], slide=[(0.3, 0.1), (0.0, -0.5), (0.2, 0.2)], twist=[0.0, 0.05, -0.03])
    batch = sensor.simulate(GS2, heights, motion)
    for b in range(3):
        single = sensor.simulate(GS2, heights[b], jax.tree.map(lambda x: x[b], motion))
        for name in ("pressure", "traction", "displacement", "markers", "wrench", "image"):
            np.testing.assert_allclose(getattr(batch, name)[b], getattr(single, name), rtol=1e-4, atol=1e-6, err_msg=name)


def test_sequences_share_a_height_field():
    h = analytic.sphere(GS2, 8.0)
    seq = sensor.press_slide(1.0, (1.0, 0.0), frames=6, press_frames=3)
    r = sensor.simulate(GS2, h, seq)
    assert r.markers.shape == (6, 529, 3)
    fz = -np.asarray(r.wrench)[:, 2]
    assert np.all(np.diff(fz[:3]) > 0)  # pressing in
    fx = np.asarray(r.wrench)[:, 0]
    assert fx[2] == pytest.approx(0.0, abs=1e-3) and np.all(np.diff(fx[3:]) >= -1e-3)  # then dragging
    batch = sensor.simulate(GS2, np.stack([h, h]), jax.tree.map(lambda x: np.stack([x, x]), seq))
    assert batch.markers.shape == (2, 6, 529, 3)


def test_outputs_shapes_and_conventions():
    r = sensor.simulate(GS2, analytic.sphere(GS2, 8.0, (3.0, 0.0)), sensor.Motion.make(depth=1.0))
    ny, nx = GS2.grid
    assert r.displacement.shape == (ny, nx, 3) and r.depth_map.shape == (ny, nx)
    assert r.markers.shape == (529, 3) and r.image.shape == (128, 128, 3)
    depth_map, disp = np.asarray(r.depth_map), np.asarray(r.displacement)
    # Indentation is positive into the gel; the cloud's z goes negative; contact is where the object pushes.
    np.testing.assert_allclose(depth_map, -disp[..., 2])
    assert depth_map.max() == pytest.approx(1.0, abs=0.01)
    assert np.asarray(r.markers)[:, 2].min() == pytest.approx(-1.0, abs=0.05)
    np.testing.assert_allclose(np.asarray(r.markers - r.marker_displacement), GS2.marker_rest(), atol=1e-6)
    # Wrench on the sensor: pushed along -z; an off-centre press at x = +3 mm tilts it about -y.
    fz, my = float(r.wrench[2]), float(r.wrench[4])
    area = GS2.cell_size**2
    assert fz == pytest.approx(-float(np.asarray(r.pressure).sum()) * area, rel=1e-5)
    assert my == pytest.approx(-3.0 * fz, rel=0.02)
    image = np.asarray(r.image)
    assert 0.0 <= image.min() and image.max() <= 1.0


def test_image_shows_markers_and_contact():
    flat = sensor.simulate(GS2, analytic.sphere(GS2, 8.0), sensor.Motion.make(depth=0.0))
    pressed = sensor.simulate(GS2, analytic.sphere(GS2, 8.0), sensor.Motion.make(depth=1.5))
    dark = np.asarray(flat.image).mean(-1) < 0.15
    expected = 529 * np.pi * GS2.lighting.marker_radius**2 / (GS2.face[0] * GS2.face[1])
    assert 0.5 * expected < dark.mean() < 2.0 * expected
    diff = np.abs(np.asarray(pressed.image) - np.asarray(flat.image)).mean(-1)
    centre = diff[48:80, 48:80].mean()
    corner = diff[:16, :16].mean()
    assert centre > 5 * corner


def test_noise_is_seeded():
    r = sensor.simulate(GS2, analytic.sphere(GS2, 8.0), sensor.Motion.make(depth=1.0))
    a = noise.add_noise(GS2, r, jax.random.key(0))
    b = noise.add_noise(GS2, r, jax.random.key(0))
    c = noise.add_noise(GS2, r, jax.random.key(1))
    np.testing.assert_array_equal(a.markers, b.markers)
    assert not np.allclose(a.markers, c.markers)
    std = np.std(np.asarray(a.markers - r.markers), axis=0)
    np.testing.assert_allclose(std, GS2.noise.marker_std, rtol=0.2)


@pytest.mark.parametrize("name", sorted(sensor.PROFILES))
def test_every_profile_senses(name):
    prof = sensor.get_profile(name)
    r = sensor.simulate(prof, analytic.sphere(prof, 6.0), sensor.Motion.make(depth=min(1.0, prof.max_depth), slide=(0.2, 0.0)))
    assert r.markers.shape == (prof.num_markers, 3)
    assert r.image.shape == prof.image_size + (3,)
    assert np.isfinite(np.asarray(r.markers)).all() and float(r.wrench[2]) < 0
    assert prof.source


def test_bad_inputs_get_clear_errors():
    h = analytic.sphere(GS2, 8.0)
    ok = sensor.Motion.make(depth=1.0)
    with pytest.raises(ValueError, match="shape"):
        sensor.simulate(GS2, h[:-1], ok)
    bad = h.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sensor.simulate(GS2, bad, ok)
    with pytest.raises(ValueError, match="beyond"):
        sensor.simulate(GS2, h, sensor.Motion.make(depth=3.5))
    with pytest.raises(ValueError, match=">= 0"):
        sensor.simulate(GS2, h, sensor.Motion.make(depth=-0.1))
    with pytest.raises(ValueError, match="non-finite"):
        sensor.simulate(GS2, h, sensor.Motion.make(depth=1.0, slide=(np.inf, 0.0)))
    with pytest.raises(ValueError, match="batch"):
        sensor.simulate(GS2, np.stack([h, h]), sensor.Motion.make(depth=[1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="thickness"):
        GS2.replace(thickness=-1.0)
    with pytest.raises(ValueError, match="poisson"):
        GS2.replace(poisson=0.5)
    with pytest.raises(KeyError, match="known"):
        sensor.get_profile("nope")


def test_infinite_height_means_no_object():
    h = analytic.sphere(GS2, 8.0)
    h_inf = np.where(h >= sensor.NO_SURFACE, np.inf, h)
    a = sensor.simulate(GS2, h, sensor.Motion.make(depth=1.0))
    b = sensor.simulate(GS2, h_inf, sensor.Motion.make(depth=1.0))
    np.testing.assert_allclose(a.wrench, b.wrench, rtol=1e-6)


def test_warm_start_from_a_nearby_frame_gives_the_same_reading():
    h = analytic.sphere(GS2, 8.0)
    before = sensor.Motion.make(depth=1.0, slide=(0.30, 0.0))
    after = sensor.Motion.make(depth=1.05, slide=(0.35, 0.05))
    fn = jax.jit(lambda height, m, w: sensor.sense(GS2, height, m, warm=w))
    previous = sensor.simulate(GS2, h, before)
    warm = fn(jax.numpy.asarray(h), after, previous)
    cold = sensor.simulate(GS2, h, after)
    np.testing.assert_allclose(warm.wrench, cold.wrench, rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(warm.markers, cold.markers, atol=5e-3)
