"""Insert tube: put a tube, held with an unknown in-hand offset and tilt, into a rack hole.

The tube (a capsule) hangs from the hand at a random offset along and across its axis and a random
tilt about the grasp axis; a sleeve on the hand hides the held part from the camera, so the camera
sees where the rack is but not how the tube sits in the hand: the pads do. The rack is four walls
around a square hole of half side ``radius + clearance``, its position random.

Success: the tube tip at least ``depth`` below the rim, within ``clearance`` of the hole's axis, for
``hold_steps`` control steps in a row (the episode then ends).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from fgcltp_jax.envs.base import SURFACE_FRICTION, Task
from fgcltp_jax.envs.camera import Camera
from fgcltp_jax.envs.held_object import HeldObject

TUBE = HeldObject(name="tube", kind="capsule", radius=0.008, half_length=0.04, grasp_from_top=0.006, mass=0.05, rgba="0.2 0.5 0.85 1")


@dataclasses.dataclass(frozen=True)
class InsertTube(Task):
    name: str = "insert_tube"
    instruction: str = "insert the tube into the hole of the rack"
    horizon: int = 150  # 5 s at 30 Hz
    held: HeldObject = TUBE
    camera: Camera = Camera(position=(0.35, -0.25, 0.35), look_at=(0.0, 0.0, 0.06))
    friction: tuple[float, float] = (0.3, 0.6)
    clearance: float = 0.0025  # m, radial play of the tube in the hole
    rack_height: float = 0.04
    wall: float = 0.02
    hole_range: float = 0.03  # hole centre uniform in +-range (x and y)
    depth: float = 0.015  # tip this far below the rim counts as inserted
    hold_steps: int = 5

    @property
    def hole_half(self) -> float:
        return self.held.radius + self.clearance

    def world_xml(self) -> str:
        a, w, h = self.hole_half, self.wall, self.rack_height / 2
        walls = [
            (a + w, 0.0, w, a + 2 * w),
            (-(a + w), 0.0, w, a + 2 * w),
            (0.0, a + w, a, w),
            (0.0, -(a + w), a, w),
        ]
        geoms = "".join(
            f'<geom name="rack_{i}" type="box" pos="{x:.4f} {y:.4f} {h:.4f}" size="{sx:.4f} {sy:.4f} {h:.4f}" rgba="0.55 0.45 0.35 1" friction="{SURFACE_FRICTION}"/>'
            for i, (x, y, sx, sy) in enumerate(walls)
        )
        return f'<body name="rack" pos="0 0 0">{geoms}</body>'

    def hand_xml(self) -> str:
        # The sleeve: hides the grasp (and the tube's top 3 cm) from the camera; it collides with nothing.
        return '<geom name="sleeve" type="box" pos="0 0 -0.004" size="0.024 0.026 0.022" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0" mass="0"/>'

    def surface_geoms(self) -> tuple[str, ...]:
        return ("rack_0", "rack_1", "rack_2", "rack_3", "floor")

    def shifted(self) -> "InsertTube":
        # The hole anywhere in +-4.5 cm rather than +-3 cm: 55 % of the shifted square lies outside the demos' range.
        return dataclasses.replace(self, hole_range=1.5 * self.hole_range)

    def sample_params(self, rng: jax.Array) -> dict:
        hole = jax.random.uniform(rng, (2,), minval=-self.hole_range, maxval=self.hole_range)
        return {"hole_xy": hole}

    def model_fields(self, env, params: dict) -> dict:
        body = env.mj_model.body("rack").id
        pos = jnp.asarray(env.model.body_pos).at[body].set(jnp.concatenate([params["hole_xy"], jnp.zeros(1)]))
        return {"body_pos": pos}

    def init_progress(self, env, params: dict) -> dict:
        return {"held_steps": jnp.zeros((), jnp.int32)}

    def update(self, env, progress, data, force, params):
        tip = self.held_point(env, data, self.held.tip_z)
        below_rim = self.rack_height - tip[2]
        radial = jnp.linalg.norm(tip[:2] - params["hole_xy"])
        inside = (below_rim >= self.depth) & (radial <= self.clearance)
        held = jnp.where(inside, progress["held_steps"] + 1, 0)
        metrics = {"tip_below_rim": below_rim, "radial_error": radial, "force": force, "force_norm": jnp.linalg.norm(force)}
        success = held >= self.hold_steps
        return {"held_steps": held}, metrics, success, success

