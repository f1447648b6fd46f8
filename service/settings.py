"""Service settings, read from ``DSSE_*`` environment variables.

Built by :func:`load_settings` when an app is created, never at import, so tests and
``dsse serve`` can each build their own.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

LogLevel = Literal["critical", "error", "warning", "info", "debug"]


class Settings(BaseSettings):
    """What an operator can set.

    Attributes:
        models_dir: folder holding one ``<feeder>/`` folder per feeder served.
        api_token: bearer token every ``/v1`` call must carry; no auth when unset.
        max_body_bytes: largest request body accepted (413 beyond).
        max_measurements: most measurements in one snapshot (422 beyond).
        max_batch: most snapshots in one batch request (422 beyond).
        onnx_threads: onnxruntime intra-op threads of a model's session for single
            snapshots and small batches.
        onnx_batch_threads: intra-op threads of its session for batches of
            ``service.p2n2.BATCH_SESSION_MIN_ROWS`` rows or more (the machine's cores,
            at most four, by default).
        estimate_threads: threads of the process's estimation pool, which runs WLS,
            ``auto`` and batches (:mod:`service.executor`); one by default, as the GIL
            lets one run at a time: use ``dsse serve --workers`` for more cores.
        estimate_processes: worker processes that run single WLS and ``auto`` estimates
            off the server's GIL (:mod:`service.procpool`), each with its own copy of the
            feeders and models; 0 (the default) runs them on the pool's threads, where
            WLS's one compiled call gives up the GIL for the whole estimate. For a
            feeder whose estimates take the general path for long (bad data removed, the
            sparse formulation), a process keeps them off the event loop's lock. The
            pool's bound counts their jobs (as many run at once as there are processes).
        estimate_inline: let single WLS and ``auto`` estimates of a feeder whose latest
            estimate took under ``service.executor.INLINE_MAX_S`` run on the event loop
            rather than a pool thread (:meth:`service.executor.EstimationPool.run_short`):
            what a worker with one core of its own saves in GIL hand-overs. ``dsse serve``
            turns it on unless set where its workers are at least the cores
            (:func:`dsse.cmd_serve.estimate_inline`).
        max_queue: estimates that may wait for the pool beyond those running; a request
            finding it full is answered 503 with ``Retry-After``.
        log_level: level of the service's logs.
        opentelemetry: FastAPI's own OpenTelemetry traces, metrics and logs of each
            request, to the process's global providers (as configured by, say,
            ``opentelemetry-instrument``). Off by default: the service's metrics are
            Prometheus's at ``/metrics``, and with it on FastAPI looks the three global
            providers up on every request (some 3-6 µs) even where none is configured.
        echo_endpoint: also serve ``POST /echo`` (parses the body, answers bytes); for
            benchmarks only.
        ui_vmin_pu: the operator's page's lower voltage limit by default (ANSI C84.1
            Range A); the page can change it.
        ui_vmax_pu: its upper limit by default.
    """

    model_config = SettingsConfigDict(env_prefix="DSSE_", extra="ignore")

    models_dir: Path = Path("models")
    api_token: SecretStr | None = None
    max_body_bytes: int = Field(default=32 * 1024 * 1024, gt=0)
    max_measurements: int = Field(default=10_000, gt=0)
    max_batch: int = Field(default=1000, gt=0)
    onnx_threads: int = Field(default=1, ge=1)
    onnx_batch_threads: int = Field(default_factory=lambda: min(os.cpu_count() or 1, 4), ge=1)
    estimate_threads: int = Field(default=1, ge=1)
    estimate_processes: int = Field(default=0, ge=0)
    estimate_inline: bool = False
    max_queue: int = Field(default=64, ge=0)
    log_level: LogLevel = "info"
    opentelemetry: bool = False
    echo_endpoint: bool = False
    ui_vmin_pu: float = Field(default=0.95, gt=0)
    ui_vmax_pu: float = Field(default=1.05, gt=0)

    @model_validator(mode="after")
    def _limits_in_order(self) -> Settings:
        if self.ui_vmin_pu >= self.ui_vmax_pu:
            raise ValueError(f"DSSE_UI_VMIN_PU ({self.ui_vmin_pu}) must be below "
                             f"DSSE_UI_VMAX_PU ({self.ui_vmax_pu})")
        return self


def load_settings(**overrides: object) -> Settings:
    """Settings from the environment, with keyword overrides taking precedence."""
    return Settings(**overrides)  # type: ignore[arg-type]
