"""The dataset generator end to end: determinism, resume, splits, the CLIs."""

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from fgcltp_jax.data import generate as gen
from fgcltp_jax.data import labels, store
from fgcltp_jax.data.touches import TouchConfig, depth_tolerance
from fgcltp_jax.objects import vocab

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
    # The deformation shape is valid exactly with contact; the object's class is its tag.
    shape, shape_valid = ds.field("shape"), ds.field("shape_valid")
    assert (shape_valid == ds.field("position_valid")).all() and (shape[~shape_valid] == -1).all()
    assert np.isin(shape[shape_valid], np.arange(len(labels.SHAPE_CLASSES))).all()
    tags = [ds.metadata["objects"][o]["shape"] for o in ds.field("object")]
    assert [vocab.SHAPE_CLASSES[c] for c in ds.field("object_class")] == tags
    assert ds.metadata["vocab"]["shape"] == list(labels.SHAPE_CLASSES)
    assert ds.metadata["config"]["num_samples"] == 48 and len(ds.metadata["objects"]) == 136
    ds.verify()


def test_no_frame_deeper_than_commanded_and_the_redraws_counted(tiny):
    _, ds = tiny
    realised = ds.field("depth_map").astype(np.float32).reshape(len(ds), -1).max(axis=1)
    float16 = 2e-3  # the depth map is stored as float16
    assert (realised <= ds.field("motion_depth") + depth_tolerance(gen.get_profile(TINY.profile)) + float16).all()
    assert ds.metadata["generator_version"] == gen.GENERATOR_VERSION == 4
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


def test_different_seed_differs_and_split_by_object(tiny, tmp_path):
    assert gen.GeneratorConfig().split_by_object is False  # the paper's split, by touch, is the default
    config = dataclasses.replace(TINY, num_samples=48, seed=3, split_by_object=True, test_fraction=0.5)
    ds = gen.generate(config, tmp_path / "by_object")
    held = set(ds.metadata["test_objects"])
    assert len(held) == 68
    objects, split = ds.field("object"), ds.field("split")
    assert all((o in held) == bool(s) for o, s in zip(objects, split))
    # Whole objects are held out: no object has a frame in both splits, and both splits have some.
    train, test = set(objects[split == 0].tolist()), set(objects[split == 1].tolist())
    assert train and test and not train & test
    assert not np.array_equal(objects, tiny[1].field("object"))  # seed 3 touches other objects than seed 0


def test_shards_of_every_size_run_one_compiled_simulation(tiny, tmp_path):
    """On the CPU a call of the simulation is a fixed number of touches (a short shard is padded), so
    datasets of other shard sizes reuse the program the first one compiled (each size compiled its own)."""
    profile = gen.get_profile(TINY.profile)
    per_call = gen.touches_per_call(TINY.touch.frames)
    assert per_call is not None and per_call != TINY.touches_per_shard
    simulate, heights = gen._simulate_fn(profile, TINY.touch, "clean"), gen._heights_fn(profile, TINY.touch)
    compiled = simulate._cache_size(), heights._cache_size()  # tiny's programs
    other = gen.generate(dataclasses.replace(TINY, num_samples=3 * TINY.touch.frames, touches_per_shard=2), tmp_path / "other")
    assert len(other) == 18 and sorted(set(other.field("touch").tolist())) == [0, 1, 2] and other.complete
    assert (simulate._cache_size(), heights._cache_size()) == compiled


def test_the_accelerators_one_call_a_shard_gives_the_cpus_dataset(tmp_path, monkeypatch):
    """Where the sensor vectorises a whole batch (accelerators: ``default_chunk`` None) a shard is one
    call; its dataset is the CPU's fixed calls' up to rounding: the same labels, the floats within it."""
    from fgcltp_jax.sensor import model

    config = dataclasses.replace(TINY, num_samples=2 * TINY.touch.frames, touches_per_shard=2)
    cpu = gen.generate(config, tmp_path / "cpu")
    monkeypatch.setattr(model, "default_chunk", lambda: None)
    assert gen.touches_per_call(TINY.touch.frames) is None
    whole = gen.generate(config, tmp_path / "whole")
    for spec in gen.fields(gen.get_profile(TINY.profile)):
        a, b = cpu.field(spec.name), whole.field(spec.name)
        if spec.name == "image" or np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), rtol=1e-4, atol=2e-3 if spec.name != "image" else 1.0,
                                       err_msg=spec.name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=spec.name)


def test_ensure_generated_regenerates_its_own_stale_dataset(tmp_path):
    config = dataclasses.replace(TINY, num_samples=8, touches_per_shard=2)
    root = tmp_path / "small"
    first = gen.ensure_generated(config, root)
    assert first.complete and gen.ensure_generated(config, root).root == first.root  # present: used as it is
    manifest = root / store.MANIFEST_NAME
    m = json.loads(manifest.read_text())
    m["metadata"]["generator_version"] = gen.GENERATOR_VERSION - 1  # as if an older generator wrote it,
    del m["metadata"]["config"]["proxy_units"]  # before a field (here at its default) existed
    manifest.write_text(json.dumps(m))
    again = gen.ensure_generated(config, root)
    assert again.metadata["generator_version"] == gen.GENERATOR_VERSION
    gen.generate(config, tmp_path / "fresh")
    assert digest(root) == digest(tmp_path / "fresh")  # generated anew, not patched
    old = tmp_path / f"small.v{gen.GENERATOR_VERSION - 1}"  # the stale one, moved aside
    assert json.loads((old / store.MANIFEST_NAME).read_text())["metadata"]["generator_version"] == gen.GENERATOR_VERSION - 1
    # Another config's old dataset is not this config's to replace: the store's version error.
    m["metadata"]["config"]["seed"] = 99
    manifest.write_text(json.dumps(m))
    with pytest.raises(store.DatasetError, match="generator_version"):
        gen.ensure_generated(config, root)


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


def test_real_proxy_dataset_has_the_same_touches_and_labels_and_its_twin_comes_from_one_simulation(tiny, tmp_path, capsys):
    root, clean = tiny
    proxy = gen.generate(gen.proxy_twin(TINY), tmp_path / "proxy_alone")
    for name in ("depth", "area", "object", "motion_depth", "axis_valid"):
        np.testing.assert_array_equal(proxy.field(name), clean.field(name))
    markers = proxy.field("markers")
    lost = np.isnan(markers).any(axis=-1)
    assert 0 < lost.mean() < 0.1  # the tracker loses a few markers
    assert not np.allclose(markers[~lost], clean.field("markers")[~lost])
    # The frames of a touch are one sensor unit's; the units take turns and each has its own
    # calibration, recorded with its rest frame (the lattice through that calibration).
    units, touch = proxy.field("sensor_unit"), proxy.field("touch")
    np.testing.assert_array_equal(units, touch % TINY.proxy_units)
    records = proxy.metadata["sensor_units"]
    scales = [u["geometry_scale"] for u in records]
    assert len(records) == TINY.proxy_units == len(set(scales)) and len({u["force_scale"] for u in records}) == len(records)
    nominal = np.asarray(proxy.metadata["marker_rest"])
    for unit in records:
        np.testing.assert_allclose(unit["marker_rest"], nominal * unit["geometry_scale"], atol=1e-5)
    # A clean dataset: one ideal unit at the nominal rest, which took every frame.
    assert (clean.field("sensor_unit") == 0).all()
    assert clean.metadata["sensor_units"] == [{"geometry_scale": 1.0, "force_scale": 1.0, "marker_rest": clean.metadata["marker_rest"]}]

    # The two from one simulation, both folders fresh: every file is the one each generation writes alone.
    def files(folder):  # the dataset's own files (not a reader's cache beside them)
        return {k: v for k, v in digest(folder).items() if not k.startswith(".")}

    alone = tmp_path / "proxy_alone"
    gen.generate(TINY, tmp_path / "clean", proxy_root=tmp_path / "proxy")
    assert files(tmp_path / "clean") == files(root) and files(tmp_path / "proxy") == files(alone)
    # The clean folder complete and the twin's killed after its first shard: each resumes on its own.
    manifest = json.loads((alone / store.MANIFEST_NAME).read_text())
    manifest["shards"] = manifest["shards"][:1]
    manifest["num_samples"] = manifest["shards"][0]["num_samples"]
    (tmp_path / "proxy" / store.MANIFEST_NAME).write_text(json.dumps(manifest))
    before = files(tmp_path / "clean")
    gen.generate(TINY, tmp_path / "clean", proxy_root=tmp_path / "proxy")
    assert files(tmp_path / "clean") == before and files(tmp_path / "proxy") == files(alone)
    with pytest.raises(ValueError, match="real_proxy=False"):
        gen.generate(gen.proxy_twin(TINY), tmp_path / "x", proxy_root=tmp_path / "y")
    # The command line's --proxy-twin writes DIR and DIR_proxy.
    from data_tools import generate as generate_cli

    args = ["--out", str(tmp_path / "cli"), "--config.num-samples", "24", "--config.touches-per-shard", "4", "--config.touch.points", "16384"]
    generate_cli.main([*args, "--proxy-twin"])
    cli, twin = store.open_dataset(tmp_path / "cli"), store.open_dataset(tmp_path / "cli_proxy")
    assert len(cli) == len(twin) == 24 and twin.metadata["config"]["real_proxy"] and not cli.metadata["config"]["real_proxy"]
    np.testing.assert_array_equal(twin.field("depth"), cli.field("depth"))
    with pytest.raises(SystemExit):
        generate_cli.main([*args, "--proxy-twin", "--config.real-proxy"])
    assert "leave --config.real-proxy off" in capsys.readouterr().err


def test_every_short_run_of_touches_holds_out_its_share():
    config = gen.GeneratorConfig(test_fraction=0.1)
    held = np.array([gen._touch_in_test(config, t) for t in range(20_000)])
    assert abs(held.mean() - 0.1) < 1e-3
    windows = held[: 16 * 1000].reshape(-1, 16).sum(axis=1)
    assert windows.min() >= 1 and windows.max() <= 3  # never an empty test split, even at 16 touches
    other = np.array([gen._touch_in_test(gen.GeneratorConfig(seed=1), t) for t in range(200)])
    assert (other != held[:200]).any()  # the seed moves the sequence
