"""A grid sweep over pretraining fields, one run per combination (each resumable on its own).

    python -m experiments.sweep [PRESET] --grid model.variant=fgcltp,cltp optimizer.schedule.peak_lr=1e-3,3e-4
           [--workdir outputs/sweep] [--set max_steps=200 ...]

Every combination trains in WORKDIR/<field=value,...>; ``sweep.json`` there collects each run's last
metrics. Values are parsed as the field's type (int, float, bool, str, None). Compiled programs go to
JAX's persistent cache (``--compilation-cache``, default WORKDIR/jax_cache, or JAX's own
``JAX_COMPILATION_CACHE_DIR`` where it is set): combinations that differ only in the optimizer's numbers
(peak rate, warm-up, length, weight decay, Adam's betas and eps, the clipping norm) train through one
compiled step.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import typing
from pathlib import Path

from fgcltp_jax.io_utils import atomic_path
from fgcltp_jax.train import compilation_cache
from fgcltp_jax.train.loop import train
from fgcltp_jax.train.presets import PRETRAIN_PRESETS as PRESETS, ensure_data


def _field_type(obj, name: str):
    hints = typing.get_type_hints(type(obj))
    if name not in hints:
        raise KeyError(f"{type(obj).__name__} has no field {name!r}; fields: {', '.join(f.name for f in dataclasses.fields(obj))}")
    return hints[name]


def _parse(kind, text: str):
    if text == "None":
        return None
    base = next((t for t in typing.get_args(kind) if t is not type(None)), kind) if typing.get_args(kind) else kind
    if base is bool:
        if text.lower() not in ("true", "false"):
            raise ValueError(f"expected true or false, got {text!r}")
        return text.lower() == "true"
    return base(text) if base in (int, float, str) else text


def set_field(config, path: str, text: str):
    """Return ``config`` with the dotted field ``path`` set from ``text``."""
    head, _, rest = path.partition(".")
    if rest:
        return dataclasses.replace(config, **{head: set_field(getattr(config, head), rest, text)})
    return dataclasses.replace(config, **{head: _parse(_field_type(config, head), text)})


def run(preset: str, grid: list[str], workdir: Path, sets: list[str]) -> list[dict]:
    base = PRESETS[preset]
    for item in sets:
        key, _, value = item.partition("=")
        base = set_field(base, key, value)
    axes = []
    for item in grid:
        key, _, values = item.partition("=")
        if not values:
            raise SystemExit(f"--grid item {item!r} must be field=value1,value2")
        axes.append([(key, v) for v in values.split(",")])
    ensure_data(base)
    results = []
    for combo in itertools.product(*axes):
        name = ",".join(f"{k}={v}" for k, v in combo) or "base"
        config = base
        for key, value in combo:
            config = set_field(config, key, value)
        config = dataclasses.replace(config, workdir=str(workdir / name))
        metrics = train(config)
        metrics.pop("params", None)
        results.append({"run": name, **{k: v for k, v in metrics.items() if isinstance(v, (int, float))}})
        with atomic_path(workdir / "sweep.json") as tmp:
            tmp.write_text(json.dumps(results, indent=2))
        print(name, {k: round(v, 4) for k, v in results[-1].items() if isinstance(v, float)})
    return results


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("preset", nargs="?", default="cpu-small", choices=sorted(PRESETS))
    parser.add_argument("--grid", nargs="+", default=[], help="field=v1,v2 ... (dotted fields)")
    parser.add_argument("--set", dest="sets", nargs="*", default=[], help="field=value applied to every run")
    parser.add_argument("--workdir", type=Path, default=Path("outputs/sweep"))
    parser.add_argument("--compilation-cache", type=Path, default=None, help="JAX's persistent compilation cache (default WORKDIR/jax_cache)")
    args = parser.parse_args(argv)
    compilation_cache.enable(args.compilation_cache or compilation_cache.active() or args.workdir / "jax_cache")
    run(args.preset, args.grid, args.workdir, args.sets)


if __name__ == "__main__":
    main()
