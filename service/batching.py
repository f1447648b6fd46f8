"""Batching of network inferences across concurrent requests.

A P2N2 inference costs about the same for eight snapshots as for one: at batch size one
the network's layers are matrix-vector products, bound by reading the weights. So the
estimate route hands its input row to an :class:`InferenceBatcher`, which stacks the rows
of concurrent requests into one inference and hands each request its own rows back. The
graph gives every row the same bits whatever the batch, so batching never changes an
answer. Nothing waits for a batch to fill, and there is no timeout. The batcher works in
one of two ways:

- **On the event loop** (a fast model): the first row to arrive schedules the inference
  a few turns of the loop later (``turns``), and every row that arrives meanwhile joins
  it. The requests that one burst of socket reads woke (a closed-loop client's
  connections answer together, so they come back together) thus share one inference. A
  lone request waits for those turns only, a few microseconds.
- **In its own thread** (a slow model): one inference runs at a time, and rows that
  arrive while it runs are stacked into the next. onnxruntime releases the GIL, so the
  loop parses the next requests meanwhile. An idle batcher runs a lone row at once.
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

Run = Callable[[np.ndarray], tuple[np.ndarray, ...]]
_Pending = tuple[np.ndarray, "asyncio.Future[tuple[np.ndarray, ...]]"]


class InferenceBatcher:
    """Runs ``run(x)`` on stacked rows for the coroutines of one event loop.

    Args:
        run: the inference, ``(rows, features) -> outputs``, each ``(rows, ...)``.
        max_rows: most rows stacked into one call.
        threaded: run inferences in the batcher's own thread (else on the event loop).
        turns: on the loop, how many turns after the first row the inference runs.
        name: the thread's name prefix.

    Attributes:
        threaded: whether inferences run in the batcher's thread.
        calls: inferences run so far.
        rows: rows they held (``rows / calls`` is the mean batch).
    """

    def __init__(self, run: Run, max_rows: int = 64, threaded: bool = False, turns: int = 2,
                 name: str = "inference") -> None:
        if turns < 1:
            raise ValueError(f"turns must be at least 1, got {turns}")
        self._run = run
        self._max_rows = max_rows
        self.threaded = threaded
        self._turns = turns
        self._name = name
        self._pending: deque[_Pending] = deque()
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._busy = False  # a drain (thread) or a flush (loop) is scheduled or running
        self._executor: ThreadPoolExecutor | None = None
        self._drainer: asyncio.Task[None] | None = None  # referenced while it runs
        self.calls = 0
        self.rows = 0

    async def run(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """``run(x)``, possibly as part of a larger call: the outputs of ``x``'s rows."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[tuple[np.ndarray, ...]] = loop.create_future()
        with self._lock:
            alone = self._busy and loop is not self._loop  # another loop is batching
            start = not self._busy
            if not alone:
                self._pending.append((x, fut))
                self._busy = True
                self._loop = loop
        if alone:  # a second loop (another test client) runs unbatched
            return (await loop.run_in_executor(self._pool(), self._run, x) if self.threaded
                    else self._run(x))
        if start:
            if self.threaded:
                self._drainer = loop.create_task(self._drain(loop))
            else:
                loop.call_soon(self._flush, loop, self._turns - 1)
        return await fut

    def _next(self) -> list[_Pending] | None:
        """The next stack of pending rows, at most ``max_rows`` (at least one request).

        None, and the batcher idle, when nothing is pending.
        """
        with self._lock:
            if not self._pending:
                self._busy = False
                return None
            take = [self._pending.popleft()]
            rows = len(take[0][0])
            while self._pending and rows + len(self._pending[0][0]) <= self._max_rows:
                take.append(self._pending.popleft())
                rows += len(take[-1][0])
        return take

    def _stack(self, take: list[_Pending]) -> np.ndarray:
        x = take[0][0] if len(take) == 1 else np.concatenate([t[0] for t in take])
        self.calls += 1
        self.rows += len(x)
        return x

    def _run_safely(self, x: np.ndarray) -> tuple[tuple[np.ndarray, ...] | None,
                                                   Exception | None]:
        """``(run(x), None)``, or ``(None, the error)``: the callers' to handle, each."""
        try:
            return self._run(x), None
        except Exception as exc:
            return None, exc

    @staticmethod
    def _hand_out(take: list[_Pending], outs: tuple[np.ndarray, ...] | None,
                  exc: Exception | None) -> None:
        """Each caller its rows of ``outs``, or the error (callers that gave up skipped)."""
        k = 0
        for xi, fut in take:
            n = len(xi)
            if not fut.done():  # a caller that gave up (client gone) is skipped
                if exc is not None:
                    fut.set_exception(exc)
                else:
                    fut.set_result(tuple(o[k:k + n] for o in outs))  # type: ignore[union-attr]
            k += n

    def _flush(self, loop: asyncio.AbstractEventLoop, turns_left: int) -> None:
        """On the loop: after ``turns_left`` more turns, run everything pending."""
        if turns_left > 0:
            loop.call_soon(self._flush, loop, turns_left - 1)
            return
        while (take := self._next()) is not None:
            self._hand_out(take, *self._run_safely(self._stack(take)))

    def _pool(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix=self._name)
        return self._executor

    async def _drain(self, loop: asyncio.AbstractEventLoop) -> None:
        """In the thread: run what is pending, a stack at a time, until nothing is."""
        try:
            while (take := self._next()) is not None:
                self._hand_out(take, *await loop.run_in_executor(
                    self._pool(), self._run_safely, self._stack(take)))
        except BaseException:  # cancelled with the loop: the next call starts afresh
            with self._lock:
                self._busy = False
            raise
