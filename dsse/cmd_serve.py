"""``dsse serve`` and ``dsse openapi``: run the estimation service, write its schema.

Only the service's dependencies are imported here (no torch, no OpenDSS).

With ``--workers N`` each worker binds its own ``SO_REUSEPORT`` socket
(:mod:`dsse.serve_workers`), so that connections are spread over the workers.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any

import typer

from dsse.cli import app, fail, friendly

APP_FACTORY = "service.app:create_app"


def estimate_inline(workers: int, cores: int | None = None) -> bool:
    """``DSSE_ESTIMATE_INLINE`` unless set: on where the workers are at least the cores.

    A worker with a core and no more gains nothing from a pool thread beside its event
    loop but the GIL's hand-overs (:meth:`service.executor.EstimationPool.run_short`).

    Args:
        workers: the server's worker processes.
        cores: the cores this process may run on (default: its CPU affinity).
    """
    cores = len(os.sched_getaffinity(0)) if cores is None else cores
    return workers >= cores


@app.command()
@friendly
def serve(
    models: Annotated[Path | None, typer.Option(
        help="Folder of feeder folders (default: DSSE_MODELS_DIR or ./models).")] = None,
    host: Annotated[str, typer.Option(help="Interface to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 1,
    log_level: Annotated[str | None, typer.Option(
        help="critical, error, warning, info or debug (default: DSSE_LOG_LEVEL or info).")] = None,
) -> None:
    """Serve the estimation API (every feeder folder under --models) with uvicorn."""
    import uvicorn

    if models is not None:
        if not models.is_dir():
            fail(f"no models folder at {models}")
        os.environ["DSSE_MODELS_DIR"] = str(models.resolve())
    if log_level is not None:
        os.environ["DSSE_LOG_LEVEL"] = log_level
    os.environ.setdefault("DSSE_ESTIMATE_INLINE", str(int(estimate_inline(workers))))
    from service.settings import load_settings

    try:
        settings = load_settings()
    except ValueError as exc:  # pydantic's ValidationError: a DSSE_* variable is malformed
        fail(f"invalid settings: {exc}")
        return
    options: dict[str, Any] = {"factory": True, "host": host, "port": port,
                               "log_level": settings.log_level, "access_log": False,
                               "proxy_headers": False}
    if workers == 1:
        uvicorn.run(APP_FACTORY, **options)
        return
    from dsse.serve_workers import port_free, run_workers

    problem = port_free(host, port)
    if problem:
        fail(f"cannot listen on {host}:{port}: {problem}")
    run_workers(uvicorn.Config(APP_FACTORY, workers=workers, **options))


@app.command()
@friendly
def openapi(
    out: Annotated[Path | None, typer.Option(help="File to write (default: print).")] = None,
) -> None:
    """Write the API's OpenAPI schema as YAML (the repository keeps it as openapi.yaml)."""
    import yaml

    from service.app import create_app
    from service.settings import Settings

    doc = json.loads(json.dumps(create_app(Settings()).openapi()))
    text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True, width=100)
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text)
        typer.echo(f"wrote {out}")
