"""Run independent tasks serially, on every local core, or on a Dask cluster: the same results.

A task is a module-level function and its (picklable) arguments; :meth:`Runner.map` returns the
results in the order of its items, whichever worker finished first, so a caller that derives
every seed from the task's identity (never from the order of execution) gets the same numbers
bit for bit from ``--jobs 1``, ``--jobs N`` and ``--dask ADDRESS``.

Engines:
- ``jobs == 1`` and no cluster: a plain loop in this process (no pickling, nothing started);
- ``jobs > 1``: a ``concurrent.futures.ProcessPoolExecutor`` of ``jobs`` processes, started from
  a fork server that has already imported the simulator (each worker starts in milliseconds, not
  seconds, and never inherits this process's threads); the workers ignore SIGINT so that Ctrl-C
  reaches only this process, which then terminates them (no orphans) and re-raises;
- ``dask="local"``: a ``distributed.LocalCluster`` of ``jobs`` single-threaded worker processes
  (what a cluster run does, on one machine: the tests compare it with the other two);
- ``dask="tcp://HOST:8786"``: the Dask scheduler there. Its workers must have this project
  installed (the same version: the tasks are pickled by reference to deploy.* functions) and
  the same numpy, or the results differ in the last bits. ``pip install -e '.[cluster]'``.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

__all__ = ["Runner", "default_jobs", "add_engine_args", "runner_from_args", "EngineError"]

Progress = Callable[[int], None] | None

# Imported once in the fork server, so every worker starts with them loaded.
_PRELOAD = ["numpy", "scipy.linalg", "deploy.sim", "deploy.experiments_leader", "deploy.grid"]


class EngineError(RuntimeError):
    """The engine could not start or reach its cluster (a one-line message naming it)."""


def default_jobs() -> int:
    """The cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Runner:
    """``map(fn, items, progress)`` -> ``[fn(*item) for item in items]``, in parallel.

    Use it as a context manager (or call :meth:`close`): the pool or cluster is started on the
    first map that has more than one item and kept for the next maps."""

    def __init__(self, jobs: int = 1, dask: str | None = None) -> None:
        if jobs < 1:
            raise EngineError(f"--jobs must be >= 1, got {jobs}")
        self.jobs = jobs
        self.dask = dask
        self._pool: ProcessPoolExecutor | None = None
        self._client: Any = None
        self._cluster: Any = None

    # ---- lifetime -------------------------------------------------------------------------------
    def __enter__(self) -> Runner:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.close(abort=exc_type is not None)

    def describe(self) -> str:
        """What runs the tasks, for logs and metrics.json."""
        if self.dask == "local":
            return f"dask LocalCluster, {self.jobs} workers"
        if self.dask:
            return f"dask scheduler {self.dask}"
        return "serial" if self.jobs == 1 else f"{self.jobs} local processes"

    def close(self, abort: bool = False) -> None:
        """Stop the pool or cluster; ``abort`` terminates workers that are still running a task."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown(wait=not abort, cancel_futures=True)
            if abort:
                self._terminate(pool)
        if self._client is not None:
            client, self._client = self._client, None
            client.close()
        if self._cluster is not None:
            cluster, self._cluster = self._cluster, None
            cluster.close()

    @staticmethod
    def _terminate(pool: ProcessPoolExecutor) -> None:
        stop = getattr(pool, "terminate_workers", None)  # Python >= 3.14
        if stop is not None:
            stop()
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        for p in procs:
            p.terminate()
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()

    # ---- map ------------------------------------------------------------------------------------
    def map(self, fn: Callable[..., Any], items: Sequence[tuple], progress: Progress = None) -> list[Any]:
        """``fn(*item)`` for every item, results in item order; ``progress(1)`` after each."""
        items = list(items)
        if self.dask:
            return self._map_dask(fn, items, progress)
        if self.jobs == 1 or len(items) <= 1:
            out = []
            for it in items:
                out.append(fn(*it))
                if progress is not None:
                    progress(1)
            return out
        return self._map_pool(fn, items, progress)

    def _map_pool(self, fn: Callable[..., Any], items: list[tuple], progress: Progress) -> list[Any]:
        if self._pool is None:
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(_PRELOAD)
            self._pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx, initializer=_ignore_sigint)
        futs: list[Future] = [self._pool.submit(fn, *it) for it in items]
        try:
            pending = set(futs)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    f.result()  # a task's exception ends the map here, naming the task's error
                    if progress is not None:
                        progress(1)
            return [f.result() for f in futs]
        except BaseException:
            for f in futs:
                f.cancel()
            self.close(abort=True)
            raise

    def _start_dask(self) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise EngineError("--dask needs dask.distributed: pip install -e '.[cluster]'") from None
        if self.dask == "local":
            # The worker processes inherit an ignored SIGINT (as the pool's do): Ctrl-C reaches only
            # this process, which closes the cluster, instead of a traceback from every worker.
            try:
                previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
            except ValueError:  # not the main thread: signals are not ours to change
                previous = None
            try:
                self._cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1, processes=True,
                                             dashboard_address=None, silence_logs=logging.ERROR)
            finally:
                if previous is not None:
                    signal.signal(signal.SIGINT, previous)
            self._client = Client(self._cluster)
        else:
            try:
                self._client = Client(self.dask, timeout="10s")
            except (OSError, TimeoutError, ValueError) as e:
                raise EngineError(f"--dask {self.dask}: cannot reach the scheduler ({e})") from None

    def _map_dask(self, fn: Callable[..., Any], items: list[tuple], progress: Progress) -> list[Any]:
        from distributed import as_completed

        if self._client is None:
            self._start_dask()
        client = self._client
        futs = [client.submit(fn, *it, pure=False) for it in items]
        try:
            for f in as_completed(futs):
                f.result()
                if progress is not None:
                    progress(1)
            return client.gather(futs)
        except BaseException:
            client.cancel(futs)
            self.close(abort=True)
            raise


def add_engine_args(p: argparse.ArgumentParser) -> None:
    """The options that choose the engine: ``--jobs`` and ``--dask``."""
    g = p.add_argument_group("parallel runs (the same seeds and results whichever engine runs them)")
    g.add_argument("--jobs", type=int, default=None, metavar="N",
                   help=f"worker processes on this machine (default: all cores, {default_jobs()} here; "
                        "1 = serial in this process)")
    g.add_argument("--dask", default=None, metavar="ADDRESS|local",
                   help="run on a Dask cluster: a scheduler address (tcp://HOST:8786; its workers need this "
                        "project installed) or 'local' to start a LocalCluster of --jobs workers here "
                        "(pip install -e '.[cluster]')")


def runner_from_args(args: argparse.Namespace) -> Runner:
    """The Runner the options ask for; a bad value raises EngineError with a one-line message."""
    jobs = default_jobs() if args.jobs is None else args.jobs
    if jobs < 1:
        raise EngineError(f"--jobs must be >= 1, got {jobs}")
    if args.dask is not None:
        if args.dask != "local" and "://" not in args.dask and ":" not in args.dask:
            raise EngineError(f"--dask must be 'local' or a scheduler address like tcp://HOST:8786, got {args.dask!r}")
        if args.dask != "local":
            try:
                import distributed  # noqa: F401
            except ImportError:
                raise EngineError("--dask needs dask.distributed: pip install -e '.[cluster]'") from None
    return Runner(jobs, args.dask)
