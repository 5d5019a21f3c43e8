"""Training metrics: JSON lines (the record) and TensorBoard event files (for looking)."""

from __future__ import annotations

import json
import time
from pathlib import Path


class MetricsWriter:
    """Appends one JSON object a line to ``metrics.jsonl`` and scalars to TensorBoard under ``tb/``.

    TensorBoard files are written with the ``tensorboard`` package's own event writer (no TensorFlow).
    """

    def __init__(self, workdir: str | Path, *, tensorboard: bool = True):
        self.path = Path(workdir) / "metrics.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a", buffering=1)
        self._tb = None
        if tensorboard:
            from tensorboard.summary.writer.event_file_writer import EventFileWriter

            self._tb = EventFileWriter(str(Path(workdir) / "tb"))

    def write(self, step: int, metrics: dict, *, prefix: str = "train") -> None:
        values = {k: float(v) for k, v in metrics.items()}
        self._file.write(json.dumps({"step": int(step), "split": prefix, "time": time.time(), **values}) + "\n")
        if self._tb is not None:
            from tensorboard.compat.proto import event_pb2, summary_pb2

            summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=f"{prefix}/{k}", simple_value=v) for k, v in values.items()])
            self._tb.add_event(event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary))

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(workdir: str | Path) -> list[dict]:
    path = Path(workdir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
