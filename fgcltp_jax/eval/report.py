"""Tables and plots in the shapes of the paper's Fig. 5, Table II and Table III, from result dicts.

Every writer is atomic; tables come as markdown and CSV, plots as PNG.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fgcltp_jax.io_utils import atomic_path  # noqa: E402


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def write_table(rows: list[list], header: list[str], stem: Path, title: str = "") -> str:
    """``stem``.md and ``stem``.csv; returns the markdown."""
    md = ([f"**{title}**", ""] if title else []) + ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    text = "\n".join(md) + "\n"
    with atomic_path(stem.with_suffix(".md")) as tmp:
        tmp.write_text(text)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows([[c if not isinstance(c, float) else round(c, 6) for c in r] for r in rows])
    with atomic_path(stem.with_suffix(".csv")) as tmp:
        tmp.write_text(buf.getvalue())
    return text


def write_json(obj, path: Path) -> None:
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        return str(o)

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=default))


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def plot_bars(values: dict[str, dict[str, float]], path: Path, title: str, ylabel: str,
              errors: dict[str, dict[str, float | tuple[float, float]]] | None = None) -> None:
    """Grouped bars: one group per task (inner keys), one bar per method (outer keys). ``errors``, in
    the same layout: a symmetric error bar (an sd) or ``(low, high)`` (an interval's ends) per bar."""
    methods = list(values)
    tasks = list(dict.fromkeys(t for m in methods for t in values[m]))
    x = np.arange(len(tasks))
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(tasks) + 2), 4))
    for i, m in enumerate(methods):
        heights = np.array([values[m].get(t, np.nan) for t in tasks], float)
        yerr = None
        if errors is not None:
            bars = [errors.get(m, {}).get(t) for t in tasks]
            lower = [np.nan if e is None else (h - e[0] if isinstance(e, tuple) else e) for h, e in zip(heights, bars)]
            upper = [np.nan if e is None else (e[1] - h if isinstance(e, tuple) else e) for h, e in zip(heights, bars)]
            yerr = np.nan_to_num(np.array([lower, upper], float))
        ax.bar(x + i * width, heights, width, label=m, yerr=yerr, capsize=2 if yerr is not None else 0)
    ax.set_xticks(x + width * (len(methods) - 1) / 2, tasks, rotation=20)
    if errors is not None and any(np.nanmin([values[m].get(t, 0.0) for t in tasks] or [0.0]) < 0 for m in methods):
        ax.axhline(0.0, color="k", linewidth=0.6)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_confusion(confusion: np.ndarray, classes, path: Path, title: str) -> None:
    c = np.asarray(confusion, float)
    norm = c / np.maximum(c.sum(axis=1, keepdims=True), 1)
    size = max(4, 0.35 * len(classes) + 2)
    fig, ax = plt.subplots(figsize=(size, size))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(classes)), classes, rotation=90, fontsize=7)
    ax.set_yticks(range(len(classes)), classes, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_scatter(pairs: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str) -> None:
    """Regression scatter, prediction against truth, with the y = x line, one panel per quantity."""
    names = list(pairs)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.2), squeeze=False)
    for ax, name in zip(axes[0], names):
        truth, pred = (np.asarray(a, float) for a in pairs[name])
        ax.scatter(truth, pred, s=4, alpha=0.5)
        lo, hi = float(np.nanmin([truth.min(initial=0), pred.min(initial=0)])), float(np.nanmax([truth.max(initial=1), pred.max(initial=1)]))
        ax.plot([lo, hi], [lo, hi], "k--", linewidth=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("truth")
        ax.set_ylabel("prediction")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
