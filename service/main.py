"""The app factory: ``create_app(settings)`` builds the FastAPI app; its lifespan loads the models.

Nothing is read at import time. API keys are read in ``create_app`` (a bad keys file fails at once); the models
are loaded once, in the lifespan, onto ``app.state.registry``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from pydantic.json_schema import models_json_schema

from service import __version__
from service.auth import API_KEY_HEADER, KeyStore
from service.errors import NotAuthenticated, ServiceError
from service.logs import configure_logging
from service.metrics import Metrics
from service.middleware import RequestContextMiddleware
from service.registry import ModelRegistry
from service.routes_health import router as health_router
from service.routes_v1 import router as v1_router
from service.routes_v2 import router as v2_router
from service.schemas import BatchControlRequest, ControlRequest, V2InferRequest
from service.settings import Settings

__all__ = ["create_app"]

logger = logging.getLogger("service")

_RAW_BODY_MODELS = (ControlRequest, BatchControlRequest, V2InferRequest)
"""Request models of the routes that parse their body themselves: added to the OpenAPI components by hand."""


def _error_response(request: Request, status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    key = "error" if request.url.path.startswith("/v2") else "detail"
    return JSONResponse({key: message}, status_code=status, headers=headers)


async def _service_error(request: Request, error: ServiceError) -> JSONResponse:
    headers = {"WWW-Authenticate": API_KEY_HEADER} if isinstance(error, NotAuthenticated) else None
    if error.status_code >= 500 and error.status_code != 503:
        logger.error("service error", extra={"error": str(error)})
    return _error_response(request, error.status_code, str(error), headers)


async def _unexpected_error(request: Request, error: Exception) -> JSONResponse:
    logger.error("unexpected error", exc_info=error, extra={"path": request.url.path})
    return _error_response(request, 500, "internal error")


def _openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema is None:
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        _, extra = models_json_schema([(model, "validation") for model in _RAW_BODY_MODELS],
                                      ref_template="#/components/schemas/{model}")
        schema.setdefault("components", {}).setdefault("schemas", {}).update(extra.get("$defs", {}))
        app.openapi_schema = schema
    return app.openapi_schema


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service app for ``settings`` (default: from ``DPC_*`` environment variables)."""
    settings = settings if settings is not None else Settings()
    configure_logging(settings.log_level)
    keys = KeyStore.from_sources(keys_file=settings.api_keys_file, keys_text=settings.api_keys)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        registry = ModelRegistry(settings.model_dir, intra_op_threads=settings.intra_op_threads,
                                 fallback=settings.fallback)
        registry.load_all()
        app.state.registry = registry
        if keys.open:
            logger.warning("no API key configured: the service is OPEN, every caller may use and reload every "
                           "model; set DPC_API_KEYS_FILE or DPC_API_KEYS")
        logger.info("service ready", extra={"models": registry.names(), "model_dir": str(settings.model_dir)})
        yield
        logger.info("service stopping")

    app = FastAPI(
        title="DPC policy service",
        version=__version__,
        description="Explicit differentiable predictive control laws for buildings, served from ONNX. POST "
        "/v1/control returns the N-step control trajectory inside the input bounds. Temperatures in degC; inputs "
        "and disturbances in the units of GET /v1/models/{name}.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.keys = keys
    app.state.registry = ModelRegistry(settings.model_dir)  # empty until the lifespan runs: control answers 503
    app.state.metrics = metrics = Metrics(models_loaded=lambda: len(app.state.registry.names()))
    app.add_exception_handler(ServiceError, _service_error)  # type: ignore[arg-type]
    app.add_exception_handler(Exception, _unexpected_error)
    app.add_middleware(RequestContextMiddleware, metrics=metrics, access_log=settings.access_log)
    app.include_router(v1_router)
    app.include_router(v2_router)
    app.include_router(health_router)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
