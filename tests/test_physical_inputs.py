"""Physically impossible inputs are refused or flagged, never turned into plausible-looking readings."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from fgcltp_jax import sensor
from fgcltp_jax.data import generate as gen
from fgcltp_jax.data.touches import TouchConfig, depth_tolerance, plan_touch
from fgcltp_jax.objects import analytic
from fgcltp_jax.sensor import heightfield

GS2 = sensor.get_profile("gelstereo2")
YCB = Path(__file__).resolve().parents[2] / "shared" / "meshes" / "ycb"


def tilted_plane(profile, margin, slope):
    """A plane rising along +x from 0 at the face's -x edge, so it dips below the gel plane in the margin."""
    xy = np.asarray(heightfield.grid_points(profile, margin))
    return (slope * (xy[..., 0] + 0.5 * profile.face[0])).astype(np.float32)


# ------------------------------------------------------------------------------- the gel-thickness bound


def test_a_surface_below_the_gel_is_refused():
    deep = np.full(GS2.grid, -10.0, np.float32)  # the object starts 10 mm inside a 3.8 mm gel
    with pytest.raises(ValueError, match=r"indentation 11 mm is beyond the 3\.8 mm gel"):
        sensor.simulate(GS2, deep, sensor.Motion.make(depth=1.0))
    # Below the plane but within the gel is a legal (if odd) input: the bound is the gel, not zero.
    r = sensor.simulate(GS2, np.full(GS2.grid, -2.0, np.float32), sensor.Motion.make(depth=1.0))
    assert np.isfinite(np.asarray(r.wrench)).all()


def test_the_bound_follows_the_slide_through_the_margin():
    m = 12
    plane = tilted_plane(GS2, m, np.tan(np.deg2rad(60.0)))  # 8.4 mm below the gel plane at the margin's edge
    press = sensor.Motion.make(depth=1.0)
    sensor.check_inputs(GS2, plane, press)  # at first contact the face sees only surface above 0
    slid = sensor.Motion.make(depth=1.0, slide=np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [4.0, 0.0]]))
    with pytest.raises(ValueError, match=r"at \(3,\) of the batch and frame axes"):
        sensor.check_inputs(GS2, plane, slid)  # the 4 mm slide drags the low surface under the face
    sensor.check_inputs(GS2, plane, first_frames(slid, slice(0, 2)))


def first_frames(motion, index):
    return sensor.Motion(**{k: np.asarray(getattr(motion, k))[index] for k in ("depth", "slide", "twist", "twist_center")})


def test_the_realised_depth_is_the_deepest_overlap():
    # The sensor's depth map peaks where the rigid object reaches deepest: the planner's measure.
    m = 10
    plane = tilted_plane(GS2, m, np.tan(np.deg2rad(10.0)))
    motion = sensor.Motion.make(depth=0.5, slide=(2.0, 0.0))
    r = sensor.simulate(GS2, plane, motion)
    reach = float(heightfield.deepest_indentation(GS2, plane, motion))
    edge = 0.5 * GS2.cell_size  # the face's first cell centre sits half a cell inside its edge
    assert reach == pytest.approx(0.5 + (2.0 - edge) * np.tan(np.deg2rad(10.0)), abs=1e-4)
    assert float(np.asarray(r.depth_map).max()) == pytest.approx(reach, abs=2e-3)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: analytic.sphere(GS2, -8.0), "radius must be > 0"),
        (lambda: analytic.sphere(GS2, 0.0), "radius must be > 0"),
        (lambda: analytic.sphere(GS2, float("nan")), "radius must be > 0"),
        (lambda: analytic.cylinder(GS2, 4.0, length=-1.0), "length must be > 0"),
        (lambda: analytic.cylinder(GS2, -4.0), "radius must be > 0"),
        (lambda: analytic.capsule(GS2, -2.0, 5.0), "radius must be > 0"),
        (lambda: analytic.capsule(GS2, 2.0, -5.0), "length must be >= 0"),
        (lambda: analytic.flat_punch(GS2, -3.0), "radius must be > 0"),
        (lambda: analytic.box_edge(GS2, edge_radius=0.0), "edge_radius must be > 0"),
        (lambda: analytic.box_edge(GS2, tilt=-0.1), "tilt must lie in"),
    ],
)
def test_analytic_shapes_refuse_impossible_sizes(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_analytic_shapes_still_accept_their_limits():
    np.testing.assert_allclose(analytic.capsule(GS2, 3.0, 0.0), analytic.sphere(GS2, 3.0), atol=1e-5)  # no length: a sphere
    assert analytic.box_edge(GS2, tilt=0.0).min() >= 0.0


# ------------------------------------------------------------------------------- degenerate motions


@pytest.mark.parametrize(
    "make",
    [
        lambda: sensor.press_slide(1.0, (1.0, 0.0), frames=4, press_frames=4),
        lambda: sensor.press_twist(1.0, 0.1, frames=4, press_frames=4),
        lambda: sensor.press_slide(1.0, (1.0, 0.0), frames=4, press_frames=0),
        lambda: sensor.press(1.0, frames=0),
    ],
)
def test_sequences_without_room_for_their_motion_are_refused(make):
    with pytest.raises(ValueError, match="frames"):
        make()
    assert sensor.press_slide(1.0, (1.0, 0.0), frames=2, press_frames=1).lead_shape == (2,)


# ------------------------------------------------------------------------------- touches no deeper than commanded


def object_set(name):
    if name == "library":
        return None
    if not YCB.is_dir() or not any(YCB.glob("*.stl")):
        pytest.skip(f"no YCB meshes under {YCB}")
    return str(YCB)


def realised_over_every_object(folder, per_object, seed=0):
    """(commanded, realised) depths (touches, frames) of ``per_object`` slides and twists of every
    object, planned as the generator plans them, and how many poses were drawn again."""
    config = gen.GeneratorConfig(mesh_folder=folder, touch=TouchConfig(points=16_384, primitive_weights=(0.0, 1.0, 1.0)))
    objects = gen.load_objects(config)
    planned = []
    for obj_id, obj in enumerate(objects):
        for k in range(per_object):
            rng = np.random.default_rng([seed, obj_id, k])
            planned.append((obj_id, plan_touch(obj, GS2, config.touch, rng), 0, rng))
    planned, heights, redrawn = gen._planned_heights(config, planned)
    motions = jax.tree.map(lambda *x: np.stack(x), *[p[1].motion for p in planned])
    # Measured here from the posed height fields themselves, not by the planner's helpers.
    lowest = jax.jit(jax.vmap(jax.vmap(lambda h, m: jnp.min(heightfield.posed(GS2, h, m)), in_axes=(None, 0))))(heights, motions)
    return np.asarray(motions.depth), np.asarray(motions.depth) - np.asarray(lowest), redrawn


def check_no_touch_too_deep(folder, per_object):
    commanded, realised, redrawn = realised_over_every_object(folder, per_object)
    excess = realised - commanded
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= depth_tolerance(GS2), f"touch {worst}: {realised[worst]:.3f} mm realised at {commanded[worst]:.3f} commanded"
    assert realised.max() < GS2.thickness
    return redrawn


@pytest.mark.parametrize("objects, per_object", [("library", 1), ("ycb", 4)])
def test_no_touch_indents_deeper_than_commanded(objects, per_object):
    redrawn = check_no_touch_too_deep(object_set(objects), per_object)
    assert redrawn > 0  # the sample has poses that dragged low surface under the face, and redrew them


@pytest.mark.slow
@pytest.mark.parametrize("objects", ["library", "ycb"])
def test_no_touch_indents_deeper_than_commanded_many(objects):
    check_no_touch_too_deep(object_set(objects), per_object=8)


def test_the_tolerance_leaves_the_gel_untouched():
    for profile in sensor.PROFILES.values():
        assert profile.max_depth + depth_tolerance(profile) < profile.thickness, profile.name


# ------------------------------------------------------------------------------- real marker clouds


def test_a_marker_far_off_the_gel_is_lost_and_counted():
    from fgcltp_jax.data import real_clouds

    rest = GS2.marker_rest()
    pressed = rest.copy()
    pressed[:, 2] -= 0.5 * np.exp(-np.sum(rest[:, :2] ** 2, axis=1) / 20.0)
    far, nan = pressed.copy(), pressed.copy()
    far[100] = (1e6, 0.0, 0.0)
    nan[100] = np.nan
    frame = real_clouds.unify_frame(rest, far)
    assert (frame.lost, frame.impossible) == (1, 1)
    np.testing.assert_array_equal(frame.points, real_clouds.unify_frame(rest, nan).points)  # as if lost
    with pytest.warns(UserWarning, match="1 marker"):
        real_clouds.to_unified(rest, far)
    assert real_clouds.unify_frame(rest, pressed).lost == 0
    # The reach is the profile's gel: 5 mm into a 3.8 mm gel is impossible, unknown gels are given more room.
    deep = pressed.copy()
    deep[200, 2] = -5.0
    assert real_clouds.unify_frame(rest, deep, profile=GS2).impossible == 1
    assert real_clouds.unify_frame(rest, deep).impossible == 0
    everything = np.full_like(rest, 1e6)
    with pytest.raises(ValueError, match="no marker left"):
        real_clouds.unify_frame(rest, everything)


# ------------------------------------------------------------------------------- scene actions


def test_a_degenerate_6d_rotation_is_invalid_and_holds_the_last_rotation():
    from fgcltp_jax.envs import rotations
    from fgcltp_jax.envs.base import action_valid, sanitize_action

    identity = np.array([1.0, 0, 0, 0, 1, 0])
    assert bool(rotations.sixd_valid(identity)) and bool(rotations.sixd_valid(3.0 * identity + 0.2))
    for bad in (np.zeros(6), np.array([1.0, 0, 0, 2, 0, 0]), np.array([0.0, 0, 0, 0, 1, 0]), np.array([np.nan, 0, 0, 0, 1, 0])):
        assert not bool(rotations.sixd_valid(bad)), bad
    last = jnp.asarray(np.concatenate([[0.1, 0.2, 0.3], rotations.matrix_to_6d(rotations.axis_angle([0, 0, 1], 0.5)), [0.7]]), jnp.float32)
    zero_rotation = last.at[3:9].set(0.0).at[0].set(0.15)
    applied = np.asarray(sanitize_action(zero_rotation, last))
    np.testing.assert_allclose(applied[3:9], last[3:9])  # held, not the identity
    assert applied[0] == pytest.approx(0.15)  # the rest of the action still applies
    np.testing.assert_allclose(np.asarray(sanitize_action(last.at[1].set(jnp.nan), last)), last)  # NaN holds, as before
    assert not bool(action_valid(zero_rotation)) and not bool(action_valid(last.at[9].set(jnp.inf))) and bool(action_valid(last))


@struct.dataclass
class _StandInState:
    obs: dict
    t: jax.Array
    done: jax.Array
    success: jax.Array
    unstable: jax.Array
    metrics: dict


class _Always:
    """A stand-in scene (no MJX, so the test is fast): every episode succeeds at its third step."""

    horizon = 6

    class task:
        name = "always"

    def reset(self, key):
        false = jnp.zeros((), bool)
        return _StandInState(obs={}, t=jnp.zeros((), jnp.int32), done=false, success=false, unstable=false, metrics={"x": jnp.zeros(())})

    def step(self, state, action):
        t = state.t + 1
        return state.replace(t=t, done=t >= 3, success=t >= 3)


class _Sloppy:
    """A NaN action at step 1, a degenerate rotation at step 2, NaN again once the episode is over."""

    def __init__(self, sloppy: bool):
        self.sloppy = sloppy

    def init(self, state):
        return jnp.zeros((), jnp.int32)

    def act(self, carry, obs, state, rng):
        good = jnp.asarray([0.0, 0, 0.1, 1, 0, 0, 0, 1, 0, 1])
        if not self.sloppy:
            return carry, good
        action = jnp.where(state.t == 1, good.at[0].set(jnp.nan), good)
        action = jnp.where(state.t == 2, good.at[3:9].set(0.0), action)
        return carry, jnp.where(state.done, jnp.full_like(good, jnp.nan), action)


@pytest.mark.parametrize("host_loop", [True, False], ids=["host-loop", "scan"])
def test_the_harness_counts_invalid_actions_and_flags_their_episodes(host_loop):
    from fgcltp_jax.envs import evaluate

    ev = evaluate.evaluate(_Always(), _Sloppy(True), seeds=[10, 11], host_loop=host_loop)
    np.testing.assert_array_equal(ev.invalid_actions, [2, 2])  # those after the episode ended don't count
    np.testing.assert_array_equal(ev.steps, [3, 3])  # done worlds are held
    assert ev.flagged_seeds == [10, 11]
    assert not ev.success.any() and ev.success_rate == 0.0  # the scene said success; a flagged episode is not one
    summary = ev.summary()
    assert summary["invalid_actions"] == 4 and summary["flagged_seeds"] == [10, 11]
    clean = evaluate.evaluate(_Always(), _Sloppy(False), seeds=[10, 11], host_loop=host_loop)
    assert clean.success.all() and clean.summary()["invalid_actions"] == 0 and clean.flagged_seeds == []


def test_an_unhashable_policy_compiles_its_step_once_in_the_host_loop():
    """A policy neither hashable nor a pytree is jitted once per rollout, not once per control step."""
    from fgcltp_jax.envs import evaluate

    class Unhashable(_Sloppy):
        __hash__ = None

    compiled = []

    def on_compile(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(kwargs.get("fun_name", ""))

    jax.monitoring.register_event_duration_secs_listener(on_compile)
    try:
        ev = evaluate.evaluate(_Always(), Unhashable(True), seeds=[20, 21], horizon=5, host_loop=True)
    finally:
        jax.monitoring.unregister_event_duration_listener(on_compile)
    np.testing.assert_array_equal(ev.invalid_actions, [2, 2])
    assert sum("_policy_step" in name for name in compiled) == 1, compiled


# ------------------------------------------------------------------------------- reading a workdir


def test_describing_an_untrained_workdir_leaves_it_as_it_was(tmp_path):
    from fgcltp_jax.train.runs import config_of

    with pytest.raises(FileNotFoundError, match="train the run first"):
        config_of(tmp_path)
    assert list(tmp_path.iterdir()) == []  # no empty checkpoints/ folder left behind
