"""Lap solves in worker processes, so that no lap blocks the server (protocol/README.md §6).

The server's socket loop keeps every session; a lap is solved in a process of a
``concurrent.futures.ProcessPoolExecutor`` from the session's state (``Session.to_state``) and
the lap's body, and comes back as the session's new state and the ``bias_update`` body
(``solve_lap``). Each worker is an executor of its own and solves one lap at a time, so a worker
that dies fails its own lap alone. Laps of one session are solved one at a time, in order (the
server queues the next until the last is back); laps of different sessions run side by side. The workers start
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
    from uwb_ibe.offboard.session import Session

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
    pipeline and run its compiled kernels once (``uwb_ibe.offboard.frameworks.warm_up``), so the first
    lap a vehicle sends does not pay for loading them."""
    import threading

    threading.Thread(target=_exit_with_parent, args=(parent, stop), daemon=True, name="parent-watch").start()
    try:
        from uwb_ibe.offboard import frameworks

        frameworks.warm_up()
    except Exception as exc:  # noqa: BLE001 - a failed warm-up only costs the first lap time
        logger.warning("worker warm-up failed: %r", exc)


def _ready() -> int:
    return os.getpid()


class LapPool:
    """``workers`` worker processes, each in an executor of its own (a slot) that solves one lap
    at a time: ``idle()`` → an idle slot or None, ``submit(state, log)`` → (a Future of
    ``solve_lap``, its slot), ``release(slot, broken)`` once its future is done. A worker that
    dies breaks its own slot only (``BrokenProcessPool`` on that slot's one lap): ``release(slot,
    broken=True)`` starts that slot again and leaves the other workers, and their laps, alone."""

    def __init__(self, workers: int):
        import multiprocessing

        self.workers = int(workers)
        # spawn: a fork of a process holding ZeroMQ sockets and threads is not safe
        self.context = multiprocessing.get_context("spawn")
        # one stop event per slot: a worker killed inside the event's wait would leave a shared
        # one's condition waiting for it for ever, and every later set() would hang
        started = [self._start_slot() for _ in range(self.workers)]
        self.slots = [executor for executor, _ in started]
        self.stops = [stop for _, stop in started]
        self.busy = [False] * self.workers
        self.restarts = 0

    def _start_slot(self) -> tuple:
        stop = self.context.Event()
        executor = ProcessPoolExecutor(max_workers=1, mp_context=self.context, initializer=_warm,
                                       initargs=(os.getpid(), stop))
        # one call starts its worker now; it warms up in the background
        executor.submit(_ready)
        return executor, stop

    def idle(self) -> int | None:
        """The first slot without a lap, or None when every worker solves one."""
        return next((k for k, b in enumerate(self.busy) if not b), None)

    def submit(self, state: dict, log: dict):
        """(future, slot): ``solve_lap(state, log)`` on an idle slot (ValueError if none is)."""
        slot = self.idle()
        if slot is None:
            raise ValueError("every worker is solving a lap")
        self.busy[slot] = True
        return self.slots[slot].submit(solve_lap, state, log), slot

    def release(self, slot: int, broken: bool = False) -> None:
        """The slot's lap is done; ``broken``: its worker died, so the slot starts a new one
        (without waiting on the dead one)."""
        self.busy[slot] = False
        if broken:   # the dead worker's executor and stop event are left alone
            self.slots[slot].shutdown(wait=False, cancel_futures=True)
            self.slots[slot], self.stops[slot] = self._start_slot()
            self.restarts += 1

    def close(self) -> None:
        """Stop the workers at once (``_exit_with_parent``) and wait until they are gone."""
        for stop in self.stops:
            stop.set()
        for executor in self.slots:
            executor.shutdown(wait=True, cancel_futures=True)
