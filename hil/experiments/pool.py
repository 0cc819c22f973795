"""Where runs execute: this process, local worker processes, or a Dask cluster.

One interface, :class:`Pool`: ``results(tasks)`` yields ``(index, record)`` as
runs finish (index into ``tasks``), may be called again for the next batch
(the workers stay up), ``drain()`` after Ctrl-C gives the runs under way,
``close()`` ends what the pool started. The task function is
:func:`hil.experiments.worker.run_task` unless one is given.

Local workers use one start method, spawn: a worker starts clean, without the
parent's threads (progress display, Dask client) and imports the code as it is
on disk when the pool starts. They ignore SIGINT: Ctrl-C reaches the whole
process group, and the parent alone decides (it lets the runs under way finish
so that they are recorded). A script that starts local workers needs the usual
``if __name__ == "__main__":`` guard (spawned workers import the main module).

A task that raises inside a worker (it should not: the worker records its own
failures) or is lost by Dask (e.g. KilledWorker) comes back as a failure
record. When the local pool itself breaks (a worker killed, out of memory, a
crash in C), ``results`` raises ``concurrent.futures.BrokenExecutor``: the
caller decides whether that ends its work.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Iterator, Sequence

from ddmr_errors import UserError

from .record import failure
from .worker import run_task

__all__ = ["DaskConnectError", "DaskCluster", "InProcess", "LocalWorkers", "Pool", "make_pool"]


class DaskConnectError(UserError, ValueError):
    """The Dask scheduler given with --dask cannot be reached."""


def _worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Pool:
    label = "?"

    def __init__(self, fn: Callable[[dict], dict] = run_task):
        self.fn = fn

    def results(self, tasks: Sequence[dict]) -> Iterator[tuple[int, dict]]:
        raise NotImplementedError

    def drain(self) -> Iterator[tuple[int, dict]]:
        return iter(())

    def close(self) -> None:
        pass

    def __enter__(self) -> "Pool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class InProcess(Pool):
    label = "this process"

    def results(self, tasks: Sequence[dict]) -> Iterator[tuple[int, dict]]:
        for i, t in enumerate(tasks):
            yield i, self.fn(t)


class LocalWorkers(Pool):
    def __init__(self, workers: int, fn: Callable[[dict], dict] = run_task):
        super().__init__(fn)
        self.workers = max(1, workers)
        self.label = f"{self.workers} local worker process{'es' if self.workers != 1 else ''}"
        self.pool = None
        self.futures: dict = {}
        self.handed: set = set()  # results already given to the caller

    def results(self, tasks: Sequence[dict]) -> Iterator[tuple[int, dict]]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if self.pool is None:
            self.pool = ProcessPoolExecutor(max_workers=self.workers, initializer=_worker_init,
                                            mp_context=multiprocessing.get_context("spawn"))
        self.futures = {self.pool.submit(self.fn, t): i for i, t in enumerate(tasks)}
        self.handed = set()
        for f in as_completed(self.futures):
            self.handed.add(f)
            yield self.futures[f], self._result(f, tasks)

    def _result(self, f, tasks: Sequence[dict]) -> dict:
        from concurrent.futures import BrokenExecutor

        e = f.exception()
        if e is None:
            return f.result()
        if isinstance(e, BrokenExecutor):
            raise e
        return failure(tasks[self.futures[f]], f"worker failed: {type(e).__name__}: {e}")

    def drain(self) -> Iterator[tuple[int, dict]]:
        """After Ctrl-C: drop the queued runs, wait for those under way (a second Ctrl-C stops them)."""
        from concurrent.futures import as_completed

        for f in self.futures:
            f.cancel()
        running = [f for f in self.futures if not f.cancelled() and f not in self.handed]
        try:
            for f in as_completed(running):
                if f.exception() is None:
                    yield self.futures[f], f.result()
        except KeyboardInterrupt:
            self._terminate()

    def _terminate(self) -> None:
        # concurrent.futures has no public way to stop a running task; end our own workers
        for p in list(getattr(self.pool, "_processes", {}).values()):
            p.terminate()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


class DaskCluster(Pool):
    connect_timeout = 10.0

    def __init__(self, address: Any, fn: Callable[[dict], dict] = run_task, prefix: str = "ddmr"):
        super().__init__(fn)
        self.address = address
        self.prefix = prefix
        self.client = None
        self.own_client = False
        self.futures: list = []
        self.label = f"the Dask cluster at {address}" if isinstance(address, str) else "a Dask cluster"

    def _connect(self) -> None:
        from distributed import Client

        if self.client is not None:
            return
        if isinstance(self.address, Client):
            self.client = self.address
            return
        try:
            self.client = Client(self.address, timeout=self.connect_timeout, set_as_default=False)
        except (OSError, ValueError) as e:  # unreachable (TimeoutError is an OSError) or a bad address
            raise DaskConnectError(f"--dask {self.address}: cannot reach a Dask scheduler there: {e}") from None
        self.own_client = True

    def results(self, tasks: Sequence[dict]) -> Iterator[tuple[int, dict]]:
        from distributed import as_completed

        self._connect()
        run_id = os.urandom(4).hex()
        self.futures = [self.client.submit(self.fn, t, key=f"{self.prefix}-{run_id}-{i}", pure=False)
                        for i, t in enumerate(tasks)]
        index = {f.key: i for i, f in enumerate(self.futures)}
        for f in as_completed(self.futures, loop=self.client.loop):
            i = index[f.key]
            if f.status == "error":  # the task itself never raises: this is a lost worker (e.g. KilledWorker)
                yield i, failure(tasks[i], f"dask: {type(f.exception()).__name__}: {f.exception()}")
            else:
                yield i, f.result()

    def drain(self) -> Iterator[tuple[int, dict]]:
        if self.client is not None:
            self.client.cancel([f for f in self.futures if not f.done()])
        return iter(())

    def close(self) -> None:
        if self.client is not None and self.own_client:
            self.client.close()
        self.client = None


def add_pool_options(parser) -> None:
    """The command-line options that choose the pool: --workers N, --dask ADDRESS (sweep, tune)."""
    parser.add_argument("--workers", type=int, metavar="N", default=None,
                        help="local worker processes (default: the CPU count); 0 runs in this process")
    parser.add_argument("--dask", metavar="ADDRESS", default=None,
                        help="run on a Dask cluster, e.g. tcp://127.0.0.1:8786 (its workers must see the output "
                             "folder)")


def make_pool(*, workers: int | None = None, dask: Any = None, tasks: int | None = None,
              fn: Callable[[dict], dict] = run_task, prefix: str = "ddmr") -> Pool:
    """dask (an address or a distributed.Client) wins; workers == 0: this process; otherwise local
    workers (default: the CPU count, at most ``tasks``)."""
    if dask is not None:
        return DaskCluster(dask, fn, prefix)
    if workers == 0:
        return InProcess(fn)
    n = workers if workers is not None else (os.cpu_count() or 1)
    return LocalWorkers(max(1, min(n, tasks or n)), fn)
