"""Contact3D-Sim dataset generation: objects x touches -> sensor readings + labels -> a sharded store.

Shard ``i`` is a pure function of (config, i): touch ``t`` of it draws from a numpy generator seeded by
``(seed, i, t)`` and the JAX stages are deterministic, so a killed run resumes without losing or
duplicating samples, and the same seed gives the same bytes, however many planner processes ran. A sample is one frame; the frames of one touch share a touch id and a
split, so no touch straddles train and test.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import multiprocessing
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data.host_worker import init_host_worker
from fgcltp_jax.data import labels as label_rules
from fgcltp_jax.data import store, vocab
from fgcltp_jax.data.touches import PRIMITIVES, TouchConfig, plan_touch
from fgcltp_jax.objects.library import TactileObject, build_library
from fgcltp_jax.sensor import heightfield, model, real_proxy
from fgcltp_jax.sensor.profiles import SensorProfile, get_profile

GENERATOR_VERSION = 1


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    profile: str = "gelstereo2"
    """Sensor profile name."""
    num_samples: int = 100_000
    """Frames in all (the last shard is cut to fit)."""
    touches_per_shard: int = 64
    seed: int = 0
    test_fraction: float = 0.1
    """Share of touches (or of objects, with split_by_object) in the test split."""
    split_by_object: bool = False
    """Hold out whole objects instead of touches."""
    mesh_folder: str | None = None
    """A folder of STL/OBJ/PLY meshes to touch instead of the built-in library."""
    real_proxy: bool = False
    """Store the real-proxy perturbation of every reading (markers lost as NaN, noise, stiffening,
    calibration and lighting errors; ``sensor.real_proxy``) instead of the clean one. Labels stay those
    of the clean reading, and the same seed gives the same touches as the clean dataset."""
    touch: TouchConfig = TouchConfig()

    def __post_init__(self):
        if self.num_samples < 1 or self.touches_per_shard < 1:
            raise ValueError("num_samples and touches_per_shard must be >= 1")
        if not 0 <= self.test_fraction < 1:
            raise ValueError(f"test_fraction must lie in [0, 1), got {self.test_fraction}")

    @property
    def samples_per_shard(self) -> int:
        return self.touches_per_shard * self.touch.frames

    @property
    def num_shards(self) -> int:
        return math.ceil(self.num_samples / self.samples_per_shard)


@functools.lru_cache(maxsize=4)
def _load_folder(folder: str) -> tuple[TactileObject, ...]:
    from fgcltp_jax.objects.mesh_loader import load_mesh_folder

    return load_mesh_folder(folder)


def load_objects(config: GeneratorConfig) -> tuple[TactileObject, ...]:
    return build_library() if config.mesh_folder is None else _load_folder(config.mesh_folder)


def test_objects(config: GeneratorConfig, num_objects: int) -> np.ndarray:
    """Indices of the held-out objects (empty unless split_by_object)."""
    if not config.split_by_object or config.test_fraction == 0:
        return np.zeros(0, np.int64)
    count = max(1, round(config.test_fraction * num_objects))
    return np.sort(np.random.default_rng([config.seed, 2**31 - 1]).choice(num_objects, count, replace=False))


def fields(profile: SensorProfile) -> list[store.FieldSpec]:
    ny, nx = profile.grid
    h, w = profile.image_size
    n = profile.num_markers
    F = store.FieldSpec
    return [
        F("markers", (n, 3), "float32"),
        F("image", (h, w, 3), "uint8"),
        F("depth_map", (ny, nx), "float16"),
        F("contact_mask", (ny, nx), "bool"),
        F("wrench", (6,), "float32"),
        F("depth", (), "float32"),
        F("area", (), "float32"),
        F("position_px", (2,), "float32"),
        F("position_region", (), "int8"),
        F("position_valid", (), "bool"),
        F("axis_deg", (), "float32"),
        F("axis_ratio", (), "float32"),
        F("axis_valid", (), "bool"),
        F("slide_deg", (), "float32"),
        F("slide_mm", (), "float32"),
        F("slide_valid", (), "bool"),
        F("twist_rad", (), "float32"),
        F("twist_sign", (), "int8"),
        F("twist_valid", (), "bool"),
        F("shape", (), "int16"),
        F("texture", (), "int16"),
        F("texture_valid", (), "bool"),
        F("object", (), "int16"),
        F("touch", (), "int32"),
        F("frame", (), "int8"),
        F("primitive", (), "int8"),
        F("split", (), "int8"),
        F("motion_depth", (), "float32"),
        F("motion_slide", (2,), "float32"),
        F("motion_twist", (), "float32"),
    ]


@functools.lru_cache(maxsize=8)
def _simulate_fn(profile: SensorProfile, margin: int, proxy: bool = False):
    """Jitted: surface points of B touches + their (B, T) motions -> readings and labels, (B, T, ...)."""

    def one_touch(points, motions):
        height = heightfield.splat(profile, points, jnp.ones(points.shape[0], bool), margin)
        readings = jax.vmap(lambda m: model.sense(profile, height, m))(motions)
        labels = jax.vmap(lambda r: label_rules.compute(profile, r.marker_displacement, r.contact_mask, r.wrench))(readings)
        return readings, labels

    def perturbed(readings, keys):
        seen = jax.vmap(lambda r, k: real_proxy.perturb(profile, r, k))(readings, keys)
        return readings.replace(markers=seen.markers, image=seen.image, wrench=seen.wrench)

    def run(points, motions, keys=None):
        # As many touches per vectorised chunk as the sensor's default chunk has frames.
        chunk = model.default_chunk()
        touches = None if chunk is None else max(1, chunk // motions.depth.shape[1])
        readings, labels = model.chunked(lambda pm: one_touch(*pm), (points, motions), touches)
        if proxy:
            readings = jax.vmap(perturbed)(readings, keys)
        return readings, labels

    return jax.jit(run)


def _plan(config: GeneratorConfig, shard: int, touch: int):
    """Touch ``touch`` of shard ``shard``: (object id, plan, split), from its own seeded generator."""
    objects = load_objects(config)
    rng = np.random.default_rng([config.seed, shard, touch])
    obj_id = int(rng.integers(len(objects)))
    plan = plan_touch(objects[obj_id], get_profile(config.profile), config.touch, rng)
    if config.split_by_object:
        is_test = obj_id in set(test_objects(config, len(objects)).tolist())
    else:
        is_test = rng.uniform() < config.test_fraction
    return obj_id, plan, int(is_test)


def _shard_size(config: GeneratorConfig, index: int) -> tuple[int, int]:
    """(frames, touches) of shard ``index`` (the last shard may be short)."""
    count = min(config.samples_per_shard, config.num_samples - index * config.samples_per_shard)
    return count, math.ceil(count / config.touch.frames)


def _submit_plans(config: GeneratorConfig, index: int, pool: concurrent.futures.Executor | None):
    """The plans of shard ``index``: computed here without a pool; with one, submitted at once (so
    the work starts now) and returned as an iterator over the results in touch order."""
    touches = _shard_size(config, index)[1]
    if pool is None:
        return [_plan(config, index, t) for t in range(touches)]
    return pool.map(functools.partial(_plan, config, index), range(touches), chunksize=8)


def make_shard(
    config: GeneratorConfig,
    objects: tuple[TactileObject, ...],
    index: int,
    pool: concurrent.futures.Executor | None = None,
    planned=None,
) -> dict[str, np.ndarray]:
    """Shard ``index``: its touches, simulated and labelled, flattened to one row per frame. ``pool``
    (a process pool) plans the touches in parallel: the result is the same without it. ``planned``:
    this shard's plans already submitted (``_submit_plans``), so planning overlaps other work."""
    profile = get_profile(config.profile)
    frames = config.touch.frames
    count, touches = _shard_size(config, index)
    planned = list(_submit_plans(config, index, pool) if planned is None else planned)
    object_ids = [p[0] for p in planned]
    plans = [p[1] for p in planned]
    splits = [p[2] for p in planned]
    points = np.stack([p.points for p in plans])
    motions = jax.tree.map(lambda *x: jnp.stack(x), *[p.motion for p in plans])
    simulate = _simulate_fn(profile, config.touch.margin_cells(profile), config.real_proxy)
    # The proxy's noise has its own seed stream, apart from the touches'.
    keys = jax.random.split(jax.random.fold_in(jax.random.key(config.seed ^ 0x5EA1), index), touches * frames).reshape(touches, frames)
    readings, labels = simulate(jnp.asarray(points), motions, keys)

    def flat(x):
        x = np.asarray(x)
        return x.reshape((-1,) + x.shape[2:])[:count]

    def per_touch(values):
        return np.repeat(np.asarray(values), frames)[:count]

    label_names = [f.name for f in dataclasses.fields(labels) if f.name != "wrench"]
    raw = {
        "markers": flat(readings.markers),
        "image": np.round(flat(readings.image) * 255.0),
        "depth_map": flat(readings.depth_map),
        "contact_mask": flat(readings.contact_mask),
        "wrench": flat(readings.wrench),
        **{name: flat(getattr(labels, name)) for name in label_names},
        "shape": per_touch([vocab.class_index(vocab.SHAPE_CLASSES, objects[i].shape_class) for i in object_ids]),
        "texture": per_touch([vocab.class_index(vocab.TEXTURE_CLASSES, objects[i].texture_class) for i in object_ids]),
        "texture_valid": per_touch([label_rules.texture_resolvable(profile, objects[i].texture) for i in object_ids]),
        "object": per_touch(object_ids),
        "touch": per_touch(index * config.touches_per_shard + np.arange(touches)),
        "frame": np.tile(np.arange(frames), touches)[:count],
        "primitive": per_touch([p.primitive for p in plans]),
        "split": per_touch(splits),
        "motion_depth": flat(motions.depth),
        "motion_slide": flat(motions.slide),
        "motion_twist": flat(motions.twist),
    }
    # Dtypes come from the one field list (``fields``), so the schema is written once.
    return {spec.name: np.asarray(raw[spec.name]).astype(spec.dtype) for spec in fields(profile)}


def metadata(config: GeneratorConfig, objects: tuple[TactileObject, ...]) -> dict:
    profile = get_profile(config.profile)
    return {
        "generator_version": GENERATOR_VERSION,
        "config": dataclasses.asdict(config),
        "profile": dataclasses.asdict(profile),
        "marker_rest": profile.marker_rest().round(6).tolist(),
        "objects": [{"name": o.name, "category": o.category, "shape": o.shape_class, "texture": o.texture_class} for o in objects],
        "test_objects": test_objects(config, len(objects)).tolist(),
        "vocab": {"shape": list(vocab.SHAPE_CLASSES), "texture": list(vocab.TEXTURE_CLASSES), "primitive": list(PRIMITIVES)},
        "label_rules": {
            "axis_ratio_min": label_rules.AXIS_RATIO_MIN,
            "min_axis_markers": label_rules.MIN_AXIS_MARKERS,
            "slide_min_mm": label_rules.SLIDE_MIN_MM,
            "twist_min_rad": label_rules.TWIST_MIN_RAD,
        },
    }


def generate(config: GeneratorConfig, root: str | Path, *, progress=None, workers: int = 0) -> store.Dataset:
    """Write (or resume) the dataset of ``config`` under ``root``.

    ``workers`` > 0 plans touches in that many processes (worth it where spare CPU cores feed an
    accelerator; on a 2-core CPU run the JAX stages already use both cores). It changes no byte.
    """
    objects = load_objects(config)
    profile = get_profile(config.profile)
    # "spawn": forking a process that already runs JAX's threads can deadlock the child.
    spawn = multiprocessing.get_context("spawn")
    pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=spawn, initializer=init_host_worker) if workers > 0 else None
    ahead: dict[int, object] = {}

    def shard(i: int) -> dict[str, np.ndarray]:
        # With planner processes, the next shard's planning runs while this one simulates and is
        # written (the two took 2.2 s and 1.5-1.9 s a shard on the H100 machine, one after another).
        planned = ahead.pop(i, None)
        if pool is not None and i + 1 < config.num_shards:
            ahead[i + 1] = _submit_plans(config, i + 1, pool)
        return make_shard(config, objects, i, pool, planned)

    try:
        return store.write_dataset(
            root,
            fields=fields(profile),
            num_shards=config.num_shards,
            make_shard=shard,
            metadata=metadata(config, objects),
            progress=progress,
        )
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
