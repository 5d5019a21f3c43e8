"""Generate (or resume) a Contact3D-Sim dataset.

    python -m data_tools.generate [PRESET] --out DIR [--profiles gelstereo2 dmtac] [--config.num-samples N] ...

PRESET (``fgcltp_jax.data.generate.GENERATOR_PRESETS``) is ``cpu-small`` (default: 1,536 frames, a
minute or two on a laptop CPU) or ``gpu-full`` (100,000 frames, the paper's size). Several profiles
write one dataset each, under DIR/<profile>. ``--proxy-twin`` also writes each dataset's real-proxy
twin (the same touches and labels, as the proxy's sensor units see them) from the same simulation, in
DIR_proxy (or DIR/<profile>_proxy). A killed run picks up where it stopped when run again with the
same arguments.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from tqdm import tqdm

from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.data.generate import GENERATOR_PRESETS, GeneratorConfig, generate


@dataclasses.dataclass(frozen=True)
class GenerateArgs:
    out: Path = Path("outputs/contact3d")
    """Output folder."""
    profiles: tuple[str, ...] = ("gelstereo2",)
    """Sensor profiles; more than one writes DIR/<profile> for each."""
    config: GeneratorConfig = GeneratorConfig()
    proxy_twin: bool = False
    """Also write each dataset's real-proxy twin beside it (``<folder>_proxy``), from the same simulation."""

    def __post_init__(self):
        if self.proxy_twin and self.config.real_proxy:
            raise ValueError("--proxy-twin writes a clean dataset's real-proxy twin: leave --config.real-proxy off")


PRESETS = {name: GenerateArgs(config=config) for name, config in GENERATOR_PRESETS.items()}


def run(args: GenerateArgs) -> list[Path]:
    roots = []
    for name in args.profiles:
        config = dataclasses.replace(args.config, profile=name)
        root = args.out / name if len(args.profiles) > 1 else args.out
        twin = root.with_name(f"{root.name}_proxy") if args.proxy_twin else None
        start = time.perf_counter()
        with tqdm(total=config.num_samples, unit="sample", desc=name, dynamic_ncols=True, mininterval=1.0) as bar:

            def progress(finished, total):
                samples = min(finished * config.samples_per_shard, config.num_samples)
                bar.update(samples - bar.n)

            dataset = generate(config, root, progress=progress, proxy_root=twin)
            bar.update(len(dataset) - bar.n)
        seconds = time.perf_counter() - start
        redrawn = int(dataset.info_totals().get("redrawn_poses", 0))
        print(f"{name}: {len(dataset)} samples in {dataset.num_finished_shards} shards at {root} ({seconds:.1f} s; "
              f"{redrawn} poses drawn again as too deep)" + (f"; its real-proxy twin at {twin}" if twin else ""))
        roots += [root] + ([twin] if twin else [])
    return roots


def main(argv: list[str] | None = None) -> None:
    run(parse_with_presets(GenerateArgs, PRESETS, "cpu-small", argv, __doc__))

if __name__ == "__main__":
    main()
