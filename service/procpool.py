"""Estimation in worker processes: WLS off the server's interpreter lock.

WLS holds the GIL in its Python parts, and gives it up in each compiled kernel. Run on a
thread of the server process it competes with the event loop for the lock: the loop's
probes, P2N2 requests and bodies wait for it, and after each kernel the estimate waits for
the loop. When an estimate was many kernels with Python between them, a flood of
``/healthz`` or P2N2 requests on the same worker cut ``auto``'s rate from ~330 to 105-237
req/s on a thread, and from ~450 to 346-378 in a process (``dsse bench --only load``,
``load_auto_rps_c16_beside_p2n2``). With ``DSSE_ESTIMATE_PROCESSES`` those estimates run
in that many worker processes of their own, each holding its own copy of the registry
(feeders and models, loaded once at start-up): the event loop keeps the server's lock to
itself. The default is 0: since WLS estimates a snapshot of the service's block form in
one compiled call and ``auto``'s P2N2 part runs on the event loop, a pool thread serves
more (beside a P2N2 flood in two runs of three: README, "Under load"); a process still
shields the loop from long estimates of the general path (bad data removed, the sparse
formulation) and from a worker's heavy P2N2 traffic.

A job crosses as small, plain data: the feeder's name, the method, and the snapshot as
its layout (a token, with the layout's pickled bytes the first time a worker is sent it, so
that each worker keeps one object per layout and its per-layout caches hold) and its two
rows of numbers; for ``auto``, whose P2N2 part the server runs on its event loop (stacked
with concurrent requests' inferences), the job is auto's WLS from P2N2's estimate
(:data:`AUTO_WLS`, with that start). The answer comes back as the estimate's fields (the
parent puts its own feeder back) or the error's class and fields. The code and inputs are
those a thread would run, so the answer is the same.

Each worker has a pipe of its own: the server writes a job to it from the thread that
submits it, and one thread a worker reads its answers, in the order it was sent them.
``concurrent.futures.ProcessPoolExecutor`` moved every job and answer through a manager
thread and a queue-feeder thread, three hand-overs of the server's lock a job: it cost
365-395 µs of the server's CPU a job against 120-130 for the pipe (a job of this size, 16
in flight, measured side by side).
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import multiprocessing
import os
import pickle
import signal
import threading
import weakref
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from grid.errors import DsseError
from grid.estimate import Estimate
from grid.measurements import Measurement, MeasurementBlock, MeasurementLayout
from service.errors import ApiError

# --- in a worker -----------------------------------------------------------------------------

_REGISTRY: Any = None
_LAYOUTS: dict[int, MeasurementLayout] = {}
AUTO_WLS = "auto-wls"
"""The method of a job that is ``auto``'s WLS half (:func:`service.policy.auto_wls`)."""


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


def _estimate_job(feeder: str, method: str, payload: tuple[Any, ...],
                  start: np.ndarray | None = None) -> tuple[str, Any]:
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
        if method == AUTO_WLS:
            est = policy.auto_wls(entry.feeder, measurements, start)
        else:
            est = policy.estimate(entry.feeder, entry.model, measurements, method)
    except DsseError as exc:
        return "error", (type(exc), exc.args, exc.__dict__)
    return "ok", {k: v for k, v in est.__dict__.items() if k != "feeder"}


_STOP = b"stop"


def _worker_main(conn: Connection, models_dir: str, max_measurements: int,
                 onnx_threads: int) -> None:
    """A worker process: load the registry, say so, then answer jobs in order until stopped.

    It ignores Ctrl-C (the terminal's SIGINT reaches the whole process group): the server
    stops it when it shuts down, and a server that is gone closes its socket.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _init_worker(models_dir, max_measurements, onnx_threads)
    except BaseException as exc:
        conn.send_bytes(pickle.dumps(("failed", f"{type(exc).__name__}: {exc}")))
        raise
    conn.send_bytes(pickle.dumps(("ready", os.getpid())))
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return  # the server is gone
        if data == _STOP:
            return
        try:
            answer = pickle.dumps(_estimate_job(*pickle.loads(data)), pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # sent back as the job's error
            answer = _raised(exc)
        try:
            conn.send_bytes(answer)
        except OSError:
            return


def _raised(exc: Exception) -> bytes:
    """A job's unexpected error, pickled (as a RuntimeError naming it where it cannot be)."""
    try:
        return pickle.dumps(("raised", exc), pickle.HIGHEST_PROTOCOL)
    except Exception:
        return pickle.dumps(("raised", RuntimeError(f"{type(exc).__name__}: {exc}")))


# --- in the server ---------------------------------------------------------------------------


def _restarted() -> ApiError:
    return ApiError(503, "estimator_restarted", "an estimation worker process died; it "
                    "is being started afresh: retry shortly", headers={"Retry-After": "5"})


_IN_FLIGHT = 2  # jobs a worker's socket holds: one running, one read next


class _Worker:
    """One estimation process: its socket, the jobs it holds, and the thread reading answers.

    At most ``_IN_FLIGHT`` jobs are in the socket (the rest wait here, and the reader sends
    the next as an answer comes back), so that sending never waits for a busy worker: the
    server's event loop submits.
    """

    def __init__(self, initargs: tuple[Any, ...], on_exit: Any) -> None:
        # spawn: a fresh interpreter (the server's threads and onnxruntime sessions are
        # not fork-safe)
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=_worker_main, args=(child, *initargs), daemon=True,
                                   name="dsse-estimate")
        self.process.start()
        child.close()
        self.ready: Future[int] = Future()
        self.alive = True
        self.stopping = False
        self._sent_layouts: set[int] = set()  # layout tokens whose bytes it was given
        self._jobs: deque[tuple[Future[Any], Any]] = deque()  # in the socket, in order
        self._backlog: deque[tuple[Future[Any], Any, bytes]] = deque()
        self._lock = threading.Lock()
        self._on_exit = on_exit
        self._reader = threading.Thread(target=self._read, name="dsse-estimate-answers",
                                        daemon=True)
        self._reader.start()

    @property
    def load(self) -> int:
        """Jobs given and not answered."""
        return len(self._jobs) + len(self._backlog)

    def give(self, out: Future[Any], feeder_obj: Any, job: tuple[Any, ...]) -> bool:
        """Take one job (``job[2]`` its payload, ``job[3]`` its start); False if the worker died."""
        with self._lock:
            if not self.alive:
                return False
            payload = job[2]
            if payload[0] == "block":  # ("block", token, layout bytes, values, sigmas)
                if payload[1] in self._sent_layouts:
                    job = (*job[:2], (payload[0], payload[1], None, *payload[3:]), *job[3:])
                else:
                    self._sent_layouts.add(payload[1])
            data = pickle.dumps(job, pickle.HIGHEST_PROTOCOL)
            out.set_running_or_notify_cancel()  # an answer on its way cannot be cancelled
            if len(self._jobs) < _IN_FLIGHT:
                self._send(out, feeder_obj, data)
            else:
                self._backlog.append((out, feeder_obj, data))
        return True

    def _send(self, out: Future[Any], feeder_obj: Any, data: bytes) -> None:
        self._jobs.append((out, feeder_obj))
        with contextlib.suppress(OSError):  # it died: the reader fails the job with the others
            self.conn.send_bytes(data)

    def stop(self, timeout_s: float = 30.0) -> None:
        """Let it finish the jobs it was given, then stop it."""
        with self._lock:
            self.stopping = True
        deadline_s = timeout_s
        while self.load and self.alive and deadline_s > 0:
            self._reader.join(0.05)
            deadline_s -= 0.05
        with self._lock:
            if self.alive:
                with contextlib.suppress(OSError):
                    self.conn.send_bytes(_STOP)
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self._reader.join(timeout_s)
        self.conn.close()

    def _read(self) -> None:
        try:
            kind, value = pickle.loads(self.conn.recv_bytes())
            if kind != "ready":
                raise RuntimeError(f"an estimation process could not load the models: {value}")
            self.ready.set_result(value)
            while True:
                data = self.conn.recv_bytes()
                with self._lock:
                    out, feeder_obj = self._jobs.popleft()
                    if self._backlog:
                        self._send(*self._backlog.popleft())
                try:
                    _resolve(out, feeder_obj, pickle.loads(data))
                except Exception as exc:  # an answer that cannot be read
                    if not out.done():
                        out.set_exception(exc)
        except (EOFError, OSError):
            pass
        except BaseException as exc:  # the start waits on it
            if not self.ready.done():
                self.ready.set_exception(exc)
        with self._lock:
            self.alive = False
            held = [j[0] for j in self._jobs] + [j[0] for j in self._backlog]
            self._jobs.clear()
            self._backlog.clear()
        was_ready = self.ready.done() and self.ready.exception() is None
        if not self.ready.done():
            self.ready.set_exception(RuntimeError(
                "an estimation process exited while loading the models (see its log)"))
        for out in held:
            out.set_exception(_restarted())
        if was_ready and not self.stopping:
            self._on_exit(self)


def _resolve(out: Future[Any], feeder_obj: Any, answer: tuple[str, Any]) -> None:
    """A job's future from its worker's answer."""
    kind, state = answer
    if kind == "raised":
        out.set_exception(state)
    elif kind == "error":
        cls, args, fields = state
        exc = cls.__new__(cls)
        exc.args = args
        exc.__dict__.update(fields)
        out.set_exception(exc)
    else:
        est = Estimate.__new__(Estimate)
        est.__dict__.update(state)
        est.__dict__["feeder"] = feeder_obj
        out.set_result(est)


class ProcessEstimates:
    """Worker processes that estimate single snapshots (see the module docstring).

    Args:
        processes: worker processes.
        models_dir: the models folder they load.
        max_measurements: as the server's registry.
        onnx_threads: onnxruntime threads of their models' sessions.

    The workers start loading at once; :meth:`start` waits for them, and :meth:`shutdown`
    stops them. A worker that dies fails the jobs it held with a 503 and is started afresh.
    """

    def __init__(self, processes: int, models_dir: Path, max_measurements: int,
                 onnx_threads: int = 1) -> None:
        if processes < 1:
            raise ValueError("ProcessEstimates needs at least one process")
        self.processes = processes
        self._initargs = (str(models_dir), max_measurements, onnx_threads)
        self._lock = threading.Lock()
        self._closed = False
        self._workers = [_Worker(self._initargs, self._replace) for _ in range(processes)]
        self._tokens: weakref.WeakKeyDictionary[MeasurementLayout, tuple[int, bytes]] = \
            weakref.WeakKeyDictionary()
        self._counter = itertools.count(1)

    def start(self) -> list[int]:
        """Wait until every worker has loaded the registry; their pids."""
        return sorted(w.ready.result() for w in list(self._workers))

    def shutdown(self) -> None:
        """Finish the jobs sent and stop the workers."""
        with self._lock:
            self._closed = True
            workers = list(self._workers)
        for w in workers:
            w.stop()

    def estimate(self, feeder: str, feeder_obj: Any, measurements: Sequence[Measurement],
                 method: str, start: np.ndarray | None = None) -> Estimate:
        """:meth:`submit`, waited for."""
        return self.submit(feeder, feeder_obj, measurements, method, start).result()

    def submit(self, feeder: str, feeder_obj: Any, measurements: Sequence[Measurement],
               method: str, start: np.ndarray | None = None) -> Future[Estimate]:
        """``policy.estimate`` of one snapshot in a worker (or auto's WLS half): its future.

        The job goes to the worker with the fewest jobs in hand. The future's error is
        what the estimate raised, as it raised it (a :class:`~grid.errors.DsseError`), or
        a 503 :class:`ApiError` where a worker died (it is then started afresh).

        Args:
            feeder: the feeder's name.
            feeder_obj: this process's feeder of that name (the estimate's ``feeder``).
            measurements: the snapshot, parsed.
            method: ``auto`` or ``wls`` (or ``p2n2``); :data:`AUTO_WLS`: ``auto``'s WLS
                from ``start`` (:func:`service.policy.auto_wls`).
            start: with :data:`AUTO_WLS`, P2N2's voltages (None: a flat start).
        """
        out: Future[Estimate] = Future()
        job = (feeder, method, self._pack(measurements), start)
        for worker in sorted(self._workers, key=lambda w: w.load):
            if worker.give(out, feeder_obj, job):
                return out
        out.set_exception(_restarted())
        return out

    def _replace(self, dead: _Worker) -> None:
        dead.process.join(5.0)
        with self._lock:
            if self._closed or dead not in self._workers:
                return
            self._workers[self._workers.index(dead)] = _Worker(self._initargs, self._replace)

    def _pack(self, measurements: Sequence[Measurement]) -> tuple[Any, ...]:
        if isinstance(measurements, MeasurementBlock):
            lay = measurements.layout
            token = self._tokens.get(lay)
            if token is None:
                token = (next(self._counter), pickle.dumps(lay, protocol=pickle.HIGHEST_PROTOCOL))
                self._tokens[lay] = token
            return ("block", token[0], token[1], measurements.values, measurements.sigmas)
        return ("list", list(measurements))
