"""Route dependencies, as ``Annotated`` aliases: the registry, the settings, the metrics and the caller.

All are ``async`` so FastAPI resolves them on the event loop, not in its thread pool. The three hot routes
(``/v1/control``, ``/v1/control/batch``, ``/v2/models/{name}/infer``) take :func:`hot_context` instead: FastAPI's
dependency resolution was a third of their in-process time (benchmarks/bench_service_inprocess.py); their
``X-API-Key`` header is documented with :data:`API_KEY_PARAMETER`.
"""

from __future__ import annotations

from typing import Annotated, Any, NamedTuple

from fastapi import Depends, Header, Request

from service.auth import API_KEY_HEADER, Caller, KeyStore
from service.body import scope_header
from service.metrics import Metrics
from service.registry import ModelRegistry
from service.settings import Settings

__all__ = [
    "API_KEY_PARAMETER",
    "CallerDep",
    "HotContext",
    "MetricsDep",
    "RegistryDep",
    "SettingsDep",
    "hot_context",
]

_KEY_DESCRIPTION = "API key (see service/auth.py); not needed when the service runs open."
API_KEY_PARAMETER: dict[str, Any] = {"name": API_KEY_HEADER, "in": "header", "required": False,
                                     "schema": {"type": "string"}, "description": _KEY_DESCRIPTION}
"""The OpenAPI parameter object of the ``X-API-Key`` header, for routes that read it without a dependency."""
_KEY_NAME = API_KEY_HEADER.lower().encode("latin-1")


async def get_registry(request: Request) -> ModelRegistry:
    """The app's model registry (empty until the lifespan has loaded the models)."""
    return request.app.state.registry


async def get_settings(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


async def get_metrics(request: Request) -> Metrics:
    """The app's metrics."""
    return request.app.state.metrics


async def get_caller(
    request: Request,
    api_key: Annotated[str | None, Header(alias=API_KEY_HEADER, description=_KEY_DESCRIPTION)] = None,
) -> Caller:
    """The caller of the ``X-API-Key`` header; 401 without a valid key (unless no key is configured)."""
    keys: KeyStore = request.app.state.keys
    return keys.authenticate(api_key)


RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
CallerDep = Annotated[Caller, Depends(get_caller)]


class HotContext(NamedTuple):
    """What a hot route needs, read straight from ``app.state`` (a tuple: built on every request)."""

    registry: ModelRegistry
    """The models."""
    settings: Settings
    """The settings."""
    metrics: Metrics
    """The metrics."""
    caller: Caller
    """Who is calling (the key was checked)."""


def hot_context(request: Request) -> HotContext:
    """The registry, settings, metrics and the authenticated caller; raises NotAuthenticated (401). Marks the
    request as an inference request, for the statistics (see :class:`service.middleware.RequestContextMiddleware`)."""
    request.scope["state"]["inference"] = True
    state = request.app.state
    caller = state.keys.authenticate(scope_header(request.scope, _KEY_NAME))
    return HotContext(state.registry, state.settings, state.metrics, caller)
