"""The elastic contact solve: normal pressure by constrained conjugate gradients, then Coulomb tractions.

Both solves act on a grid of square cells and use the bonded-layer kernels of ``layer_green`` through
zero-padded FFT convolutions. All functions are pure and shape-static: jit and vmap them freely.

* Normal: displacement-controlled Polonsky & Keer (1999) CG. Unknown pressure ``p >= 0`` with gap
  ``g = gap0 + K_nn * p >= 0`` and ``p g = 0``, where ``gap0`` is the rigid gap (negative where the
  undeformed gel and the object overlap).
* Tangential: the stick / partial-slip problem of Cattaneo and Mindlin for the commanded rigid motion.
  In stick the surface follows the object, ``K_tt * tau + K_tn * p = w``; everywhere
  ``|tau| <= mu p``. It is the minimum of a convex quadratic over per-cell discs, solved by FISTA
  (accelerated projected gradient) with adaptive restart. Loading is taken as proportional (no
  memory of earlier frames), and the normal problem ignores the tangential tractions' small normal
  effect (Goodman's approximation), as most tactile simulators do.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from flax import struct

from fgcltp_jax.sensor import layer_green
from fgcltp_jax.sensor.profiles import SensorProfile


@struct.dataclass
class Kernels:
    """Spectra of the (2 ny, 2 nx) zero-padded convolution kernels of one profile (see layer_green)."""

    xx: jax.Array
    xy: jax.Array
    yy: jax.Array
    nn: jax.Array
    xn: jax.Array
    yn: jax.Array
    lipschitz_t: float = struct.field(pytree_node=False)
    lipschitz_n: float = struct.field(pytree_node=False)


def kernels_for(profile: SensorProfile) -> Kernels:
    """The profile's kernels as complex64 arrays (the numpy build is cached per geometry)."""
    ny, nx = profile.grid
    k = layer_green.grid_kernels(ny, nx, profile.cell_size, profile.thickness, profile.young, profile.poisson)
    arrays = {f.name: jnp.asarray(getattr(k, f.name), jnp.complex64) for f in dataclasses.fields(k) if f.name not in ("lipschitz_t", "lipschitz_n")}
    return Kernels(**arrays, lipschitz_t=k.lipschitz_t, lipschitz_n=k.lipschitz_n)


def _spectrum(field: jax.Array) -> jax.Array:
    ny, nx = field.shape
    return jnp.fft.rfft2(field, s=(2 * ny, 2 * nx))


def _back(spectrum: jax.Array, shape: tuple[int, int]) -> jax.Array:
    ny, nx = shape
    return jnp.fft.irfft2(spectrum, s=(2 * ny, 2 * nx))[:ny, :nx]


def convolve(kernel: jax.Array, field: jax.Array) -> jax.Array:
    """Linear (non-periodic) convolution of a (ny, nx) field with a padded kernel spectrum."""
    return _back(kernel * _spectrum(field), field.shape)


def tangential_displacement(k: Kernels, tau: jax.Array, pressure: jax.Array) -> jax.Array:
    """(ny, nx, 2) in-plane surface displacement from tractions ``tau`` (ny, nx, 2) and pressure."""
    sx, sy, sp = _spectrum(tau[..., 0]), _spectrum(tau[..., 1]), _spectrum(pressure)
    shape = pressure.shape
    ux = _back(k.xx * sx + k.xy * sy + k.xn * sp, shape)
    uy = _back(k.xy * sx + k.yy * sy + k.yn * sp, shape)
    return jnp.stack([ux, uy], axis=-1)


@struct.dataclass
class NormalSolution:
    pressure: jax.Array  # (ny, nx) MPa
    indentation: jax.Array  # (ny, nx) mm, surface displacement into the gel
    iterations: jax.Array
    residual: jax.Array  # max complementarity violation, mm


def solve_normal(
    k: Kernels, gap0: jax.Array, *, init: jax.Array | None = None, tol: float = 1e-4, max_iter: int = 200
) -> NormalSolution:
    """Polonsky-Keer CG for a rigid punch at a fixed approach; ``gap0`` in mm, (ny, nx).

    ``init``: a starting pressure (e.g. the previous frame's); by default the pressure that would
    close each overlap on its own cell.
    """
    kernel = k.nn
    p0 = jnp.maximum(-gap0, 0.0) / k.lipschitz_n
    if init is not None:
        # Keep the warm start only where the object still overlaps; elsewhere use the local guess.
        p0 = jnp.where(gap0 < 0, jnp.maximum(init, p0), 0.0)

    def body(state):
        p, t, g_norm_old, reset, it, _ = state
        g = convolve(kernel, p) + gap0
        active = p > 0
        g_a = jnp.where(active, g, 0.0)
        g_norm = jnp.sum(g_a * g_a)
        beta = jnp.where(reset | (g_norm_old <= 0), 0.0, g_norm / jnp.maximum(g_norm_old, 1e-30))
        t = jnp.where(active, g + beta * t, 0.0)
        r = convolve(kernel, t)
        denom = jnp.sum(jnp.where(active, r * t, 0.0))
        step = jnp.where(denom > 0, jnp.sum(g_a * t) / jnp.where(denom > 0, denom, 1.0), 0.0)
        p_new = jnp.maximum(p - step * t, 0.0)
        overlap = (~active) & (g < 0)  # touching but carrying no load: let pressure in
        p_new = jnp.where(overlap, p_new - step * g, p_new)
        change = jnp.sum(jnp.abs(p_new - p)) / jnp.maximum(jnp.sum(p_new), 1e-30)
        return p_new, t, g_norm, jnp.any(overlap), it + 1, change

    def cond(state):
        *_, it, change = state
        return (it < max_iter) & (change > tol)

    init = (p0, jnp.zeros_like(gap0), jnp.asarray(0.0, gap0.dtype), jnp.asarray(True), jnp.asarray(0), jnp.asarray(jnp.inf, gap0.dtype))
    p, _, _, _, iterations, _ = jax.lax.while_loop(cond, body, init)
    indentation = convolve(kernel, p)
    gap = indentation + gap0
    residual = jnp.maximum(jnp.max(jnp.where(p > 0, jnp.abs(gap), 0.0)), jnp.max(jnp.maximum(-gap, 0.0)))
    return NormalSolution(pressure=p, indentation=indentation, iterations=iterations, residual=residual)


@struct.dataclass
class TangentialSolution:
    traction: jax.Array  # (ny, nx, 2) MPa, exerted by the object on the gel
    displacement: jax.Array  # (ny, nx, 2) mm, in-plane surface displacement (tractions and bulge)
    stick: jax.Array  # (ny, nx) bool: in contact and below the Coulomb limit
    iterations: jax.Array


def _project(tau: jax.Array, limit: jax.Array) -> jax.Array:
    norm = jnp.sqrt(jnp.sum(tau * tau, axis=-1) + 1e-30)
    return tau * (jnp.minimum(norm, limit) / norm)[..., None]


def _fista(k: Kernels, tol: float, problem, state, max_iter: int):
    """FISTA iterations on one tangential problem ``(limit, rhs)`` from ``state`` = (tau, y, momentum,
    iterations so far, last change), until ``tol`` or ``max_iter`` iterations in all."""
    limit, rhs = problem
    step = 1.0 / k.lipschitz_t
    shape = limit.shape

    def apply_tt(tau):
        sx, sy = _spectrum(tau[..., 0]), _spectrum(tau[..., 1])
        return jnp.stack([_back(k.xx * sx + k.xy * sy, shape), _back(k.xy * sx + k.yy * sy, shape)], axis=-1)

    def body(state):
        tau, y, momentum, it, _ = state
        grad = apply_tt(y) - rhs
        tau_new = _project(y - step * grad, limit)
        # Adaptive restart (O'Donoghue & Candes): drop the momentum when it points uphill.
        uphill = jnp.sum(grad * (tau_new - tau)) > 0
        momentum = jnp.where(uphill, 1.0, momentum)
        momentum_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * momentum**2))
        y_new = tau_new + ((momentum - 1.0) / momentum_new) * (tau_new - tau)
        scale = jnp.maximum(jnp.max(limit), 1e-30)
        change = jnp.max(jnp.abs(tau_new - tau)) / scale
        return tau_new, y_new, momentum_new, it + 1, change

    def cond(state):
        *_, it, change = state
        return (it < max_iter) & (change > tol)

    return jax.lax.while_loop(cond, body, state)


def _compacting_iterate(run, compaction: tuple[int, float], max_iter: int, tol: float):
    """``run`` (problem, state, max_iter) -> state, as a function that runs a vmapped batch in two
    passes: every solve up to ``first`` iterations, then only the unfinished ones (gathered into a
    pool of ``share`` of the batch, iterated up to ``max_iter``, scattered back). When more are
    unfinished than the pool holds, all of them carry on instead. Either way each solve ends as the
    plain solve would (to float rounding); what changes is that a batch whose slow solves are few no
    longer iterates all of its solves until the slowest stops.

    Written with ``custom_vmap``: unbatched it is ``run``; under one vmap the rule flattens the batch
    and compacts it; under nested vmaps (pads inside worlds) the rule's own call is batched again
    and flattens the outer axis into the same pool.
    """
    first, share = compaction
    if not (first >= 1 and 0.0 < share <= 1.0):
        raise ValueError(f"compaction needs first >= 1 and 0 < share <= 1, got {compaction}")

    def compact(problem, state):  # leading axis: the pooled solves
        n = jax.tree.leaves(state)[0].shape[0]
        state = jax.vmap(lambda p, s: run(p, s, min(first, max_iter)))(problem, state)
        capacity = min(n, max(1, math.ceil(share * n)))
        _, _, _, it, change = state
        unfinished = (it < max_iter) & (change > tol)

        def pool(state):
            _, pick = jax.lax.top_k(jnp.where(unfinished, change, -jnp.inf), capacity)
            sub_problem, sub_state = jax.tree.map(lambda x: x[pick], (problem, state))
            sub_state = jax.vmap(lambda p, s: run(p, s, max_iter))(sub_problem, sub_state)
            # Picked solves that had already stopped leave their loop at once and come back unchanged.
            return jax.tree.map(lambda x, y: x.at[pick].set(y), state, sub_state)

        def everyone(state):
            return jax.vmap(lambda p, s: run(p, s, max_iter))(problem, state)

        # More unfinished solves than the pool holds (the batch moving in step, e.g. every world's
        # first grasp): all carry on, as plain vmapped solves would. So the answers are the plain
        # solves' whatever the batch does; only the time differs.
        return jax.lax.cond(jnp.sum(unfinished) > capacity, everyone, pool, state)

    pooled = jax.custom_batching.custom_vmap(compact)

    @pooled.def_vmap
    def _pool_rule(axis_size, in_batched, problem, state):
        problem, state = _broadcast_batched(axis_size, tuple(in_batched), (problem, state))
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), (problem, state))
        out = pooled(*flat)
        return jax.tree.map(lambda x: x.reshape((axis_size, -1) + x.shape[1:]), out), jax.tree.map(lambda _: True, out)

    single = jax.custom_batching.custom_vmap(lambda problem, state: run(problem, state, max_iter))

    @single.def_vmap
    def _single_rule(axis_size, in_batched, problem, state):
        problem, state = _broadcast_batched(axis_size, tuple(in_batched), (problem, state))
        out = pooled(problem, state)
        return out, jax.tree.map(lambda _: True, out)

    return single


def _broadcast_batched(axis_size: int, in_batched, tree):
    """Give every leaf of ``tree`` a leading axis of ``axis_size`` (custom_vmap passes unbatched leaves bare)."""
    return jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), tree, in_batched)


def solve_tangential(
    k: Kernels,
    pressure: jax.Array,
    target: jax.Array,
    friction: float,
    *,
    init: jax.Array | None = None,
    tol: float = 3e-4,
    max_iter: int = 300,
    compaction: tuple[int, float] | None = None,
) -> TangentialSolution:
    """Coulomb tractions for a rigid in-plane motion ``target`` (ny, nx, 2) mm of the object surface.

    ``tol`` bounds the last step's traction change relative to the largest Coulomb limit. Against a
    solve to 1e-6, the default leaves surface-displacement errors of 1 um (median) and 7 um (worst) on
    the benchmark's mix of touches: at the level of real marker-tracking noise. ``init`` is a starting
    traction (the previous frame's, projected onto the new Coulomb discs); by default zero, which beat a
    full-slip or a local start in iteration count on that mix.

    ``compaction = (first, share)`` changes only how a *vmapped* batch of solves is run (see
    ``_compacting_iterate``), not its answers: all solves take at most ``first`` iterations
    together, then the unfinished ones carry on alone (in a pool of ``share`` of the batch) up to
    ``max_iter``. A vmapped while-loop otherwise iterates every solve until the slowest stops.
    Forward only: the pooled path has no derivative rule (the scenes use it; nothing differentiates
    them).
    """
    limit = friction * pressure
    contact = pressure > 0
    bulge = tangential_displacement(k, jnp.zeros_like(target), pressure)
    rhs = jnp.where(contact[..., None], target - bulge, 0.0)
    start = jnp.zeros_like(target) if init is None else _project(init, limit)
    state = (start, start, jnp.asarray(1.0, pressure.dtype), jnp.asarray(0), jnp.asarray(jnp.inf, pressure.dtype))
    run = functools.partial(_fista, k, tol)
    if compaction is None:
        state = run((limit, rhs), state, max_iter)
    else:
        state = _compacting_iterate(run, compaction, max_iter, tol)((limit, rhs), state)
    tau, _, _, iterations, _ = state
    displacement = tangential_displacement(k, tau, pressure)
    stick = contact & (jnp.linalg.norm(tau, axis=-1) < 0.999 * limit)
    return TangentialSolution(traction=tau, displacement=displacement, stick=stick, iterations=iterations)

