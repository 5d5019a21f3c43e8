"""Scripted experts: privileged policies that know the true in-hand offset and contact force.

Each expert is a policy in the harness's sense (``evaluate.Policy``): ``init(state) -> carry`` and
``act(carry, obs, state, rng) -> (carry, action)``. They read ``state.params`` (the true in-hand
offset, the board or rack pose) and ``state.metrics`` (the true contact force), which a learned
policy must not. Motions are time-scheduled waypoints, linearly interpolated; contact phases close a
force loop by moving the target into the surface (an integral controller on the normal force).
"""

from __future__ import annotations

import abc
import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from fgcltp_jax.envs import rotations
from fgcltp_jax.envs.base import State
from fgcltp_jax.envs.handwriting import Handwriting
from fgcltp_jax.envs.held_object import point_in_hand
from fgcltp_jax.envs.insert_tube import InsertTube
from fgcltp_jax.envs.wipe_board import WipeBoard


def _ramp(t, t0, t1):
    return jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)


def _lerp(a, b, w):
    return a + (b - a) * w


def _action(pos, rot, grip=1.0):
    return jnp.concatenate([pos, rotations.matrix_to_6d(rot), jnp.full(1, grip)])


def _upright(offset, surface_rot=None):
    """Hand rotation that undoes the in-hand tilt, so the object's frame matches ``surface_rot``."""
    undo = rotations.axis_angle((0.0, 1.0, 0.0), -offset[2])
    return undo if surface_rot is None else surface_rot @ undo


@dataclasses.dataclass(frozen=True)
class InsertExpert:
    task: InsertTube
    above: float = 0.02  # tip this far above the rim before descending
    below: float = 0.03  # final tip depth below the rim

    def init(self, state: State):
        return {"start": state.obs["proprio"][:3]}

    def act(self, carry, obs, state: State, rng):
        t = state.t.astype(jnp.float32)
        offset = state.params["offset"]
        rot = _upright(offset)
        tip = point_in_hand(offset, self.task.held.tip_z)
        hole = jnp.concatenate([state.params["hole_xy"], jnp.zeros(1)])
        hand_for = lambda height: hole + jnp.array([0.0, 0.0, height]) - rot @ tip  # noqa: E731
        start = carry["start"]
        above = hand_for(self.task.rack_height + self.above)
        below = hand_for(self.task.rack_height - self.below)
        pos = jnp.where(t < 50, _lerp(start, above, _ramp(t, 0, 40)), _lerp(above, below, _ramp(t, 55, 110)))
        tilt = _ramp(t, 0, 40)
        return carry, _action(pos, _upright(offset * jnp.array([1.0, 1.0, tilt])))


@dataclasses.dataclass(frozen=True)
class _ContactExpert(abc.ABC):
    """Shared by the board tasks: a held-object point follows a path on the board under force control."""

    gain: float = 4e-5  # m of extra press per N of force error, per control step
    max_press: float = 0.02

    @abc.abstractmethod
    def _point_z(self) -> float:
        """Object-frame height of the point that touches the board."""

    @abc.abstractmethod
    def _path(self, t):
        """(board-frame point (3,) where the press is 0, pressing?) at control step t."""

    @abc.abstractmethod
    def _target_force(self) -> float:
        """Normal force (N) the force loop holds."""

    def init(self, state: State):
        return {"start": state.obs["proprio"][:3], "press": jnp.zeros(())}

    def act(self, carry, obs, state: State, rng):
        task = self.task
        t = state.t.astype(jnp.float32)
        offset = state.params["offset"]
        board_rot = task.board.rotation(state.params)
        rot = _upright(offset, board_rot)
        point = point_in_hand(offset, self._point_z())
        goal, pressing = self._path(t)
        error = self._target_force() - state.metrics["force_normal"]
        press = jnp.where(pressing, jnp.clip(carry["press"] + self.gain * error, 0.0, self.max_press), 0.0)
        goal = goal - jnp.array([0.0, 0.0, press])
        pos = task.board.to_world(state.params, goal) - rot @ point
        approach = _ramp(t, 0, 40)
        pos = jnp.where(t < 40, _lerp(carry["start"], pos, approach), pos)
        return {"start": carry["start"], "press": press}, _action(pos, rot)


@dataclasses.dataclass(frozen=True)
class WipeExpert(_ContactExpert):
    task: WipeBoard = WipeBoard()
    lane: float = 0.02  # the two passes run at x = -lane and +lane
    reach: float = 0.055

    def _point_z(self):
        return self.task.bottom_z

    def _target_force(self):
        return self.task.target_force

    def _path(self, t):
        hover, r, x = 0.015, self.reach, self.lane
        down = _ramp(t, 40, 60)
        pass1 = _ramp(t, 60, 150)
        shift = _ramp(t, 150, 170)
        pass2 = _ramp(t, 170, 260)
        lift = _ramp(t, 265, 280)
        px = _lerp(-x, x, shift)
        py = jnp.where(t < 160, _lerp(-r, r, pass1), _lerp(r, -r, pass2))
        pz = hover * (1 - down) + hover * lift
        return jnp.stack([px, py, pz]), (t >= 55) & (t < 265)


@dataclasses.dataclass(frozen=True)
class HandwritingExpert(_ContactExpert):
    task: Handwriting = Handwriting()
    overlap: float = 0.5  # rad drawn past a full turn, so the circle closes

    def _point_z(self):
        return self.task.held.tip_z

    def _target_force(self):
        return 2.0 * self.task.ink_force

    tip_gain: float = 0.3  # share of the tip's tracking error corrected each step

    def act(self, carry, obs, state: State, rng):
        # The felt tip drags on the board and the compliant grasp lets the pen lean: the expert
        # reads the true tip position (privileged) and shifts its target by the integrated error.
        goal, pressing = self._path(state.t.astype(jnp.float32))
        error = jnp.where(pressing, goal[:2] - state.metrics["tip_board"][:2], 0.0)
        correction = carry["tip"] + self.tip_gain * error
        inner = {"start": carry["start"], "press": carry["press"]}
        new, action = _ContactExpert.act(self, inner, obs, state, rng)
        shift = self.task.board.rotation(state.params) @ jnp.concatenate([correction, jnp.zeros(1)])
        action = action.at[:3].add(shift)
        return {**new, "tip": correction}, action

    def init(self, state: State):
        return {**_ContactExpert.init(self, state), "tip": jnp.zeros(2)}

    def _path(self, t):
        hover = 0.015
        down = _ramp(t, 40, 60)
        turn = _ramp(t, 60, 220) * (2 * jnp.pi + self.overlap)
        lift = _ramp(t, 225, 240)
        r = self.task.radius
        pz = hover * (1 - down) + hover * lift
        return jnp.stack([r * jnp.cos(turn), r * jnp.sin(turn), pz]), (t >= 55) & (t < 225)


def expert_for(task):
    """The scripted expert of a task."""
    if isinstance(task, InsertTube):
        return InsertExpert(task=task)
    if isinstance(task, WipeBoard):
        return WipeExpert(task=task)
    if isinstance(task, Handwriting):
        return HandwritingExpert(task=task)
    raise ValueError(f"no expert for task {type(task).__name__}")


@struct.dataclass
class Blind:
    """An expert that believes the object sits in the hand with no offset: what a policy that cannot
    sense the grasp would do. The gap between it and the expert is what touch is worth here.

    It acts on ``seen`` times the true offset: 0, the default, is the grasp-blind expert, 1 the expert
    itself. ``seen`` is an input of the rollout, not a constant of it, so both reference rows of a task
    run one compiled program."""

    expert: object = struct.field(pytree_node=False)
    seen: jax.Array = struct.field(default_factory=lambda: jnp.zeros((), jnp.float32))

    def _hide(self, state: State) -> State:
        offset = state.params["offset"]
        return state.replace(params={**state.params, "offset": offset * jnp.asarray(self.seen, offset.dtype)})

    def init(self, state: State):
        return self.expert.init(self._hide(state))

    def act(self, carry, obs, state: State, rng):
        return self.expert.act(carry, obs, self._hide(state), rng)
