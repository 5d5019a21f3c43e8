"""Describe a touch with a trained run: a dataset sample or a real marker-cloud file.

    python -m data_tools.describe --workdir RUN --data DATASET [--index 5 | --cloud FILE [--rest FILE]] [--style S]

The run's model and config come from its latest checkpoint (``train.restore``). ``--index`` (default 0) describes that global sample of DATASET and
prints its true base description next to the decoded one; ``--cloud`` describes a marker cloud
(``data.real_clouds``: .npy, .txt/.csv or a Tac3D frame; ``--rest`` gives a plain cloud's rest frame).
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m data_tools.describe", description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", required=True, help="the trained run's folder")
    parser.add_argument("--data", required=True, help="dataset folder (the model is built on its batches)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--index", type=int, default=None, help="global sample index of DATASET (default 0)")
    group.add_argument("--cloud", default=None, help="marker-cloud file (.npy, .txt, .csv, Tac3D)")
    parser.add_argument("--rest", default=None, help="rest frame of a plain --cloud")
    parser.add_argument("--style", default=None, choices=("tokens", "numbers", "words"))
    args = parser.parse_args(argv)

    from fgcltp_jax.data import labels, language, real_clouds
    from fgcltp_jax.eval.describe import describe_touch
    from fgcltp_jax.eval.features import eval_loader
    from fgcltp_jax.text.tokenizer import TextTokenizer
    from fgcltp_jax.train import restore

    model, params, config = restore(args.workdir)
    style = args.style or config.model.caption_style
    loader = eval_loader(config, args.data, "all", batch_size=1)
    tokenizer = TextTokenizer.from_pretrained()
    if args.cloud is not None:
        rest, deformed = real_clouds.load_frame(args.cloud, args.rest)
        frame = real_clouds.unify_frame(rest, deformed, displacement_channels=config.model.displacement_channels)
        points = frame.points
        if "tactile" not in config.model.modalities:
            raise SystemExit(f"variant {config.model.variant!r} has no point tower: it cannot read a marker cloud")
        text, slots = describe_touch(model, params, tokenizer, {"points": points[None].astype(np.float32)}, style)
        print(f"cloud: {args.cloud} ({rest.shape[0]} markers, {frame.lost} lost, {frame.impossible} of them beyond the gel's reach)")
    else:
        index = 0 if args.index is None else args.index
        if index not in set(loader.indices.tolist()):
            raise SystemExit(f"{args.data}: no sample {index} (0-{int(loader.indices.max())})")
        batch = loader.batch([index])
        text, slots = describe_touch(model, params, tokenizer, batch, style)
        sample = {k: np.asarray(batch[k])[0] for k in labels.LABEL_FIELDS}
        print(f"sample {index}")
        print(f"true:      {language.describe(sample, style, loader.image_size)}")
    print(f"described: {text}")
    print("slots:", json.dumps({k: v for k, v in slots.items() if k != "scores"}))


if __name__ == "__main__":
    main()
