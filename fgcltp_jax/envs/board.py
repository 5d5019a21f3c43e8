"""A flat board (whiteboard, table to wipe) of randomised height and tilt, shared by two tasks.

The board is a plane geom in its own static body; each world writes the body's pose into its model.
Board frame: origin at the board's centre, z along its normal (up), x / y in its surface.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs import rotations
from fgcltp_jax.envs.base import SURFACE_FRICTION, Task


@dataclasses.dataclass(frozen=True)
class Board:
    height: tuple[float, float] = (0.03, 0.07)  # m, range of the centre's height
    tilt_deg: float = 5.0  # max tilt about world x and about world y
    rgba: str = "0.95 0.95 0.97 1"
    half_size: float = 0.15  # visual extent (the plane collides everywhere)

    def xml(self) -> str:
        return (
            f'<body name="board" pos="0 0 {np.mean(self.height):.4f}">'
            f'<geom name="board" type="plane" size="{self.half_size} {self.half_size} 0.01" rgba="{self.rgba}" friction="{SURFACE_FRICTION}"/></body>'
        )

    def sample(self, rng: jax.Array) -> dict:
        k_h, k_t = jax.random.split(rng)
        h = jax.random.uniform(k_h, (), minval=self.height[0], maxval=self.height[1])
        tilt = jax.random.uniform(k_t, (2,), minval=-1.0, maxval=1.0) * np.deg2rad(self.tilt_deg)
        return {"board_height": h, "board_tilt": tilt}

    @staticmethod
    def rotation(params: dict) -> jax.Array:
        rx, ry = params["board_tilt"][0], params["board_tilt"][1]
        return rotations.axis_angle((1.0, 0.0, 0.0), rx) @ rotations.axis_angle((0.0, 1.0, 0.0), ry)

    @staticmethod
    def origin(params: dict) -> jax.Array:
        return jnp.stack([0.0, 0.0, params["board_height"]])

    def model_fields(self, env, params: dict) -> dict:
        body = env.mj_model.body("board").id
        m = env.model
        pos = jnp.asarray(m.body_pos).at[body].set(self.origin(params))
        quat = jnp.asarray(m.body_quat).at[body].set(rotations.matrix_to_quat(self.rotation(params)))
        return {"body_pos": pos, "body_quat": quat}

    def to_board(self, params: dict, world_point: jax.Array) -> jax.Array:
        """Board-frame coordinates (3,) of a world point (z: height above the surface)."""
        return self.rotation(params).T @ (world_point - self.origin(params))

    def to_world(self, params: dict, board_point: jax.Array) -> jax.Array:
        return self.origin(params) + self.rotation(params) @ board_point


class BoardTask(Task):
    """A task played on a ``Board`` (the dataclass field ``board``): its world, randomisation and model
    fields, and the board's normal force on the held object."""

    board: Board

    def world_xml(self) -> str:
        return self.board.xml()

    def surface_geoms(self) -> tuple[str, ...]:
        return ("board",)

    def sample_params(self, rng: jax.Array) -> dict:
        return self.board.sample(rng)

    def shifted(self) -> "BoardTask":
        # The height range widened by a quarter of its span at each end, the tilt by 60 %.
        lo, hi = self.board.height
        pad = (hi - lo) / 4
        board = dataclasses.replace(self.board, height=(lo - pad, hi + pad), tilt_deg=1.6 * self.board.tilt_deg)
        return dataclasses.replace(self, board=board)

    def model_fields(self, env, params: dict) -> dict:
        return self.board.model_fields(env, params)

    def normal_force(self, params: dict, force: jax.Array) -> jax.Array:
        return jnp.dot(force, self.board.rotation(params)[:, 2])
