"""Opportunistic batching of network inferences across concurrent requests.

A P2N2 inference costs about the same for eight snapshots as for one: at batch size one
the network's layers are matrix-vector products, bound by reading the weights. So under
concurrent load the estimate route hands its input row to an :class:`InferenceBatcher`,
which runs one inference at a time in its own thread (onnxruntime releases the GIL: the
event loop parses the next requests meanwhile) and stacks every row that arrived while
the previous inference ran into the next one. Nothing waits for a batch to fill: an idle
batcher runs a lone row at once, so batching costs a thread hand-off, never a timeout.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

Run = Callable[[np.ndarray], tuple[np.ndarray, ...]]


class InferenceBatcher:
    """Runs ``run(x)`` on stacked rows, one call at a time, for the coroutines of one loop.

    Args:
        run: the inference, ``(rows, features) -> outputs``, each ``(rows, ...)``; called
            in the batcher's thread.
        max_rows: most rows stacked into one call.
        name: the thread's name prefix.
    """

    def __init__(self, run: Run, max_rows: int = 64, name: str = "inference") -> None:
        self._run = run
        self._max_rows = max_rows
        self._name = name
        self._pending: deque[tuple[np.ndarray, asyncio.Future[tuple[np.ndarray, ...]]]] = \
            deque()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._drainer: asyncio.Task[None] | None = None
        self._executor: ThreadPoolExecutor | None = None

    async def run(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """``run(x)``, possibly as part of a larger call: the outputs of ``x``'s rows."""
        loop = asyncio.get_running_loop()
        if self._drainer is None:
            self._loop = loop
        elif loop is not self._loop:  # another loop (a second test client): no batching
            return await loop.run_in_executor(self._pool(), self._run, x)
        fut: asyncio.Future[tuple[np.ndarray, ...]] = loop.create_future()
        self._pending.append((x, fut))
        if self._drainer is None:
            self._drainer = loop.create_task(self._drain(loop))
        return await fut

    def _pool(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix=self._name)
        return self._executor

    async def _drain(self, loop: asyncio.AbstractEventLoop) -> None:
        """Run what is pending, a stack of rows at a time, until nothing is."""
        try:
            while self._pending:
                take = [self._pending.popleft()]
                rows = len(take[0][0])
                while self._pending and rows + len(self._pending[0][0]) <= self._max_rows:
                    take.append(self._pending.popleft())
                    rows += len(take[-1][0])
                x = take[0][0] if len(take) == 1 else np.concatenate([t[0] for t in take])
                try:
                    outs = await loop.run_in_executor(self._pool(), self._run, x)
                except Exception as exc:  # the callers' to handle, each
                    for _, fut in take:
                        if not fut.done():
                            fut.set_exception(exc)
                    continue
                k = 0
                for xi, fut in take:
                    n = len(xi)
                    if not fut.done():  # a caller that gave up (client gone) is skipped
                        fut.set_result(tuple(o[k:k + n] for o in outs))
                    k += n
        finally:
            self._drainer = None
