"""Start-up of a pretraining command: from the process's start to its first finished step, compile
cache cold, then warm, part by part.

    python -m benchmarks.startup [--quick] [--preset cpu-small|gpu-full] [--data DIR] [--seeds N] [-- FLAGS...]

Each start is a fresh ``python -m experiments.pretrain PRESET --max-steps 2`` in a new work folder: the
first with an empty compilation cache, the second with the cache the first filled (``JAX_COMPILATION_
CACHE_DIR``, JAX's own setting). Its parts are the ones ``train`` logs in ``WORKDIR/startup.jsonl``
(loader and dataset check, first batch, model and text weights, restore, the packing of the state (awaited), the
wait for the workers' first batch, the step's tracing, its compile or read from the cache, first step);
"imports" is the rest, from the process's start to ``train``. ``--data``: the dataset (default: the small
one, generated first if missing, not timed). Flags after ``--`` go to the command (``--no-pretrained-text``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

from benchmarks.common import report
from fgcltp_jax.train.loop import read_startup
from fgcltp_jax.train.presets import PRETRAIN_PRESETS, ensure_data
from fgcltp_jax.train.seeds import seed_values, seed_workdirs

PARTS = ("loader_s", "first_batch_s", "model_s", "restore_s", "pack_s", "batch_wait_s", "trace_s", "compile_s", "first_step_s")


def start(preset: str, data: str, workdir: Path, cache: Path, seeds: int, extra: list[str]) -> dict:
    """One start of the command; its parts and its whole time to the first finished step."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", "PYTHONUNBUFFERED": "1"}
    command = [sys.executable, "-m", "experiments.pretrain", preset, "--data", data, "--workdir", str(workdir), "--max-steps", "2",
               "--seeds", str(seeds), "--no-progress", *extra]
    began = time.time()
    proc = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if proc.returncode:
        raise SystemExit(f"{' '.join(command)} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    first = seed_workdirs(workdir, seed_values(0, seeds))[0]
    (line,) = read_startup(first)
    parts = {k: line[k] for k in PARTS if k in line}
    whole = line["time"] - began  # the line is written once the first step has finished
    return {"imports_s": whole - line["total_s"], **parts, "to_first_step_s": whole}


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the cpu-small preset (the default on a CPU)")
    parser.add_argument("--preset", default=None, choices=sorted(PRETRAIN_PRESETS))
    parser.add_argument("--data", default=None)
    parser.add_argument("--seeds", type=int, default=1)
    args = parser.parse_args(argv)
    preset = args.preset or ("cpu-small" if args.quick or jax.default_backend() == "cpu" else "gpu-full")
    config = PRETRAIN_PRESETS[preset]
    if args.data is None:
        config = PRETRAIN_PRESETS["cpu-small"]
        ensure_data(config)
    data = args.data or config.data
    rows, figures = [], {"preset": preset, "data": data, "seeds": args.seeds}
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "jax_cache"
        for name in ("cold", "warm"):
            parts = start(preset, data, Path(tmp) / name, cache, args.seeds, extra)
            rows.append([name, *(f"{v:.1f}" for v in parts.values())])
            figures.update({f"{name}_{k}": round(v, 2) for k, v in parts.items()})
            header = ["cache", *(k[:-2] for k in parts)]
    report("startup", header, rows, {**figures, "target_warm_s": 60, "target_cold_s": 120})


if __name__ == "__main__":
    main()
