"""A pure ASGI middleware: request id, one JSON access-log line and the HTTP metrics per request.

The request id is the caller's ``X-Request-ID`` if valid (see :func:`service.logs.valid_request_id`), else a new
one; it is set in :data:`service.logs.request_id_var` and ``scope["state"]["request_id"]`` for the routes, and
echoed in the response header. A route tells which model it used by setting ``scope["state"]["model"]``, and
that it is an inference route by setting ``scope["state"]["inference"]`` (for the protocol's statistics).
"""

from __future__ import annotations

import logging
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.logs import new_request_id, request_id_var, valid_request_id
from service.metrics import Metrics

__all__ = ["RequestContextMiddleware"]

access_logger = logging.getLogger("service.access")

_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


class RequestContextMiddleware:
    """Wraps every HTTP request: id, timing, access log, metrics."""

    def __init__(self, app: ASGIApp, *, metrics: Metrics, access_log: bool = True) -> None:
        self.app = app
        self.metrics = metrics
        self.access_log = access_log

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        header_id = None
        for name, value in scope["headers"]:
            if name == b"x-request-id":
                header_id = value.decode("latin-1")
                break
        request_id = header_id if valid_request_id(header_id) else new_request_id()
        state: dict[str, Any] = scope.setdefault("state", {})
        state["request_id"] = request_id
        token = request_id_var.set(request_id)
        status = 500
        raw_id = request_id.encode("latin-1")

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", []), (b"x-request-id", raw_id)]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            seconds = time.perf_counter() - start
            route = scope.get("route")
            route_path = getattr(route, "path", "unmatched")
            model = state.get("model", "")
            method = scope["method"] if scope["method"] in _METHODS else "other"  # a bounded label (h11 passes any)
            self.metrics.observe_request(route=route_path, method=method, status=status, model=model, seconds=seconds,
                                         inference=state.get("inference", False))
            if self.access_log:
                access_logger.info("request", extra={"request_id": request_id, "method": scope["method"],
                                                     "route": route_path,
                                                     "path": scope["path"], "status": status, "model": model,
                                                     "duration_ms": round(seconds * 1e3, 3)})
            request_id_var.reset(token)
