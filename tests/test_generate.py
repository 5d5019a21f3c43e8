"""The dataset generator end to end: determinism, resume, splits, the CLIs."""

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest

from fgcltp_jax.data import generate as gen
from fgcltp_jax.data import store
from fgcltp_jax.data.touches import TouchConfig, depth_tolerance

TINY = gen.GeneratorConfig(num_samples=48, touches_per_shard=4, touch=TouchConfig(points=16_384))


def digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "data"
    return root, gen.generate(TINY, root)


def test_samples_fields_and_labels(tiny):
    root, ds = tiny
    assert len(ds) == 48 and ds.complete
    s = ds[5]
    assert s["markers"].shape == (529, 3) and s["image"].dtype == np.uint8
    assert set(ds.field("frame")) == set(range(TINY.touch.frames))
    # Frames of one touch share object, split and primitive.
    touch = ds.field("touch")
    for name in ("object", "split", "primitive"):
        values = ds.field(name)
        for t in np.unique(touch):
            assert len(np.unique(values[touch == t])) == 1
    # Invalid labels are masked and NaN, never silently zero.
    for value, valid in (("axis_deg", "axis_valid"), ("slide_deg", "slide_valid"), ("twist_rad", "twist_valid")):
        v, ok = ds.field(value), ds.field(valid)
        assert np.isnan(v[~ok]).all() and np.isfinite(v[ok]).all()
    assert (ds.field("depth") >= 0).all() and (ds.field("area") <= 1).all()
    assert ds.metadata["config"]["num_samples"] == 48 and len(ds.metadata["objects"]) == 136
    ds.verify()


def test_no_frame_deeper_than_commanded_and_the_redraws_counted(tiny):
    _, ds = tiny
    realised = ds.field("depth_map").astype(np.float32).reshape(len(ds), -1).max(axis=1)
    float16 = 2e-3  # the depth map is stored as float16
    assert (realised <= ds.field("motion_depth") + depth_tolerance(gen.get_profile(TINY.profile)) + float16).all()
    assert ds.metadata["generator_version"] == gen.GENERATOR_VERSION == 3
    assert [sorted(info) for info in ds.shard_info] == [["redrawn_poses"]] * TINY.num_shards
    assert ds.info_totals()["redrawn_poses"] == sum(info["redrawn_poses"] for info in ds.shard_info)


def test_same_seed_same_bytes_and_resume(tiny, tmp_path):
    root, _ = tiny
    # Interrupt a second run after its first shard, then resume it: identical to the uninterrupted one.
    calls = []

    def flaky(i, objects=gen.load_objects(TINY)):
        calls.append(i)
        if i == 1 and calls.count(1) == 1:
            raise KeyboardInterrupt
        return gen.make_shard(TINY, objects, i)

    other = tmp_path / "again"
    kwargs = dict(fields=gen.fields(gen.get_profile(TINY.profile)), num_shards=TINY.num_shards, metadata=gen.metadata(TINY, gen.load_objects(TINY)))
    with pytest.raises(KeyboardInterrupt):
        store.write_dataset(other, make_shard=flaky, **kwargs)
    store.write_dataset(other, make_shard=flaky, **kwargs)
    assert calls == [0, 1, 1]
    assert digest(other) == digest(root)


def test_different_seed_differs_and_split_by_object(tmp_path):
    config = dataclasses.replace(TINY, num_samples=24, seed=3, split_by_object=True, test_fraction=0.25)
    ds = gen.generate(config, tmp_path / "by_object")
    held = set(ds.metadata["test_objects"])
    assert len(held) == 34
    objects, split = ds.field("object"), ds.field("split")
    assert all((o in held) == bool(s) for o, s in zip(objects, split))


def test_config_errors():
    with pytest.raises(ValueError, match="test_fraction"):
        gen.GeneratorConfig(test_fraction=1.5)
    with pytest.raises(ValueError):
        gen.GeneratorConfig(num_samples=0)


def test_command_lines(tiny, tmp_path, capsys):
    from data_tools import generate as generate_cli
    from data_tools import inspect as inspect_cli

    root, _ = tiny
    gallery, labels_png = inspect_cli.run(inspect_cli.InspectArgs(root=root, out=tmp_path / "inspect", samples=3))
    assert gallery.stat().st_size > 10_000 and labels_png.stat().st_size > 10_000
    out = tmp_path / "cli"
    generate_cli.main(["--out", str(out), "--config.num-samples", "24", "--config.touches-per-shard", "4", "--config.touch.points", "16384"])
    assert len(store.open_dataset(out)) == 24
    from fgcltp_jax.data.store import main as verify_main

    assert verify_main(["verify", str(out)]) == 0
    assert "ok" in capsys.readouterr().out


def test_real_proxy_dataset_has_the_same_touches_and_labels(tiny, tmp_path):
    root, clean = tiny
    proxy = gen.generate(dataclasses.replace(TINY, real_proxy=True), tmp_path / "proxy")
    for name in ("depth", "area", "object", "motion_depth", "axis_valid"):
        np.testing.assert_array_equal(proxy.field(name), clean.field(name))
    markers = proxy.field("markers")
    lost = np.isnan(markers).any(axis=-1)
    assert 0 < lost.mean() < 0.1  # the tracker loses a few markers
    assert not np.allclose(markers[~lost], clean.field("markers")[~lost])


def test_every_short_run_of_touches_holds_out_its_share():
    config = gen.GeneratorConfig(test_fraction=0.1)
    held = np.array([gen._touch_in_test(config, t) for t in range(20_000)])
    assert abs(held.mean() - 0.1) < 1e-3
    windows = held[: 16 * 1000].reshape(-1, 16).sum(axis=1)
    assert windows.min() >= 1 and windows.max() <= 3  # never an empty test split, even at 16 touches
    other = np.array([gen._touch_in_test(gen.GeneratorConfig(seed=1), t) for t in range(200)])
    assert (other != held[:200]).any()  # the seed moves the sequence
