"""Batched evaluation: any policy over B worlds, in one jitted ``lax.scan`` or stepped from the host.

A policy is two pure functions of one world, vmapped here: ``init(state) -> carry`` and
``act(carry, obs, state, rng) -> (carry, action)``; ``state`` is passed for privileged experts only.
A learned policy is batched instead (:class:`BatchedPolicy`): ``init_batch(obs) -> carry`` and
``act_batch(carry, obs, t, keys) -> (carry, actions)`` see all B worlds at once and no ``state``, so
nothing privileged, and ``t`` is the scan's unbatched step: a policy that replans every E steps can
branch on it with ``lax.cond``, which under ``vmap`` (a batched predicate) would run both branches,
the model every step. A policy that is a pytree (a ``flax.struct.dataclass``) enters the jitted
rollout as an argument, so its weights are inputs, not constants, and one compiled program serves
every checkpoint of a shape. Worlds that are done (success held, horizon reached, unstable) are
frozen: their state and carry (leading axis B) stop changing, so one scan of the horizon serves
episodes of every length.

Two loops run the same steps in the same order. The scan compiles scene and policy into one program:
the faster on an accelerator, the default there. The host loop calls one compiled scene step per (scene,
batch size), which every policy shares, and the policy's own small programs, once per control step: on a
CPU, where compiling the scene is most of a short evaluation, the default there (``host_loop_default``).

A policy's invalid actions (a NaN or inf entry, a degenerate 6D rotation: ``base.action_valid``) are
held by the scene (``base.sanitize_action``) and counted per episode; an episode with any is flagged
and never counts as a success, so a policy that emits NaN cannot look healthy.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.envs.base import State, TactileEnv, action_valid


class Policy(Protocol):
    def init(self, state: State) -> Any: ...

    def act(self, carry: Any, obs: dict, state: State, rng: jax.Array) -> tuple[Any, jax.Array]: ...


class BatchedPolicy(Protocol):
    def init_batch(self, obs: dict) -> Any: ...

    def act_batch(self, carry: Any, obs: dict, t: jax.Array, keys: jax.Array) -> tuple[Any, jax.Array]: ...


def is_batched(policy) -> bool:
    return hasattr(policy, "act_batch") and hasattr(policy, "init_batch")


def _is_pytree(policy) -> bool:
    """True when ``policy`` flattens to arrays (a registered pytree), not to itself."""
    leaves = jax.tree.leaves(policy)
    return not (len(leaves) == 1 and leaves[0] is policy) and all(isinstance(x, (jax.Array, np.ndarray)) for x in leaves)


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % by default); (0, 1) for no trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _freeze(done, old, new):
    return jax.tree.map(lambda o, n: jnp.where(done.reshape(done.shape + (1,) * (n.ndim - done.ndim)), o, n), old, new)


def rollout(env: TactileEnv, policy: Policy, keys: jax.Array, horizon: int | None = None, record: bool = False):
    """Run ``policy`` from ``env.reset(key)`` for each key (B,). Returns the final states and, with
    ``record``, per-step (T, B, ...) observations before each action, the actions, whether each was
    valid, the done mask and the metrics after each step (a jitted caller that keeps only part of the
    trace pays for no more)."""
    states, trace, _ = _run(env, policy, keys, horizon, record)
    return states, trace


def _split_keys(keys: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(reset keys, action keys) of each world's key."""
    reset_keys, act_keys = jax.vmap(lambda k: jnp.stack(jax.random.split(k)))(keys).transpose(1, 0)
    return reset_keys, act_keys


def _policy_start(policy, states: State):
    return policy.init_batch(states.obs) if is_batched(policy) else jax.vmap(policy.init)(states)


def _policy_step(policy, states: State, carry, t: jax.Array, act_keys: jax.Array):
    """The actions at step ``t`` and the policy's next carry, held where a world is done."""
    keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(act_keys)
    if is_batched(policy):
        new_carry, actions = policy.act_batch(carry, states.obs, t, keys)
    else:
        new_carry, actions = jax.vmap(policy.act)(carry, states.obs, states, keys)
    return _freeze(states.done, carry, new_carry), actions


def _scene_step(env: TactileEnv, states: State, actions: jax.Array, invalid: jax.Array, record: bool):
    """The worlds after ``actions`` (done ones held), the invalid-action counts, and with ``record`` the step's record."""
    new = jax.vmap(env.step)(states, actions)
    valid = jax.vmap(action_valid)(actions)
    invalid = invalid + (~states.done & ~valid).astype(jnp.int32)
    out = None
    if record:
        out = {
            "obs": states.obs, "action": actions, "valid_action": valid, "active": ~states.done,
            "force": states.metrics["force"], "qpos": states.data.qpos, "metrics": new.metrics,
        }
    return _freeze(states.done, states, new), invalid, out


def _run(env: TactileEnv, policy: Policy, keys: jax.Array, horizon: int | None, record: bool):
    """``rollout``, and the invalid actions each world received while its episode ran (B,) int32."""
    horizon = env.horizon if horizon is None else horizon
    reset_keys, act_keys = _split_keys(keys)
    states = jax.vmap(env.reset)(reset_keys)
    carry = _policy_start(policy, states)

    def body(c, t):
        states, carry, invalid = c
        carry, actions = _policy_step(policy, states, carry, t, act_keys)
        states, invalid, out = _scene_step(env, states, actions, invalid, record)
        return (states, carry, invalid), out

    invalid = jnp.zeros(keys.shape[0], jnp.int32)
    (states, _, invalid), trace = jax.lax.scan(body, (states, carry, invalid), jnp.arange(horizon))
    return states, trace, invalid


class _PolicyPrograms:
    """``fun(policy, *args)`` jitted two ways: with a pytree policy as an argument (its weights are
    inputs: one compile per shape), or with a hashable policy static (part of the program);
    ``static``: the static positions of ``fun``'s arguments after the policy."""

    def __init__(self, fun, static: tuple = ()):
        self.fun, self.static = fun, static
        self.policy_input = jax.jit(fun, static_argnums=static)
        self.policy_static = jax.jit(fun, static_argnums=(0, *static))


def _bind(programs: _PolicyPrograms, policy):
    """``programs.fun`` with ``policy`` bound, jitted: a pytree policy as an input, a hashable one static
    (jax.jit's own cache keeps those programs), any other (unhashable, not a pytree) jitted here, so a
    caller that steps it binds it once."""
    if _is_pytree(policy):
        return functools.partial(programs.policy_input, policy)
    try:
        hash(policy)
    except TypeError:
        return jax.jit(functools.partial(programs.fun, policy), static_argnums=tuple(i - 1 for i in programs.static))
    return functools.partial(programs.policy_static, policy)


def _final_scan(policy, env: TactileEnv, keys: jax.Array, horizon: int | None):
    """The scan's final states and invalid-action counts."""
    states, _, invalid = _run(env, policy, keys, horizon, False)
    return states, invalid


def _recorded_scan(policy, env: TactileEnv, keys: jax.Array, horizon: int | None):
    return _run(env, policy, keys, horizon, True)


def _scene_reset(env: TactileEnv, keys: jax.Array):
    reset_keys, act_keys = _split_keys(keys)
    return jax.vmap(env.reset)(reset_keys), act_keys


# The scan: scene and policy as one program per (scene, policy structure, batch size). The host loop: one
# scene program per (scene, batch size, recorded or not) that every policy shares, and each policy's own.
_final_scan_jit = _PolicyPrograms(_final_scan, static=(1, 3))
_recorded_scan_jit = _PolicyPrograms(_recorded_scan, static=(1, 3))
_scene_reset_jit = jax.jit(_scene_reset, static_argnums=0)
_scene_advance = jax.jit(_scene_step, static_argnums=(0, 4))
_policy_start_jit = _PolicyPrograms(_policy_start)
_policy_step_jit = _PolicyPrograms(_policy_step)


def _host_run(env: TactileEnv, policy, keys: jax.Array, horizon: int | None, record: bool):
    """``_run`` stepped from Python over the jitted scene and policy programs: the same steps in the same
    order, with the trace (on the host) stacked from each step's record."""
    horizon = env.horizon if horizon is None else horizon
    if horizon < 1:
        raise ValueError(f"a rollout needs a horizon of at least one step, got {horizon}")
    # Every input committed to the worlds' one device, so that each step's programs see the same input
    # shardings as the first's (weights restored onto a mesh would give the policy's outputs that mesh's
    # sharding, and an uncommitted first step a second lowering): one compile of each program.
    device = next(iter(keys.devices()))
    keys = jax.device_put(keys, device)
    if _is_pytree(policy):
        policy = jax.device_put(policy, device)
    start, act = _bind(_policy_start_jit, policy), _bind(_policy_step_jit, policy)
    states, act_keys = _scene_reset_jit(env, keys)
    carry = jax.device_put(start(states), device)  # a constant comes out uncommitted
    invalid = jax.device_put(jnp.zeros(keys.shape[0], jnp.int32), device)
    steps = []
    for t in range(horizon):
        carry, actions = act(states, carry, np.int32(t), act_keys)
        states, invalid, out = _scene_advance(env, states, actions, invalid, record)
        if record:
            steps.append(out)
    trace = jax.tree.map(lambda *x: np.stack(x), *jax.device_get(steps)) if record else None
    return states, trace, invalid


def host_loop_default() -> bool:
    """Whether rollouts step from the host by default: on a CPU, where compiling is most of a short
    evaluation and one compiled scene then serves every policy; elsewhere the scan, one program."""
    return jax.default_backend() == "cpu"


def _rolled(env: TactileEnv, policy, keys: jax.Array, horizon: int | None, record: bool, jit: bool = True,
            host_loop: bool | None = None):
    """(final states, trace or None, invalid counts) by the chosen loop."""
    if not jit:
        return _run(env, policy, keys, horizon, record)
    if host_loop_default() if host_loop is None else host_loop:
        return _host_run(env, policy, keys, horizon, record)
    if record:
        return _bind(_recorded_scan_jit, policy)(env, keys, horizon)
    states, invalid = _bind(_final_scan_jit, policy)(env, keys, horizon)
    return states, None, invalid


def recorded_rollout(env: TactileEnv, policy, keys: jax.Array, horizon: int | None = None, host_loop: bool | None = None):
    """``rollout(..., record=True)`` jitted, with the invalid-action counts: (final states, trace, invalid (B,)).

    ``host_loop`` (default :func:`host_loop_default`): step one compiled scene program and the policy's
    programs from Python, so that every policy on a scene, at one batch size, shares the scene's compile;
    or (False) run the scan, scene and policy compiled as one program (one per scene, policy structure and
    batch size; the faster on an accelerator). Demonstration collection (``envs.demos``) and
    ``evaluate(paths=True)`` both run the recorded program, so in the scan too a reference row evaluated at
    the demonstrations' batch size compiles nothing new."""
    return _rolled(env, policy, keys, horizon, True, host_loop=host_loop)


@dataclasses.dataclass
class Evaluation:
    task: str
    seeds: list[int]
    success: np.ndarray  # (B,) bool; neither unstable nor flagged
    unstable: np.ndarray  # (B,) bool; unstable episodes count as failures
    steps: np.ndarray  # (B,) control steps taken
    metrics: dict  # final per-episode task metrics, (B, ...)
    invalid_actions: np.ndarray  # (B,) int: actions the scene had to hold (NaN, inf, degenerate rotation)
    paths: tuple[np.ndarray, np.ndarray] | None = None  # with ``paths=True``: hand positions (T, B, 3) m, active (T, B)

    @property
    def flagged(self) -> np.ndarray:
        """(B,) bool: the policy emitted an invalid action; such an episode counts as a failure."""
        return self.invalid_actions > 0

    @property
    def flagged_seeds(self) -> list[int]:
        return [s for s, f in zip(self.seeds, self.flagged) if f]

    @property
    def success_rate(self) -> float:
        return float(self.success.mean()) if self.success.size else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(int(self.success.sum()), int(self.success.size))

    @property
    def unstable_seeds(self) -> list[int]:
        return [s for s, u in zip(self.seeds, self.unstable) if u]

    def summary(self) -> dict:
        lo, hi = self.interval
        scalars = {k: float(np.mean(v)) for k, v in self.metrics.items() if np.ndim(v) == 1}
        return {
            "task": self.task, "episodes": len(self.seeds), "success_rate": self.success_rate,
            "wilson_95": [lo, hi], "unstable_seeds": self.unstable_seeds, "mean_steps": float(self.steps.mean()),
            "invalid_actions": int(self.invalid_actions.sum()), "flagged_seeds": self.flagged_seeds,
            "mean_metrics": scalars,
        }


def evaluate(env: TactileEnv, policy: Policy | BatchedPolicy, seeds: Sequence[int], horizon: int | None = None,
             jit: bool = True, paths: bool = False, host_loop: bool | None = None) -> Evaluation:
    """Success and metrics of ``policy`` on the episodes of ``seeds`` (one world each, all at once);
    ``paths`` keeps the hand's trajectory too (``render.trajectory_plot``'s input), read from the
    recorded rollout (``recorded_rollout``, the program demonstrations are collected with);
    ``host_loop``: the loop, as there (default: stepped from the host on a CPU, the scan elsewhere)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate needs at least one seed")
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
    states, trace, invalid = _rolled(env, policy, keys, horizon, paths, jit, host_loop)
    trace = None if trace is None else (trace["obs"]["proprio"][..., :3], trace["active"])
    unstable, invalid = np.asarray(states.unstable), np.asarray(invalid)
    return Evaluation(
        task=env.task.name, seeds=seeds, success=np.asarray(states.success) & ~unstable & (invalid == 0), unstable=unstable,
        steps=np.asarray(states.t), metrics={k: np.asarray(v) for k, v in states.metrics.items()}, invalid_actions=invalid,
        paths=None if trace is None else (np.asarray(trace[0]), np.asarray(trace[1])),
    )
