"""Pieces of the MJX scenes that need no scene rollout: rotations, the interval, the contact-force
wrapper, the pads' geometry and the mount's match to the sensor model."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from fgcltp_jax.envs import TASKS, evaluate, mjx_compat, rotations, tactile_pads
from fgcltp_jax.envs.handwriting import PEN, longest_gap
from fgcltp_jax.envs.insert_tube import TUBE
from fgcltp_jax.envs.wipe_board import ERASER
from fgcltp_jax.sensor import get_profile
from fgcltp_jax.sensor.model import sense
from fgcltp_jax.sensor.motion import Motion

DMTAC = get_profile("dmtac")


def random_rotations(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return rotations.quat_to_matrix(jnp.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True), jnp.float32))


def test_6d_rotation_round_trips_both_ways():
    r = random_rotations(64)
    assert np.allclose(rotations.sixd_to_matrix(rotations.matrix_to_6d(r)), r, atol=1e-5)
    r6 = np.random.default_rng(1).normal(size=(64, 6)).astype(np.float32)
    m = rotations.sixd_to_matrix(jnp.asarray(r6))
    assert np.allclose(jnp.einsum("bij,bik->bjk", m, m), np.eye(3), atol=1e-5)
    assert np.allclose(jnp.linalg.det(m), 1.0, atol=1e-5)
    # Gram-Schmidt keeps the first column's direction.
    first = r6[:, :3] / np.linalg.norm(r6[:, :3], axis=-1, keepdims=True)
    assert np.allclose(m[:, :, 0], first, atol=1e-5)
    assert np.allclose(rotations.matrix_to_6d(rotations.sixd_to_matrix(rotations.matrix_to_6d(m))), rotations.matrix_to_6d(m), atol=1e-5)


def test_quaternion_round_trip_and_mujoco_agreement():
    r = random_rotations(32, seed=3)
    q = rotations.matrix_to_quat(r)
    assert np.allclose(rotations.quat_to_matrix(q), r, atol=1e-5)
    for qi, ri in zip(np.asarray(q, np.float64), np.asarray(r)):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, qi)
        assert np.allclose(mat.reshape(3, 3), ri, atol=1e-5)


def test_wilson_interval_known_values():
    lo, hi = evaluate.wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    lo, hi = evaluate.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)
    assert evaluate.wilson_interval(20, 20)[1] == 1.0
    assert evaluate.wilson_interval(0, 0) == (0.0, 1.0)


def test_longest_gap_is_circular():
    covered = np.ones(12, bool)
    assert int(longest_gap(jnp.asarray(covered))) == 0
    covered[[0, 1, 10, 11]] = False  # one gap of 4 across the seam
    assert int(longest_gap(jnp.asarray(covered))) == 4
    assert int(longest_gap(jnp.zeros(12, bool))) == 12


def test_contact_force_points_from_surface_into_the_object():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><option cone="pyramidal"/><worldbody><geom name="floor" type="plane" size="1 1 .1"/>'
        '<body pos="0 0 0.05"><freejoint/><geom name="box" type="box" size=".05 .05 .05" mass="2"/></body>'
        "</worldbody></mujoco>"
    )
    m, d = mjx_compat.put_model(model), mjx_compat.make_data(model)
    step = jax.jit(mjx_compat.step)
    for _ in range(200):
        d = step(m, d)
    f = mjx_compat.force_between(m, d, model.geom("box").id, [model.geom("floor").id])
    assert f[2] == pytest.approx(2 * 9.81, rel=0.05)  # the floor carries the box's weight, upwards
    g = mjx_compat.force_between(m, d, model.geom("floor").id, [model.geom("box").id])
    assert np.allclose(g, -f, atol=1e-5)


def test_pad_motions_follow_the_pad_frames():
    offset = jnp.array([0.002, 0.001, 0.1])
    heights, centers = tactile_pads.rest_heights(DMTAC, TUBE, offset, margin=4)
    assert heights.shape == (2, DMTAC.grid[0] + 8, DMTAC.grid[1] + 8)
    assert np.allclose(centers, [[2.0, -1.0], [2.0, 1.0]])
    # The two pads see mirror images: pad A's y is pad B's -y.
    assert np.allclose(heights[0], heights[1][::-1, :], atol=1e-4) or np.allclose(heights[0][::-1], heights[1], atol=1e-4)
    m = tactile_pads.pad_motions(jnp.array([0.0005, 0.0002, 0.01]), 0.3, centers)
    assert np.allclose(m.slide, [[0.5, -0.2], [0.5, 0.2]], atol=1e-6)
    assert np.allclose(m.twist, [-0.01, 0.01])


@pytest.mark.parametrize("held", [TUBE, PEN, ERASER], ids=lambda h: h.name)
def test_mount_stiffness_matches_the_sensor_model(held):
    """The mount stands for two pads in parallel: its stiffness is within 30 % of twice what the
    sensor model gives for one pad at the grip depth."""
    heights, centers = tactile_pads.rest_heights(DMTAC, held, jnp.zeros(3), margin=4)
    h, c = heights[1], centers[1]
    run = jax.jit(lambda slide, twist: sense(DMTAC, h, Motion.make(held.grip_depth, slide, twist, c)).wrench)
    k_slide = float(run(jnp.array([0.05, 0.0]), 0.0)[0]) / 0.05 * 1e3  # N/m
    k_twist = float(run(jnp.zeros(2), 0.005)[5]) / 0.005 * 1e-3  # N m / rad
    assert held.slide_stiffness == pytest.approx(2 * k_slide, rel=0.3)
    assert held.hinge_stiffness == pytest.approx(2 * k_twist, rel=0.3)


def test_pad_readings_show_the_grasp_in_the_label_conventions():
    """What a policy can feel, read with the dataset's label rules: the tube's in-hand tilt is the
    contact's principal axis (+theta on pad B, -theta on pad A), a slide of the mount along the tube
    is a 0-degree slide on both pads, and a hinge rotation twists the pads in opposite senses."""
    from fgcltp_jax.data import labels

    theta = np.deg2rad(8.0)
    heights, centers = tactile_pads.rest_heights(DMTAC, TUBE, jnp.array([0.0, 0.0, theta]), margin=8)

    def read(deflection):
        motions = tactile_pads.pad_motions(jnp.asarray(deflection, jnp.float32), TUBE.grip_depth, centers)
        r = tactile_pads.sense_pads(DMTAC, heights, motions, None)
        return [labels.compute(DMTAC, r.marker_displacement[i], r.contact_mask[i], r.wrench[i]) for i in range(2)]

    run = jax.jit(read)
    still = run([0.0, 0.0, 0.0])
    assert bool(still[0].axis_valid) and bool(still[1].axis_valid)
    assert float(still[1].axis_deg) == pytest.approx(8.0, abs=2.0)
    assert float(still[0].axis_deg) == pytest.approx(172.0, abs=2.0)
    slid = run([0.0008, 0.0, 0.0])
    for pad in slid:
        assert bool(pad.slide_valid)
        assert min(float(pad.slide_deg), 360.0 - float(pad.slide_deg)) < 10.0
    turned = run([0.0, 0.0, 0.03])
    assert int(turned[0].twist_sign) == -int(turned[1].twist_sign) != 0


def test_the_shifted_scenes_draw_beyond_the_demonstrations_ranges():
    keys = jax.random.split(jax.random.key(0), 512)
    for name, task_type in TASKS.items():
        task = task_type()
        base, wide = (jax.vmap(t.sample_params)(keys) for t in (task, task.shifted()))
        for k in base:
            lo, hi = np.min(base[k]), np.max(base[k])
            outside = (np.asarray(wide[k]) < lo) | (np.asarray(wide[k]) > hi)
            assert 0.2 < outside.mean() < 0.6, (name, k)  # a quarter to a half beyond, the rest within
