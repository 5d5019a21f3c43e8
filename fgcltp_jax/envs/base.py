"""A batched, jitted tactile manipulation scene: pure ``reset(rng) -> State`` and ``step(State, action)``.

One floating 6-DoF hand (a mocap target pulls it through a soft weld; gravity compensated) holds one
object on a compliant mount (``held_object``) between two tactile pads (``tactile_pads``). A task adds
the world around it (a rack, a board), its randomisation, its progress (dirt, ink) and its success test.

Control at ``control_hz`` (30 Hz, as in the paper) with ``substeps`` physics steps each (16: a 2.08 ms
step). The action a (10,) is **absolute**: the target hand position in the world frame (m), the target
hand rotation as a 6D vector (the first two columns of the rotation matrix, ``rotations``), and the
gripper command in [0, 1], which presses both pads into the object by ``grip * held.grip_depth`` mm.

MJX set-up: the pure-JAX implementation (``mjx_compat.IMPL``), the Newton solver with few iterations
(4, line search 8: with one or a few contacts it converges in 2-3, and CG needs many more), pyramidal
friction cones (the contact-force decoding is vectorised for them), the implicitfast integrator (the
mount's springs and dampers are integrated implicitly, so the stiff mount stays stable at 2 ms).
Domain randomisation (friction, mass, in-hand offset, scene poses) lives in ``State.params`` and is
written into the model inside ``step`` (vmapped: each world has its own model fields).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from fgcltp_jax.envs import mjx_compat, rotations, tactile_pads
from fgcltp_jax.envs.camera import Camera
from fgcltp_jax.envs.held_object import HeldObject
from fgcltp_jax.sensor.profiles import SensorProfile, get_profile

ACTION_DIM = 10
SURFACE_FRICTION = 0.05  # of every scene surface: below any held object's, see ``Task.friction``
MAX_QVEL = 1.0e3  # |qvel| beyond this (rad/s or m/s) counts as an exploded simulation


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    control_hz: float = 30.0
    substeps: int = 16
    profile: str = "dmtac"  # the paper's gripper carries two DM-Tac M sensors
    pad_margin: int = 8  # height-field cells beyond the pad face, so a slide brings in surface, not void
    tactile: bool = True  # False: no sensing, zero tactile observations (vision-only runs, timing)
    # The pads' tangential solve stops at this tolerance or iteration count (the dataset solves to
    # 3e-4 with up to 300). Each control step starts from the last one's tractions, so a capped solve
    # carries on converging over the next steps; the cap keeps marker errors near the DM-Tac markers'
    # 1 um noise at a fraction of the cost (figures in docs/results.md).
    tangential_tol: float = 1e-3
    tangential_max_iter: int = 16
    # Vmapped solves iterate until the batch's slowest stops, and few solves are slow. So every solve
    # of a batch takes at most ``first`` iterations, then only the unfinished ones carry on, alone, in
    # a pool of ``share`` of the batch, up to ``tangential_max_iter`` (all of them when more are
    # unfinished than the pool holds). The answers are the plain solves' (``contact.solve_tangential``);
    # None: plain. Speed-up measured in docs/results.md.
    tangential_compaction: tuple[int, float] | None = (4, 0.25)
    # The normal solve's tolerance (the dataset's: 1e-4). Looser here because a scene solves every
    # control step and errors stay far below the markers' noise (docs/results.md).
    normal_tol: float = 1e-3
    solver_iterations: int = 4
    line_search_iterations: int = 8

    @property
    def timestep(self) -> float:
        return 1.0 / (self.control_hz * self.substeps)


@struct.dataclass
class WarmStart:
    """What the next control step's contact solves start from (see ``sensor.sense``)."""

    pressure: jax.Array
    traction: jax.Array


@struct.dataclass
class State:
    data: Any  # mjx.Data
    params: dict  # this world's randomisation (privileged)
    progress: dict  # the task's running state (dirt, ink, hold counter); privileged
    heights: jax.Array  # (2, rows, cols) pad height fields at first contact (fixed per episode)
    centers: jax.Array  # (2, 2) twist centres on the pads, mm
    warm: WarmStart
    obs: dict
    action: jax.Array  # the last action applied (10,)
    metrics: dict  # this step's task metrics (privileged: true contact force, ...)
    t: jax.Array  # control steps taken
    success: jax.Array  # bool: the task's success test holds now
    done: jax.Array  # bool: success held long enough, horizon reached, or unstable
    unstable: jax.Array  # bool: NaN or exploding state seen (the data is frozen at the last good step)


def action_valid(action: jax.Array) -> jax.Array:
    """() bool: every entry finite and the 6D rotation not degenerate (``rotations.sixd_valid``)."""
    return jnp.isfinite(action).all() & rotations.sixd_valid(action[3:9])


def sanitize_action(action: jax.Array, last: jax.Array) -> jax.Array:
    """What a step applies: a NaN or inf entry holds the last target's, and a degenerate 6D rotation
    (a zero half, parallel halves) holds the last rotation, since it names none. ``last`` is valid."""
    action = jnp.where(jnp.isfinite(action), action, last)
    return action.at[3:9].set(jnp.where(rotations.sixd_valid(action[3:9]), action[3:9], last[3:9]))


def _blank_reading(profile: SensorProfile):
    """Zero pad readings of the right shapes, for scenes built with ``tactile=False``."""
    from fgcltp_jax.sensor.markers import rest_positions

    ny, nx = profile.grid
    rest = jnp.asarray(rest_positions(profile))
    return _Blank(
        pressure=jnp.zeros((2, ny, nx)), traction=jnp.zeros((2, ny, nx, 2)),
        markers=jnp.broadcast_to(rest, (2,) + rest.shape), wrench=jnp.zeros((2, 6)),
        normal_iterations=jnp.zeros(2, jnp.int32), tangential_iterations=jnp.zeros(2, jnp.int32),
    )


def _with_solver_metrics(metrics: dict, reading) -> dict:
    """The pads' solver iterations this step (2,), next to the task's metrics: where the stopping
    rules bind, and what sets a batch's pace (vmapped solves run until their slowest world stops)."""
    return {**metrics, "pad_normal_iterations": reading.normal_iterations, "pad_tangential_iterations": reading.tangential_iterations}


@struct.dataclass
class _Blank:
    pressure: jax.Array
    traction: jax.Array
    markers: jax.Array
    wrench: jax.Array
    normal_iterations: jax.Array
    tangential_iterations: jax.Array


class Task(abc.ABC):
    """What a scene adds to the hand: the abstract methods below, and any of the others (see the
    three tasks)."""

    name: str = "task"
    instruction: str = ""
    horizon: int = 150
    held: HeldObject
    camera: Camera = Camera()
    # Coulomb friction of the held object, randomised per world. MuJoCo takes the larger of two
    # geoms' frictions, so the scene's surfaces carry a low one and the held object's value rules.
    friction: tuple[float, float] = (0.5, 1.0)

    @abc.abstractmethod
    def world_xml(self) -> str:
        """MJCF inside <worldbody>, besides the hand (static geoms: rack, board, occluders)."""

    def hand_xml(self) -> str:
        """Extra hand geoms (visual only), e.g. a sleeve that hides the grasp from the camera."""
        return ""

    @abc.abstractmethod
    def surface_geoms(self) -> tuple[str, ...]:
        """Geoms whose contact force on the held object the task measures."""

    @abc.abstractmethod
    def sample_params(self, rng: jax.Array) -> dict:
        """This world's task randomisation (rack or board pose, ...) from ``rng``."""

    def model_fields(self, env: "TactileEnv", params: dict) -> dict:
        """Model fields this world overrides (beyond friction, mass and mount rest pose)."""
        return {}

    start_height: float = 0.22  # m: the hand starts here, upright, within +-1 cm in x and y

    def initial_hand(self, params: dict, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Initial hand position (3,) and rotation matrix (3, 3)."""
        xy = jax.random.uniform(rng, (2,), minval=-0.01, maxval=0.01)
        return jnp.concatenate([xy, jnp.array([self.start_height])]), jnp.eye(3)

    def held_point(self, env: "TactileEnv", data, z_local: float) -> jax.Array:
        """World position of the object-axis point at object-frame height ``z_local`` (the tip: ``held.tip_z``)."""
        rot = data.xmat[env.held_body].reshape(3, 3)
        return data.xpos[env.held_body] + rot @ jnp.array([0.0, 0.0, z_local])

    def init_progress(self, env: "TactileEnv", params: dict) -> dict:
        return {}

    @abc.abstractmethod
    def update(self, env: "TactileEnv", progress: dict, data, force: jax.Array, params: dict) -> tuple[dict, dict, jax.Array, jax.Array]:
        """-> (progress, metrics, success now, finished early)."""

    def shifted(self) -> "Task":
        """This task with its scene randomised beyond the demonstrations' ranges (an evaluation under
        distribution shift, ``experiments.policy --shift``)."""
        raise ValueError(f"task {self.name!r} defines no shifted scene")


def _in_hand_offset(rng: jax.Array, along: float, across: float, tilt_deg: float) -> jax.Array:
    ks = jax.random.split(rng, 3)
    u = jax.random.uniform(ks[0], (), minval=-along, maxval=along)
    v = jax.random.uniform(ks[1], (), minval=-across, maxval=across)
    phi = jax.random.uniform(ks[2], (), minval=-1.0, maxval=1.0) * np.deg2rad(tilt_deg)
    return jnp.stack([u, v, phi])


def _pose_action(pos: jax.Array, rot: jax.Array) -> jax.Array:
    """The action (10,) commanding the hand to ``pos``, ``rot`` with the grip closed."""
    return jnp.concatenate([pos, rotations.matrix_to_6d(rot), jnp.ones(1)])


class TactileEnv:
    """``reset`` and ``step`` are pure functions of arrays: jit them, vmap them over worlds."""

    def __init__(self, task: Task, config: SceneConfig = SceneConfig()):
        self.task = task
        self.config = config
        self.profile: SensorProfile = get_profile(config.profile)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml())
        self.model = mjx_compat.put_model(self.mj_model)
        self._data0 = mjx_compat.make_data(self.mj_model)
        name = lambda kind, n: mujoco.mj_name2id(self.mj_model, kind, n)  # noqa: E731
        self.hand_body = name(mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.held_body = name(mujoco.mjtObj.mjOBJ_BODY, "held")
        self.held_geom = name(mujoco.mjtObj.mjOBJ_GEOM, "held")
        self.surface_geoms = np.array([name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in task.surface_geoms()], np.int32)
        if (self.surface_geoms < 0).any():
            raise ValueError(f"task {task.name!r} names surface geoms {task.surface_geoms()} not all in its scene")
        mount = [self.mj_model.joint(f"mount_{k}") for k in ("u", "v", "phi")]
        self.mount_qpos = np.array([j.qposadr[0] for j in mount])
        self.instruction = task.instruction
        self.horizon = task.horizon

    # A scene is a function of its (frozen) task and config: equal scenes share jax.jit's compiled
    # programs (the env is a static argument of every rollout), whichever ``make`` call built them.
    def __eq__(self, other) -> bool:
        return isinstance(other, TactileEnv) and type(other.task) is type(self.task) and (other.task, other.config) == (self.task, self.config)

    def __hash__(self) -> int:
        return hash((type(self.task), self.task, self.config))

    # -- model ------------------------------------------------------------------------------
    def xml(self) -> str:
        c, held, cam = self.config, self.task.held, self.task.camera
        pad_y = held.radius + 0.004
        pads = "".join(
            f'<geom name="pad_{n}" type="box" pos="0 {s * pad_y:.4f} 0" size="0.0105 0.004 0.0105" rgba="0.15 0.15 0.15 1" contype="0" conaffinity="0" mass="0"/>'
            for n, s in (("a", 1), ("b", -1))
        )
        fingers = "".join(
            f'<geom type="box" pos="0 {s * (pad_y + 0.008):.4f} 0.03" size="0.012 0.004 0.045" rgba="0.6 0.6 0.65 1" contype="0" conaffinity="0" mass="0.05"/>'
            for s in (1, -1)
        )
        return f"""
<mujoco model="{self.task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{c.timestep:.8f}" integrator="implicitfast" cone="pyramidal" solver="Newton"
          iterations="{c.solver_iterations}" ls_iterations="{c.line_search_iterations}"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <!-- mjx.ray (3.17) indexes mat_rgba even when no geom has a material: keep one material. -->
  <asset><material name="plain" rgba="1 1 1 1"/></asset>
  <worldbody>
    <light pos="0.3 -0.3 1.0" dir="-0.3 0.3 -1"/>
    <camera name="view" pos="{' '.join(map(str, cam.position))}" mode="targetbody" target="look" fovy="{cam.fovy_deg}"/>
    <body name="look" pos="{' '.join(map(str, cam.look_at))}"/>
    <geom name="floor" type="plane" size="0.6 0.6 0.01" rgba="0.85 0.85 0.8 1" friction="{SURFACE_FRICTION}"/>
    {self.task.world_xml()}
    <body name="target" mocap="true" pos="0 0 0.3"/>
    <body name="hand" pos="0 0 0.3" gravcomp="1">
      <freejoint name="hand"/>
      <geom name="palm" type="box" pos="0 0 0.08" size="0.03 0.045 0.012" rgba="0.6 0.6 0.65 1" contype="0" conaffinity="0" mass="0.6"/>
      {fingers}
      {pads}
      {self.task.hand_xml()}
      <body name="held" pos="0 0 0">
        {held.mount_xml()}
        {held.geom_xml()}
      </body>
    </body>
  </worldbody>
  <equality><weld body1="target" body2="hand" solref="0.02 1"/></equality>
</mujoco>"""

    def _model_for(self, params: dict):
        m = self.model
        qpos_spring = jnp.asarray(m.qpos_spring).at[self.mount_qpos].set(params["offset"])
        friction = jnp.asarray(m.geom_friction).at[self.held_geom, 0].set(params["friction"])
        mass = jnp.asarray(m.body_mass).at[self.held_body].multiply(params["mass_scale"])
        fields = dict(qpos_spring=qpos_spring, geom_friction=friction, body_mass=mass)
        fields.update(self.task.model_fields(self, params))
        return m.replace(**fields)

    # -- reset / step ---------------------------------------------------------------------------
    def sample_params(self, rng: jax.Array) -> dict:
        k_task, k_off, k_f, k_m = jax.random.split(rng, 4)
        params = dict(self.task.sample_params(k_task))
        params.setdefault("offset", _in_hand_offset(k_off, 0.004, 0.002, 10.0))
        lo, hi = self.task.friction
        params["friction"] = jax.random.uniform(k_f, (), minval=lo, maxval=hi)
        params["mass_scale"] = jax.random.uniform(k_m, (), minval=0.7, maxval=1.3)
        return params

    def _initial_pose(self, rng: jax.Array) -> tuple[dict, jax.Array, jax.Array]:
        k_params, k_hand = jax.random.split(rng)
        params = self.sample_params(k_params)
        return (params, *self.task.initial_hand(params, k_hand))

    def initial_action(self, rng: jax.Array) -> jax.Array:
        """``reset(rng).action`` (the commanded start pose, 10,) without the scene's physics: cheap to
        compile, for centring a policy's normalisers on where the hand starts."""
        _, pos, rot = self._initial_pose(rng)
        return _pose_action(pos, rot)

    def reset(self, rng: jax.Array) -> State:
        params, pos, rot = self._initial_pose(rng)
        m = self._model_for(params)
        quat = rotations.matrix_to_quat(rot)
        d = self._data0
        qpos = jnp.asarray(d.qpos).at[:3].set(pos).at[3:7].set(quat).at[self.mount_qpos].set(params["offset"])
        d = d.replace(qpos=qpos, mocap_pos=pos[None], mocap_quat=quat[None])
        d = mjx_compat.forward(m, d)
        heights, centers = tactile_pads.rest_heights(self.profile, self.task.held, params["offset"], self.config.pad_margin)
        action = _pose_action(pos, rot)
        reading = self._sense(d, heights, centers, params, action[9], None)
        progress = self.task.init_progress(self, params)
        _, metrics, _, _ = self.task.update(self, progress, d, jnp.zeros(3), params)
        metrics = _with_solver_metrics(metrics, reading)
        false = jnp.zeros((), bool)
        return State(
            data=d, params=params, progress=progress, heights=heights, centers=centers,
            warm=WarmStart(pressure=reading.pressure, traction=reading.traction),
            obs=self._observe(m, d, reading, action), action=action, metrics=metrics,
            t=jnp.zeros((), jnp.int32), success=false, done=false, unstable=false,
        )

    def _sense(self, d, heights, centers, params, grip, warm):
        """Both pads' readings from the mount's deflection and the gripper command."""
        if not self.config.tactile:
            return _blank_reading(self.profile)
        deflection = d.qpos[self.mount_qpos] - params["offset"]
        motions = tactile_pads.pad_motions(deflection, grip * self.task.held.grip_depth, centers)
        c = self.config
        rules = dict(normal_tol=c.normal_tol, tangential_tol=c.tangential_tol, tangential_max_iter=c.tangential_max_iter, tangential_compaction=c.tangential_compaction)
        return tactile_pads.sense_pads(self.profile, heights, motions, warm, **rules)

    def _observe(self, m, d, reading, action) -> dict:
        """What a policy may see: tactile clouds and wrenches, the camera, proprioception."""
        rot = d.xmat[self.hand_body].reshape(3, 3)
        proprio = jnp.concatenate([d.xpos[self.hand_body], rotations.matrix_to_6d(rot), action[9:10]])
        return {
            "tactile_markers": reading.markers,  # (2, N, 3) mm, pad frames
            "tactile_wrench": reading.wrench,  # (2, 6) N and N mm on each sensor, pad frames
            "image": self.task.camera.render(m, d),  # (H, W) depth in [0, 1]
            "proprio": proprio,  # (10,) hand position, 6D rotation, grip: the action's layout
        }

    def step(self, state: State, action: jax.Array) -> State:
        action = sanitize_action(action, state.action)
        grip = jnp.clip(action[9], 0.0, 1.0)
        action = action.at[9].set(grip)
        m = self._model_for(state.params)
        rot = rotations.sixd_to_matrix(action[3:9])
        d = state.data.replace(mocap_pos=action[None, :3], mocap_quat=rotations.matrix_to_quat(rot)[None])

        def substep(d, _):
            d = mjx_compat.step(m, d)
            return d, mjx_compat.force_between(m, d, self.held_geom, self.surface_geoms)

        d, forces = jax.lax.scan(substep, d, None, length=self.config.substeps)
        force = forces.mean(axis=0)
        stable = jnp.isfinite(d.qpos).all() & jnp.isfinite(d.qvel).all() & (jnp.abs(d.qvel).max() < MAX_QVEL)
        unstable = state.unstable | ~stable
        d = jax.tree.map(lambda new, old: jnp.where(unstable, old, new), d, state.data)
        force = jnp.where(unstable, 0.0, force)
        reading = self._sense(d, state.heights, state.centers, state.params, grip, state.warm)
        progress, metrics, success, finished = self.task.update(self, state.progress, d, force, state.params)
        metrics = _with_solver_metrics(metrics, reading)
        t = state.t + 1
        done = state.done | unstable | finished | (t >= self.horizon)
        return State(
            data=d, params=state.params, progress=progress, heights=state.heights, centers=state.centers,
            warm=WarmStart(pressure=reading.pressure, traction=reading.traction),
            obs=self._observe(m, d, reading, action), action=action, metrics=metrics, t=t,
            success=success & ~unstable, done=done, unstable=unstable,
        )
