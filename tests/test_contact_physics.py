"""Physics of the normal and tangential solves, with the tolerances written into each test."""

import jax
import numpy as np
import pytest

from fgcltp_jax import sensor
from fgcltp_jax.objects import analytic

GS2 = sensor.get_profile("gelstereo2")


def force(reading):
    return np.asarray(reading.wrench)


def test_sphere_matches_hertz_in_thick_layer_limit():
    # h = 40 mm against contact radii <= 1.8 mm (a/h < 0.05); cells of 0.2 mm resolve the contact.
    prof = GS2.replace(grid=(64, 64), cell_size=0.2, thickness=40.0, marker_grid=(5, 5), max_depth_ratio=0.5)
    radius = 10.0
    depths = np.array([0.1, 0.2, 0.3])
    h = analytic.sphere(prof, radius)
    heights = np.broadcast_to(h, (3,) + h.shape)
    r = sensor.simulate(prof, heights, sensor.Motion.make(depth=depths))
    f_sim = -force(r)[:, 2]
    f_hertz = 4.0 / 3.0 * prof.effective_modulus * np.sqrt(radius) * depths**1.5
    np.testing.assert_allclose(f_sim, f_hertz, rtol=0.05)
    a_sim = np.sqrt(np.asarray(r.contact_mask).sum(axis=(1, 2)) * prof.cell_size**2 / np.pi)
    a_hertz = np.sqrt(radius * depths)
    # Contact radius within 5 % or one cell, whichever is larger (the edge is resolved to a cell).
    assert np.all(np.abs(a_sim - a_hertz) <= np.maximum(0.05 * a_hertz, prof.cell_size))


def test_thinner_layer_is_stiffer():
    forces = []
    for thickness in (2.0, 3.8, 8.0):
        prof = GS2.replace(thickness=thickness)
        r = sensor.simulate(prof, analytic.sphere(prof, 8.0), sensor.Motion.make(depth=1.0))
        forces.append(-force(r)[2])
    assert forces[0] > forces[1] > forces[2] > 0


def test_force_rises_with_depth_and_zero_depth_is_zero():
    h = analytic.sphere(GS2, 8.0)
    depths = np.array([0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
    r = sensor.simulate(GS2, np.broadcast_to(h, (len(depths),) + h.shape), sensor.Motion.make(depth=depths))
    fz = -force(r)[:, 2]
    assert fz[0] == 0.0
    assert np.all(np.diff(fz) > 0)
    assert np.abs(np.asarray(r.displacement[0])).max() == 0.0
    assert np.abs(np.asarray(r.marker_displacement[0])).max() == 0.0
    assert not np.asarray(r.contact_mask[0]).any()


def _contact_markers(reading):
    return np.asarray(reading.marker_displacement)[:, 2] < -0.05


@pytest.mark.parametrize("angle_deg", [0.0, 37.0, 90.0, 200.0, 315.0])
def test_slide_direction_follows_command(angle_deg):
    a = np.deg2rad(angle_deg)
    r = sensor.simulate(GS2, analytic.sphere(GS2, 10.0), sensor.Motion.make(depth=1.5, slide=(0.6 * np.cos(a), 0.6 * np.sin(a))))
    inside = _contact_markers(r)
    mean = np.asarray(r.marker_displacement)[inside, :2].mean(axis=0)
    measured = np.rad2deg(np.arctan2(mean[1], mean[0])) % 360
    # Within 2 degrees of the command.
    assert abs((measured - angle_deg + 180) % 360 - 180) < 2.0
    # The tractions push the sensor along the slide, bounded by Coulomb.
    fx, fy, fz = force(r)[:3]
    assert np.hypot(fx, fy) <= GS2.friction * -fz * (1 + 1e-4)
    assert np.dot([fx, fy], [np.cos(a), np.sin(a)]) > 0


def test_large_slide_is_gross_sliding_at_the_coulomb_limit():
    r = sensor.simulate(GS2, analytic.sphere(GS2, 10.0), sensor.Motion.make(depth=1.0, slide=(6.0, 0.0)))
    fx, _, fz = force(r)[:3]
    np.testing.assert_allclose(fx, GS2.friction * -fz, rtol=0.01)
    assert not np.asarray(r.stick_mask).any()


@pytest.mark.parametrize("twist", [0.08, -0.08])
def test_twist_sign(twist):
    r = sensor.simulate(GS2, analytic.flat_punch(GS2, 4.0), sensor.Motion.make(depth=0.6, twist=twist))
    inside = _contact_markers(r)
    rest = np.asarray(r.markers - r.marker_displacement)[inside]
    disp = np.asarray(r.marker_displacement)[inside]
    curl = np.sum(rest[:, 0] * disp[:, 1] - rest[:, 1] * disp[:, 0])
    assert np.sign(curl) == np.sign(twist)
    assert np.sign(force(r)[5]) == np.sign(twist)  # torque about z on the sensor follows the twist


def test_rotating_the_indenter_rotates_the_field():
    # A cylinder along x with a slide along x, against the same rotated by 90 degrees (CCW).
    h0 = analytic.cylinder(GS2, 6.0, angle=0.0, length=14.0, center=(1.0, 0.5))
    h1 = analytic.cylinder(GS2, 6.0, angle=np.pi / 2, length=14.0, center=(-0.5, 1.0))
    r0 = sensor.simulate(GS2, h0, sensor.Motion.make(depth=1.0, slide=(0.4, 0.0)))
    r1 = sensor.simulate(GS2, h1, sensor.Motion.make(depth=1.0, slide=(0.0, 0.4)))
    u0, u1 = np.asarray(r0.displacement), np.asarray(r1.displacement)
    # Grid index (row=y, col=x); rotating x -> R x maps cell (i, j) to (j, n-1-i).
    n = GS2.grid[0]
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    rotated = np.empty_like(u0)
    rotated[j, n - 1 - i, 0] = -u0[i, j, 1]
    rotated[j, n - 1 - i, 1] = u0[i, j, 0]
    rotated[j, n - 1 - i, 2] = u0[i, j, 2]
    scale = np.abs(u0).max()
    np.testing.assert_allclose(u1, rotated, atol=0.01 * scale)


def test_force_converges_with_grid():
    h_coarse = analytic.sphere(GS2, 8.0)
    fine = GS2.replace(grid=(128, 128), cell_size=GS2.cell_size / 2)
    h_fine = analytic.sphere(fine, 8.0)
    motion = sensor.Motion.make(depth=1.0, slide=(0.3, 0.0))
    f0 = force(sensor.simulate(GS2, h_coarse, motion))[:3]
    f1 = force(sensor.simulate(fine, h_fine, motion))[:3]
    # Force at the default grid within 2 % of a grid twice as fine.
    np.testing.assert_allclose(f0[2], f1[2], rtol=0.02)
    np.testing.assert_allclose(f0[0], f1[0], rtol=0.02)


def test_normal_load_bulges_a_thin_layer_outwards():
    # Frictionless press: a near-incompressible layer bonded to a rigid base pushes its surface outwards
    # and up around the contact; a thick compressible layer (half-space-like) pulls it inwards.
    thin = GS2.replace(friction=0.0)
    thick = GS2.replace(friction=0.0, poisson=0.0, thickness=30.0)
    x, y = GS2.cell_centers()
    row, col = np.argmin(np.abs(y - 0.2)), np.argmin(np.abs(x - 6.0))
    u_thin = np.asarray(sensor.simulate(thin, analytic.sphere(thin, 8.0), sensor.Motion.make(depth=1.0)).displacement)
    u_thick = np.asarray(sensor.simulate(thick, analytic.sphere(thick, 8.0), sensor.Motion.make(depth=1.0)).displacement)
    assert u_thin[row, col, 0] > 0.01 and u_thin[row, col, 2] > 0
    assert u_thick[row, col, 0] < -0.01


def test_pooled_tangential_solves_give_the_plain_answers():
    # Compaction changes how a vmapped batch iterates, not what each solve ends at: with the pool
    # too small for the unfinished solves (fallback), large enough, and nested vmaps (pads in worlds).
    from fgcltp_jax.sensor import contact

    profile = sensor.get_profile("dmtac")
    k = contact.kernels_for(profile)
    ny, nx = profile.grid
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:ny, :nx]
    batch = 8
    pressure = np.stack([np.maximum(0.0, 0.3 - ((xx - nx / 2 - rng.integers(-5, 5)) ** 2 + (yy - ny / 2) ** 2) / rng.uniform(40, 200)) for _ in range(batch)]).astype(np.float32)
    target = (rng.normal(size=(batch, 1, 1, 2)) * rng.uniform(0.001, 0.3, (batch, 1, 1, 1)) * np.ones((1, ny, nx, 1))).astype(np.float32)

    def solve(compaction, p=pressure, t=target, nest=False):
        f = lambda p, t: contact.solve_tangential(k, p, t, 1.0, tol=1e-3, max_iter=60, compaction=compaction)  # noqa: E731
        f = jax.vmap(jax.vmap(f)) if nest else jax.vmap(f)
        return jax.jit(f)(p, t)

    plain = solve(None)
    assert np.asarray(plain.iterations).min() > 4  # every solve outlasts the first pass
    for compaction in ((4, 1.0), (4, 0.25), (2, 0.5)):
        pooled = solve(compaction)
        np.testing.assert_array_equal(pooled.iterations, plain.iterations)
        np.testing.assert_allclose(pooled.traction, plain.traction, atol=1e-6)
    # Only one slow solve: it is pooled, the others stop where they converged.
    easy = target.copy()
    easy[1:] *= 1e-4
    plain_easy, pooled_easy = solve(None, t=easy), solve((4, 0.125), t=easy)
    np.testing.assert_array_equal(pooled_easy.iterations, plain_easy.iterations)
    nested = solve((4, 0.25), pressure.reshape(4, 2, ny, nx), target.reshape(4, 2, ny, nx, 2), nest=True)
    np.testing.assert_array_equal(np.asarray(nested.iterations).ravel(), plain.iterations)
    single = contact.solve_tangential(k, pressure[0], target[0], 1.0, tol=1e-3, max_iter=60, compaction=(4, 0.25))
    assert int(single.iterations) == int(plain.iterations[0])
    with pytest.raises(ValueError, match="compaction"):
        contact.solve_tangential(k, pressure[0], target[0], 1.0, compaction=(0, 0.5))
