"""Estimation in worker processes: WLS and ``auto`` off the server's interpreter lock.

WLS (and ``auto``, whose P2N2 part runs with it) holds the GIL in its Python parts, and
gives it up in each compiled kernel and inference. Run on a thread of the server process
it competes with the event loop for the lock: the loop's probes, P2N2 requests and bodies
wait for it, and after each kernel the estimate waits for the loop. A flood of
``/healthz`` or P2N2 requests on the same worker cut ``auto``'s rate from ~330 to 105-237
req/s on a thread, and from ~450 to 346-378 in a process (``dsse bench --only load``,
``load_auto_rps_c16_beside_p2n2``). With
``DSSE_ESTIMATE_PROCESSES`` (under ``dsse serve`` 1 by default where each worker has two
cores, :func:`dsse.cmd_serve.estimate_processes`) those estimates run in that many worker
processes of their own, each holding its own copy of the registry (feeders and models,
loaded once at start-up): the event loop keeps the server's lock to itself.

A job crosses as small, plain data: the feeder's name, the method, and the snapshot as
its layout (a token with the layout's pickled bytes, which a worker unpickles only for a
token it has not seen, so that each worker keeps one object per layout and its
per-layout caches hold) and its two rows of numbers. The answer comes back as the
estimate's fields (the parent puts its own feeder back) or the error's class and
fields. The code and inputs are those a thread would run, so the answer is the same.
"""

from __future__ import annotations

import gc
import itertools
import multiprocessing
import os
import pickle
import threading
import weakref
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from grid.errors import DsseError
from grid.estimate import Estimate
from grid.measurements import Measurement, MeasurementBlock, MeasurementLayout
from service.errors import ApiError

# --- in a worker -----------------------------------------------------------------------------

_REGISTRY: Any = None
_LAYOUTS: dict[int, MeasurementLayout] = {}


def _init_worker(models_dir: str, max_measurements: int, onnx_threads: int) -> None:
    """Load the registry once, as the server does, with one BLAS thread."""
    import scipy.linalg  # noqa: F401  (its own OpenBLAS: loaded before the limit)
    from threadpoolctl import threadpool_limits

    from service.registry import Registry

    threadpool_limits(limits=1, user_api="blas")
    global _REGISTRY
    _REGISTRY = Registry.load(Path(models_dir), max_measurements, onnx_threads, onnx_threads)
    gc.collect()
    gc.freeze()


def _pid() -> int:
    return os.getpid()


def _estimate_job(feeder: str, method: str, payload: tuple[Any, ...]) -> tuple[str, Any]:
    """Estimate one snapshot in the worker: ("ok", estimate fields) or ("error", ...)."""
    from service import policy

    entry = _REGISTRY.entries[feeder]
    if payload[0] == "block":
        _, token, data, values, sigmas = payload
        layout = _LAYOUTS.get(token)
        if layout is None:
            layout = _LAYOUTS.setdefault(token, pickle.loads(data))  # from our parent
        measurements: Sequence[Measurement] = MeasurementBlock(layout, values, sigmas)
    else:
        measurements = payload[1]
    try:
        est = policy.estimate(entry.feeder, entry.model, measurements, method)
    except DsseError as exc:
        return "error", (type(exc), exc.args, exc.__dict__)
    return "ok", {k: v for k, v in est.__dict__.items() if k != "feeder"}


# --- in the server ---------------------------------------------------------------------------


class ProcessEstimates:
    """Worker processes that estimate single snapshots (see the module docstring).

    Args:
        processes: worker processes.
        models_dir: the models folder they load.
        max_measurements: as the server's registry.
        onnx_threads: onnxruntime threads of their models' sessions.

    Call :meth:`start` before :meth:`estimate`, and :meth:`shutdown` at the end.
    """

    def __init__(self, processes: int, models_dir: Path, max_measurements: int,
                 onnx_threads: int = 1) -> None:
        if processes < 1:
            raise ValueError("ProcessEstimates needs at least one process")
        self.processes = processes
        self._initargs = (str(models_dir), max_measurements, onnx_threads)
        self._lock = threading.Lock()
        self._pool = self._new_pool()
        self._tokens: weakref.WeakKeyDictionary[MeasurementLayout, tuple[int, bytes]] = \
            weakref.WeakKeyDictionary()
        self._counter = itertools.count(1)

    def _new_pool(self) -> ProcessPoolExecutor:
        # spawn: a fresh interpreter (the server's threads and onnxruntime sessions are
        # not fork-safe)
        return ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context(
            "spawn"), initializer=_init_worker, initargs=self._initargs)

    def start(self) -> list[int]:
        """Start every worker and wait until each has loaded the registry; their pids."""
        futures = [self._pool.submit(_pid) for _ in range(self.processes)]
        return sorted({f.result() for f in futures})

    def shutdown(self) -> None:
        """Finish the running jobs and stop the workers."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def estimate(self, feeder: str, feeder_obj: Any, measurements: Sequence[Measurement],
                 method: str) -> Estimate:
        """:meth:`submit`, waited for."""
        return self.submit(feeder, feeder_obj, measurements, method).result()

    def submit(self, feeder: str, feeder_obj: Any, measurements: Sequence[Measurement],
               method: str) -> Future[Estimate]:
        """``policy.estimate`` of one snapshot in a worker: its future.

        The future's error is what the estimate raised, as it raised it (a
        :class:`~grid.errors.DsseError`), or a 503 :class:`ApiError` where a worker died
        (the workers are then started afresh).

        Args:
            feeder: the feeder's name.
            feeder_obj: this process's feeder of that name (the estimate's ``feeder``).
            measurements: the snapshot, parsed.
            method: ``auto`` or ``wls`` (or ``p2n2``).
        """
        pool = self._pool
        out: Future[Estimate] = Future()
        try:
            job = pool.submit(_estimate_job, feeder, method, self._pack(measurements))
        except BrokenProcessPool:
            out.set_exception(self._restarted(pool))
            return out

        def done(f: Future[tuple[str, Any]]) -> None:
            try:
                kind, state = f.result()
            except BrokenProcessPool:
                out.set_exception(self._restarted(pool))
                return
            except BaseException as exc:  # the job could not be run or sent back
                out.set_exception(exc)
                return
            if kind == "error":
                cls, args, fields = state
                exc = cls.__new__(cls)
                exc.args = args
                exc.__dict__.update(fields)
                out.set_exception(exc)
                return
            est = Estimate.__new__(Estimate)
            est.__dict__.update(state)
            est.__dict__["feeder"] = feeder_obj
            out.set_result(est)

        job.add_done_callback(done)
        return out

    def _restarted(self, broken: ProcessPoolExecutor) -> ApiError:
        with self._lock:
            if self._pool is broken:
                self._pool = self._new_pool()
        return ApiError(503, "estimator_restarted", "an estimation worker process died; it "
                        "is being started afresh: retry shortly", headers={"Retry-After": "5"})

    def _pack(self, measurements: Sequence[Measurement]) -> tuple[Any, ...]:
        if isinstance(measurements, MeasurementBlock):
            lay = measurements.layout
            token = self._tokens.get(lay)
            if token is None:
                token = (next(self._counter), pickle.dumps(lay, protocol=pickle.HIGHEST_PROTOCOL))
                self._tokens[lay] = token
            return ("block", token[0], token[1], measurements.values, measurements.sigmas)
        return ("list", list(measurements))
