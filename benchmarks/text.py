"""Sentences per second of the text towers (jit, fixed max_length, compilation excluded).

    python -m benchmarks.text [--quick] [--batches 1 64 256] [--max-length 64]

MiniLM (all-MiniLM-L6-v2, 6 layers, width 384) uses the pretrained weights when
``text.pretrained.find_minilm`` finds them and random weights otherwise (the table says which;
speed does not depend on the values). The CLIP text tower (``models.text_clip``, ViT-B/32 size,
random weights) is timed too when that module is present. Inputs are random ids with random lengths
(attention mask), padded to ``max_length``. The last printed line is a JSON object of the figures.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import report, time_call
from fgcltp_jax.models import text_minilm as tm


def random_batch(batch: int, length: int, vocab: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    ids = rng.integers(1000, vocab, size=(batch, length)).astype(np.int32)
    lens = rng.integers(length // 4, length + 1, size=batch)
    mask = (np.arange(length)[None] < lens[:, None]).astype(np.int32)
    ids = np.where(mask > 0, ids, 0).astype(np.int32)
    return jnp.asarray(ids), jnp.asarray(mask)


def minilm_tower():
    try:
        module, params, _ = tm.load_minilm()
        from fgcltp_jax.text.pretrained import find_minilm

        source = f"pretrained ({find_minilm()})"
    except FileNotFoundError as err:
        module, params = tm.init_random()
        source = f"random (no weights found: {str(err).splitlines()[0][:80]}...)"
    fn = jax.jit(lambda p, ids, mask: module.apply({"params": p}, ids, mask))
    return fn, params, module.config.vocab_size, source


def clip_tower():
    """(fn, params, vocab, note) of the CLIP text tower with random weights, or (None, ..., note)."""
    try:
        from fgcltp_jax.models import text_clip
    except ImportError as err:
        return None, None, 0, f"skipped: fgcltp_jax.models.text_clip not importable ({err})"
    try:
        config = text_clip.vit_b_32_text() if hasattr(text_clip, "vit_b_32_text") else text_clip.CLIPTextConfig()
        module = text_clip.CLIPTextTransformer(config)
        params = text_clip.init_params(config, 0)
    except Exception as err:  # another helper's API may differ: note it, do not fail the benchmark
        return None, None, 0, f"skipped: text_clip API not as expected ({type(err).__name__}: {err})"

    def apply(p, ids, mask):
        out = module.apply({"params": p}, ids, mask)
        return out.text_embeds if getattr(out, "text_embeds", None) is not None else out.pooler_output

    return jax.jit(apply), params, config.vocab_size, f"random weights, width {config.hidden_size}, {config.num_layers} layers"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="batches 1 and 64, few repeats")
    parser.add_argument("--batches", type=int, nargs="*", default=None)
    parser.add_argument("--max-length", type=int, default=64)
    args = parser.parse_args(argv)
    batches = args.batches or ([1, 64] if args.quick else [1, 64, 256])
    repeats, min_s = (2, 0.3) if args.quick else (5, 2.0)
    length = args.max_length

    towers = []
    fn, params, vocab, source = minilm_tower()
    towers.append(("minilm", fn, params, vocab, source))
    cfn, cparams, cvocab, cnote = clip_tower()
    if cfn is not None:
        towers.append(("clip", cfn, cparams, cvocab, cnote))
    print(f"minilm: {source}")
    print(f"clip: {cnote}")

    rows, figures = [], {"max_length": length, "minilm_weights": source.split(" ")[0], "clip": cnote.split(":")[0]}
    for name, fn, params, vocab, _ in towers:
        for batch in batches:
            ids, mask = random_batch(batch, length, vocab)
            seconds = time_call(fn, params, ids, mask, repeats=repeats, min_seconds=min_s)
            rate = batch / seconds
            rows.append([name, batch, length, f"{seconds * 1e3:.2f}", f"{rate:.1f}"])
            figures[f"{name}_sentences_per_s_b{batch}"] = round(rate, 1)
    report("text", ["tower", "batch", "max_length", "ms/call", "sentences/s"], rows, figures)


if __name__ == "__main__":
    main()
