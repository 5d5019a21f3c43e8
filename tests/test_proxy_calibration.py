"""The real-proxy's calibration belongs to a sensor unit: drawn once per unit, recorded with the unit's
own rest frame, and the loader measures a frame's displacement against the rest of the unit that took
it, so a scale error never reads as a radial field. Clean datasets are read as before."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fgcltp_jax.data import generate as gen
from fgcltp_jax.data import loader as loader_lib
from fgcltp_jax.data import store
from fgcltp_jax.data.augment import points_from_markers
from fgcltp_jax.sensor import real_proxy, unified
from fgcltp_jax.sensor.profiles import get_profile
from fgcltp_jax.sensor.real_proxy import Calibration, RealProxyConfig

GS2 = get_profile("gelstereo2")
NOMINAL = np.asarray(GS2.marker_rest(), np.float32)
UNITS = Calibration(geometry_scale=np.array([1.03, 0.97], np.float32), force_scale=np.array([1.0, 1.0], np.float32))
"""Two strongly miscalibrated units (1.5 sigma each way), so a radial field would be plain."""
FRAMES = 8
DEFAULT = RealProxyConfig()


def untouched_frames(units: np.ndarray, config: RealProxyConfig = DEFAULT) -> np.ndarray:
    """Proxy markers (F, N, 3) of no-contact frames, frame f taken by unit ``units[f]`` of ``UNITS``."""
    rest = jnp.asarray(NOMINAL)
    ny, nx = GS2.grid
    h, w = GS2.image_size

    def one(key, calibration):
        seen = real_proxy.perturb_arrays(GS2, rest, jnp.zeros_like(rest), jnp.zeros((ny, nx)), jnp.zeros(6), jnp.full((h, w, 3), 0.5),
                                         key, config, calibration)
        return seen.markers

    calibration = jax.tree.map(lambda table: jnp.asarray(table[units]), UNITS)
    return np.asarray(jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), len(units)), calibration))


def mean_radial(displacement: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Per frame, the mean over tracked markers of the displacement's component away from the face centre."""
    r_hat = xy / np.maximum(np.linalg.norm(xy, axis=-1, keepdims=True), 1e-6)
    return np.nanmean(np.sum(displacement[..., :2] * r_hat, axis=-1), axis=-1)


def write(root, config: gen.GeneratorConfig, markers: np.ndarray, units: np.ndarray, metadata: dict | None = None) -> store.Dataset:
    """A one-shard dataset of ``markers`` (F, N, 3) taken by ``units`` (F,), every other field zero
    (the test split, no contact): the loader's input without running the simulation."""
    specs = gen.fields(GS2)
    arrays = {f.name: np.zeros((len(markers), *f.shape), f.dtype) for f in specs}
    arrays.update(markers=markers.astype(np.float32), sensor_unit=units.astype(np.int8), split=np.ones(len(markers), np.int8),
                  touch=np.arange(len(markers), dtype=np.int32))
    return store.write_dataset(root, fields=specs, num_shards=1, make_shard=lambda i: arrays,
                               metadata=metadata or gen.metadata(config, ()))


def proxy_metadata(units: Calibration = UNITS) -> dict:
    md = gen.metadata(gen.GeneratorConfig(real_proxy=True, proxy_units=len(units.geometry_scale)), ())
    return {**md, "sensor_units": real_proxy.unit_records(GS2, units)}


def test_an_untouched_frame_reads_the_proxys_noise_only():
    units = np.arange(FRAMES) % 2
    markers = untouched_frames(units)
    rests = loader_lib.unit_rest_frames(proxy_metadata(), NOMINAL)
    np.testing.assert_allclose(rests[0], NOMINAL * 1.03, atol=1e-5)  # the unit's rest: the lattice through its calibration
    displacement = loader_lib.markers_on_lattice(markers, units, rests, NOMINAL) - NOMINAL
    assert np.abs(mean_radial(displacement, NOMINAL[:, :2])).max() < 0.01  # mm: noise and outliers average out
    stale = mean_radial(markers - NOMINAL, NOMINAL[:, :2])  # against the nominal rest: the scale error's radial field
    assert np.all(np.abs(stale) > 0.2) and np.all(np.sign(stale) == np.where(units == 0, 1, -1))
    # Without outliers, what is left is the tracking noise, through the unit's scale.
    quiet = untouched_frames(units, RealProxyConfig(outlier_rate=0.0))
    noise = loader_lib.markers_on_lattice(quiet, units, rests, NOMINAL) - NOMINAL
    np.testing.assert_allclose(np.nanstd(noise.reshape(-1, 3), axis=0), DEFAULT.marker_std, rtol=0.1)


def test_units_draw_their_calibration_once():
    three = real_proxy.draw_units(0, 3)
    assert len(set(three.geometry_scale.tolist())) == 3 and len(set(three.force_scale.tolist())) == 3  # units differ
    five = real_proxy.draw_units(0, 5)
    np.testing.assert_array_equal(five.geometry_scale[:3], three.geometry_scale)  # a unit is itself, however many there are
    np.testing.assert_array_equal(real_proxy.draw_units(0, 3).force_scale, three.force_scale)
    assert not np.array_equal(real_proxy.draw_units(1, 3).geometry_scale, three.geometry_scale)
    assert np.all(np.abs(five.geometry_scale - 1) < 5 * DEFAULT.geometry_scale_std)
    off = real_proxy.draw_units(0, 3, RealProxyConfig(geometry_scale_std=0.0, force_scale_std=0.0))
    np.testing.assert_array_equal(off.geometry_scale, 1.0)
    np.testing.assert_array_equal(real_proxy.unit_of_touch(np.arange(7), 3), [0, 1, 2, 0, 1, 2, 0])
    with pytest.raises(ValueError, match="number of sensor units"):
        real_proxy.draw_units(0, 0)
    with pytest.raises(ValueError, match="proxy_units"):
        gen.GeneratorConfig(proxy_units=0)
    # The generator's table: the proxy's drawn units, or the clean dataset's one ideal sensor.
    proxy = gen.sensor_units(gen.GeneratorConfig(real_proxy=True, proxy_units=3))
    np.testing.assert_array_equal(proxy.geometry_scale, three.geometry_scale)
    clean = gen.metadata(gen.GeneratorConfig(), ())
    assert clean["sensor_units"] == [{"geometry_scale": 1.0, "force_scale": 1.0, "marker_rest": clean["marker_rest"]}]


def test_the_loader_measures_each_frame_against_its_units_rest(tmp_path):
    units = np.arange(FRAMES) % 2
    markers = untouched_frames(units)
    ds = write(tmp_path / "proxy", gen.GeneratorConfig(real_proxy=True, proxy_units=2), markers, units, proxy_metadata())
    config = loader_lib.LoaderConfig(batch_size=FRAMES, split="test", shuffle=False, captions=False, displacement_channels=True, prefetch=0)
    batch = loader_lib.TactileLoader(ds, config).batch(np.arange(FRAMES))
    nodes = np.asarray(unified.canonical_xy())
    node_displacement = batch["points"][..., 3:] * unified.DISPLACEMENT_UNIT_MM
    assert np.abs(mean_radial(node_displacement, nodes)).max() < 0.01
    stale = points_from_markers(markers, NOMINAL, displacement_channels=True)[..., 3:] * unified.DISPLACEMENT_UNIT_MM
    assert np.abs(mean_radial(stale, nodes)).min() > 0.2


def test_a_clean_dataset_is_read_as_before(tmp_path):
    rng = np.random.default_rng(0)
    markers = NOMINAL + rng.normal(0.0, 0.05, (FRAMES, *NOMINAL.shape)).astype(np.float32)
    ds = write(tmp_path / "clean", gen.GeneratorConfig(), markers, np.zeros(FRAMES))
    config = loader_lib.LoaderConfig(batch_size=FRAMES, split="test", shuffle=False, captions=False, displacement_channels=True, prefetch=0)
    batch = loader_lib.TactileLoader(ds, config).batch(np.arange(FRAMES))
    # Bit for bit the clouds of the stored markers on the nominal rest, the rule before sensor units.
    np.testing.assert_array_equal(batch["points"], points_from_markers(markers, NOMINAL, displacement_channels=True))


def test_bad_units_and_missing_rest_frames_are_named(tmp_path):
    md = proxy_metadata()
    without = {k: v for k, v in md.items() if k != "sensor_units"}
    with pytest.raises(ValueError, match="real-proxy dataset without its sensor units' rest frames"):
        loader_lib.unit_rest_frames(without, NOMINAL)
    lacking = copy.deepcopy(md)
    del lacking["sensor_units"][1]["marker_rest"]
    with pytest.raises(ValueError, match="lacks a unit's rest frame 'marker_rest'"):
        loader_lib.unit_rest_frames(lacking, NOMINAL)
    short = copy.deepcopy(md)
    short["sensor_units"][1]["marker_rest"] = short["sensor_units"][1]["marker_rest"][:-1]
    with pytest.raises(ValueError, match=r"rest frames have shapes \[\(529, 3\), \(528, 3\)\]"):
        loader_lib.unit_rest_frames(short, NOMINAL)
    rests = loader_lib.unit_rest_frames(md, NOMINAL)
    with pytest.raises(ValueError, match=r"sensor unit\(s\) \[2\] out of range: the dataset records 2 unit\(s\)"):
        loader_lib.markers_on_lattice(np.stack([NOMINAL] * 2), np.array([0, 2]), rests, NOMINAL)
    # The loader names them when it opens the folder.
    config = loader_lib.LoaderConfig(split="test", captions=False, prefetch=0)
    proxy = gen.GeneratorConfig(real_proxy=True, proxy_units=2)
    frames = np.stack([NOMINAL] * 2)
    with pytest.raises(ValueError, match=r"shard 0: sensor unit\(s\) \[5\] out of range"):
        loader_lib.TactileLoader(write(tmp_path / "bad_unit", proxy, frames, np.array([0, 5]), md), config)
    with pytest.raises(ValueError, match="without its sensor units' rest frames"):
        loader_lib.TactileLoader(write(tmp_path / "no_rest", proxy, frames, np.array([0, 1]), without), config)
