"""Route dependencies, as ``Annotated`` aliases: the registry, the settings, the metrics and the caller.

All are ``async`` so FastAPI resolves them on the event loop, not in its thread pool.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from service.auth import API_KEY_HEADER, Caller, KeyStore
from service.metrics import Metrics
from service.registry import ModelRegistry
from service.settings import Settings

__all__ = ["CallerDep", "MetricsDep", "RegistryDep", "SettingsDep"]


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
    api_key: Annotated[str | None, Header(alias=API_KEY_HEADER, description="API key (see service/auth.py); "
                                          "not needed when the service runs open.")] = None,
) -> Caller:
    """The caller of the ``X-API-Key`` header; 401 without a valid key (unless no key is configured)."""
    keys: KeyStore = request.app.state.keys
    return keys.authenticate(api_key)


RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
CallerDep = Annotated[Caller, Depends(get_caller)]
