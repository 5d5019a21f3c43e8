"""The real-proxy ablation's perturbed copies: every effect off gives back the clean test frames, the
default effects change only the observations, and the row configs switch off one effect each."""

import dataclasses

import numpy as np
import pytest

from fgcltp_jax.data import generate as gen
from fgcltp_jax.data import store
from fgcltp_jax.data.loader import SPLITS, LoaderConfig, TactileLoader, unit_rest_frames
from fgcltp_jax.data.touches import TouchConfig
from fgcltp_jax.eval.proxy_ablation import EFFECTS, ablation_configs, perturbed_test_copy
from fgcltp_jax.sensor.real_proxy import RealProxyConfig


@pytest.fixture(scope="module")
def clean(pretrain_data):
    return store.open_dataset(pretrain_data)  # the run's shared dataset (conftest), read only


def _test_rows(ds):
    rows = [ds.shard(s) for s in range(ds.num_finished_shards)]
    return {k: np.concatenate([np.asarray(r[k])[np.asarray(r["split"]) == SPLITS["test"]] for r in rows]) for k in rows[0]}


def test_every_effect_off_gives_back_the_clean_test_split(clean, tmp_path):
    off = RealProxyConfig()
    for fields in EFFECTS.values():
        off = dataclasses.replace(off, **fields)
    copy = perturbed_test_copy(clean.root, tmp_path / "off", off)
    a, b = _test_rows(clean), _test_rows(copy)
    assert len(copy) == len(a["split"]) > 0 and np.all(b["split"] == SPLITS["test"])
    # Without calibration errors every unit is the ideal sensor at the nominal rest.
    assert all(u["geometry_scale"] == 1.0 and u["marker_rest"] == clean.metadata["marker_rest"] for u in copy.metadata["sensor_units"])
    np.testing.assert_allclose(b["markers"], a["markers"], atol=1e-5)
    np.testing.assert_array_equal(b["image"], a["image"])
    np.testing.assert_allclose(b["wrench"], a["wrench"], rtol=1e-6, atol=1e-7)


def test_default_effects_change_observations_not_labels(clean, tmp_path):
    copy = perturbed_test_copy(clean.root, tmp_path / "all", RealProxyConfig())
    a, b = _test_rows(clean), _test_rows(copy)
    assert np.isnan(b["markers"]).any()  # lost markers
    valid = ~np.isnan(b["markers"])
    assert np.abs(b["markers"][valid] - a["markers"][valid]).max() > 1e-3
    for label in ("depth", "area", "position_region", "shape", "texture", "slide_deg", "twist_sign"):
        np.testing.assert_array_equal(b[label], a[label], err_msg=label)
    # The frames are taken by sensor units as in a generated real-proxy dataset, each recorded with its
    # calibration and rest frame; the loader measures against them.
    units = copy.metadata["sensor_units"]
    np.testing.assert_array_equal(b["sensor_unit"], b["touch"] % len(units))
    assert len(units) == gen.GeneratorConfig().proxy_units and len({u["geometry_scale"] for u in units}) == len(units)
    rests = unit_rest_frames(copy.metadata, np.asarray(copy.metadata["marker_rest"], np.float32))
    np.testing.assert_allclose(rests[1], np.asarray(clean.metadata["marker_rest"]) * units[1]["geometry_scale"], atol=1e-5)
    batch = TactileLoader(copy, LoaderConfig(batch_size=4, split="test", shuffle=False, captions=False, prefetch=0)).batch(np.arange(4))
    assert batch["points"].shape == (4, 529, 3) and np.isfinite(batch["points"]).all()
    # Rerunning with the same config resumes the finished copy; a proxy dataset is refused as a source.
    assert len(perturbed_test_copy(clean.root, tmp_path / "all", RealProxyConfig())) == len(copy)
    proxy_root = tmp_path / "proxy"
    gen.generate(gen.GeneratorConfig(num_samples=16, touches_per_shard=8, real_proxy=True, touch=TouchConfig(points=16_384)), proxy_root)
    with pytest.raises(ValueError, match="already a real-proxy"):
        perturbed_test_copy(proxy_root, tmp_path / "twice", RealProxyConfig())


def test_each_row_switches_off_one_effect():
    rows = ablation_configs()
    assert rows["all effects"] == RealProxyConfig()
    for name, fields in EFFECTS.items():
        row = dataclasses.asdict(rows[f"without {name}"])
        changed = {k for k, v in row.items() if v != dataclasses.asdict(RealProxyConfig())[k]}
        assert changed == set(fields), name
