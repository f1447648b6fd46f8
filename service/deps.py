"""Dependencies of the routes: settings, the feeder registry, a feeder, the token check.

Each check is also a plain function of the request (:func:`authorize`,
:func:`feeder_entry`) for the estimate routes, which take the request alone and skip
FastAPI's per-request dependency solving (:class:`service.routers.common.RequestOnlyRoute`).
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param

from service.errors import ApiError
from service.metrics import Metrics
from service.registry import FeederEntry, Registry
from service.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="Required when the server sets "
                     "DSSE_API_TOKEN: 'Authorization: Bearer <token>'.")


async def get_settings(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings  # type: ignore[no-any-return]


async def get_metrics(request: Request) -> Metrics:
    """The app's metrics."""
    return request.app.state.metrics  # type: ignore[no-any-return]


async def get_registry(request: Request) -> Registry:
    """The loaded feeders.

    Raises:
        ApiError: 503 before the lifespan has loaded them.
    """
    return registry_of(request)


def registry_of(request: Request) -> Registry:
    """The loaded feeders (:func:`get_registry` as a plain function)."""
    reg = getattr(request.app.state, "registry", None)
    if reg is None:
        raise ApiError(503, "not_ready", "the service is starting; feeders are not loaded yet")
    return reg  # type: ignore[no-any-return]


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
RegistryDep = Annotated[Registry, Depends(get_registry)]


FEEDER_MAX_LENGTH = 200
FeederName = Annotated[str, Path(description="Feeder name, e.g. ieee123.",
                                 max_length=FEEDER_MAX_LENGTH)]


async def get_entry(request: Request, feeder: FeederName) -> FeederEntry:
    """The feeder named in the path.

    Raises:
        ApiError: 404 for a feeder not served, 503 for one that is unavailable (or
            before the feeders are loaded).
    """
    return entry_named(request, feeder)


def feeder_entry(request: Request) -> FeederEntry:
    """The feeder of the path's ``{feeder}``, checked as :data:`FeederName` declares it.

    Raises:
        ApiError: 422 for a name longer than the limit, else as :func:`get_entry`.
    """
    feeder: str = request.path_params["feeder"]
    if len(feeder) > FEEDER_MAX_LENGTH:
        raise ApiError(422, "invalid_request", "the request's parameters are invalid",
                       [f"path.feeder: String should have at most {FEEDER_MAX_LENGTH} "
                        "characters"])
    return entry_named(request, feeder)


def entry_named(request: Request, feeder: str) -> FeederEntry:
    """The feeder called ``feeder`` (see :func:`get_entry`)."""
    registry = registry_of(request)
    entry = registry.entries.get(feeder)
    if entry is None:
        known = ", ".join(sorted(registry.entries)) or "none"
        raise ApiError(404, "feeder_not_found", f"no feeder {feeder!r}; served: {known}")
    if not entry.available:
        raise ApiError(503, "feeder_unavailable", f"feeder {feeder!r} is unavailable: "
                       f"{entry.reason}", [entry.reason])
    return entry


EntryDep = Annotated[FeederEntry, Depends(get_entry)]


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Check the bearer token where the server has one.

    Raises:
        ApiError: 401 without the right token.
    """
    _check_token(request, credentials.credentials if credentials is not None else "")


def authorize(request: Request) -> None:
    """:func:`require_token` as a plain function: the bearer token read as HTTPBearer reads it.

    Raises:
        ApiError: 401 without the right token.
    """
    if request.app.state.settings.api_token is None:
        return
    scheme, credentials = get_authorization_scheme_param(request.headers.get("authorization"))
    _check_token(request, credentials if scheme.lower() == "bearer" else "")


def _check_token(request: Request, given: str) -> None:
    token = request.app.state.settings.api_token
    if token is None:
        return
    if not given or not hmac.compare_digest(given.encode(), token.get_secret_value().encode()):
        raise ApiError(401, "unauthorized", "missing or wrong bearer token",
                       ["send 'Authorization: Bearer <token>'"],
                       headers={"WWW-Authenticate": "Bearer"})
