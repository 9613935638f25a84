"""Lap solves in worker processes, so that no lap blocks the server (protocol/README.md §6).

The server's socket loop keeps every session; a lap is solved in a process of a
``concurrent.futures.ProcessPoolExecutor`` from the session's state (``Session.to_state``) and
the lap's body, and comes back as the session's new state and the ``bias_update`` body
(``solve_lap``). Laps of one session are solved one at a time, in order (the server queues the
next until the last is back); laps of different sessions run side by side. The workers start
with the pool and, while the server already listens, import the pipeline and run its compiled
kernels once: a lap sent meanwhile waits until a worker is warm, and none pays for loading them.
"""
from __future__ import annotations

import logging
import os
from concurrent.futures import ProcessPoolExecutor

__all__ = ["LapPool", "solve_lap", "default_workers"]

logger = logging.getLogger(__name__)


def default_workers() -> int:
    """Worker processes by default: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS
        return max(1, os.cpu_count() or 1)


def solve_lap(state: dict, log: dict) -> tuple[dict, dict]:
    """(the session's state after the lap, the bias_update body): ``Session.process`` on a
    session rebuilt from ``state``. Runs in a worker process."""
    from offboard.session import Session

    session = Session.from_state(state)
    body = session.process(log)
    return session.to_state(), body


#: how often a worker checks that the server that started it is still there, s
PARENT_CHECK_SECONDS = 1.0


def _exit_with_parent(parent: int, stop) -> None:
    """Exit this worker once its parent (the server) is gone or sets ``stop`` (a
    multiprocessing Event): a server killed with SIGKILL cannot shut its pool down, and its
    workers would otherwise wait on the call queue for ever; a server that stops does not wait
    for a worker still warming up or solving a lap whose reply it would not send."""
    while os.getppid() == parent and not stop.wait(PARENT_CHECK_SECONDS):
        pass
    os._exit(0)


def _warm(parent: int, stop) -> None:
    """Worker initializer: watch the server process ``parent`` and its ``stop``
    (``_exit_with_parent``: a server gone before this worker started is noticed too), import the
    pipeline and run its compiled kernels once (``offboard.frameworks.warm_up``), so the first
    lap a vehicle sends does not pay for loading them."""
    import threading

    threading.Thread(target=_exit_with_parent, args=(parent, stop), daemon=True, name="parent-watch").start()
    try:
        from offboard import frameworks

        frameworks.warm_up()
    except Exception as exc:  # noqa: BLE001 - a failed warm-up only costs the first lap time
        logger.warning("worker warm-up failed: %r", exc)


def _ready() -> int:
    return os.getpid()


class LapPool:
    """``workers`` processes solving laps (``submit(state, log)`` → a Future of ``solve_lap``)."""

    def __init__(self, workers: int):
        import multiprocessing

        self.workers = int(workers)
        # spawn: a fork of a process holding ZeroMQ sockets and threads is not safe
        context = multiprocessing.get_context("spawn")
        self.stop = context.Event()
        self.executor = ProcessPoolExecutor(max_workers=self.workers, mp_context=context, initializer=_warm,
                                            initargs=(os.getpid(), self.stop))
        # one call each starts every worker now (a pool starts one per call it cannot give an idle
        # worker); they warm up in the background
        for _ in range(self.workers):
            self.executor.submit(_ready)

    def submit(self, state: dict, log: dict):
        return self.executor.submit(solve_lap, state, log)

    def close(self) -> None:
        """Stop the workers at once (``_exit_with_parent``) and wait until they are gone."""
        self.stop.set()
        self.executor.shutdown(wait=True, cancel_futures=True)
