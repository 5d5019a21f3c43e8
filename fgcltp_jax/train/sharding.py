"""Data parallelism over a device mesh, and training seeds side by side: the same code on 1 or N devices,
on one or several hosts.

One seed: a 1-D mesh ``(data,)``; the batch is split along ``data``, parameters and optimizer state are
replicated, and XLA inserts the gradient all-reduce. Several seeds (a vmapped run, ``train.seeds``): a
2-D mesh ``(seed, data)``; every array of the state has a leading seed axis split along ``seed``, and the
batch ``(seeds, B, ...)`` along both. With S seeds on D devices the ``seed`` axis has D devices when S is
a multiple of D (each holds S / D seeds), else S when D is a multiple of S (each seed's batch split over
D / S devices); other counts are refused. For several hosts call ``initialize_distributed`` first (each
process then feeds its own slice of the global batch).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA = "data"
SEED = "seed"


def make_mesh(devices=None, seeds: int = 1) -> Mesh:
    """The mesh of a run of ``seeds`` seeds over ``devices`` (default: all)."""
    devices = np.asarray(devices if devices is not None else jax.devices())
    if seeds == 1:
        return Mesh(devices, (DATA,))
    n = devices.size
    if seeds % n == 0:
        shape = (n, 1)
    elif n % seeds == 0:
        shape = (seeds, n // seeds)
    else:
        raise ValueError(f"{seeds} seeds do not split over {n} devices: use a seed count that divides {n} or is a multiple of it")
    if jax.process_count() > 1:
        raise ValueError("several seeds in one run are not supported across hosts: run one seed a host, or one host")
    return Mesh(devices.reshape(shape), (SEED, DATA))


def has_seeds(mesh: Mesh) -> bool:
    return SEED in mesh.axis_names


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Where a batch goes: split along ``data`` (and along ``seed`` on its leading axis, where there is one)."""
    return NamedSharding(mesh, P(SEED, DATA) if has_seeds(mesh) else P(DATA))


def state_sharding(mesh: Mesh) -> NamedSharding:
    """Where the train state goes: replicated, or split along its leading seed axis."""
    return NamedSharding(mesh, P(SEED) if has_seeds(mesh) else P())


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Place a host batch (this process's part of the global batch) on the mesh (``data_sharding``)."""
    sharding = data_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    n = mesh.shape[DATA]
    if batch_size % n:
        raise ValueError(f"batch size {batch_size} does not split over {n} devices; use a multiple of {n}")


def initialize_distributed(coordinator_address: str | None, num_processes: int | None, process_id: int | None) -> None:
    """``jax.distributed.initialize`` when a coordinator is given (multi-host); a no-op otherwise."""
    if coordinator_address:
        jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id)
