"""Optimiser with partial fine-tuning (paper IV-C) expressed as data.

Which parameters train and which take weight decay are decided by rules over the '/'-joined
parameter path (e.g. ``text/layer_0/attention/query/kernel``): a sequence of ``(regex, label)``,
FIRST MATCH WINS, a path matching none gets the default label (as big_vision does). Regexes are
matched with :func:`re.fullmatch` against the whole path, so write ``.*`` where a prefix/suffix may
vary.

* Freezing: labels ``"train"`` / ``"frozen"``. :func:`make_optimizer` builds
  ``optax.multi_transform({"train": chain(clip_by_global_norm, adamw), "frozen": set_to_zero()})``,
  so frozen parameters get an update of exactly zero (neither Adam nor weight decay can move them,
  and their gradients do not enter the clipping norm).
* Weight decay: labels ``"decay"`` / ``"no_decay"`` (default ``"no_decay"``), used as AdamW's mask
  over the trainable parameters.

Defaults (paper IV-C: "the embeddings of the original CLIP vocabulary are frozen, and only the
embeddings of the new digital tokens are optimized"): everything under the text tower's top-level key
``text/`` is frozen (the transformer and the pretrained token table ``base``) EXCEPT a table named
``numeric`` (the numeric-token rows of ``NumericExtendedEmbed``: ``text/word_embeddings/numeric`` for
MiniLM, ``text/token_embedding/numeric`` for the CLIP tower). All other towers, projections, the
regression head and ``logit_scale`` train. Weight decay goes to weight matrices (``kernel``) and the
numeric rows, not to biases, LayerNorm scales, other embedding tables or ``logit_scale``.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fgcltp_jax.train.flat_adamw import flat_adamw

TRAIN = "train"
FROZEN = "frozen"
DECAY = "decay"
NO_DECAY = "no_decay"

# text/<anything> is frozen unless the path's last component is ``numeric``.
TEXT_FROZEN_REGEX = r"text/(?!(?:.*/)?numeric$).*"
DEFAULT_FROZEN_RULES: tuple[str, ...] = (TEXT_FROZEN_REGEX,)
DEFAULT_DECAY_RULES: tuple[tuple[str, str], ...] = (
    (r"(?:.*/)?(?:bias|scale|logit_scale)", NO_DECAY),
    (r"(?:.*/)?kernel", DECAY),
    (r"(?:.*/)?numeric", DECAY),
)


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """Linear warm-up from 0 to ``peak_lr`` over ``warmup_steps``, then cosine decay to
    ``peak_lr * end_lr_ratio`` at ``total_steps`` (``total_steps`` counts the warm-up too).
    Values are not given in the paper; these are CLIP-fine-tuning-style defaults."""

    peak_lr: float = 1e-4
    warmup_steps: int = 500
    total_steps: int = 10_000
    end_lr_ratio: float = 0.0

    def __post_init__(self):
        if self.warmup_steps < 0 or self.total_steps <= self.warmup_steps:
            raise ValueError(f"need 0 <= warmup_steps < total_steps, got {self.warmup_steps}, {self.total_steps}")

    def numbers(self) -> np.ndarray:
        """The schedule as data, ``(peak_lr, warmup_steps, total_steps, end_lr)`` in float32, for
        :func:`warmup_cosine`: a train step that takes them as an argument compiles once for every
        schedule (a learning-rate sweep, another run length)."""
        return np.asarray([self.peak_lr, self.warmup_steps, self.total_steps, self.peak_lr * self.end_lr_ratio], np.float32)

    def create(self) -> optax.Schedule:
        numbers = self.numbers()
        return lambda count: warmup_cosine(count, numbers)


def warmup_cosine(count, numbers) -> jax.Array:
    """The learning rate at update ``count`` of the schedule ``numbers`` (``ScheduleConfig.numbers``,
    traced or not): ``optax.warmup_cosine_decay_schedule(0, peak, warmup, total, end)``'s value."""
    peak, warmup, total, end = (numbers[i] for i in range(4))
    count = jnp.asarray(count, jnp.float32)
    rise = peak * jnp.clip(count / jnp.maximum(warmup, 1.0), 0.0, 1.0)
    decay_steps = total - warmup
    cosine = 0.5 * (1.0 + jnp.cos(jnp.pi * jnp.clip(count - warmup, 0.0, decay_steps) / decay_steps))
    return jnp.where(count < warmup, rise, end + (peak - end) * cosine)


def _key_name(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def path_string(path) -> str:
    """A ``jax.tree_util`` key path as ``'a/b/c'``."""
    return "/".join(_key_name(k) for k in path)


def param_labels(params, rules: Sequence[tuple[str, str]], default: str):
    """A pytree like ``params`` of str labels: for each leaf, the label of the first rule whose regex
    fullmatches its '/'-joined path, else ``default``."""
    compiled = [(re.compile(p), lab) for p, lab in rules]

    def label(path, _):
        name = path_string(path)
        for pattern, lab in compiled:
            if pattern.fullmatch(name):
                return lab
        return default

    return jax.tree_util.tree_map_with_path(label, params)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW (``b1``, ``b2``, ``eps``, decoupled ``weight_decay`` scaled by the schedule, as optax
    does) after global-norm clipping (``grad_clip_norm``; None = off) on the trainable parameters.

    ``frozen_rules``: regexes (frozen) or ``(regex, "train"|"frozen")`` pairs, first match wins,
    default label ``"train"``. ``decay_rules``: ``(regex, "decay"|"no_decay")`` pairs, first match
    wins, default ``"no_decay"``."""

    schedule: ScheduleConfig = ScheduleConfig()
    weight_decay: float = 0.05
    b1: float = 0.9
    b2: float = 0.98
    eps: float = 1e-6
    grad_clip_norm: float | None = 1.0
    frozen_rules: tuple[Any, ...] = DEFAULT_FROZEN_RULES
    decay_rules: tuple[tuple[str, str], ...] = DEFAULT_DECAY_RULES
    flat: bool = False
    """Run the optimizer on one vector per weight-decay group (``flat_adamw``): the same updates to rounding in
    a few operations instead of several per parameter array; another state layout (``FlatAdamWState``)."""

    def numbers(self) -> np.ndarray:
        """Every number of the optimizer as data, float32: the schedule's (``ScheduleConfig.numbers``),
        then ``weight_decay, b1, b2, eps`` and the clipping norm (0 when off). A train step that takes
        them as an argument (``make_optimizer(..., numbers)``) compiles once for a sweep over any of them;
        only whether clipping is on and the rules are part of the program."""
        extra = [self.weight_decay, self.b1, self.b2, self.eps, self.grad_clip_norm or 0.0]
        return np.concatenate([self.schedule.numbers(), np.asarray(extra, np.float32)])

    def program(self) -> OptimizerConfig:
        """This config with every number of ``numbers`` set to one fixed value (zero; a clipping norm to
        1): what a train step taking the numbers as an argument compiles (whether clipping is on, the
        rules). Two configs with equal ``program()`` run one compiled step."""
        return dataclasses.replace(self, schedule=ScheduleConfig(peak_lr=0.0, warmup_steps=0, total_steps=1, end_lr_ratio=0.0),
                                   weight_decay=0.0, b1=0.0, b2=0.0, eps=0.0, grad_clip_norm=None if self.grad_clip_norm is None else 1.0)


def _freeze_rules(config: OptimizerConfig) -> list[tuple[str, str]]:
    return [(r, FROZEN) if isinstance(r, str) else tuple(r) for r in config.frozen_rules]


def optimizer_labels(params, config: OptimizerConfig = OptimizerConfig()):
    """``"train"`` / ``"frozen"`` for every leaf of ``params``."""
    labels = param_labels(params, _freeze_rules(config), TRAIN)
    bad = {l for l in jax.tree_util.tree_leaves(labels) if l not in (TRAIN, FROZEN)}
    if bad:
        raise ValueError(f"frozen_rules produced labels {bad}; only {TRAIN!r} / {FROZEN!r} are allowed")
    return labels


def trainable_mask(params, config: OptimizerConfig = OptimizerConfig()):
    """Bool pytree like ``params``: True where the parameter trains."""
    return jax.tree_util.tree_map(lambda l: l == TRAIN, optimizer_labels(params, config))


def decay_mask(params, config: OptimizerConfig = OptimizerConfig()):
    """Bool pytree like ``params``: True where ``decay_rules`` give ``"decay"`` (before freezing;
    frozen parameters never move whatever this says)."""
    labels = param_labels(params, config.decay_rules, NO_DECAY)
    bad = {l for l in jax.tree_util.tree_leaves(labels) if l not in (DECAY, NO_DECAY)}
    if bad:
        raise ValueError(f"decay_rules produced labels {bad}; only {DECAY!r} / {NO_DECAY!r} are allowed")
    return jax.tree_util.tree_map(lambda l: l == DECAY, labels)


def count_params(params, mask=None) -> int:
    """Number of scalars in ``params`` (only where ``mask`` is True, when given)."""
    sizes = jax.tree_util.tree_map(lambda x: int(np.size(x)), params)
    if mask is None:
        return int(sum(jax.tree_util.tree_leaves(sizes)))
    return int(sum(s for s, m in zip(jax.tree_util.tree_leaves(sizes), jax.tree_util.tree_leaves(mask)) if m))


NUMERIC_ROWS_REGEX = r"text/(?:.*/)?numeric"


def numeric_rows_frozen(config: OptimizerConfig) -> OptimizerConfig:
    """``config`` with the numeric-token rows frozen as well: for a model whose captions hold no numeric
    token (words, printed numbers), whose rows get a gradient of exactly zero. Frozen, the step skips
    the text tower's backward pass; every other parameter's update is the same (the zero gradients do
    not enter the clipping norm), and the unused rows keep their initial values instead of decaying."""
    return dataclasses.replace(config, frozen_rules=(NUMERIC_ROWS_REGEX, *config.frozen_rules))


def make_optimizer(config: OptimizerConfig, params, numbers=None) -> optax.GradientTransformation:
    """The optimiser for ``params`` (only its tree structure and paths are used). ``numbers``: the
    optimizer's numbers (``OptimizerConfig.numbers``: schedule, AdamW's, the clipping norm) as an array
    of the step's, so that its compiled program holds none of them as a constant; None: ``config``'s own.
    Either way the optimizer's state is the same."""
    if numbers is None:
        learning_rate = config.schedule.create()
        weight_decay, b1, b2, eps, clip = config.weight_decay, config.b1, config.b2, config.eps, config.grad_clip_norm
    else:
        learning_rate = lambda count: warmup_cosine(count, numbers[:4])  # noqa: E731
        weight_decay, b1, b2, eps, clip = (numbers[i] for i in range(4, 9))
    if config.flat:
        return flat_adamw(learning_rate, trainable_mask(params, config), decay_mask(params, config), b1=b1, b2=b2, eps=eps,
                          weight_decay=weight_decay, clip_norm=None if config.grad_clip_norm is None else clip)
    labels = optimizer_labels(params, config)

    # Called by optax on the trainable sub-tree (frozen leaves replaced by empty MaskedNodes), so
    # the decay mask is recomputed from paths rather than passed as a full-tree constant.
    def decay_fn(p):
        return decay_mask(p, config)

    parts = []
    if config.grad_clip_norm is not None:
        parts.append(optax.clip_by_global_norm(clip))
    parts.append(optax.adamw(learning_rate, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay, mask=decay_fn))
    return optax.multi_transform({TRAIN: optax.chain(*parts), FROZEN: optax.set_to_zero()}, labels)


__all__ = [
    "TRAIN",
    "FROZEN",
    "DECAY",
    "NO_DECAY",
    "TEXT_FROZEN_REGEX",
    "NUMERIC_ROWS_REGEX",
    "numeric_rows_frozen",
    "DEFAULT_FROZEN_RULES",
    "DEFAULT_DECAY_RULES",
    "ScheduleConfig",
    "warmup_cosine",
    "OptimizerConfig",
    "path_string",
    "param_labels",
    "optimizer_labels",
    "trainable_mask",
    "decay_mask",
    "count_params",
    "make_optimizer",
]
