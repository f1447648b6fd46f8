"""The estimation service: ``create_app()`` builds the FastAPI app.

Settings come from ``DSSE_*`` variables (:mod:`service.settings`) when the app is
created; the feeders and their ONNX sessions are loaded in the lifespan, once per
worker. Run it with ``dsse serve`` (uvicorn with this factory).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import sys
import time
from collections.abc import AsyncIterator, Collection
from contextlib import asynccontextmanager
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema
from starlette.concurrency import run_in_threadpool
from threadpoolctl import threadpool_limits

from service.errors import install_handlers
from service.executor import EstimationPool
from service.latest import LatestEstimates
from service.metrics import Metrics
from service.middleware import RequestContextMiddleware
from service.procpool import ProcessEstimates
from service.registry import Registry
from service.routers import estimate, feeders, ops, ui
from service.routers.common import DirectRoutes, RequestOnlyRoute
from service.schemas import BatchIn, ColumnarBatchIn, SnapshotIn
from service.settings import Settings, load_settings

DESCRIPTION = """\
Three-phase distribution system state estimation. Post a snapshot of measurements (PMU
phasors, smart-meter and pseudo load powers, zero injections) for a feeder; the answer is
the voltage phasor of every bus and phase, estimated by a pruned physics-aware neural
network (P2N2) and, where the snapshot makes the feeder observable, by weighted least
squares (WLS) started from it.

Every error is `{"error": {"code", "message", "details": [...]}}` with a 4xx status.
With `DSSE_API_TOKEN` set, every `/v1` call needs `Authorization: Bearer <token>`.
"""


def _version() -> str:
    try:
        return version("dsse")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "0"


class LogFormatter(logging.Formatter):
    """``logging.Formatter``, with the date and time text made once a second.

    ``formatTime`` converts and formats the time for every line, a third of the
    formatting of an access line; the text is the same.
    """

    _second: tuple[int, str] = (-1, "")

    def formatTime(self, record: logging.LogRecord,  # noqa: N802 (logging's name)
                   datefmt: str | None = None) -> str:
        """The record's time as ``logging.Formatter`` writes it."""
        if datefmt is not None or not self.default_msec_format:
            return super().formatTime(record, datefmt)
        second = int(record.created)
        cached = self._second
        if cached[0] != second:
            cached = self._second = (second, time.strftime(self.default_time_format,
                                                           self.converter(record.created)))
        return self.default_msec_format % (cached[1], record.msecs)


def configure_logging(level: str) -> None:
    """Send the service's logs (``dsse.*``) to stderr at ``level``."""
    logger = logging.getLogger("dsse")
    logger.setLevel(level.upper())
    if not logger.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(LogFormatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
        logger.addHandler(h)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app, with its own settings, metrics and (in its lifespan) feeder registry.

    Args:
        settings: settings to use; read from the environment when None.
    """
    settings = settings or load_settings()
    configure_logging(settings.log_level)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Concurrency comes from requests: a multi-threaded BLAS under WLS only contends.
        # SciPy's LAPACK has its own OpenBLAS, loaded with scipy.linalg: load it first, or
        # the limit misses it (a 196 x 196 Cholesky then takes ~100 ms on a busy machine).
        import scipy.linalg  # noqa: F401

        threadpool_limits(limits=1, user_api="blas")
        procs = settings.estimate_processes
        app.state.pool = EstimationPool(max(settings.estimate_threads, procs),
                                        settings.max_queue, settings.estimate_inline)
        if procs:
            app.state.procs = ProcessEstimates(procs, settings.models_dir,
                                               settings.max_measurements, settings.onnx_threads)
            # the workers load the registry while this process does
            starting = asyncio.ensure_future(run_in_threadpool(app.state.procs.start))
        app.state.registry = await run_in_threadpool(
            Registry.load, settings.models_dir, settings.max_measurements, settings.onnx_threads,
            settings.onnx_batch_threads)
        if procs:
            await starting
        # The feeders and models live as long as the process: keep the collector from
        # walking them on every full collection (shorter pauses on the hot path).
        gc.collect()
        gc.freeze()
        yield
        app.state.registry = None
        app.state.pool.shutdown()
        if app.state.procs is not None:
            app.state.procs.shutdown()
            app.state.procs = None

    otel = settings.opentelemetry
    app = FastAPI(title="dsse", version=_version(), description=DESCRIPTION, lifespan=lifespan,
                  telemetry={"tracing": otel, "metrics": otel, "logs": otel})
    app.state.settings = settings
    app.state.metrics = Metrics()
    app.state.latest = LatestEstimates()
    app.state.registry = None
    app.state.pool = None
    app.state.procs = None
    install_handlers(app)
    app.include_router(estimate.router)
    app.include_router(feeders.router)
    app.include_router(ops.router)
    ui.install(app)
    if settings.echo_endpoint:
        app.include_router(ops.echo_router)

    def served() -> Collection[str]:
        reg = app.state.registry
        return reg.entries if reg is not None else ()

    def batchers() -> dict[str, Any]:
        reg = app.state.registry
        entries = reg.entries.values() if reg is not None else ()
        return {e.name: e.model.batcher for e in entries if e.model is not None}

    app.state.metrics.watch_batchers(batchers)
    app.state.metrics.watch_pool(
        lambda: app.state.pool.waiting if app.state.pool is not None else 0)
    # the last added is the outermost: request context around the direct routes
    app.add_middleware(DirectRoutes, routes=[r for r in estimate.router.routes
                                             if isinstance(r, RequestOnlyRoute)],
                       handlers=app.exception_handlers)
    app.add_middleware(RequestContextMiddleware, metrics=app.state.metrics, known_feeders=served)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the request bodies the routes read themselves."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description,
                         routes=app.routes)
    _, defs = models_json_schema([(SnapshotIn, "validation"), (BatchIn, "validation"),
                                  (ColumnarBatchIn, "validation")],
                                 ref_template="#/components/schemas/{model}")
    schema.setdefault("components", {}).setdefault("schemas", {}).update(defs["$defs"])
    app.openapi_schema = schema
    return schema
