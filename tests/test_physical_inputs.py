"""Physically impossible inputs are refused or flagged, never turned into plausible-looking readings."""

import numpy as np
import pytest

from fgcltp_jax import sensor
from fgcltp_jax.objects import analytic
from fgcltp_jax.sensor import heightfield

GS2 = sensor.get_profile("gelstereo2")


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
