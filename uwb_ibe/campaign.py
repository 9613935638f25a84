"""Campaigns: many runs on Dask distributed (``uwb-ibe compare`` and ``uwb-ibe results``).

A run is a pure function of its arguments (setup, framework, seed, laps, variant, tuning) →
its metrics document, so a campaign is a map of one function over a list of jobs: each job is
submitted to a Dask cluster, retried if the worker that ran it died, and its result handed back
here as it arrives — the caller writes it to disk at once (nothing is written by a worker, so
the workers need no shared file system) and shows progress.

The cluster is a ``LocalCluster`` of one single-threaded worker process per core by default
(nothing to start), or the scheduler a user already runs (``scheduler="tcp://HOST:PORT"``:
``dask scheduler`` and ``dask worker`` by hand, over SSH, or a batch system through
dask-jobqueue — docs/benchmarks.md has the commands). Its workers need this package installed
in the same version: they import the run's function by name.
"""
from __future__ import annotations

import logging
import os
from contextlib import contextmanager

__all__ = ["cluster_client", "run_jobs", "CampaignError", "RETRIES"]

logger = logging.getLogger(__name__)

#: times a job is submitted again when the worker running it is lost (killed, out of memory)
RETRIES = 2


class CampaignError(RuntimeError):
    """The campaign cannot run: the scheduler cannot be reached, or a job failed (its message
    names the job)."""


#: s: how long a Dask scheduler has to answer a connection, handshake included
SCHEDULER_TIMEOUT_S = 10.0


def probe_scheduler(address: str, seconds: float) -> None:
    """TimeoutError unless a Dask peer at ``address`` completes a connection and its handshake
    within ``seconds``; OSError where nothing listens. ``distributed.Client``'s own timeout covers
    the connection, not the handshake: a port that accepts and stays silent (another service's)
    would hold it for ever."""
    import asyncio

    from distributed.comm import connect

    async def probe():
        comm = await asyncio.wait_for(connect(address, timeout=seconds), seconds)
        await comm.close()

    try:
        asyncio.run(probe())
    except asyncio.TimeoutError:
        raise TimeoutError(f"no Dask handshake within {seconds:g} s") from None


@contextmanager
def cluster_client(scheduler: str | None = None, workers: int | None = None):
    """A ``distributed.Client``: of the scheduler at ``scheduler`` (tcp://HOST:PORT), or of a
    LocalCluster of ``workers`` single-threaded processes (default: the machine's cores),
    closed (with its cluster) on exit."""
    from distributed import Client, LocalCluster

    from uwb_ibe.api import single_threaded_blas

    single_threaded_blas()  # here, and in the local workers: they inherit its environment
    if scheduler is not None:
        try:
            probe_scheduler(scheduler, SCHEDULER_TIMEOUT_S)
            client = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S:g}s")
        except (OSError, TimeoutError) as exc:
            raise CampaignError(f"no Dask scheduler answers at {scheduler} ({exc}); start one with "
                                f"'dask scheduler' and workers with 'dask worker {scheduler}'") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    # the scheduler of a local cluster runs in this process: its INFO lines are not ours to show
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(max(logging.WARNING, level))
    try:
        # one thread per worker: a run is single-threaded Python; the scheduler's HTTP server on
        # a free port (":0"), never a fixed one another cluster may hold
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                          silence_logs=logging.WARNING) as cluster, Client(cluster) as client:
            yield client
    finally:
        quiet.setLevel(level)


def run_jobs(client, function, jobs: list, on_result) -> int:
    """Run ``function(job)`` for every job on the client's cluster; ``on_result(job, result)``
    is called here, in this process, as each one finishes (in the order they finish). A job whose
    worker is lost is run again up to RETRIES times. Returns the number of jobs run.

    CampaignError naming the job if one raised (the results already handed over stay)."""
    from distributed import as_completed

    if not jobs:
        return 0
    futures = client.map(function, jobs, pure=False, retries=RETRIES)
    index = {f.key: job for f, job in zip(futures, jobs)}
    done = 0
    for future in as_completed(futures):
        job = index[future.key]
        try:
            result = future.result()
        except Exception as exc:  # noqa: BLE001 - named and re-raised as the campaign's error
            for f in futures:
                f.cancel()
            raise CampaignError(f"run {job!r} failed: {type(exc).__name__}: {exc}") from exc
        on_result(job, result)
        done += 1
    return done
