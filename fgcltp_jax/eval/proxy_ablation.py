"""Which effect of the real-proxy perturbation makes the sim-to-real gap of Table III.

The clean test split of the source dataset is perturbed again (``sensor.real_proxy.perturb_arrays``,
the one rule the generator uses) with every effect on, and then with one effect switched off at a
time; the source-fitted probes of a frozen encoder are applied to each copy. The rise in accuracy
when an effect is off is its share of the gap. All copies use the same random keys, so two rows
differ only in the effect switched off. The labels stay those of the clean frames, as in the
generator's real-proxy datasets. As there, the frames are taken by sensor units with a calibration
each (``real_proxy.draw_units``, taking the touches in turn), and every copy records the units'
calibrations and rest frames, against which the loader measures its displacements: the calibration
effects (geometry scale, force calibration) are per unit, the rest per frame.

* :data:`EFFECTS` — effect name -> the ``RealProxyConfig`` fields that switch it off;
* :func:`perturbed_test_copy` ``(source, out, config, seed, units)`` — a dataset of the perturbed test split;
* :func:`ablation_configs` ``()`` — the rows: ``all effects`` and ``without <effect>``.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fgcltp_jax.data import store
from fgcltp_jax.data.generate import SENSOR_UNIT_FIELD, GeneratorConfig
from fgcltp_jax.data.loader import SPLITS
from fgcltp_jax.sensor import real_proxy
from fgcltp_jax.sensor.profiles import SensorProfile, get_profile
from fgcltp_jax.sensor.real_proxy import RealProxyConfig, perturb_arrays
from fgcltp_jax.shapes import pad_rows, padded_size

EFFECTS: dict[str, dict] = {
    "tracking noise": {"marker_std": (0.0, 0.0, 0.0)},
    "lost markers": {"missing_rate": 0.0},
    "outliers": {"outlier_rate": 0.0},
    "stiffening": {"stiffening": 0.0},
    "geometry scale": {"geometry_scale_std": 0.0},  # per unit, as the force calibration's scale
    "force calibration": {"force_scale_std": 0.0, "force_noise_std": (0.0, 0.0, 0.0)},
    "lighting": {"image_gain_std": 0.0, "image_offset_std": 0.0, "image_color_std": 0.0, "vignetting": 0.0, "image_noise_std": 0.0},
}


def ablation_configs(base: RealProxyConfig = RealProxyConfig()) -> dict[str, RealProxyConfig]:
    rows = {"all effects": base}
    for name, off in EFFECTS.items():
        rows[f"without {name}"] = dataclasses.replace(base, **off)
    return rows


def _config_numbers(config: RealProxyConfig) -> dict[str, jax.Array]:
    """The config's fields as arrays: every ablation row then runs one compiled program."""
    return {f.name: jnp.asarray(getattr(config, f.name), jnp.float32) for f in dataclasses.fields(config)}


@functools.lru_cache(maxsize=16)
def _perturb_fn(profile: SensorProfile):
    def one(markers, rest, depth_map, wrench, image, key, calibration, numbers):
        seen = perturb_arrays(profile, markers, markers - rest, depth_map, wrench, image, key, RealProxyConfig(**numbers), calibration)
        return seen.markers, seen.image, seen.wrench

    return jax.jit(jax.vmap(one, in_axes=(0, None, 0, 0, 0, 0, 0, None)))


def perturbed_test_copy(source: str | Path, out: str | Path, config: RealProxyConfig, seed: int = 0,
                        units: int = GeneratorConfig.proxy_units) -> store.Dataset:
    """The test split of the clean dataset ``source`` perturbed by ``config``, written to ``out`` (one
    shard per source shard that has test frames; resumes like every dataset). Frame ``i`` of source
    shard ``s`` draws from ``fold_in(fold_in(key(seed), s), i)`` whatever ``config`` is; its touch is
    taken by unit ``real_proxy.unit_of_touch(touch, units)`` of ``real_proxy.draw_units(seed, units,
    config)`` (the same normals for every config), recorded as in a generated real-proxy dataset."""
    src = store.open_dataset(source)
    md = src.metadata
    if md.get("config", {}).get("real_proxy"):
        raise ValueError(f"{source} is already a real-proxy dataset: perturb the clean one")
    profile = get_profile(md["config"]["profile"])
    rest = jnp.asarray(np.asarray(md["marker_rest"], np.float32))
    calibrations = real_proxy.draw_units(seed, units, config)
    test_code = SPLITS["test"]
    shards = [s for s in range(src.num_finished_shards) if np.any(np.asarray(src.shard(s)["split"]) == test_code)]
    if not shards:
        raise ValueError(f"{source}: no test frames to perturb")
    fn, numbers = _perturb_fn(profile), _config_numbers(config)

    def make_shard(i: int) -> dict[str, np.ndarray]:
        s = shards[i]
        rows = src.shard(s)
        keep = np.flatnonzero(np.asarray(rows["split"]) == test_code)
        arrays = {k: np.asarray(v)[keep] for k, v in rows.items()}
        keys = jax.vmap(lambda j: jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), s), j))(jnp.asarray(keep))
        image = jnp.asarray(arrays["image"], jnp.float32) / 255.0
        arrays["sensor_unit"] = real_proxy.unit_of_touch(arrays["touch"], units).astype(SENSOR_UNIT_FIELD.dtype)
        calibration = jax.tree.map(lambda table: table[arrays["sensor_unit"]], calibrations)
        n, size = len(keep), padded_size(len(keep))  # shards of other test counts share a program
        pad = lambda x: jnp.asarray(pad_rows(np.asarray(x), size))  # noqa: E731
        markers, image, wrench = fn(pad(arrays["markers"]), rest, pad(np.asarray(arrays["depth_map"], np.float32)), pad(arrays["wrench"]),
                                    pad(image), jax.random.wrap_key_data(pad(jax.random.key_data(keys))),
                                    jax.tree.map(pad, calibration), numbers)
        arrays["markers"] = np.asarray(markers[:n], np.float32)
        arrays["image"] = np.asarray(jnp.clip(jnp.round(image[:n] * 255.0), 0.0, 255.0), np.uint8)
        arrays["wrench"] = np.asarray(wrench[:n], np.float32)
        return arrays

    metadata = {**md, "sensor_units": real_proxy.unit_records(profile, calibrations),
                "proxy_ablation": {"source": str(source), "seed": seed, "units": units, "config": dataclasses.asdict(config)}}
    # A source written before frames recorded their unit gains the field.
    fields = src.fields if any(f.name == SENSOR_UNIT_FIELD.name for f in src.fields) else (*src.fields, SENSOR_UNIT_FIELD)
    return store.write_dataset(out, fields=fields, num_shards=len(shards), make_shard=make_shard, metadata=metadata)
