"""Dependencies of the routes: settings, the feeder registry, a feeder, the token check."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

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
    reg = getattr(request.app.state, "registry", None)
    if reg is None:
        raise ApiError(503, "not_ready", "the service is starting; feeders are not loaded yet")
    return reg  # type: ignore[no-any-return]


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
RegistryDep = Annotated[Registry, Depends(get_registry)]
FeederName = Annotated[str, Path(description="Feeder name, e.g. ieee123.", max_length=200)]


async def get_entry(request: Request, feeder: FeederName) -> FeederEntry:
    """The feeder named in the path.

    Raises:
        ApiError: 404 for a feeder not served, 503 for one that is unavailable (or
            before the feeders are loaded).
    """
    registry = await get_registry(request)  # not a sub-dependency: this is the hot path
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
    token = request.app.state.settings.api_token
    if token is None:
        return
    given = credentials.credentials if credentials is not None else ""
    if not given or not hmac.compare_digest(given.encode(), token.get_secret_value().encode()):
        raise ApiError(401, "unauthorized", "missing or wrong bearer token",
                       ["send 'Authorization: Bearer <token>'"],
                       headers={"WWW-Authenticate": "Bearer"})
