"""The pretraining loader (data.loader, data.augment, data.prefetch) and the regression targets (data.targets)."""

from __future__ import annotations

import dataclasses
import gc
import threading
import time

import numpy as np
import pytest

from fgcltp_jax.data import generate as gen
from fgcltp_jax.data import store
from fgcltp_jax.data import targets as T
from fgcltp_jax.data import augment
from fgcltp_jax.data.augment import AugmentConfig
from fgcltp_jax.data.loader import LoaderConfig, TactileLoader, caption_hash
from fgcltp_jax.data.touches import TouchConfig
from fgcltp_jax.text.tokenizer import TextTokenizer
from fgcltp_jax.sensor.profiles import get_profile
from fgcltp_jax.sensor.unified import CANONICAL_SIDE, UNIFIED_POINTS


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("loader") / "ds"
    # test_fraction 0.3 so that the 8 touches of this seed give both splits (6 train, 2 test touches).
    config = gen.GeneratorConfig(num_samples=48, touches_per_shard=4, test_fraction=0.3, touch=TouchConfig(points=16384))
    return gen.generate(config, root)


@pytest.fixture(scope="module")
def tokenizer():
    return TextTokenizer.from_pretrained()


@pytest.fixture(scope="module")
def splits(dataset):
    split = dataset.field("split")
    assert (split == 0).sum() >= 12 and (split == 1).sum() >= 6, "fixture must hold both splits"
    return split


def make(dataset, tokenizer, **kw) -> TactileLoader:
    return TactileLoader(dataset, LoaderConfig(**kw), tokenizer)


def collect(loader, epoch=0):
    return list(loader.epoch(epoch))


def cat(batches, key):
    return np.concatenate([b[key] for b in batches], axis=0)


def plain(dataset, tokenizer, **kw):
    """All samples in stored order, no augmentation, base captions."""
    base = dict(batch_size=16, split="all", shuffle=False, drop_last=False, paraphrases=False)
    base.update(kw)
    return make(dataset, tokenizer, **base)


def angle_diff(a, b, period):
    d = np.mod(np.asarray(a, np.float64) - np.asarray(b, np.float64), period)
    return np.minimum(d, period - d)


# ------------------------------------------------------------------------------------------------ shapes


@pytest.mark.parametrize("channels", [3, 6])
def test_shapes_and_dtypes(dataset, tokenizer, channels):
    loader = make(dataset, tokenizer, batch_size=8, displacement_channels=channels == 6, max_text_length=48)
    batches = collect(loader)
    assert len(batches) == len(loader) == loader.steps_per_epoch == loader.num_samples // 8
    h, w = dataset.metadata["profile"]["image_size"]
    k = len(T.REGRESSION_TARGETS)
    expected = {
        "points": ((8, UNIFIED_POINTS, channels), np.float32),
        "image": ((8, h, w, 3), np.float32),
        "input_ids": ((8, 48), np.int32),
        "attention_mask": ((8, 48), np.int32),
        "caption_id": ((8,), np.int64),
        "targets": ((8, k), np.float32),
        "target_valid": ((8, k), bool),
        "depth": ((8,), np.float32),
        "area": ((8,), np.float32),
        "position_px": ((8, 2), np.float32),
        "position_valid": ((8,), bool),
        "position_region": ((8,), np.int8),
        "axis_deg": ((8,), np.float32),
        "axis_valid": ((8,), bool),
        "slide_deg": ((8,), np.float32),
        "slide_valid": ((8,), bool),
        "twist_sign": ((8,), np.int8),
        "twist_valid": ((8,), bool),
        "shape": ((8,), np.int8),
        "shape_valid": ((8,), bool),
        "object_class": ((8,), np.int16),
        "texture": ((8,), np.int16),
        "texture_valid": ((8,), bool),
        "object": ((8,), np.int16),
        "touch": ((8,), np.int32),
        "index": ((8,), np.int64),
        "rotation_deg": ((8,), np.float32),
    }
    for b in batches:
        assert set(b) == set(expected)
        for key, (shape, dtype) in expected.items():
            assert b[key].shape == shape, key
            assert b[key].dtype == np.dtype(dtype), key
        assert np.all(np.isfinite(b["points"]))
        assert 0.0 <= b["image"].min() and b["image"].max() <= 1.0
        assert np.all(b["input_ids"][:, 0] == tokenizer.cls_id)
        assert np.all(b["attention_mask"].sum(1) > 2)


# ---------------------------------------------------------------------------------- sampling and splits


def test_determinism_and_epoch_orders(dataset, tokenizer, splits):
    loader = make(dataset, tokenizer, batch_size=8, seed=3)
    a, b = collect(loader, 0), collect(loader, 0)
    for x, y in zip(a, b, strict=True):
        assert set(x) == set(y)
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)
    other = collect(loader, 1)
    assert not np.array_equal(cat(a, "index"), cat(other, "index"))
    # A second loader with the same config gives the same stream.
    again = collect(make(dataset, tokenizer, batch_size=8, seed=3), 0)
    np.testing.assert_array_equal(cat(a, "caption_id"), cat(again, "caption_id"))
    np.testing.assert_array_equal(cat(a, "points"), cat(again, "points"))
    # Resuming mid-epoch gives the same later batches.
    resumed = list(loader.epoch(0, start=2))
    assert len(resumed) == len(a) - 2
    np.testing.assert_array_equal(cat(resumed, "points"), cat(a[2:], "points"))
    np.testing.assert_array_equal(cat(resumed, "input_ids"), cat(a[2:], "input_ids"))
    # drop_last (train default) drops the remainder only.
    assert cat(a, "index").size == (splits == 0).sum() // 8 * 8


def test_every_training_sample_once_without_drop_last(dataset, tokenizer, splits):
    loader = make(dataset, tokenizer, batch_size=10, drop_last=False)
    train = np.nonzero(splits == 0)[0]
    for epoch in (0, 1):
        batches = collect(loader, epoch)
        assert len(batches) == len(loader) == -(-train.size // 10)
        assert batches[-1]["index"].shape == (train.size % 10 or 10,)
        seen = cat(batches, "index")
        assert seen.size == train.size
        np.testing.assert_array_equal(np.sort(seen), train)


def test_split_filtering(dataset, tokenizer, splits):
    test = collect(make(dataset, tokenizer, batch_size=4, split="test", shuffle=False))
    idx = cat(test, "index")
    np.testing.assert_array_equal(idx, np.nonzero(splits == 1)[0])  # test split keeps its last batch
    everything = collect(make(dataset, tokenizer, batch_size=16, split="all", drop_last=False))
    assert np.sort(cat(everything, "index")).tolist() == list(range(len(dataset)))
    # Labels passed through are the stored labels of those samples.
    np.testing.assert_array_equal(cat(test, "object"), dataset.field("object")[idx])
    np.testing.assert_array_equal(cat(test, "depth"), dataset.field("depth")[idx])


def test_clear_errors(dataset, tokenizer, splits, tmp_path):
    with pytest.raises(ValueError, match="larger than split"):
        make(dataset, tokenizer, batch_size=int((splits == 0).sum()) + 1)
    with pytest.raises(ValueError, match="split"):
        LoaderConfig(split="validation")
    with pytest.raises(ValueError, match="caption_style"):
        LoaderConfig(caption_style="poems")
    # A dataset without test samples: copy the fixture with every split set to train.
    shards = [dict(dataset.shard(i)) for i in range(dataset.num_finished_shards)]
    for s in shards:
        s["split"] = np.zeros_like(s["split"])
    only_train = store.write_dataset(
        tmp_path / "train_only", fields=dataset.fields, num_shards=len(shards),
        make_shard=lambda i: {k: np.asarray(v) for k, v in shards[i].items()}, metadata=dataset.metadata,
    )
    with pytest.raises(ValueError, match="no samples"):
        TactileLoader(only_train, LoaderConfig(split="test"), tokenizer)


# --------------------------------------------------------------------------------------------- captions


def test_captions_by_style(dataset, tokenizer):
    tokens = cat(collect(plain(dataset, tokenizer, caption_style="tokens")), "input_ids")
    words = cat(collect(plain(dataset, tokenizer, caption_style="words")), "input_ids")
    assert np.all((tokens >= tokenizer.base_vocab_size).any(axis=1)), "every tokens caption has numeric ids"
    assert not np.any(words >= tokenizer.base_vocab_size), "words captions have no numeric ids"
    assert np.all(tokens < tokenizer.vocab_size)


def test_caption_ids_and_paraphrases(dataset, tokenizer):
    base = plain(dataset, tokenizer)
    texts = base.captions(np.arange(len(dataset)))
    batches = collect(base)
    np.testing.assert_array_equal(cat(batches, "caption_id"), [caption_hash(t) for t in texts])
    assert caption_hash(texts[0]) == caption_hash(str(texts[0]))
    # Paraphrases: a fixed-seed choice per (seed, epoch, index); some change between epochs.
    para = plain(dataset, tokenizer, paraphrases=True, seed=5)
    e0, e1 = para.captions(np.arange(len(dataset)), 0), para.captions(np.arange(len(dataset)), 1)
    assert e0 == para.captions(np.arange(len(dataset)), 0)
    assert e0 != e1
    assert e0 != texts  # not only base descriptions
    ids0 = cat(collect(para, 0), "caption_id")
    np.testing.assert_array_equal(ids0, [caption_hash(t) for t in e0])


# ---------------------------------------------------------------------------------------------- targets


def test_targets_valid_and_decode(dataset, tokenizer):
    batches = collect(plain(dataset, tokenizer))
    tgt, valid = cat(batches, "targets"), cat(batches, "target_valid")
    assert np.all(np.isfinite(tgt))
    assert np.all((tgt[valid] >= 0) & (tgt[valid] <= 1))
    assert np.all(tgt[~valid] == 0)
    col = T.TARGET_INDEX
    for name, mask in T.TARGET_MASKS.items():
        want = np.ones(len(dataset), bool) if mask is None else dataset.field(mask)
        np.testing.assert_array_equal(valid[:, col[name]], want, err_msg=name)

    image_size = dataset.metadata["profile"]["image_size"]
    dec = T.decode_targets(tgt, image_size)
    depth = dataset.field("depth")
    assert depth.max() < T.DEPTH_SCALE_MM
    np.testing.assert_allclose(dec["depth"], depth, atol=1e-6 * 4)
    np.testing.assert_allclose(dec["area"], dataset.field("area"), atol=1e-6)
    pv = dataset.field("position_valid")
    np.testing.assert_allclose(dec["position_px"][pv], dataset.field("position_px")[pv], atol=1e-4)
    av, sv = dataset.field("axis_valid"), dataset.field("slide_valid")
    assert av.any() and sv.any()
    assert np.all(angle_diff(dec["axis_deg"][av], dataset.field("axis_deg")[av], 180.0) < 1e-3)
    assert np.all(angle_diff(dec["slide_deg"][sv], dataset.field("slide_deg")[sv], 360.0) < 1e-3)
    assert np.all((dec["axis_deg"] >= 0) & (dec["axis_deg"] < 180))
    assert np.all((dec["slide_deg"] >= 0) & (dec["slide_deg"] < 360))


def test_targets_edge_angles():
    batch = {
        "depth": np.array([0.0, 5.0, 1.0]), "area": np.array([0.0, 1.0, 0.5]),
        "position_px": np.array([[0.0, 128.0], [np.nan, np.nan], [64.0, 32.0]]),
        "position_valid": np.array([True, False, True]),
        "axis_deg": np.array([179.9995, 0.0, 90.0]), "axis_valid": np.array([True, True, False]),
        "slide_deg": np.array([359.9995, 180.0, np.nan]), "slide_valid": np.array([True, True, False]),
    }
    tgt, valid = T.targets_from_labels(batch, (128, 128))
    assert tgt.shape == (3, T.NUM_TARGETS) and tgt.dtype == np.float32
    assert tgt[1, T.TARGET_INDEX["depth"]] == 1.0  # clipped at 4 mm
    assert not valid[1, T.TARGET_INDEX["pos_x"]] and not valid[2, T.TARGET_INDEX["slide_sin"]]
    dec = T.decode_targets(tgt, (128, 128))
    assert angle_diff(dec["axis_deg"][0], 179.9995, 180.0) < 1e-3
    assert angle_diff(dec["slide_deg"][0], 359.9995, 360.0) < 1e-3
    assert abs(dec["slide_deg"][1] - 180.0) < 1e-3
    np.testing.assert_allclose(dec["position_px"][[0, 2]], [[0.0, 128.0], [64.0, 32.0]], atol=1e-4)
    assert "position_px" not in T.decode_targets(tgt)


# ----------------------------------------------------------------------------------------- augmentation


def test_rotation_by_90_rotates_labels_points_and_image(dataset, tokenizer):
    base = collect(plain(dataset, tokenizer, displacement_channels=True))
    aug = AugmentConfig(rotation_deg=90.0, fixed_rotation=True)
    rot = collect(plain(dataset, tokenizer, displacement_channels=True, augment=aug))
    get = lambda bs, k: cat(bs, k)  # noqa: E731
    assert np.all(get(rot, "rotation_deg") == 90.0)  # a centred square face: nothing leaves the image
    np.testing.assert_array_equal(get(rot, "index"), get(base, "index"))

    sv = get(base, "slide_valid")
    assert sv.any()
    np.testing.assert_array_less(angle_diff(get(rot, "slide_deg")[sv], get(base, "slide_deg")[sv] + 90.0, 360.0), 1e-3)
    av = get(base, "axis_valid")
    np.testing.assert_array_less(angle_diff(get(rot, "axis_deg")[av], get(base, "axis_deg")[av] + 90.0, 180.0), 1e-3)
    # Image coordinates (u right, v down) on a square image: a 90-degree turn counter-clockwise maps
    # (u, v) to (v, H - u).
    h, w = dataset.metadata["profile"]["image_size"]
    assert h == w
    pv = get(base, "position_valid")
    pos, pos_r = get(base, "position_px")[pv], get(rot, "position_px")[pv]
    np.testing.assert_allclose(pos_r, np.stack([pos[:, 1], h - pos[:, 0]], -1), atol=1e-3)
    # Targets follow the rotated labels.
    dec = T.decode_targets(get(rot, "targets"), (h, w))
    np.testing.assert_array_less(angle_diff(dec["slide_deg"][sv], get(base, "slide_deg")[sv] + 90.0, 360.0), 1e-3)
    # Regions: the top-left third goes to the bottom-left third, and so on.
    region, region_r = get(base, "position_region")[pv], get(rot, "position_region")[pv]
    row, col = region // 3, region % 3
    np.testing.assert_array_equal(region_r, (2 - col) * 3 + row)

    # The unified displacement field rotated: D'(R p) = R D(p), on the canonical grid node (r, c) ->
    # (c, n - 1 - r).
    n = CANONICAL_SIDE
    disp = get(base, "points")[..., 3:].reshape(-1, n, n, 3)
    disp_r = get(rot, "points")[..., 3:].reshape(-1, n, n, 3)
    r, c = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    expected = np.empty_like(disp)
    expected[:, c, n - 1 - r, 0] = -disp[:, r, c, 1]
    expected[:, c, n - 1 - r, 1] = disp[:, r, c, 0]
    expected[:, c, n - 1 - r, 2] = disp[:, r, c, 2]
    np.testing.assert_allclose(disp_r, expected, atol=1e-6)
    assert np.abs(disp).max() > 1e-3  # the check is not vacuous
    # Depth survives the rotation; the image turned with the cloud (np.rot90 = counter-clockwise).
    np.testing.assert_allclose(get(rot, "points")[..., 2].min(1), get(base, "points")[..., 2].min(1), atol=1e-6)
    np.testing.assert_allclose(get(rot, "image"), np.rot90(get(base, "image"), 1, axes=(1, 2)), atol=2e-3)


def test_random_rotation_keeps_labels_consistent(dataset, tokenizer):
    aug = AugmentConfig(rotation_deg=180.0)
    rot = collect(plain(dataset, tokenizer, augment=aug, split="all"))
    base = collect(plain(dataset, tokenizer, split="all"))
    phi = cat(rot, "rotation_deg")
    assert np.all(np.abs(phi) <= 180.0) and np.unique(phi).size > 10
    sv = cat(base, "slide_valid")
    np.testing.assert_array_less(angle_diff(cat(rot, "slide_deg")[sv], cat(base, "slide_deg")[sv] + phi[sv], 360.0), 1e-3)
    h, w = dataset.metadata["profile"]["image_size"]
    pv = cat(base, "position_valid")
    p = cat(rot, "position_px")[pv]
    assert np.all((p >= 0) & (p <= [w, h]))
    # Position rotated about the image centre: the distance to it is kept.
    centre = np.array([w / 2, h / 2])
    np.testing.assert_allclose(np.linalg.norm(p - centre, axis=1), np.linalg.norm(cat(base, "position_px")[pv] - centre, axis=1), atol=1e-3)
    assert np.all(np.isfinite(cat(rot, "points")))
    tgt, valid = cat(rot, "targets"), cat(rot, "target_valid")
    assert np.all((tgt[valid] >= 0) & (tgt[valid] <= 1))


def test_marker_dropout_leaves_a_finite_cloud(dataset, tokenizer):
    base = collect(plain(dataset, tokenizer, displacement_channels=True))
    drop = collect(plain(dataset, tokenizer, displacement_channels=True, augment=AugmentConfig(marker_dropout=0.5)))
    pts, pts_d = cat(base, "points"), cat(drop, "points")
    assert np.all(np.isfinite(pts_d))
    assert not np.array_equal(pts, pts_d)
    # Dropout resamples the same field from fewer markers: close on average, off near sharp edges.
    assert np.abs(pts - pts_d).mean() < 0.005 and np.abs(pts - pts_d).max() < 0.3
    np.testing.assert_array_equal(cat(base, "targets"), cat(drop, "targets"))


@pytest.mark.parametrize("channels", [False, True])
def test_points_from_markers_equal_the_loaders_clouds(dataset, tokenizer, channels):
    batch = next(iter(plain(dataset, tokenizer, displacement_channels=channels)))
    markers = dataset.field("markers")[batch["index"]]
    rest = np.asarray(dataset.metadata["marker_rest"])
    np.testing.assert_array_equal(augment.points_from_markers(markers, rest, channels), batch["points"])
    one = augment.points_from_markers(markers[3], rest, displacement_channels=channels)
    assert one.shape == (UNIFIED_POINTS, 6 if channels else 3) and one.dtype == np.float32
    np.testing.assert_allclose(one, batch["points"][3], atol=1e-6)
    # Any sensor's lattice, e.g. dmtac's 400 markers (the scenes' pads): a rest frame is flat and still.
    pad = get_profile("dmtac").marker_rest()
    still = augment.points_from_markers(pad, pad, displacement_channels=True)
    assert still.shape == (UNIFIED_POINTS, 6) and np.all(still[:, 2:] == 0.0)
    with pytest.raises(ValueError, match="N = 400"):
        augment.points_from_markers(markers[0], pad)


def test_batch_of_given_indices_equals_the_epochs(dataset, tokenizer):
    loader = make(dataset, tokenizer, batch_size=8, seed=3, augment=AugmentConfig(marker_dropout=0.1, rotation_deg=20.0), prefetch=0)
    first = next(iter(loader.epoch(1)))
    again = loader.batch(first["index"], epoch=1)
    assert again.keys() == first.keys()
    for key in first:
        np.testing.assert_array_equal(again[key], first[key], err_msg=key)
    with pytest.raises(IndexError, match="indices"):
        loader.batch([len(dataset)])


def test_captions_need_a_tokenizer(dataset):
    with pytest.raises(ValueError, match="tokenizer"):
        TactileLoader(dataset, LoaderConfig())


def test_points_keep_absolute_depth(dataset, tokenizer):
    batches = collect(plain(dataset, tokenizer))
    pts = cat(batches, "points")
    depth = cat(batches, "depth")
    np.testing.assert_allclose(pts[..., 2].min(axis=1) * 10.0, -depth, atol=0.05)
    assert depth.max() > 1.0  # deep presses present


# -------------------------------------------------------------------------------------------- prefetch


def _settle(count, timeout=5.0):
    end = time.monotonic() + timeout
    while threading.active_count() > count and time.monotonic() < end:
        gc.collect()
        time.sleep(0.02)
    return threading.active_count()


def test_prefetch_reraises_worker_errors_without_leaking(dataset, tokenizer):
    before = threading.active_count()
    loader = make(dataset, tokenizer, batch_size=4, prefetch=2)
    original = loader.batch
    calls = []

    def flaky(idx, epoch):
        calls.append(epoch)
        if len(calls) == 2:
            raise RuntimeError("boom in the worker")
        return original(idx, epoch)

    loader.batch = flaky
    it = loader.epoch(0)
    first = next(it)
    assert first["points"].shape[0] == 4
    with pytest.raises(RuntimeError, match="boom in the worker"):
        next(it)
    with pytest.raises(StopIteration):
        next(it)
    del it
    assert _settle(before) == before


def test_prefetch_stops_on_close_and_on_garbage_collection(dataset, tokenizer):
    before = threading.active_count()
    loader = make(dataset, tokenizer, batch_size=4, prefetch=1)
    it = loader.epoch(0)
    next(it)
    assert threading.active_count() == before + 1
    it.close()
    assert _settle(before) == before
    with loader.epoch(1) as it2:
        next(it2)
    assert _settle(before) == before
    it3 = loader.epoch(2)
    next(it3)
    del it3
    assert _settle(before) == before
    # Prefetched and synchronous streams are equal.
    sync = dataclasses.replace(loader.config, prefetch=0)
    a = collect(loader, 4)
    b = collect(TactileLoader(dataset, sync, tokenizer), 4)
    for x, y in zip(a, b, strict=True):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)
    assert _settle(before) == before


def test_worker_processes_give_the_same_batches(dataset, tokenizer):
    """Batches built in worker processes equal those built in-process, byte for byte, from any start."""
    config = LoaderConfig(batch_size=6, seed=3, augment=AugmentConfig(marker_dropout=0.1, rotation_deg=20.0), prefetch=0)
    local = TactileLoader(dataset, config, tokenizer=tokenizer)
    pooled = TactileLoader(dataset, dataclasses.replace(config, workers=2, prefetch=1), tokenizer=tokenizer)
    early = TactileLoader(dataset, dataclasses.replace(config, workers=2, prefetch=0), tokenizer=tokenizer)
    early.start_workers()  # spawning in the background: a close at once neither hangs nor leaves them
    early.close()
    assert early._pool is None
    pooled.start_workers()  # started ahead, as the train loop does, they give the same batches
    try:
        for epoch, start in ((0, 0), (1, 1)):
            a = list(local.epoch(epoch, start=start))
            b = list(pooled.epoch(epoch, start=start))
            assert len(a) == len(b) > 0
            for x, y in zip(a, b):
                assert x.keys() == y.keys()
                for k in x:
                    np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    finally:
        pooled.close()
    assert pooled._pool is None
    with pytest.raises(ValueError, match="workers"):
        LoaderConfig(workers=-2)


def test_a_loader_without_captions_builds_the_same_arrays(dataset, tokenizer):
    config = LoaderConfig(batch_size=8, shuffle=False, split="all", augment=AugmentConfig(), prefetch=0)
    with_text = next(iter(TactileLoader(dataset, config, tokenizer=tokenizer)))
    bare_loader = TactileLoader(dataset, dataclasses.replace(config, captions=False))
    assert bare_loader.tokenizer is None  # none needed, none given
    bare = next(iter(bare_loader))
    assert "input_ids" in with_text and not {"input_ids", "attention_mask", "caption_id"} & set(bare)
    for key in bare:
        np.testing.assert_array_equal(bare[key], with_text[key], err_msg=key)


def test_a_loader_of_one_input_builds_it_alone_and_the_same(dataset, tokenizer):
    """``inputs``: a point encoder's loader builds no images, an image encoder's no clouds; what they do
    build, the labels and the targets equal the two-input loader's, with augmentation on (one draw per sample)."""
    config = LoaderConfig(batch_size=8, shuffle=False, split="all", prefetch=0, captions=False,
                          augment=AugmentConfig(rotation_deg=15.0, marker_dropout=0.05))
    both = next(iter(TactileLoader(dataset, config)))
    for inputs, absent in ((("points",), "image"), (("image",), "points"), ((), None)):
        one = TactileLoader(dataset, dataclasses.replace(config, inputs=inputs))
        batch = next(iter(one))
        assert absent not in batch and set(batch) == set(both) - ({"points", "image"} - set(inputs))
        for key in batch:
            np.testing.assert_array_equal(batch[key], both[key], err_msg=f"{inputs}: {key}")
    for bad in (("points", "points"), ("depth",), "points"):
        with pytest.raises(ValueError, match="inputs"):
            LoaderConfig(inputs=bad)


def test_an_eval_loader_builds_its_encoders_input_alone(dataset, tokenizer):
    from fgcltp_jax.eval.features import eval_loader
    from tests.conftest import tiny_config

    point_run = tiny_config(str(dataset.root), "unused")
    image_run = dataclasses.replace(point_run, model=dataclasses.replace(point_run.model, variant="image2d"))
    points = next(iter(eval_loader(point_run, str(dataset.root), "test", batch_size=4).epoch(0)))
    images = next(iter(eval_loader(image_run, str(dataset.root), "test", batch_size=4).epoch(0)))
    assert "points" in points and "image" not in points
    assert "image" in images and "points" not in images
