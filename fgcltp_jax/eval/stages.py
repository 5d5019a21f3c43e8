"""A study's stage cache: each stage's JSON result in its output folder, reused when it is there, and
the frozen features of one trained run, computed once per (dataset, split) in a process.

* :func:`stage` ``(path, fn)``: ``fn()`` unless ``path`` exists; the result gains ``seconds``.
* :func:`add_to_stage` ``(path, added, timing)``: a stage holding several evaluators' results under
  their names, filled one evaluator at a time (:func:`missing_from` says which it lacks); its ``timing``
  (seconds by part) gathers the parts of every call that filled it.
* :func:`read_stage` ``(path)``: a stage's result, or a ValueError naming the torn file.
* :class:`FeatureCache`: ``features(dataset, split)``, and ``inputs(needs)`` for an evaluator.
* :class:`SeedFeatures`: the features of all seeds of a several-seed run from one pass, a cache a seed.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from fgcltp_jax.eval import Inputs, Needs, report
from fgcltp_jax.eval import features as feats
from fgcltp_jax.train import restore
from fgcltp_jax.train.loop import PretrainConfig, seed_configs
from fgcltp_jax.train.seeds import stack, take


def stage(path: Path, fn: Callable[[], dict]) -> dict:
    """Run ``fn`` unless ``path`` (its JSON result) exists; return the result."""
    if path.exists():
        print(f"  reusing {path}")
        return read_stage(path)
    start = time.perf_counter()
    result = fn()
    result = {**result, "seconds": round(time.perf_counter() - start, 1)}
    report.write_json(result, path)
    return json.loads(path.read_text())


def add_to_stage(path: Path, added: dict, timing: dict[str, float]) -> dict:
    """Merge ``added`` (``{name: result}``) into the stage file ``path`` (made where absent) and write it
    at once, atomically: a stage filled evaluator by evaluator resumes at the first one not written.
    ``timing`` (seconds by part) joins the file's ``timing``, and its sum the file's ``seconds``."""
    held = read_stage(path) if path.exists() else {}
    seconds = held.pop("seconds", 0.0) + sum(timing.values())
    merged = {**held, **added, "timing": {**held.get("timing", {}), **timing}, "seconds": round(seconds, 2)}
    report.write_json(merged, path)
    return json.loads(path.read_text())


def read_stage(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not a readable stage result ({err}); delete it to run that stage again") from err


def missing_from(path: Path, names: Sequence[str]) -> list[str]:
    """Which of ``names`` the stage file ``path`` does not hold yet (all of them when it is absent)."""
    if not path.exists():
        return list(names)
    held = read_stage(path)
    return [name for name in names if name not in held]


class FeatureCache:
    """Features of one trained run, computed once per (dataset, split) in this process: the
    evaluators of one variant share its source features. The trained parameters are read on first
    use, so a run whose evaluation stages are all done reads nothing.

    ``data``: dataset name -> folder (more can be added before they are asked for); ``batches``: the
    study's ``features.EvalBatches``, so that a split's clouds are built once for every variant."""

    def __init__(self, run: PretrainConfig, data: dict[str, Path], batch_size: int, *, shared: tuple[SeedFeatures, int] | None = None,
                 batches: feats.EvalBatches | None = None):
        self.run, self.data, self.batch_size = run, data, batch_size
        self._trained = None
        self._done: dict[tuple[str, str], dict] = {}
        self._shared = shared  # (the features of all seeds of its run, this seed's index)
        self._batches = batches or feats.EvalBatches(keep=False)

    @property
    def model(self):
        return self.trained[0]

    @property
    def params(self):
        return self.trained[1]

    @property
    def trained(self):
        if self._trained is None:
            if self._shared is not None:  # its run's weights, restored once for every seed
                group, k = self._shared
                model, params = group.trained
                self._trained = model, take(params, k)
            else:
                self._trained = restore(self.run.workdir)[:2]
        return self._trained

    def loader(self, dataset: str, split: str):
        return feats.eval_loader(self.run, str(self.data[dataset]), split, batch_size=self.batch_size)

    def __call__(self, dataset: str, split: str) -> dict:
        if self._shared is not None:
            group, k = self._shared
            every = group(dataset, split)
            return {**every, "features": every["features"][k]}
        if (dataset, split) not in self._done:
            loader = self._batches.loader(self.run, str(self.data[dataset]), split, self.batch_size)
            self._done[dataset, split] = feats.extract(self.model, self.params, loader)
        return self._done[dataset, split]

    def inputs(self, needs: Needs, *, seed: int = 0) -> Inputs:
        """What an evaluator with ``needs`` runs on (the model, loaders and tokenizer only if it needs them)."""
        features = {key: self(*key) for key in needs.features}
        if not needs.model:
            return Inputs(features=features, seed=seed)
        from fgcltp_jax.text.tokenizer import TextTokenizer

        return Inputs(features=features, seed=seed, model=self.model, params=self.params, loader=self.loader,
                      tokenizer=TextTokenizer.from_pretrained(), caption_style=self.run.model.caption_style)


class SeedFeatures:
    """The features of every seed of a several-seed run (``train.seeds``), from one pass over each split
    with all seeds' towers (``features.extract(..., seeds=True)``); ``caches()`` gives one
    ``FeatureCache`` a seed that reads them."""

    def __init__(self, run: PretrainConfig, data: dict[str, Path], batch_size: int, *, batches: feats.EvalBatches | None = None,
                 trained: tuple | None = None):
        self.runs = seed_configs(run)
        self.data, self.batch_size = data, batch_size
        self._batches = batches or feats.EvalBatches(keep=False)
        # ``(model, params stacked over seeds)`` given rather than restored: a benchmark's untrained towers.
        self._trained = trained
        self._done: dict[tuple[str, str], dict] = {}

    def caches(self) -> list[FeatureCache]:
        return [FeatureCache(run, self.data, self.batch_size, shared=(self, k)) for k, run in enumerate(self.runs)]

    @property
    def trained(self):
        if self._trained is None:
            restored = [restore(run.workdir) for run in self.runs]
            self._trained = restored[0][0], stack([params for _, params, _ in restored])
        return self._trained

    def __call__(self, dataset: str, split: str) -> dict:
        if (dataset, split) not in self._done:
            model, params = self.trained
            loader = self._batches.loader(self.runs[0], str(self.data[dataset]), split, batch_size=self.batch_size)
            self._done[dataset, split] = feats.extract(model, params, loader, seeds=True)
        return self._done[dataset, split]
