"""Where the service's CPU-heavy estimation work runs: one bounded pool per process.

WLS (method ``wls``, and ``auto``, which runs P2N2 then WLS) and batches are Python and
numpy holding the GIL most of the time. Run on AnyIO's default thread pool (40 threads)
sixteen concurrent requests become sixteen threads taking turns at the GIL: each request
waits for all the others, the switching itself costs, and the event loop fights them for
the interpreter, so the rate *falls* as the load rises. Here that work runs on
:class:`EstimationPool`: a few named threads (``dsse-estimate-N``; one by default, the
processes of ``dsse serve --workers`` use the other cores), BLAS pinned to one thread in
each, in front of them a queue of bounded length. A request finding the queue full is
refused at once with :class:`Overloaded` (503 with ``Retry-After``) rather than queued
without end; the event loop keeps answering everything else (``/healthz``, ``/readyz``,
P2N2) meanwhile.

The work and its inputs are what they would be on any thread, so the answer for a
snapshot does not depend on the load.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

from service.errors import ApiError

T = TypeVar("T")
THREAD_PREFIX = "dsse-estimate"


class Overloaded(ApiError):
    """The estimation queue is full: answered 503 with ``Retry-After``."""

    def __init__(self, feeder: str, waiting: int, retry_after_s: int) -> None:
        super().__init__(
            503, "overloaded",
            f"the service is at capacity ({waiting} estimates waiting); retry in "
            f"{retry_after_s} s", [f"feeder {feeder}: the estimation queue is full "
                                   "(DSSE_MAX_QUEUE); send again after Retry-After seconds"],
            headers={"Retry-After": str(retry_after_s)})
        self.feeder = feeder


def _pin_blas() -> None:
    """Each pool thread: one BLAS thread (the concurrency comes from the requests)."""
    threadpool_limits(limits=1, user_api="blas")


class EstimationPool:
    """A small thread pool with a bounded queue in front, for the event loop to await.

    Args:
        threads: threads running estimates.
        max_queue: jobs that may wait for a thread beyond those running; one more is
            refused with :class:`Overloaded`.

    Attributes:
        threads: as given.
        max_queue: as given.
        rejected: jobs refused so far.
    """

    def __init__(self, threads: int = 1, max_queue: int = 64) -> None:
        if threads < 1 or max_queue < 0:
            raise ValueError("an estimation pool needs threads >= 1 and max_queue >= 0")
        self.threads = threads
        self.max_queue = max_queue
        self.rejected = 0
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix=THREAD_PREFIX,
                                        initializer=_pin_blas)
        self._lock = threading.Lock()
        self._pending = 0  # submitted and not finished: running + waiting
        self._service_s = 0.005  # a running mean of one job's time, for Retry-After

    @property
    def pending(self) -> int:
        """Jobs submitted and not finished (running and waiting)."""
        return self._pending

    @property
    def waiting(self) -> int:
        """Jobs waiting for a thread."""
        return max(self._pending - self.threads, 0)

    def retry_after_s(self) -> int:
        """Whole seconds until the queue has drained at the recent pace (at least 1)."""
        return max(1, math.ceil(self._pending * self._service_s / self.threads))

    def _admit(self, feeder: str) -> int:
        """Count a job in, or refuse it when the queue is full; the jobs ahead of it.

        Raises:
            Overloaded: ``max_queue`` jobs already wait.
        """
        with self._lock:
            if self._pending >= self.threads + self.max_queue:
                self.rejected += 1
                raise Overloaded(feeder, self.waiting, self.retry_after_s())
            ahead = self._pending
            self._pending += 1
            return ahead

    def submit(self, feeder: str, fn: Callable[..., T], *args: Any) -> Future[T]:
        """Queue ``fn(*args)``.

        Raises:
            Overloaded: ``max_queue`` jobs already wait.
        """
        self._admit(feeder)
        try:
            fut = self._pool.submit(self._timed, fn, *args)
        except BaseException:
            self._done()
            raise
        fut.add_done_callback(lambda _f: self._done())
        return fut

    def submit_started(self, feeder: str, start: Callable[[], Future[T]]) -> Future[T]:
        """Count in a job that runs elsewhere: ``start()`` begins it and gives its future.

        For work that does not need one of the pool's threads to wait on it (an estimate
        in a worker process, :mod:`service.procpool`): the same bound, the same refusal.

        Raises:
            Overloaded: ``max_queue`` jobs already wait.
        """
        ahead = self._admit(feeder)
        t0 = time.perf_counter()
        try:
            fut = start()
        except BaseException:
            self._done()
            raise

        def finished(_f: Future[T]) -> None:
            # its time in the queue aside: the share of the wait that was its own run
            took = (time.perf_counter() - t0) / (ahead / self.threads + 1)
            self._service_s += 0.1 * (took - self._service_s)
            self._done()

        fut.add_done_callback(finished)
        return fut

    async def run_started(self, feeder: str, start: Callable[[], Future[T]]) -> T:
        """:meth:`submit_started`, awaited.

        Raises:
            Overloaded: the queue is full.
        """
        return await asyncio.wrap_future(self.submit_started(feeder, start))

    async def run(self, feeder: str, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on the pool, awaited; a cancelled caller lets it finish there.

        Raises:
            Overloaded: the queue is full.
        """
        return await asyncio.wrap_future(self.submit(feeder, fn, *args))

    def shutdown(self) -> None:
        """Finish the running jobs, drop none, stop the threads."""
        self._pool.shutdown(wait=True)

    def _timed(self, fn: Callable[..., T], *args: Any) -> T:
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self._service_s += 0.1 * (time.perf_counter() - t0 - self._service_s)

    def _done(self) -> None:
        with self._lock:
            self._pending -= 1
