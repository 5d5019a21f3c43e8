"""Zero-shot classification, touch-to-text decoding, real marker clouds and the describe CLI."""

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fgcltp_jax.data import labels, real_clouds
from fgcltp_jax.objects import vocab
from fgcltp_jax.text import numeric_tokens
from fgcltp_jax.eval import describe as describe_mod
from fgcltp_jax.eval.describe import describe_touch
from fgcltp_jax.data.loader import BATCH_LABELS
from fgcltp_jax.eval.features import EvalBatches, eval_loader, extract
from fgcltp_jax.train import restore
from fgcltp_jax.eval.zero_shot import TASKS, embed_touches, prompts, touch_embeddings, zero_shot
from fgcltp_jax.text.tokenizer import TextTokenizer, check_numeric_tokens
from fgcltp_jax.train.loop import train
from tests.conftest import tiny_config

REPO = Path(__file__).resolve().parents[1]
TAC3D = Path(__file__).resolve().parents[2] / "shared" / "real" / "tac3d" / "rest_frame_HDL1.txt"


@pytest.fixture(scope="module")
def run(tmp_path_factory, pretrain_data):
    root = tmp_path_factory.mktemp("zs")
    data = pretrain_data  # the run's shared dataset (conftest), read only
    config = tiny_config(data, root / "run", max_steps=10, checkpoint_every=5)
    train(config)
    model, params, restored = restore(config.workdir)
    # The record gives back the config the run trained with (its schedule fitted to the run's length).
    assert dataclasses.replace(restored, optimizer=config.optimizer) == config
    loader = eval_loader(config, str(data), "all", batch_size=16, tokenizer=TextTokenizer.from_pretrained())
    return config, model, params, loader


@pytest.fixture(scope="module")
def split(run):
    config, model, params, _ = run
    return extract(model, params, eval_loader(config, config.data, "all", batch_size=16))


def test_zero_shot_accuracies_and_class_counts(run, split):
    config, model, params, loader = run
    result = zero_shot(model, params, split, loader.tokenizer)
    assert set(TASKS) <= set(result)
    expected = {"depth": 4, "area": 4, "position": 9, "slide": 8, "twist": 2, "shape": len(labels.SHAPE_CLASSES),
                "texture": len(vocab.TEXTURE_CLASSES), "object": len(vocab.SHAPE_CLASSES)}
    assert set(expected) == set(TASKS)
    for task, c in expected.items():
        r = result[task]
        assert len(r["classes"]) == c and r["confusion"].shape == (c, c)
        assert r["confusion"].sum() == r["count"]
        if r["count"]:  # the accuracy is the confusion matrix's diagonal share
            assert r["accuracy"] == pytest.approx(np.trace(r["confusion"]) / r["count"])
    assert result["depth"]["count"] == loader.num_samples
    scored = [result[t]["accuracy"] for t in labels.PAPER_TASKS if result[t]["count"]]  # the object class is not averaged
    assert result["average"] == pytest.approx(np.mean(scored))


def test_prompts_cover_every_class_in_every_style():
    for style in ("tokens", "numbers", "words"):
        p = prompts(style)
        for task in TASKS:
            assert len(set(p[task])) == len(p[task]), (style, task)
    assert "<depth_0.8>" in prompts("tokens")["depth"][1]
    assert prompts("words")["depth"][1] == "An object, pressed shallowly."
    assert prompts("words")["shape"][labels.SHAPE_CLASSES.index("ring")] == "A ring-shaped object."
    assert prompts("words")["object"][vocab.SHAPE_CLASSES.index("sphere")] == "A spherical object."
    for text in sum(prompts("tokens").values(), []):
        check_numeric_tokens(text)
    assert not re.search(r"[<\d]", " ".join(sum(prompts("words").values(), [])))


def test_describe_touch_is_a_sentence(run):
    config, model, params, loader = run
    batch = next(iter(loader.epoch(0)))
    out = describe_touch(model, params, loader.tokenizer, batch)
    assert isinstance(out, list) and len(out) == 16
    for text, slots in out:
        assert text.endswith(".") and "nan" not in text.lower() and text[0].isupper()
        toks = check_numeric_tokens(text)
        assert toks and all(numeric_tokens.value(t) for t in toks)
        assert any(t.startswith("<depth_") for t in toks) and any(t.startswith("<area_") for t in toks)
        assert slots["shape"] in labels.SHAPE_CLASSES and slots["position"] in labels.REGION_CLASSES
    # The batched choice (one product a slot for all touches) takes, touch by touch, a best candidate of
    # each slot (ties up to rounding aside), and its scores are the chosen candidates' cosines.
    from fgcltp_jax.eval.zero_shot import normalize

    raw = np.asarray(embed_touches(model, params, batch), np.float32)
    embeddings = normalize(raw)
    bank = describe_mod._bank(model, params, loader.tokenizer, model.config.caption_style)
    for e, (_, slots) in zip(embeddings, out):
        for slot, (values, candidates) in bank.items():
            cosines = candidates @ e
            assert slots["scores"][slot] == pytest.approx(cosines.max(), abs=1e-6)
            assert cosines[values.index(slots[slot])] == pytest.approx(cosines.max(), abs=1e-6)
    assert [s for _, s in out] == describe_mod.decode_slots(model, params, loader.tokenizer, raw)  # the same slots, unrendered
    # One embedding; cached candidate bank; the words style too.
    text, slots = describe_touch(model, params, loader.tokenizer, np.ones(model.config.embed_dim))
    assert text.endswith(".")
    assert len(describe_mod._CACHE) >= 1
    text, slots = describe_touch(model, params, loader.tokenizer, np.ones(model.config.embed_dim), style="words")
    assert text.endswith(".") and "<" not in text
    with pytest.raises(ValueError, match="embedding"):
        describe_touch(model, params, loader.tokenizer, np.ones(3))


def test_tac3d_rest_frame_gives_zero_indentation():
    if not TAC3D.is_file():
        pytest.skip("no Tac3D frame")
    cloud = real_clouds.load_cloud(TAC3D)
    assert cloud.shape == (400, 3) and 7.0 < cloud[:, 2].min() < cloud[:, 2].max() < 12.0
    blocks = real_clouds.load_tac3d(TAC3D)
    assert blocks["3D_Displacements"].shape == (400, 3) and "3D_Forces" in blocks
    rest, deformed = real_clouds.load_frame(TAC3D)
    unified = real_clouds.to_unified(rest, deformed)
    assert unified.shape == (529, 3) and np.all(np.isfinite(unified))
    assert np.abs(unified[:, 2]).max() < 1e-6
    assert np.abs(unified[:, :2]).max() <= 1.0 + 1e-6
    # A dome's rest z is not read as indentation even when the rest is the cloud itself.
    assert np.abs(real_clouds.to_unified(cloud, cloud)[:, 2]).max() < 1e-6
    pressed = cloud.copy()
    pressed[:, 2] -= 0.5 * np.exp(-np.sum(cloud[:, :2] ** 2, axis=1) / 4.0)
    dz = real_clouds.to_unified(cloud, pressed)[:, 2] * 10.0
    assert dz.min() < -0.3 and dz.max() <= 1e-6


def test_npy_and_text_round_trips(tmp_path):
    cloud = np.random.default_rng(0).normal(size=(37, 3))
    np.save(tmp_path / "c.npy", cloud)
    np.savetxt(tmp_path / "c.txt", cloud)
    np.savetxt(tmp_path / "c.csv", cloud, delimiter=",")
    for name in ("c.npy", "c.txt", "c.csv"):
        np.testing.assert_allclose(real_clouds.load_cloud(tmp_path / name), cloud, rtol=1e-12, err_msg=name)
    rest, deformed = real_clouds.load_frame(tmp_path / "c.txt", rest=tmp_path / "c.csv")
    assert np.abs(real_clouds.to_unified(rest, deformed)[:, 2]).max() < 1e-6


@pytest.mark.parametrize(
    "name, content, match",
    [
        ("bad.npy", np.zeros((10, 2)), "shape"),
        ("nan.npy", np.full((10, 3), np.nan), "no finite"),
        ("few.npy", np.zeros((2, 3)), "at least"),
        ("junk.npy", b"not an npy file", "cannot read"),
        ("cols.txt", "1 2\n3 4\n", "3 columns"),
        ("words.csv", "a,b,c\n", "not numbers"),
        ("empty.txt", "", "no marker rows"),
    ],
)
def test_bad_files_raise_naming_the_file(tmp_path, name, content, match):
    path = tmp_path / name
    if isinstance(content, np.ndarray):
        np.save(path, content)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    with pytest.raises(ValueError, match=match) as err:
        real_clouds.load_cloud(path)
    assert name in str(err.value)
    with pytest.raises(ValueError, match="missing.txt"):
        real_clouds.load_cloud(tmp_path / "missing.txt")


def test_describe_cli(run, capsys):
    config, *_ = run
    args = ["--workdir", config.workdir, "--data", config.data]
    proc = subprocess.run([sys.executable, "-m", "data_tools.describe", *args, "--index", "3"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "true:" in proc.stdout and "described:" in proc.stdout
    if TAC3D.is_file():
        # The module's entry point ran above; the cloud's branch through its main() in this process, which
        # has the run's programs compiled already (a second process would import, restore and compile anew).
        from data_tools import describe

        capsys.readouterr()
        describe.main([*args, "--cloud", str(TAC3D)])
        out = capsys.readouterr().out
        assert "described:" in out and "400 markers" in out


def test_features_from_worker_processes_equal_in_process(run):
    """An eval loader's batches built in worker processes: the same features and labels, in order, the last
    partial batch included (96 samples in batches of 20). Without captions it builds in-process by default."""
    config, model, params, _ = run
    assert eval_loader(dataclasses.replace(config, loader_workers=2), config.data, "all").config.workers == 0
    assert eval_loader(dataclasses.replace(config, loader_workers=2), config.data, "all", captions=True,
                       tokenizer=TextTokenizer.from_pretrained()).config.workers == 2
    got = [extract(model, params, eval_loader(config, config.data, "all", batch_size=20, workers=w)) for w in (0, 2)]
    assert got[0].keys() == got[1].keys() and len(got[0]["features"]) == 96
    for key in got[0]:
        np.testing.assert_array_equal(got[0][key], got[1][key], err_msg=key)


def test_eval_batches_replay_a_split_for_the_next_encoder(run, split):
    """A study builds each split's clouds once: the second encoder reads a replay of the first pass,
    and its features and labels equal a fresh loader's; a pass cut short is not kept."""
    config, model, params, _ = run
    batches = EvalBatches()
    first = extract(model, params, batches.loader(config, config.data, "all", batch_size=16))
    replay = batches.loader(config, config.data, "all", batch_size=16)
    assert type(replay).__name__ == "_Replay" and len(replay.batches) == -(-len(split["features"]) // 16)
    assert set(replay.batches[0]) == {"points", *BATCH_LABELS}
    again = extract(model, params, replay)
    for key in split:
        np.testing.assert_array_equal(first[key], split[key], err_msg=key)
        np.testing.assert_array_equal(again[key], split[key], err_msg=key)
    other = batches.loader(config, config.data, "all", batch_size=20)  # another batch size: its own pass
    next(iter(other.epoch(0)))
    other.close()
    assert type(batches.loader(config, config.data, "all", batch_size=20)).__name__ == "_Recording"
    image_only = dataclasses.replace(config, model=dataclasses.replace(config.model, variant="image2d"))
    assert type(batches.loader(image_only, config.data, "all", batch_size=16)).__name__ == "TactileLoader"  # images are not kept


def test_touch_embeddings_from_features_equal_the_towers_own(run, split):
    """The text evaluators project the probes' features instead of running the tower again: the same
    embeddings as the tower's own forward pass, batch by batch."""
    config, model, params, loader = run
    got = touch_embeddings(model, params, split)
    own = np.concatenate([embed_touches(model, params, b) for b in loader.epoch(0)])
    np.testing.assert_allclose(got, own, atol=1e-5)
    with pytest.raises(ValueError, match="non-finite"):
        touch_embeddings(model, params, {"features": np.full_like(split["features"], np.nan)})


def test_fair_zero_shot_and_description_scores(run, split):
    from fgcltp_jax.eval.describe_scores import score_descriptions
    from fgcltp_jax.eval.zero_shot import FAIR_FORMS

    config, model, params, loader = run
    fair = zero_shot(model, params, split, loader.tokenizer, fair=True)
    assert [len(p) for p in fair["depth"]["prompts"]] == [FAIR_FORMS * n for n in (5, 7, 10, 19)]
    assert len(fair["twist"]["prompts"][0]) == FAIR_FORMS
    plain = zero_shot(model, params, split, loader.tokenizer)
    one_form = zero_shot(model, params, split, loader.tokenizer, fair=True, forms=1)
    assert one_form["twist"]["accuracy"] == plain["twist"]["accuracy"]  # one prompt a class: the same task
    scores = score_descriptions(model, params, split, loader.tokenizer, loader.image_size)
    batches = list(loader.epoch(0))
    contact = np.concatenate([b["position_valid"] for b in batches])
    assert scores["count"] == contact.sum() > 0 and scores["style"] == "tokens"
    # the depth class accuracy by hand, from the decoder's own slots
    decoded = [s for b in batches if b["position_valid"].any()
               for _, s in describe_touch(model, params, loader.tokenizer, {"points": b["points"][b["position_valid"]]})]
    truth = np.concatenate([b["depth"] for b in batches])[contact]
    by_hand = np.mean(labels.bin_index([s["depth"] for s in decoded], labels.DEPTH_CUTS_MM) == labels.bin_index(truth, labels.DEPTH_CUTS_MM))
    assert scores["depth"]["accuracy"] == pytest.approx(by_hand)
    assert scores["depth"]["error"] == pytest.approx(np.mean(np.abs(np.array([s["depth"] for s in decoded]) - truth)))
    for slot in ("axis", "slide", "twist"):
        assert 0 <= scores[slot]["presence"] <= 1


def test_text_embeddings_cut_to_the_longest_text_equal_the_full_length_ones(run):
    """embed_texts cuts the token axis to the longest prompt (rounded up to 8): padding is masked, so
    the embeddings equal those of the full 32-token program."""
    import jax.numpy as jnp

    from fgcltp_jax.eval.zero_shot import _text_fn, embed_texts, normalize

    config, model, params, loader = run
    texts = ["An object, pressed <depth_0.8>.", "The sensor is pressed against an object at <pos_x_0.50> <pos_y_0.50>.", "A smooth object."]
    got = embed_texts(model, params, loader.tokenizer, texts, chunk=2)
    tok = loader.tokenizer.encode_batch(texts, max_length=32)
    full = normalize(_text_fn(model)(params, jnp.asarray(tok["input_ids"]), jnp.asarray(tok["attention_mask"])))
    assert np.asarray(tok["attention_mask"]).sum(axis=1).max() < 24  # the cut is real here
    np.testing.assert_allclose(got, full, atol=1e-5)
    assert embed_texts(model, params, loader.tokenizer, []).shape == (0, model.config.embed_dim)
