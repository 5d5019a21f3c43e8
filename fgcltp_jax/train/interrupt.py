"""Ctrl-C and termination requests taken at a step boundary. While a training loop runs, SIGINT and
SIGTERM (what ``timeout``, a batch scheduler or a container's stop sends first) only set a flag,
which the loop checks between steps; it then saves and raises ``KeyboardInterrupt`` itself. The
default handlers would stop at whatever Python line runs, jax's dispatch of a step included; a run
stopped so has no checkpoint at the step it reached. A second signal raises at once."""

from __future__ import annotations

import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class DeferredInterrupt:
    """``with DeferredInterrupt() as stop: ... if stop.requested: raise KeyboardInterrupt``.

    Only the main thread can own a signal handler; elsewhere this does nothing and the signals behave
    as usual. The previous handlers come back on exit, and on a second signal."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, object] = {}

    def install(self) -> DeferredInterrupt:
        if not self._previous and threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def restore(self) -> None:
        for s, previous in self._previous.items():
            fallback = signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL
            signal.signal(s, previous if previous is not None else fallback)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        if self.requested:
            self.restore()
            raise KeyboardInterrupt
        self.requested = True
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        print(f"{name}: stopping at the end of this step (again to stop at once)", flush=True)

    def __enter__(self) -> DeferredInterrupt:
        return self.install()

    def __exit__(self, *exc) -> None:
        self.restore()
