"""The one place that touches MJX internals (mujoco-mjx 3.17, its JAX implementation).

Per-contact data lives in ``d._impl.contact`` and the contact-force decoding in the private module
``mujoco.mjx._src.support``; a release that moves either breaks the functions here, not the scenes.
Importing ``mujoco.mjx`` also prints a warning to stdout when the optional Warp backend is missing;
it is swallowed here so that command output stays clean.
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):
    import mujoco
    from mujoco import mjx
    from mujoco.mjx._src import support as _support

IMPL = "jax"  # the pure-JAX implementation: it runs under jit and vmap on CPU and GPU alike


def put_model(model: mujoco.MjModel) -> mjx.Model:
    return mjx.put_model(model, impl=IMPL)


def make_data(model: mujoco.MjModel) -> mjx.Data:
    return mjx.make_data(model, impl=IMPL)


def contact_forces(m: mjx.Model, d: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Every contact slot of ``d``: (geoms (C, 2), world-frame force on geom 2 (C, 3), active (C,)).

    Inactive slots (no contact this step) carry zero force. The force is the one geom 1 exerts on
    geom 2 along the contact normal, which MuJoCo points from geom 1 to geom 2.
    """
    contact = d._impl.contact
    n = contact.dist.shape[0]
    if n == 0:
        return jnp.zeros((0, 2), jnp.int32), jnp.zeros((0, 3)), jnp.zeros((0,), bool)
    forces = jnp.zeros((n, 6))
    for dim in sorted(set(np.asarray(contact.dim).tolist())):
        force, index = _support.contact_force_dim(m, d, dim)
        if index.size:
            forces = forces.at[index].set(force)
    frame = contact.frame.reshape(n, 3, 3)
    world = jnp.einsum("ci,cij->cj", forces[:, :3], frame)
    active = (np.asarray(contact.efc_address) >= 0) & (contact.dist <= contact.includemargin)
    return contact.geom, jnp.where(active[:, None], world, 0.0), active


def force_between(m: mjx.Model, d: mjx.Data, geom_a: int, geoms_b) -> jax.Array:
    """Total world-frame force (3,) that geom ``geom_a`` receives from the geoms ``geoms_b``."""
    geoms, force, _ = contact_forces(m, d)
    if geoms.shape[0] == 0:
        return jnp.zeros(3)
    b = jnp.asarray(np.atleast_1d(geoms_b))
    a_is_1 = (geoms[:, 0] == geom_a) & jnp.isin(geoms[:, 1], b)
    a_is_2 = (geoms[:, 1] == geom_a) & jnp.isin(geoms[:, 0], b)
    # ``force`` acts on geom 2; geom 1 gets the opposite.
    signed = jnp.where(a_is_2[:, None], force, 0.0) - jnp.where(a_is_1[:, None], force, 0.0)
    return signed.sum(axis=0)


def ray(m: mjx.Model, d: mjx.Data, origin: jax.Array, direction: jax.Array, exclude_body: int = -1) -> jax.Array:
    """Distance along a unit ray to the first geom it hits (-1 where it hits none)."""
    dist, _ = mjx.ray(m, d, origin, direction, bodyexclude=exclude_body)
    return dist


def step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    return mjx.step(m, d)


def forward(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    return mjx.forward(m, d)
