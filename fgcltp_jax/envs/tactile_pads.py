"""The two finger pads: the held object's geometry and in-hand motion, fed to the project's sensor model.

Pad frames (the sensor's convention: z out of the gel, towards the object). Both pads share x_pad =
hand z (the object's axis at zero offset). Pad A sits at hand +y and looks along -y, so y_pad = -hand x;
pad B sits at hand -y and looks along +y, so y_pad = +hand x. ``PAD_SIGN`` is that sign of hand x. A
hinge rotation ``phi`` about hand y is then a twist of ``PAD_SIGN * phi`` about each pad's z.

Per episode the object's rest pose on the pads (the in-hand offset) fixes each pad's height field at
first contact; per control step the mount's deflection from that rest pose is the pads' rigid motion
(slide, twist) and the gripper command their press depth. ``sensor.sense`` does the rest, warm-started
from the previous control step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs.held_object import HeldObject
from fgcltp_jax.objects.analytic import capsule_over, rectangle_over
from fgcltp_jax.sensor.heightfield import grid_points
from fgcltp_jax.sensor.model import Reading, sense
from fgcltp_jax.sensor.motion import Motion
from fgcltp_jax.sensor.profiles import SensorProfile

PAD_SIGN = np.array([-1.0, 1.0], np.float32)  # pad A, pad B
MM = 1000.0


def rest_heights(profile: SensorProfile, held: HeldObject, offset: jax.Array, margin: int) -> tuple[jax.Array, jax.Array]:
    """Height fields (2, ny + 2m, nx + 2m) of the object on each pad at first contact, and the twist
    centres (2, 2) mm: where the mount's hinge axis meets each pad.

    ``offset`` = (s, l, theta): the object's rest slide along hand z and hand x (m), and its rest
    rotation about hand y (rad).
    """
    xy = grid_points(profile, margin)
    s, l, theta = offset[0] * MM, offset[1] * MM, offset[2]
    gz = held.geom_center_z * MM
    along = s + gz * jnp.cos(theta)
    across = l + gz * jnp.sin(theta)

    def one(sign):
        center = jnp.stack([along, sign * across])
        if held.kind == "capsule":
            return capsule_over(xy, held.radius * MM, 2 * held.half_length * MM, sign * theta, center)
        half = jnp.array([held.half_length * MM, held.half_width * MM])
        return rectangle_over(xy, half, sign * theta, center)

    heights = jnp.stack([one(PAD_SIGN[0]), one(PAD_SIGN[1])])
    centers = jnp.stack([jnp.stack([s, sign * l]) for sign in PAD_SIGN])
    return heights, centers


def pad_motions(deflection: jax.Array, depth_mm: jax.Array, centers: jax.Array) -> Motion:
    """Both pads' motions (lead shape (2,)) from the mount's deflection (du, dv in m, dphi in rad)."""
    sign = jnp.asarray(PAD_SIGN)
    slide = jnp.stack([jnp.full(2, deflection[0] * MM), sign * deflection[1] * MM], axis=-1)
    return Motion(
        depth=jnp.full(2, depth_mm, jnp.float32),
        slide=slide.astype(jnp.float32),
        twist=(sign * deflection[2]).astype(jnp.float32),
        twist_center=centers.astype(jnp.float32),
    )


def sense_pads(profile: SensorProfile, heights: jax.Array, motions: Motion, warm: Reading | None, **rules) -> Reading:
    """``sensor.sense`` on both pads (leading axis 2), warm-started from ``warm`` when given;
    ``rules``: the solvers' stopping rules (``normal_tol``, ``tangential_tol``, ``tangential_max_iter``,
    ``tangential_compaction``)."""
    if warm is None:
        return jax.vmap(lambda h, m: sense(profile, h, m, **rules))(heights, motions)
    return jax.vmap(lambda h, m, w: sense(profile, h, m, warm=w, **rules))(heights, motions, warm)
