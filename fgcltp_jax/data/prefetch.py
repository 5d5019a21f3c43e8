"""Batches prepared ahead of their consumer: a prefetch thread, and a pool of worker processes.

* ``PrefetchIterator(make_iter, depth)`` runs an iterator in a daemon thread, ``depth`` items ahead.
* ``WorkerPool(processes, make)`` keeps spawned processes that each build a function once
  (``make()``) and run calls of it, handed back in order (``map``). Each process is set up by
  ``init_host_worker``: off the accelerator, and deaf to Ctrl-C, which the main process handles by
  closing the pool.

``TactileLoader`` (``data.loader``) uses both: the worker processes build the host half of each
batch, the thread keeps batches coming while the consumer trains.
"""

from __future__ import annotations

import collections
import concurrent.futures
import multiprocessing
import os
import queue
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import jax

# ---------------------------------------------------------------------------------------- the thread


def _fill(make_iter: Callable[[], Iterator], q: queue.Queue, stop: threading.Event) -> None:
    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    try:
        it = make_iter()
        try:
            for batch in it:
                if not put(("item", batch)):
                    return
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
        put(("end", None))
    except BaseException as e:  # noqa: BLE001 - handed to the consumer, which re-raises it
        put(("error", e))


class PrefetchIterator(Iterator[Any]):
    """Runs ``make_iter()`` in a daemon thread, ``depth`` items ahead through a bounded queue.

    An exception in the thread is re-raised by ``__next__``. ``close()`` (also on ``with`` exit and on
    garbage collection) stops and joins the thread. The thread holds no reference to this object, so
    dropping the iterator is enough to end it.
    """

    def __init__(self, make_iter: Callable[[], Iterator], depth: int):
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(
            target=_fill, args=(make_iter, self._queue, self._stop), name="TactileLoader-prefetch", daemon=True
        )
        self._thread.start()

    def __iter__(self) -> PrefetchIterator:
        return self

    def __next__(self):
        if self._done:
            raise StopIteration
        while True:
            try:
                kind, payload = self._queue.get(timeout=0.1)
                break
            except queue.Empty:
                if not self._thread.is_alive() and self._queue.empty():
                    self.close()
                    raise RuntimeError("TactileLoader prefetch thread died without a result") from None
        if kind == "item":
            return payload
        self.close()
        if kind == "error":
            raise payload
        raise StopIteration

    def close(self, timeout: float = 60.0) -> None:
        self._done = True
        self._stop.set()
        while True:  # free the thread if it is blocked on a full queue
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> PrefetchIterator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


# ------------------------------------------------------------------------------------- the processes


def init_host_worker() -> None:
    """Set up a process that does host-side data work (the host half of training batches).

    It is kept off the accelerator: each would otherwise claim most of a GPU's memory (seen on a GPU
    machine: out of memory). XLA's CPU threading is left as it is, so a worker computes the same bits
    as the main process.

    Ctrl-C and termination requests (SIGINT, SIGTERM to the whole process group, as ``timeout``
    sends them) are left to the main process, which then shuts its pool down: a worker interrupted
    inside the pool's queue lock left the main process hanging at exit (seen on a GPU machine, a
    ``timeout -s INT`` run that never ended)."""
    for stop in (signal.SIGINT, signal.SIGTERM):
        signal.signal(stop, signal.SIG_IGN)
    jax.config.update("jax_platforms", "cpu")


def resolve_workers(workers: int) -> int:
    """A worker count as configured (``-1``: all cores but two, at least one) -> processes to start."""
    return max((os.cpu_count() or 3) - 2, 1) if workers == -1 else int(workers)


_WORKER_FN: Callable | None = None  # in a worker process: what ``make()`` built


def _start_worker(make: Callable[[], Callable]) -> None:
    init_host_worker()
    global _WORKER_FN
    _WORKER_FN = make()


def _call_worker(args: tuple):
    return _WORKER_FN(*args)


def _ready() -> None:
    """A call that does nothing: submitted once a process, it makes the pool spawn them all now."""


class WorkerPool:
    """``processes`` spawned processes, kept until ``close``. Each runs ``init_host_worker`` and then
    builds its function once, ``fn = make()`` (``make`` is pickled: a module-level function, or a
    ``functools.partial`` of one); ``map`` runs ``fn(*args)`` for each ``args`` there."""

    def __init__(self, processes: int, make: Callable[[], Callable]):
        if processes < 1:
            raise ValueError(f"a worker pool needs at least one process, got {processes}")
        self.processes = int(processes)
        self._executor = concurrent.futures.ProcessPoolExecutor(
            self.processes, mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker, initargs=(make,),
        )

    def start(self) -> None:
        """Spawn every process now, from a background thread (the pool otherwise spawns them at the first
        ``map``): a spawn waits for its child to import the main module, and those waits and the
        children's set-up then overlap whatever the caller does next."""
        def spawn():
            for _ in range(self.processes):
                try:
                    self._executor.submit(_ready)
                except RuntimeError:  # closed meanwhile: nothing left to start
                    return

        threading.Thread(target=spawn, name="worker-pool-start", daemon=True).start()

    def map(self, calls: Iterable[tuple]) -> Iterator:
        """The results of ``fn(*args)`` for each ``args`` of ``calls``, in order, with two calls a
        process in flight. Closing the iterator early cancels the calls not yet started."""
        window: collections.deque = collections.deque()
        try:
            for args in calls:
                window.append(self._executor.submit(_call_worker, tuple(args)))
                if len(window) >= 2 * self.processes:
                    yield window.popleft().result()
            while window:
                yield window.popleft().result()
        finally:
            for future in window:
                future.cancel()

    def close(self) -> None:
        """Stop the processes (waiting for them; calls not started are cancelled)."""
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __del__(self):
        executor = getattr(self, "_executor", None)
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)


__all__ = ["PrefetchIterator", "WorkerPool", "init_host_worker", "resolve_workers"]
