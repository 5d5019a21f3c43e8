"""The sharded dataset store: round trip, determinism, resume after a kill, and corruption detection."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fgcltp_jax.data.store import (
    SCHEMA_VERSION,
    Dataset,
    DatasetError,
    FieldSpec,
    main,
    open_dataset,
    write_dataset,
)

FIELDS = (
    FieldSpec("image", (4, 3), "float32"),
    FieldSpec("mask", (4,), "bool"),
    FieldSpec("label", (), "int16"),
    FieldSpec("raw", (2, 2), "uint8"),
)
LENGTHS = (5, 3, 7)
META = {"generator": {"seed": 7, "noise": 0.1}, "sensor": "gelsight_mini", "objects": ["sphere", "cube"]}


def make_shard(i):
    n = LENGTHS[i]
    rng = np.random.default_rng(i)
    start = sum(LENGTHS[:i])
    return {
        "image": rng.standard_normal((n, 4, 3)).astype(np.float32),
        "mask": rng.random((n, 4)) > 0.5,
        "label": np.arange(start, start + n, dtype=np.int16),
        "raw": rng.integers(0, 256, (n, 2, 2), dtype=np.uint8),
    }


def write(root, make=make_shard, **kw):
    kw.setdefault("fields", FIELDS)
    kw.setdefault("num_shards", len(LENGTHS))
    kw.setdefault("metadata", META)
    return write_dataset(root, make_shard=make, **kw)


def all_bytes(root):
    root = Path(root)
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def expected(name):
    return np.concatenate([make_shard(i)[name] for i in range(len(LENGTHS))])


@pytest.fixture
def ds_root(tmp_path):
    root = tmp_path / "ds"
    write(root)
    return root


def test_round_trip(tmp_path):
    calls = []
    ds = write(tmp_path / "ds", progress=lambda d, n: calls.append((d, n)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    assert len(ds) == ds.num_samples == sum(LENGTHS) and ds.complete
    assert ds.metadata == META and ds.fields == FIELDS
    assert (tmp_path / "ds" / "shards" / "shard_00000" / "image.npy").is_file()
    for f in FIELDS:
        np.testing.assert_array_equal(ds.field(f.name), expected(f.name))
        assert ds.field(f.name).dtype == np.dtype(f.dtype)
    # one sample by global index, across shard boundaries and from the end
    for idx in (0, 4, 5, 7, 8, 14, -1, -15):
        sample = ds[idx]
        for f in FIELDS:
            np.testing.assert_array_equal(sample[f.name], expected(f.name)[idx])
            assert sample[f.name].shape == f.shape
    with pytest.raises(IndexError):
        ds[15]
    with pytest.raises(IndexError):
        ds[-16]
    with pytest.raises(KeyError, match="image"):
        ds.field("nope")
    # memory maps are read-only
    shard = ds.shard(1)
    assert isinstance(shard["image"], np.memmap)
    with pytest.raises(ValueError):
        shard["image"][0, 0, 0] = 1.0
    np.testing.assert_array_equal(shard["label"], make_shard(1)["label"])
    # the manifest
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert m["schema_version"] == SCHEMA_VERSION and m["num_shards"] == 3 and m["num_samples"] == 15
    assert [s["num_samples"] for s in m["shards"]] == list(LENGTHS)
    assert set(m["shards"][0]["files"]["image"]) == {"sha256", "bytes"}
    ds.verify()
    assert open_dataset(tmp_path / "ds").num_samples == 15


def test_batches(ds_root):
    ds = Dataset(ds_root)
    labels = expected("label")
    got = list(ds.batches(4))
    assert [len(b["label"]) for b in got] == [4, 4, 4, 3]
    np.testing.assert_array_equal(np.concatenate([b["label"] for b in got]), labels)
    np.testing.assert_array_equal(np.concatenate([b["image"] for b in got]), expected("image"))
    assert [len(b["label"]) for b in ds.batches(4, drop_last=True)] == [4, 4, 4]
    only = next(ds.batches(2, fields=["label"]))
    assert set(only) == {"label"}
    with pytest.raises(KeyError):
        next(ds.batches(2, fields=["nope"]))

    shuffled = list(ds.batches(4, shuffle=True, seed=3))
    order = np.concatenate([b["label"] for b in shuffled])
    assert sorted(order.tolist()) == labels.tolist() and order.tolist() != labels.tolist()
    again = np.concatenate([b["label"] for b in ds.batches(4, shuffle=True, seed=3)])
    np.testing.assert_array_equal(order, again)
    other = np.concatenate([b["label"] for b in ds.batches(4, shuffle=True, seed=4)])
    assert other.tolist() != order.tolist()
    # samples stay aligned across fields when shuffled
    images = np.concatenate([b["image"] for b in shuffled])
    np.testing.assert_array_equal(images, expected("image")[order])


def test_deterministic_bytes(tmp_path):
    write(tmp_path / "a")
    write(tmp_path / "b")
    a, b = all_bytes(tmp_path / "a"), all_bytes(tmp_path / "b")
    assert "manifest.json" in a and len(a) == 1 + len(FIELDS) * len(LENGTHS)
    assert a == b


def test_resume_after_interruption(tmp_path):
    write(tmp_path / "ref")
    root = tmp_path / "ds"
    calls = []

    def flaky(i):
        calls.append(i)
        if i == 2 and calls.count(2) == 1:
            raise RuntimeError("killed")
        return make_shard(i)

    with pytest.raises(RuntimeError, match="killed"):
        write(root, flaky)
    partial = Dataset(root)
    assert not partial.complete and partial.num_samples == LENGTHS[0] + LENGTHS[1]
    assert not any(p.name.startswith(".tmp") for p in (root / "shards").iterdir())

    progress = []
    ds = write(root, flaky, progress=lambda d, n: progress.append((d, n)))
    assert calls == [0, 1, 2, 2]  # finished shards were not recomputed
    assert progress == [(3, 3)]
    assert ds.complete
    assert all_bytes(root) == all_bytes(tmp_path / "ref")

    # a finished dataset returns at once
    n = len(calls)
    assert write(root, flaky).num_samples == 15 and len(calls) == n


def test_resume_cleans_stale_temp_and_unlisted_shard(tmp_path):
    write(tmp_path / "ref")
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        write(root, lambda i: make_shard(i) if i < 1 else (_ for _ in ()).throw(RuntimeError("killed")))
    shards = root / "shards"
    # a killed run's half-written temp folder ...
    stale = shards / ".tmp-shard_00001-abc"
    stale.mkdir()
    (stale / "image.npy").write_bytes(b"half")
    # ... and a shard renamed into place whose manifest update never happened (with wrong content)
    unlisted = shards / "shard_00001"
    unlisted.mkdir()
    (unlisted / "image.npy").write_bytes(b"garbage")
    (root / ".manifest.json.xyz.json").write_text("{")

    calls = []
    ds = write(root, lambda i: calls.append(i) or make_shard(i))
    assert calls == [1, 2]
    assert not stale.exists()
    assert ds.complete
    assert all_bytes(root) == all_bytes(tmp_path / "ref")
    ds.verify()


def test_different_dataset_in_same_root(ds_root):
    with pytest.raises(DatasetError, match="different dataset.*metadata.*sensor"):
        write(ds_root, metadata={**META, "sensor": "digit"})
    with pytest.raises(DatasetError, match="different dataset.*num_shards"):
        write(ds_root, num_shards=4, make=lambda i: make_shard(i % 3))
    with pytest.raises(DatasetError, match="different dataset.*fields"):
        write(ds_root, fields=FIELDS[:3], make=lambda i: {k: v for k, v in make_shard(i).items() if k != "raw"})


def test_non_empty_folder_without_manifest(tmp_path):
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(DatasetError, match="not empty"):
        write(tmp_path)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a: {**a, "image": a["image"][:, :3]}, r"'image'.*shape"),
        (lambda a: {**a, "mask": a["mask"].astype(np.uint8)}, r"'mask'.*dtype uint8.*bool"),
        (lambda a: {**a, "label": a["label"][:-1]}, r"'label'.*samples"),
        (lambda a: {k: v for k, v in a.items() if k != "raw"}, r"missing fields \['raw'\]"),
        (lambda a: {**a, "extra": a["label"]}, r"unexpected fields \['extra'\]"),
        (lambda a: {k: v[:0] for k, v in a.items()}, r"empty"),
    ],
)
def test_bad_shard_from_make_shard(tmp_path, change, match):
    with pytest.raises(ValueError, match=match):
        write(tmp_path / "ds", lambda i: change(make_shard(i)))


def test_bad_field_spec():
    with pytest.raises(ValueError, match="file name"):
        FieldSpec("a/b", (1,), "float32")
    with pytest.raises(ValueError, match="dtype"):
        FieldSpec("a", (1,), "object")
    with pytest.raises(ValueError, match="numpy dtype"):
        FieldSpec("a", (1,), "nope")
    assert FieldSpec("a", [2], "f4") == FieldSpec("a", (2,), "float32")


def test_flipped_byte_found_by_verify(ds_root):
    path = ds_root / "shards" / "shard_00001" / "image.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    ds = Dataset(ds_root)  # sizes and headers still agree
    with pytest.raises(DatasetError, match=r"shard_00001.image\.npy.*sha256.*1 bad file"):
        ds.verify()
    assert main(["verify", str(ds_root)]) == 1


def test_truncated_file(ds_root):
    path = ds_root / "shards" / "shard_00002" / "raw.npy"
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(DatasetError, match=r"shard_00002.raw\.npy.*bytes.*truncated"):
        Dataset(ds_root)
    with pytest.raises(DatasetError, match=r"shard_00002.raw\.npy"):
        Dataset(ds_root, check_sizes=False).verify()


def test_missing_file(ds_root):
    path = ds_root / "shards" / "shard_00000" / "mask.npy"
    path.unlink()
    with pytest.raises(DatasetError, match=r"shard_00000.mask\.npy.*missing"):
        Dataset(ds_root)
    # calling the writer on a damaged dataset refuses too, rather than building on it
    with pytest.raises(DatasetError, match="mask.npy"):
        write(ds_root)


def test_bad_json_manifest(ds_root):
    (ds_root / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"manifest\.json.*JSON"):
        Dataset(ds_root)
    with pytest.raises(DatasetError, match=r"manifest\.json"):
        write(ds_root)


def test_missing_manifest(tmp_path):
    with pytest.raises(DatasetError, match=r"manifest\.json"):
        Dataset(tmp_path)


def test_schema_version_mismatch(ds_root):
    path = ds_root / "manifest.json"
    m = json.loads(path.read_text())
    m["schema_version"] = 99
    path.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=rf"manifest\.json.*99.*reads schema_version {SCHEMA_VERSION}"):
        Dataset(ds_root)


def test_manifest_fields_disagree_with_header(ds_root):
    path = ds_root / "manifest.json"
    m = json.loads(path.read_text())
    m["fields"][0]["shape"] = [3, 4]  # same byte count, different shape
    path.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"shard_00000.image\.npy.*header.*\(5, 4, 3\)"):
        Dataset(ds_root)
    m["fields"][0]["shape"] = [4, 3]
    m["fields"][0]["dtype"] = "int32"  # same itemsize, different dtype
    path.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"image\.npy.*float32.*int32"):
        Dataset(ds_root)


def test_cli(ds_root):
    out = subprocess.run(
        [sys.executable, "-m", "fgcltp_jax.data.store", "verify", str(ds_root)],
        capture_output=True, text=True, check=False,
    )
    assert out.returncode == 0, out.stderr
    assert "15 samples" in out.stdout and "3/3 shards" in out.stdout
    assert "image: shape (4, 3) dtype float32" in out.stdout and out.stdout.strip().endswith("ok")
    (ds_root / "shards" / "shard_00000" / "label.npy").unlink()
    out = subprocess.run(
        [sys.executable, "-m", "fgcltp_jax.data.store", "verify", str(ds_root)],
        capture_output=True, text=True, check=False,
    )
    assert out.returncode == 1 and "label.npy" in out.stderr


def test_shard_info_is_kept_and_summed(tmp_path):
    ds = write(tmp_path / "ds", lambda i: (make_shard(i), {"redrawn": i, "note": "x"}))
    assert ds.shard_info == [{"redrawn": 0, "note": "x"}, {"redrawn": 1, "note": "x"}, {"redrawn": 2, "note": "x"}]
    assert ds.info_totals() == {"redrawn": 3}
    assert write(tmp_path / "plain").shard_info == [{}, {}, {}]
    with pytest.raises(ValueError, match="info must be a dict"):
        write(tmp_path / "bad", lambda i: (make_shard(i), 3))
