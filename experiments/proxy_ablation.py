"""Which effect of the real-proxy perturbation makes the sim-to-real gap (after ``experiments.paper``).

    python -m experiments.proxy_ablation [cpu-small | gpu-full] [--paper-out DIR] [--variant fgcltp]

Uses the paper run's source dataset and trained encoder (``--paper-out`` if the run was written
elsewhere). The probes are fitted on the clean source training features once; the table gives their
accuracy on the clean test split, on it perturbed with every real-proxy effect, and with every effect
but one (``fgcltp_jax.eval.proxy_ablation``), taken by as many sensor units as the run's real-proxy
twin has, each with its own calibration and rest frame. Writes ``OUT/proxy_ablation.{md,csv,json}``;
the perturbed copies stay in ``OUT/data`` and a rerun reuses the table.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from fgcltp_jax.cli import parse_with_presets
from fgcltp_jax.eval import Table, study
from fgcltp_jax.eval.evaluators import ACCURACY, PROBE_TASKS
from fgcltp_jax.train.seeds import recorded_seeds


@dataclasses.dataclass(frozen=True)
class AblationConfig:
    paper_preset: str = "cpu-small"
    """The ``experiments.paper`` preset (``eval.study.PAPER_PRESETS``) whose source data and trained variant are used."""
    paper_out: Path | None = None
    """That run's folder, if not the preset's own."""
    out: Path | None = None
    """Where the table and the perturbed copies go (default: PAPER_OUT/proxy_ablation)."""
    variant: str = "fgcltp"
    seed: int = 0
    """Of the perturbations' random keys (the same for every row)."""


PRESETS = {"cpu-small": AblationConfig(), "gpu-full": AblationConfig(paper_preset="gpu-full")}


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def paper_run(config: AblationConfig) -> study.PaperConfig:
    if config.paper_preset not in study.PAPER_PRESETS:
        raise ValueError(f"unknown paper preset {config.paper_preset!r}: one of {sorted(study.PAPER_PRESETS)}")
    run = study.PAPER_PRESETS[config.paper_preset]
    run = run if config.paper_out is None else dataclasses.replace(run, out=Path(config.paper_out))
    seeds = recorded_seeds(run.out / "runs" / config.variant)
    # a study of several seeds: the encoder of its first seed
    return run if seeds is None else dataclasses.replace(run, seed=seeds[0], seeds=len(seeds))


def ablation_table(config: AblationConfig, run: study.PaperConfig, out: Path) -> dict:
    from fgcltp_jax.eval import probes
    from fgcltp_jax.eval.proxy_ablation import ablation_configs, perturbed_test_copy

    specs = study.dataset_specs(run)
    data = {name: run.out / "data" / name for name in specs}
    units = specs["gelstereo2_proxy"].proxy_units  # as many sensor units as the real-proxy twin's
    if not (data["gelstereo2"] / "manifest.json").exists():
        raise FileNotFoundError(f"no source dataset in {data['gelstereo2']}: run `python -m experiments.paper {config.paper_preset}` first")
    features = study.features_of(run, config.variant, data)
    fitted = probes.fit_probes(features("gelstereo2", "train"), tasks=PROBE_TASKS)
    rows = {"clean": probes.evaluate_probes(fitted, features("gelstereo2", "test"))}
    for name, proxy in ablation_configs().items():
        print(f"[proxy ablation] {name}")
        features.data[name] = perturbed_test_copy(data["gelstereo2"], out / "data" / _slug(name), proxy, config.seed, units).root
        rows[name] = probes.evaluate_probes(fitted, features(name, "test"))
    return {"variant": config.variant, "sensor_units": units, "rows": rows}


def run(config: AblationConfig, paper_config: study.PaperConfig | None = None) -> dict:
    """``paper_config``: the paper run itself, where it is no preset (tests); else from ``config``."""
    from fgcltp_jax.eval.paper_report import write_table
    from fgcltp_jax.eval.stages import stage

    run_cfg = paper_config or paper_run(config)
    out = Path(config.out) if config.out is not None else run_cfg.out / "proxy_ablation"
    result = stage(out / "proxy_ablation.json", lambda: ablation_table(config, run_cfg, out))
    table = Table.build("proxy_ablation", f"Source-fitted probes of {result['variant']} under the real-proxy effects",
                        ("test frames",), ACCURACY, [((name,), res) for name, res in result["rows"].items()])
    print(write_table(table, out))
    return result


def main(argv: list[str] | None = None) -> None:
    run(parse_with_presets(AblationConfig, PRESETS, "cpu-small", argv, __doc__))


if __name__ == "__main__":
    main()
