"""Contact3D-Sim dataset generation: objects x touches -> sensor readings + labels -> a sharded store.

Shard ``i`` is a pure function of (config, i): touch ``t`` of it draws from a numpy generator seeded by
``(seed, i, t)`` and the JAX stages are deterministic, so a killed run resumes without losing or
duplicating samples, and the same seed gives the same bytes. A sample is one frame; the frames of one
touch share a touch id and a split, so no touch straddles train and test.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data import labels as label_rules
from fgcltp_jax.data import store
from fgcltp_jax.data.version import GENERATOR_VERSION  # also re-exported
from fgcltp_jax.objects import vocab
from fgcltp_jax.data.touches import PRIMITIVES, TouchConfig, plan_touch, realised_depth, surface_in_sensor_frame, too_deep
from fgcltp_jax.objects import surface
from fgcltp_jax.objects.library import TactileObject, build_library
from fgcltp_jax.sensor import heightfield, model, real_proxy
from fgcltp_jax.sensor.profiles import SensorProfile, get_profile

MAX_DRAWS = 100  # poses tried per touch before giving up on an object (a press never goes too deep)
MAX_SENSOR_UNITS = 127  # what the int8 ``sensor_unit`` field holds
SENSOR_UNIT_FIELD = store.FieldSpec("sensor_unit", (), "int8")
"""Which sensor unit took the frame: an index into the metadata's ``sensor_units`` (0 in a clean dataset)."""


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
    proxy_units: int = 4
    """With ``real_proxy``: the sensor units that take the frames, each with its own calibration
    (``real_proxy.draw_units``), taking the touches in turn (``real_proxy.unit_of_touch``). A clean
    dataset has one unit, the ideal sensor."""
    touch: TouchConfig = TouchConfig()

    def __post_init__(self):
        if self.num_samples < 1 or self.touches_per_shard < 1:
            raise ValueError("num_samples and touches_per_shard must be >= 1")
        units = self.proxy_units
        if isinstance(units, bool) or not isinstance(units, int) or not 1 <= units <= MAX_SENSOR_UNITS:
            raise ValueError(f"proxy_units must be an int in [1, {MAX_SENSOR_UNITS}] (the int8 sensor_unit field), got {units!r}")
        if not 0 <= self.test_fraction < 1:
            raise ValueError(f"test_fraction must lie in [0, 1), got {self.test_fraction}")

    @property
    def samples_per_shard(self) -> int:
        return self.touches_per_shard * self.touch.frames

    @property
    def num_shards(self) -> int:
        return math.ceil(self.num_samples / self.samples_per_shard)


GENERATOR_PRESETS = {
    "cpu-small": GeneratorConfig(num_samples=1536, touches_per_shard=32),
    "gpu-full": GeneratorConfig(num_samples=100_000, touches_per_shard=64),
}
"""The datasets of ``data_tools.generate``'s presets (``cpu-small`` is also the one the CPU pretraining
preset generates when its folder is missing: ``train.presets.ensure_data``)."""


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


def sensor_units(config: GeneratorConfig) -> real_proxy.Calibration:
    """The calibrations (U,) of the units that take the dataset's frames: ``proxy_units`` drawn units
    for a real-proxy dataset, the one ideal sensor for a clean one."""
    if config.real_proxy:
        return real_proxy.draw_units(config.seed, config.proxy_units)
    return real_proxy.ideal_units()


def unit_of_touch(config: GeneratorConfig, touch) -> np.ndarray:
    """The sensor unit of touch ids ``touch``."""
    return real_proxy.unit_of_touch(touch, config.proxy_units if config.real_proxy else 1)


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
        F("shape", (), "int8"),
        F("shape_valid", (), "bool"),
        F("object_class", (), "int16"),
        F("texture", (), "int16"),
        F("texture_valid", (), "bool"),
        F("object", (), "int16"),
        F("touch", (), "int32"),
        F("frame", (), "int8"),
        F("primitive", (), "int8"),
        F("split", (), "int8"),
        SENSOR_UNIT_FIELD,
        F("motion_depth", (), "float32"),
        F("motion_slide", (2,), "float32"),
        F("motion_twist", (), "float32"),
    ]


@functools.lru_cache(maxsize=2)
def _device_table(mesh_folder: str | None) -> surface.SurfaceTable:
    """The objects' faces on the default device, once per object set (72 MB for the library)."""
    objects = build_library() if mesh_folder is None else _load_folder(mesh_folder)
    return jax.device_put(surface.build_table(objects))


def touches_per_call(frames: int) -> int | None:
    """Touches in one call of the jitted simulation: on the CPU as many as the sensor's default chunk
    has frames, a fixed number, so that shards and datasets of every size run one compiled program
    (one call a shard compiled a program for each shard size); None, the whole shard, on accelerators."""
    chunk = model.default_chunk()
    return None if chunk is None else max(1, chunk // frames)


def _in_calls(fn, size: int | None, *args) -> list:
    """``fn`` over the leading axis of the host arrays ``args`` (pytrees), ``size`` rows a call, the last
    call padded with copies of its final row; ``size`` None, or exactly ``size`` rows: one call. The
    calls' outputs in order, not waited for (JAX dispatch is asynchronous)."""
    n = len(jax.tree.leaves(args)[0])
    if size is None or n == size:
        return [fn(*args)]

    def part(x, start):
        rows = np.asarray(x)[start : start + size]
        return rows if len(rows) == size else np.concatenate([rows, np.repeat(rows[-1:], size - len(rows), axis=0)])

    return [fn(*jax.tree.map(lambda x: part(x, start), args)) for start in range(0, n, size)]


def _joined(parts: list, rows: int):
    """The outputs ``parts`` of ``_in_calls`` as one array of ``rows`` rows: on the host when the calls
    were split or padded, else the one call's own (device) array."""
    if len(parts) == 1 and len(parts[0]) == rows:
        return parts[0]
    return np.concatenate([np.asarray(p) for p in parts])[:rows]


@functools.lru_cache(maxsize=8)
def _heights_fn(profile: SensorProfile, touch: TouchConfig):
    """Jitted: B planned touches -> their height fields (B, rows, cols), margin included, and the
    indentation each frame realises over them (B, T), which the planner checks against the command."""
    margin = touch.margin_cells(profile)
    radius = touch.sample_radius(profile)

    def one_touch(table, obj, contact, frame, offset, seed, motions):
        points = surface_in_sensor_frame(table, obj, contact, frame, offset, seed, radius, touch.points)
        height = heightfield.splat(profile, points, jnp.ones(points.shape[0], bool), margin)
        return height, realised_depth(profile, height, motions)

    def run(table, obj, contact, frame, offset, seed, motions):
        touches = touches_per_call(motions.depth.shape[1])
        return model.chunked(lambda a: one_touch(table, *a), (obj, contact, frame, offset, seed, motions), touches)

    return jax.jit(run)


PROXY_FIELDS = ("markers", "image", "wrench")
"""The stored fields the real-proxy perturbation changes; the labels are the clean readings'."""


@functools.lru_cache(maxsize=8)
def _simulate_fn(profile: SensorProfile, touch: TouchConfig, outputs: str = "clean"):
    """Jitted: B touches' height fields and motions -> their readings and labels, (B, T, ...), in the
    stored dtypes (converted on the device: the images come back as uint8, a quarter of the float32 bytes).
    ``outputs``: "clean" (the sensor's readings), "proxy" (as the real-proxy's units see them) or
    "twins" (both from one simulation: the clean fields, then the proxy's ``PROXY_FIELDS``)."""

    def one_touch(height, motions):
        readings = jax.vmap(lambda m: model.sense(profile, height, m))(motions)
        labels = jax.vmap(lambda r: label_rules.compute(profile, r.marker_displacement, r.contact_mask, r.wrench))(readings)
        return readings, labels

    def perturbed(readings, keys, calibration):
        # Every frame of a touch is taken by the touch's sensor unit.
        seen = jax.vmap(lambda r, k: real_proxy.perturb(profile, r, k, calibration=calibration))(readings, keys)
        return readings.replace(markers=seen.markers, image=seen.image, wrench=seen.wrench)

    def stored(readings, labels):
        out = {
            "markers": readings.markers,
            "image": jnp.clip(jnp.round(readings.image * 255.0), 0.0, 255.0),
            "depth_map": readings.depth_map,
            "contact_mask": readings.contact_mask,
            "wrench": readings.wrench,
            **{f.name: getattr(labels, f.name) for f in dataclasses.fields(labels) if f.name != "wrench"},
        }
        dtypes = {spec.name: spec.dtype for spec in fields(profile)}  # the one schema
        return {name: x.astype(dtypes[name]) for name, x in out.items()}

    def run(heights, motions, key_data, calibration):
        keys = jax.random.wrap_key_data(key_data)
        readings, labels = model.chunked(lambda a: one_touch(*a), (heights, motions), touches_per_call(motions.depth.shape[1]))
        if outputs == "clean":
            return stored(readings, labels)
        proxy = stored(jax.vmap(perturbed)(readings, keys, calibration), labels)
        if outputs == "proxy":
            return proxy
        return stored(readings, labels), {name: proxy[name] for name in PROXY_FIELDS}

    if outputs not in ("clean", "proxy", "twins"):
        raise ValueError(f"outputs must be clean, proxy or twins, got {outputs!r}")
    return jax.jit(run)


def proxy_twin(config: GeneratorConfig) -> GeneratorConfig:
    """The real-proxy dataset of ``config``'s touches (the same plans, seeds and labels)."""
    if config.real_proxy:
        raise ValueError("proxy_twin takes a clean dataset's config (real_proxy=False)")
    return dataclasses.replace(config, real_proxy=True)


def _plan(config: GeneratorConfig, shard: int, touch: int):
    """Touch ``touch`` of shard ``shard``: (object id, plan, split, generator), from its own seeded
    generator (kept: a pose that goes too deep is drawn again from it, ``_planned_heights``)."""
    objects = load_objects(config)
    rng = np.random.default_rng([config.seed, shard, touch])
    obj_id = int(rng.integers(len(objects)))
    plan = plan_touch(objects[obj_id], get_profile(config.profile), config.touch, rng)
    if config.split_by_object:
        is_test = obj_id in set(test_objects(config, len(objects)).tolist())
    else:
        is_test = _touch_in_test(config, shard * config.touches_per_shard + touch)
    return obj_id, plan, int(is_test), rng


def _planned_heights(config: GeneratorConfig, planned: list) -> tuple[list, jax.Array, int]:
    """The touches of ``planned`` with every too-deep pose drawn again (same object, same split, the
    touch's own generator, so a shard stays a function of (config, index)), their height fields on
    the device, and how many poses were drawn again."""
    profile = get_profile(config.profile)
    objects = load_objects(config)
    heights_of = _heights_fn(profile, config.touch)
    table = _device_table(config.mesh_folder)
    planned = list(planned)

    per_call = touches_per_call(config.touch.frames)

    def measure(rows, size):
        plans = [planned[i][1] for i in rows]
        motions = jax.tree.map(lambda *x: np.stack(x), *[p.motion for p in plans])
        parts = _in_calls(
            lambda *a: heights_of(table, *a), size,
            np.array([planned[i][0] for i in rows], np.int32), np.stack([p.contact for p in plans]),
            np.stack([p.frame for p in plans]), np.stack([p.contact_offset for p in plans]),
            np.array([p.sample_seed for p in plans], np.uint32), motions,
        )
        heights = _joined([h for h, _ in parts], len(rows))
        realised = np.concatenate([np.asarray(r) for _, r in parts])[: len(rows)]
        return heights, too_deep(profile, realised, motions.depth)

    def remeasure(rows):
        # Redraws are few: measured in calls of one fixed size (the CPU's own; on accelerators an eighth
        # of the shard), so that at most one extra shape compiles.
        heights, bad = measure(rows, per_call or max(1, len(planned) // 8))
        return heights, [r for r, b in zip(rows, bad) if b]

    heights, bad = measure(list(range(len(planned))), per_call)
    bad = [int(i) for i in np.flatnonzero(bad)]
    redrawn = 0
    for _ in range(MAX_DRAWS):
        if not bad:
            return planned, heights, redrawn
        for i in bad:
            obj_id, _, split, rng = planned[i]
            planned[i] = (obj_id, plan_touch(objects[obj_id], profile, config.touch, rng), split, rng)
        redrawn += len(bad)
        fresh, still = remeasure(bad)
        heights = _with_rows(heights, np.asarray(bad), fresh)
        bad = still
    names = sorted({objects[planned[i][0]].name for i in bad})
    raise RuntimeError(f"no pose within the commanded depth in {MAX_DRAWS} draws for {', '.join(names)}: check the mesh and config.touch")


def _with_rows(heights, rows: np.ndarray, fresh):
    """``heights`` with rows ``rows`` replaced by ``fresh``, on the host or the device, where it is."""
    if isinstance(heights, np.ndarray):
        heights = heights.copy()
        heights[rows] = np.asarray(fresh)
        return heights
    return heights.at[rows].set(fresh)


_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


def _touch_in_test(config: GeneratorConfig, touch_id: int) -> bool:
    """Whether touch ``touch_id`` is held out: a Weyl sequence (golden-ratio steps from a seeded
    start) rather than a coin per touch, so every run of touches, however short, holds out its
    share (1 or 2 of any 16 at 0.1) and a small dataset never ends up with an empty test split."""
    return bool((_weyl_start(config.seed) + touch_id * _GOLDEN) % 1.0 < config.test_fraction)


@functools.lru_cache(maxsize=16)
def _weyl_start(seed: int) -> float:
    return float(np.random.default_rng([seed, 2**31 - 2]).uniform())


def _shard_size(config: GeneratorConfig, index: int) -> tuple[int, int]:
    """(frames, touches) of shard ``index`` (the last shard may be short)."""
    count = min(config.samples_per_shard, config.num_samples - index * config.samples_per_shard)
    return count, math.ceil(count / config.touch.frames)


@dataclasses.dataclass
class _Dispatched:
    """A shard whose simulation has been queued on the device (JAX dispatch is asynchronous)."""

    index: int
    planned: list
    motions: object
    device: dict  # field -> its arrays, one a call of the simulation (``_in_calls``), joined by ``_collect``
    redrawn: int  # poses drawn again because they would have indented deeper than commanded
    proxy: dict | None = None  # the proxy twin's PROXY_FIELDS, when both are simulated at once

    def twin(self) -> _Dispatched:
        """The same shard as the real-proxy twin's units see it."""
        return dataclasses.replace(self, device={**self.device, **self.proxy}, proxy=None)


def _dispatch(config: GeneratorConfig, index: int, twins: bool = False) -> _Dispatched:
    """Plan shard ``index`` on the host and queue its simulation; returns before the device is done.
    ``twins``: also the proxy twin's readings (``proxy_twin(config)``), from the same simulation."""
    profile = get_profile(config.profile)
    touches = _shard_size(config, index)[1]
    # Waits for the height fields (behind the previous shard on the device) to check the depths.
    planned, heights, redrawn = _planned_heights(config, [_plan(config, index, t) for t in range(touches)])
    motions = jax.tree.map(lambda *x: np.stack(x), *[p[1].motion for p in planned])
    simulate = _simulate_fn(profile, config.touch, "twins" if twins else "proxy" if config.real_proxy else "clean")
    # The proxy's noise has its own seed stream, apart from the touches'.
    frames = config.touch.frames
    keys = jax.random.split(jax.random.fold_in(jax.random.key(config.seed ^ 0x5EA1), index), touches * frames).reshape(touches, frames)
    seen_by = proxy_twin(config) if twins else config
    units = unit_of_touch(seen_by, index * config.touches_per_shard + np.arange(touches))
    calibration = jax.tree.map(lambda table: table[units], sensor_units(seen_by))
    calls = _in_calls(simulate, touches_per_call(frames), heights, motions, np.asarray(jax.random.key_data(keys)), calibration)

    def by_field(outputs: list[dict]) -> dict:
        return {name: [out[name] for out in outputs] for name in outputs[0]}

    if twins:
        return _Dispatched(index, planned, motions, by_field([c[0] for c in calls]), redrawn, by_field([c[1] for c in calls]))
    return _Dispatched(index, planned, motions, by_field(calls), redrawn)


def _collect(config: GeneratorConfig, objects: tuple[TactileObject, ...], job: _Dispatched) -> tuple[dict[str, np.ndarray], dict]:
    """Wait for a dispatched shard and flatten it to one row per frame, with the per-touch fields;
    and the shard's counts for its manifest entry (``store.write_dataset``)."""
    profile = get_profile(config.profile)
    frames = config.touch.frames
    count, touches = _shard_size(config, job.index)
    object_ids = [p[0] for p in job.planned]
    plans = [p[1] for p in job.planned]

    def flat(x):
        x = np.asarray(x)
        return x.reshape((-1,) + x.shape[2:])[:count]

    def per_touch(values):
        return np.repeat(np.asarray(values), frames)[:count]

    raw = {
        **{name: flat(np.concatenate([np.asarray(part) for part in parts])) for name, parts in job.device.items()},
        "object_class": per_touch([vocab.class_index(vocab.SHAPE_CLASSES, objects[i].shape_class) for i in object_ids]),
        "texture": per_touch([vocab.class_index(vocab.TEXTURE_CLASSES, objects[i].texture_class) for i in object_ids]),
        "texture_valid": per_touch([label_rules.texture_resolvable(profile, objects[i].texture) for i in object_ids]),
        "object": per_touch(object_ids),
        "touch": per_touch(job.index * config.touches_per_shard + np.arange(touches)),
        "frame": np.tile(np.arange(frames), touches)[:count],
        "primitive": per_touch([p.primitive for p in plans]),
        "split": per_touch([p[2] for p in job.planned]),
        "sensor_unit": per_touch(unit_of_touch(config, job.index * config.touches_per_shard + np.arange(touches))),
        "motion_depth": flat(job.motions.depth),
        "motion_slide": flat(job.motions.slide),
        "motion_twist": flat(job.motions.twist),
    }
    # Dtypes come from the one field list (``fields``), so the schema is written once.
    arrays = {spec.name: np.asarray(raw[spec.name]).astype(spec.dtype) for spec in fields(profile)}
    return arrays, {"redrawn_poses": job.redrawn}


def make_shard(config: GeneratorConfig, objects: tuple[TactileObject, ...], index: int) -> tuple[dict[str, np.ndarray], dict]:
    """Shard ``index``: its touches, simulated and labelled, flattened to one row per frame, and its
    counts (``{"redrawn_poses": n}``: poses drawn again because they went deeper than commanded)."""
    return _collect(config, objects, _dispatch(config, index))


def metadata(config: GeneratorConfig, objects: tuple[TactileObject, ...]) -> dict:
    profile = get_profile(config.profile)
    return {
        "generator_version": GENERATOR_VERSION,
        "config": dataclasses.asdict(config),
        "profile": dataclasses.asdict(profile),
        "marker_rest": profile.marker_rest().round(6).tolist(),
        # Each unit's calibration and own rest frame, which the loader measures its frames' displacement against.
        "sensor_units": real_proxy.unit_records(profile, sensor_units(config)),
        "objects": [{"name": o.name, "category": o.category, "shape": o.shape_class, "texture": o.texture_class} for o in objects],
        "test_objects": test_objects(config, len(objects)).tolist(),
        "vocab": {"shape": list(label_rules.SHAPE_CLASSES), "object_class": list(vocab.SHAPE_CLASSES),
                  "texture": list(vocab.TEXTURE_CLASSES), "primitive": list(PRIMITIVES)},
        "label_rules": {
            "axis_ratio_min": label_rules.AXIS_RATIO_MIN,
            "min_axis_markers": label_rules.MIN_AXIS_MARKERS,
            "slide_min_mm": label_rules.SLIDE_MIN_MM,
            "twist_min_rad": label_rules.TWIST_MIN_RAD,
            "shape": {
                "closing_mm": label_rules.CLOSING_MM,
                "region_min_fraction": label_rules.REGION_MIN_FRACTION,
                "region_min_cells": label_rules.REGION_MIN_CELLS,
                "ring_hole_min": label_rules.RING_HOLE_MIN,
                "point_max_mm": label_rules.POINT_MAX_MM,
                "line_elongation_min": label_rules.LINE_ELONGATION_MIN,
                "fill_min": label_rules.FILL_MIN,
                "ellipse_elongation_min": label_rules.ELLIPSE_ELONGATION_MIN,
            },
        },
    }


def generate(config: GeneratorConfig, root: str | Path, *, progress=None, proxy_root: str | Path | None = None) -> store.Dataset:
    """Write (or resume) the dataset of ``config`` under ``root``. The poses drawn again per shard are
    in its manifest entry (``Dataset.shard_info``; ``info_totals()["redrawn_poses"]`` in all).

    ``proxy_root``: also write the real-proxy twin of the dataset (``proxy_twin(config)``) there, from
    the same simulation: each shard is simulated once for both, and the twin's bytes are those
    ``generate(proxy_twin(config), proxy_root)`` writes alone. Each folder resumes on its own.

    The next shard is planned and queued on the device before this one is copied back, hashed and
    written, so the host's work overlaps the device's. The bytes are those of ``make_shard``.
    """
    objects = load_objects(config)
    profile = get_profile(config.profile)

    def writer(spec: GeneratorConfig, folder) -> store.DatasetWriter:
        return store.DatasetWriter(folder, fields=fields(profile), num_shards=spec.num_shards, metadata=metadata(spec, objects))

    writers = [(config, writer(config, root))]
    if proxy_root is not None:
        writers.append((proxy_twin(config), writer(proxy_twin(config), proxy_root)))
    todo = sorted(set().union(*(w.missing() for _, w in writers)))
    twins = proxy_root is not None
    queued: dict[int, _Dispatched] = {}
    for n, i in enumerate(todo):
        job = queued.pop(i, None) or _dispatch(config, i, twins)
        if n + 1 < len(todo):
            queued[todo[n + 1]] = _dispatch(config, todo[n + 1], twins)
        for spec, w in writers:
            if i not in w.done:
                w.write(i, _collect(spec, objects, job if spec is config else job.twin()))
        if progress is not None:
            progress(config.num_shards - len(todo) + n + 1, config.num_shards)
    return writers[0][1].dataset()


def _same_fields(recorded, mine, defaults) -> bool:
    """``recorded`` (a manifest's JSON) equals ``mine``, where a key ``recorded`` lacks counts as equal if
    ``mine`` holds its default there (a field added since), nested configs alike."""
    if not (isinstance(recorded, dict) and isinstance(mine, dict)):
        return recorded == mine
    if set(recorded) - set(mine):
        return False  # a field since removed: another config
    return all(_same_fields(recorded[k], v, defaults.get(k)) if k in recorded else v == defaults.get(k) for k, v in mine.items())


def _written_for(recorded, config: GeneratorConfig) -> bool:
    """Whether a manifest's generator config ``recorded`` is ``config``'s own, also when an older
    generator wrote it before some of ``config``'s fields existed (they must hold their defaults)."""
    mine = store.normalize_json(dataclasses.asdict(config))
    return _same_fields(recorded, mine, store.normalize_json(dataclasses.asdict(GeneratorConfig())))


def ensure_generated(config: GeneratorConfig, root: str | Path, *, progress=None) -> store.Dataset:
    """The dataset at ``root``, generated from ``config`` first where the folder holds none.

    A folder that holds ``config``'s own dataset (the same generator config in its manifest, fields added
    since it was written at their defaults) is resumed if unfinished; if an older ``GENERATOR_VERSION``
    wrote it, its samples follow old label rules, so it is moved aside to ``ROOT.v<version>`` and generated again (a regenerable cache: the
    CPU preset's small dataset). Any other dataset there is used as it is if this code's version
    wrote it, and refused otherwise (``store.check_generator_version``'s error, which says how to
    read it anyway): it is not this config's to replace."""
    root = Path(root)
    if not (root / store.MANIFEST_NAME).exists():
        return generate(config, root, progress=progress)
    found = store.Dataset(root)
    meta = found.metadata if isinstance(found.metadata, dict) else {}
    if not _written_for(meta.get("config"), config):
        store.check_generator_version(found)
        return found
    version = meta.get("generator_version")
    if version == GENERATOR_VERSION:
        return found if found.complete else generate(config, root, progress=progress)
    aside = root.with_name(f"{root.name}.v{version}")
    if aside.exists():
        raise store.DatasetError(f"{root}: written by generator_version {version!r}, but this code generates version "
                                 f"{GENERATOR_VERSION}; it cannot be moved aside to {aside}, which exists: remove one of them")
    print(f"{root}: written by generator_version {version!r}; moved to {aside}, generating version {GENERATOR_VERSION}")
    root.rename(aside)
    return generate(config, root, progress=progress)
