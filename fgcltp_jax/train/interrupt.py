"""Ctrl-C taken at a step boundary. While a training loop runs, SIGINT only sets a flag, which the
loop checks between steps; it then saves and raises ``KeyboardInterrupt`` itself. The default
handler would raise at whatever Python line runs, jax's dispatch of a step included; a run stopped
so has no checkpoint at the step it reached. A second Ctrl-C raises at once."""

from __future__ import annotations

import signal
import threading


class DeferredInterrupt:
    """``with DeferredInterrupt() as stop: ... if stop.requested: raise KeyboardInterrupt``.

    Only the main thread can own a signal handler; elsewhere this does nothing and Ctrl-C behaves as
    usual. The previous handler comes back on exit, and on a second Ctrl-C."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None
        self._installed = False

    def install(self) -> DeferredInterrupt:
        if not self._installed and threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def restore(self) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler)
            self._installed = False

    def _handle(self, signum, frame) -> None:
        if self.requested:
            self.restore()
            raise KeyboardInterrupt
        self.requested = True
        print("Ctrl-C: stopping at the end of this step (press again to stop at once)", flush=True)

    def __enter__(self) -> DeferredInterrupt:
        return self.install()

    def __exit__(self, *exc) -> None:
        self.restore()
