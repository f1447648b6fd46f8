"""Request context: a request id on every request and response, access logs, latency.

A plain ASGI middleware (no per-request task or body copy): it reads or makes the
``X-Request-ID``, puts it in ``request.state.request_id``, adds it to the response, and
when the response is done logs one line (never headers, so never the token) and
records the latency.

The access line's record is made the short way (:class:`AccessRecord`), a tenth of a
P2N2 request's time less; it is an ordinary record for any handler or formatter.
"""

from __future__ import annotations

import logging
import os
import random
import re
import secrets
import threading
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.metrics import Metrics

_IDS = random.Random(secrets.randbits(128))
"""Generated request ids: 128 bits from a generator seeded from the OS once per process.
A call of ``secrets`` per request is a system call that gives up the GIL, and taking it
back waits for the estimation thread's Python parts (up to the interpreter's switch
interval); the ids need to be unique, not secret."""
os.register_at_fork(after_in_child=lambda: _IDS.seed(secrets.randbits(128)))

access_log = logging.getLogger("dsse.access")
REQUEST_ID_HEADER = b"x-request-id"
_VALID_ID = re.compile(rb"^[A-Za-z0-9._:-]{1,128}$")


class AccessRecord(logging.LogRecord):
    """An access line's log record, made without LogRecord's look-ups per call.

    ``Logger.info`` finds the caller by walking the stack, splits its file name and asks
    multiprocessing for the process's name: some 10 of a P2N2 request's 270 µs
    (measured in-process, 8 requests at a time). The caller of an access line is
    always the middleware, the process the same: those fields are taken from one
    record made the ordinary way (``like``); the message, time and thread are the
    call's own.
    """

    def __init__(self, like: logging.LogRecord, msg: str, args: tuple[Any, ...]) -> None:
        # no super().__init__: its look-ups are what this saves
        now = time.time()
        d = self.__dict__
        d.update(like.__dict__)
        d["msg"] = msg
        d["args"] = args
        d["created"] = now
        d["msecs"] = int((now - int(now)) * 1000) + 0.0
        d["relativeCreated"] = like.relativeCreated + (now - like.created) * 1000
        d["thread"] = threading.get_ident()
        d["threadName"] = threading.current_thread().name


class RequestContextMiddleware:
    """Request id, access log and request latency for every HTTP request."""

    def __init__(self, app: ASGIApp, metrics: Metrics, known_feeders: Any) -> None:
        self.app = app
        self.metrics = metrics
        self.known_feeders = known_feeders  # a callable giving the served feeder names
        code = self._record.__code__
        self._like = access_log.makeRecord(access_log.name, logging.INFO, code.co_filename,
                                           code.co_firstlineno, "", (), None, code.co_name)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Handle one ASGI call."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = b""
        for k, v in scope["headers"]:
            if k == REQUEST_ID_HEADER:
                rid = v
                break
        if not _VALID_ID.match(rid):
            rid = b"%032x" % _IDS.getrandbits(128)
        state = scope.setdefault("state", {})
        state["request_id"] = rid.decode()
        t0 = time.perf_counter()
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = message.get("headers", ())
                if not any(k == REQUEST_ID_HEADER for k, _ in headers):
                    message = {**message, "headers": [*headers, (REQUEST_ID_HEADER, rid)]}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            self._record(scope, state, status, time.perf_counter() - t0)

    def _record(self, scope: Scope, state: dict[str, Any], status: int, elapsed_s: float) -> None:
        route = scope.get("route")
        path_tpl = getattr(route, "path", None) or "unmatched"
        feeder = (scope.get("path_params") or {}).get("feeder", "")
        if feeder and feeder not in self.known_feeders():
            feeder = "unknown"  # never a label per made-up name
        method = state.get("estimate_method", "")
        self.metrics.request_latency(path_tpl, feeder, method, status).observe(elapsed_s)
        code = state.get("error_code")
        if code and 400 <= status < 500:
            self.metrics.rejected.labels(code).inc()
        if access_log.isEnabledFor(logging.INFO):
            access_log.handle(AccessRecord(self._like, "%s %s %s %d %.2fms", (
                state["request_id"], scope["method"], scope["path"], status, elapsed_s * 1e3)))
