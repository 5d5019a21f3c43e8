"""Wipe the board: press an eraser on a board of unknown height and tilt and clear the dirt.

Dirt covers a grid of 1 cm^2 cells in the middle of the board. A cell is cleared only while the
eraser's bottom face lies over it and the normal force of the board on the eraser is within
``force_band`` (too light leaves the dirt, too hard is not wiping either). Success: residual dirty
area below ``max_residual_cm2`` (3 cm^2, the paper's criterion). Also reported: the RMS error of the
normal force against ``target_force`` over the steps in contact.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs.board import Board, BoardTask
from fgcltp_jax.envs.camera import Camera
from fgcltp_jax.envs.held_object import HeldObject

ERASER = HeldObject(
    name="eraser", kind="box", radius=0.012, half_length=0.015, half_width=0.025, grasp_from_top=0.008, mass=0.04,
    rgba="0.9 0.8 0.3 1", grip_depth=0.05,
    # A flat face on the whole pad: ~36 N/mm and ~2.8 N m/rad a pad in the sensor model.
    slide_stiffness=72000.0, hinge_stiffness=5.6, slide_armature=0.3, hinge_armature=2e-4,
)


@dataclasses.dataclass(frozen=True)
class WipeBoard(BoardTask):
    name: str = "wipe_board"
    instruction: str = "wipe the dirt off the board with the eraser"
    horizon: int = 300  # 10 s
    held: HeldObject = ERASER
    camera: Camera = Camera(position=(0.3, -0.3, 0.45), look_at=(0.0, 0.0, 0.05))
    board: Board = Board(height=(0.03, 0.07), tilt_deg=5.0)
    friction: tuple[float, float] = (0.5, 0.9)  # rubber on a board
    start_height: float = 0.2
    cells: int = 8  # dirt grid: cells x cells
    cell_size: float = 0.01  # m
    force_band: tuple[float, float] = (3.0, 15.0)  # N
    target_force: float = 8.0
    max_residual_cm2: float = 3.0
    contact_force: float = 0.5  # N: the eraser counts as touching above this

    def cell_centers(self) -> np.ndarray:
        c = (np.arange(self.cells) - (self.cells - 1) / 2) * self.cell_size
        xx, yy = np.meshgrid(c, c)
        return np.stack([xx, yy, np.zeros_like(xx)], axis=-1).reshape(-1, 3).astype(np.float32)

    @property
    def bottom_z(self) -> float:
        return self.held.geom_center_z - self.held.half_length

    def init_progress(self, env, params: dict) -> dict:
        n = self.cells * self.cells
        return {"dirty": jnp.ones(n, bool), "force_sq_err": jnp.zeros(()), "contact_steps": jnp.zeros((), jnp.int32)}

    def update(self, env, progress, data, force, params):
        f_n = self.normal_force(params, force)
        rot = data.xmat[env.held_body].reshape(3, 3)
        origin = data.xpos[env.held_body]
        cells = jax.vmap(lambda p: self.board.to_world(params, p))(jnp.asarray(self.cell_centers()))
        local = (cells - origin) @ rot  # rows: cell centres in the eraser frame
        under = (
            (jnp.abs(local[:, 0]) <= self.held.half_width)
            & (jnp.abs(local[:, 1]) <= self.held.radius)
            & (jnp.abs(local[:, 2] - self.bottom_z) <= 0.005)
        )
        in_band = (f_n >= self.force_band[0]) & (f_n <= self.force_band[1])
        dirty = progress["dirty"] & ~(under & in_band)
        touching = f_n > self.contact_force
        sq = progress["force_sq_err"] + jnp.where(touching, (f_n - self.target_force) ** 2, 0.0)
        steps = progress["contact_steps"] + touching.astype(jnp.int32)
        residual = dirty.sum() * (self.cell_size * 100) ** 2
        metrics = {
            "force": force, "force_normal": f_n, "residual_cm2": residual,
            "force_rms_error": jnp.sqrt(sq / jnp.maximum(steps, 1)), "contact_steps": steps,
        }
        success = residual < self.max_residual_cm2
        return {"dirty": dirty, "force_sq_err": sq, "contact_steps": steps}, metrics, success, success
