"""The app factory: ``create_app(settings)`` builds the FastAPI app; its lifespan loads the models.

Nothing is read at import time. API keys are read in ``create_app`` (a bad keys file fails at once); the models
are loaded once, in the lifespan, onto ``app.state.registry``.

Every error answers ``{"detail": message}``, on /v2 ``{"error": message}`` (the Open Inference Protocol's error
object, which its clients read), unknown routes and methods included. The API docs at ``/docs`` (Swagger UI)
load their script, style and icon from the installed ``fastapi-offline`` package, so they work on a network
without internet; while the service runs open, ``POST /v1/control`` carries each loaded model's probe request as
an example, so that "Try it out" answers 200 as it stands. There is no ReDoc page: its bundle fetches its logo
from a public host.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler, request_validation_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from fastapi_offline import FastAPIOffline
from pydantic.json_schema import models_json_schema
from starlette.exceptions import HTTPException
from starlette.middleware.gzip import GZipMiddleware

from service import __version__
from service.auth import API_KEY_HEADER, KeyStore
from service.encoding import RequestDecodingMiddleware
from service.errors import NotAuthenticated, ServiceError
from service.logs import configure_logging
from service.metrics import Metrics
from service.middleware import RequestContextMiddleware
from service.policy import example_request
from service.registry import ModelRegistry
from service.routes_health import router as health_router
from service.routes_v1 import router as v1_router
from service.routes_v2 import router as v2_router
from service.schemas import BatchControlRequest, ControlRequest, V2InferRequest
from service.settings import Settings

__all__ = ["create_app"]

logger = logging.getLogger("service")

_RAW_BODY_MODELS = (ControlRequest, BatchControlRequest, V2InferRequest)
"""Request models of the routes that decode their body with msgspec (``service.decoding``): added to the OpenAPI
components by hand."""

_GZIP_MINIMUM_BYTES = 4096
"""Answers at least this long are gzip-compressed for a client that sends ``Accept-Encoding: gzip``. A single
control answer (1.8 kB for the built-in house) stays as it is: compressing it costs about 40 us, a tenth of the
request, to save one TCP segment at most; batch, metrics and docs answers are compressed."""
_GZIP_LEVEL = 1
"""zlib level of the answers: float text compresses about as well at 1 as at 9 (987 and 973 bytes for a control
answer of 1,789), at a fraction of the time."""


def _is_v2(path: str) -> bool:
    return path == "/v2" or path.startswith("/v2/")


def _error_response(request: Request, status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    key = "error" if _is_v2(request.url.path) else "detail"
    return JSONResponse({key: message}, status_code=status, headers=headers)


async def _service_error(request: Request, error: ServiceError) -> JSONResponse:
    headers = {"WWW-Authenticate": API_KEY_HEADER} if isinstance(error, NotAuthenticated) else None
    if error.status_code >= 500 and error.status_code != 503:
        logger.error("service error", extra={"error": str(error)})
    return _error_response(request, error.status_code, str(error), headers)


async def _unexpected_error(request: Request, error: Exception) -> JSONResponse:
    logger.error("unexpected error", exc_info=error, extra={"path": request.url.path})
    return _error_response(request, 500, "internal error")


async def _http_error(request: Request, error: HTTPException) -> Response:
    """Starlette's own errors (an unknown route, a method the route does not take): on /v2 in the protocol's
    error object, with a message that names the method and the path."""
    if not _is_v2(request.url.path):
        return await http_exception_handler(request, error)
    where = f"{request.method} {request.url.path}"
    if error.status_code == 404:
        message = f"{where}: no such route; the Open Inference Protocol routes of this server are listed at /docs"
    elif error.status_code == 405:
        allowed = (error.headers or {}).get("Allow", "")
        message = f"{where}: method not allowed; expected {allowed}"
    else:
        message = f"{where}: {error.detail}"
    return _error_response(request, error.status_code, message, error.headers)


async def _validation_error(request: Request, error: RequestValidationError) -> Response:
    """A path, query or header parameter that FastAPI refused: on /v2 in the protocol's error object."""
    if not _is_v2(request.url.path):
        return await request_validation_exception_handler(request, error)
    message = "; ".join(f"{'.'.join(str(part) for part in e['loc'])}: {e['msg']}" for e in error.errors())
    return _error_response(request, 422, message)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document, built once; while the service runs open, ``POST /v1/control`` gets the loaded models'
    probe requests as examples (with API keys they are left out: the document needs no key, and a key must not
    learn other buildings' model names)."""
    if app.openapi_schema is None:
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        _, extra = models_json_schema([(model, "validation") for model in _RAW_BODY_MODELS],
                                      ref_template="#/components/schemas/{model}")
        schema.setdefault("components", {}).setdefault("schemas", {}).update(extra.get("$defs", {}))
        app.openapi_schema = schema
    policies = app.state.registry.all()
    if not app.state.keys.open or not policies:
        return app.openapi_schema
    examples = {policy.name: {"summary": f"model {policy.name!r}: its probe request (GET /v1/models/"
                                         f"{policy.name}/example)",
                              "value": example_request(policy).model_dump(exclude_none=True)}
                for policy in policies}
    control = app.openapi_schema["paths"]["/v1/control"]
    body = control["post"]["requestBody"]
    content = {**body["content"]["application/json"], "examples": examples}
    post = {**control["post"], "requestBody": {**body, "content": {"application/json": content}}}
    return {**app.openapi_schema, "paths": {**app.openapi_schema["paths"], "/v1/control": {**control, "post": post}}}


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

    app = FastAPIOffline(
        redoc_url=None,
        title="DPC policy service",
        version=__version__,
        description="Explicit differentiable predictive control laws for buildings, served from ONNX. POST "
        "/v1/control returns the N-step control trajectory inside the input bounds. Temperatures in degC; inputs "
        "and disturbances in the units of GET /v1/models/{name}.",
        lifespan=lifespan,
        swagger_ui_parameters={"validatorUrl": None},  # Swagger UI's default sends the document to a public host
    )
    app.state.settings = settings
    app.state.keys = keys
    app.state.registry = ModelRegistry(settings.model_dir)  # empty until the lifespan runs: control answers 503
    app.state.metrics = metrics = Metrics(models_loaded=lambda: len(app.state.registry.names()))
    app.add_exception_handler(ServiceError, _service_error)  # type: ignore[arg-type]
    app.add_exception_handler(HTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(Exception, _unexpected_error)
    app.add_middleware(RequestDecodingMiddleware, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(GZipMiddleware, minimum_size=_GZIP_MINIMUM_BYTES, compresslevel=_GZIP_LEVEL)
    app.add_middleware(RequestContextMiddleware, metrics=metrics, access_log=settings.access_log)  # outermost
    app.include_router(v1_router)
    app.include_router(v2_router)
    app.include_router(health_router)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
