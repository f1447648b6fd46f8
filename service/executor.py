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

Where a worker process has one core and no more (``dsse serve --workers N`` with N at
least the cores), a pool thread buys no parallelism, only hand-overs: every compiled WLS
kernel and onnxruntime call releases the GIL and takes it back from the busy event loop.
There :meth:`EstimationPool.run_short` runs a single estimate on the event loop itself
when the feeder's latest estimate took under :data:`INLINE_MAX_S`, counted against the
same bound (``inline``; ``DSSE_ESTIMATE_INLINE``). Two workers on 2 cores served
``auto`` on IEEE 123 at 16 connections at 843-858 against 708-755 req/s with 2.24-2.34
against 2.49-2.57 ms of CPU a request (``dsse bench --only load``:
``load_auto_rps_c16_workers2`` and ``..._other_inline``). Since WLS estimates a snapshot
in one compiled call (one hand-over of the GIL an estimate) the two are within the host's
noise (``load_workers2_vs_other_inline`` 0.94-1.19 in three full runs).

The work and its inputs are what they would be on any thread, so the answer for a
snapshot does not depend on the load.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

from service.errors import ApiError

T = TypeVar("T")
THREAD_PREFIX = "dsse-estimate"
# A feeder's latest estimate in CPU seconds below which its next runs on the event loop:
# the interpreter's switch interval, as long as the loop may wait behind a pool thread.
INLINE_MAX_S = 0.005
_EMA = 0.1  # weight of the latest job in the running mean of a job's time


def _give_turn(turn: asyncio.Future[None]) -> None:
    """Wake the job waiting on ``turn`` (unless it was cancelled meanwhile)."""
    if not turn.done():
        turn.set_result(None)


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
        inline: let :meth:`run_short` run a feeder's short estimates on the event loop
            (whose BLAS the app pins to one thread at start-up, as it does the process's).

    Attributes:
        threads: as given.
        max_queue: as given.
        inline: as given.
        rejected: jobs refused so far.
        inline_runs: jobs :meth:`run_short` ran on the event loop so far.
    """

    def __init__(self, threads: int = 1, max_queue: int = 64, inline: bool = False) -> None:
        if threads < 1 or max_queue < 0:
            raise ValueError("an estimation pool needs threads >= 1 and max_queue >= 0")
        self.threads = threads
        self.max_queue = max_queue
        self.inline = inline
        self.rejected = 0
        self.inline_runs = 0
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix=THREAD_PREFIX,
                                        initializer=_pin_blas)
        self._lock = threading.Lock()
        self._pending = 0  # submitted and not finished: running + waiting
        self._service_s = 0.005  # a running mean of one job's time, for Retry-After
        self._feeder_s: dict[str, float] = {}  # each feeder's latest short job's CPU time
        self._turns: deque[asyncio.Future[None]] = deque()  # jobs waiting for the loop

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
        return self._submit(feeder, None, fn, *args)

    def _submit(self, feeder: str, short: str | None, fn: Callable[..., T], *args: Any
                ) -> Future[T]:
        self._admit(feeder)
        try:
            fut = self._pool.submit(self._timed, short, fn, *args)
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
            self._service_s += _EMA * (took - self._service_s)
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

    async def run_short(self, feeder: str, fn: Callable[..., T], *args: Any) -> T:
        """:meth:`run`, or on the event loop for a short job of an ``inline`` pool.

        Short: the feeder's latest job took under :data:`INLINE_MAX_S` of CPU; a feeder
        not seen yet, and one whose latest job built an estimator for a new layout, go to
        a thread. On the loop the job is counted in first and waits for the jobs counted
        before it, so that those waiting are bounded and refused as the pool's are.

        Raises:
            Overloaded: the queue is full.
        """
        if not self.inline or self._feeder_s.get(feeder, math.inf) > INLINE_MAX_S:
            return await asyncio.wrap_future(self._submit(feeder, feeder, fn, *args))
        self._admit(feeder)
        try:
            return await self._on_loop(feeder, fn, *args)
        finally:
            self._done()

    async def _on_loop(self, feeder: str, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on the event loop when its turn comes.

        Turns go in arrival order, one a loop iteration, so that the loop reads its
        sockets (a probe) between any two. Woken all in one iteration, sixteen estimates
        would run back to back before the loop looked at its sockets again, and a probe
        arriving meanwhile waited for them all (a p99 of 51 ms on two workers in a slow
        spell of the host).
        """
        loop = asyncio.get_running_loop()
        turn = loop.create_future()
        self._turns.append(turn)
        if len(self._turns) == 1:
            loop.call_soon(_give_turn, turn)  # after the callbacks of this iteration
        try:
            await turn
            self.inline_runs += 1
            return self._timed(feeder, fn, *args)
        finally:
            head = self._turns[0] is turn
            self._turns.remove(turn)
            if head and self._turns:
                _give_turn(self._turns[0])  # its task resumes after the next poll

    def shutdown(self) -> None:
        """Finish the running jobs, drop none, stop the threads."""
        self._pool.shutdown(wait=True)

    def _timed(self, short: str | None, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)``, its time in the running mean; and as feeder ``short``'s latest.

        A feeder's is the job's CPU time on its thread: what it would hold the event loop
        for, without the waits for the GIL that a pool thread has under load.
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return fn(*args)
        finally:
            self._service_s += _EMA * (time.perf_counter() - t0 - self._service_s)
            if short is not None:
                self._feeder_s[short] = time.thread_time() - c0

    def _done(self) -> None:
        with self._lock:
            self._pending -= 1
