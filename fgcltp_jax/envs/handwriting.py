"""Handwriting: draw a circle on a whiteboard with a pen held at an unknown in-hand offset.

Ink is laid only where the pen presses the board harder than ``ink_force``. The target circle is
sampled at ``samples`` points; a sample is inked when the pen tip touches within ``tolerance`` of it
while inking. Success: the circle is unbroken: no run of un-inked samples longer than ``max_gap``
(arc length).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs.board import Board, BoardTask
from fgcltp_jax.envs.camera import Camera
from fgcltp_jax.envs.held_object import HeldObject

PEN = HeldObject(name="pen", kind="capsule", radius=0.005, half_length=0.06, grasp_from_top=0.03, mass=0.02, rgba="0.1 0.1 0.1 1")


def longest_gap(covered: jax.Array) -> jax.Array:
    """Longest circular run of False in ``covered`` (K,), in samples (K when nothing is covered)."""
    k = covered.shape[0]
    twice = jnp.concatenate([covered, covered])
    idx = jnp.arange(2 * k)
    last = jax.lax.cummax(jnp.where(twice, idx, -1), axis=0)
    run = jnp.where(last < 0, idx + 1, idx - last)
    return jnp.where(covered.any(), run[k:].max(), k)


@dataclasses.dataclass(frozen=True)
class Handwriting(BoardTask):
    name: str = "handwriting"
    instruction: str = "draw a circle on the whiteboard"
    horizon: int = 250
    held: HeldObject = PEN
    camera: Camera = Camera(position=(0.3, -0.3, 0.45), look_at=(0.0, 0.0, 0.05))
    board: Board = Board(height=(0.02, 0.05), tilt_deg=3.0)
    friction: tuple[float, float] = (0.15, 0.35)  # a marker's felt tip on a whiteboard
    radius: float = 0.03  # m, the circle to draw (centred on the board)
    samples: int = 72
    tolerance: float = 0.004  # m
    max_gap: float = 0.01  # m of arc
    ink_force: float = 0.8  # N

    def circle(self) -> np.ndarray:
        a = np.arange(self.samples) * 2 * np.pi / self.samples
        return (self.radius * np.stack([np.cos(a), np.sin(a)], axis=-1)).astype(np.float32)

    def init_progress(self, env, params: dict) -> dict:
        return {"inked": jnp.zeros(self.samples, bool)}

    def update(self, env, progress, data, force, params):
        f_n = self.normal_force(params, force)
        tip = self.board.to_board(params, self.held_point(env, data, self.held.tip_z))
        near = jnp.linalg.norm(jnp.asarray(self.circle()) - tip[:2], axis=-1) <= self.tolerance
        inked = progress["inked"] | (near & (f_n > self.ink_force))
        gap = longest_gap(inked) * (2 * np.pi * self.radius / self.samples)
        metrics = {"force": force, "force_normal": f_n, "coverage": inked.mean(), "longest_gap": gap, "tip_board": tip}
        success = gap < self.max_gap
        return {"inked": inked}, metrics, success, success
