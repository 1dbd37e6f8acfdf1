"""``POST /bench/constant`` for the service benchmarks: the framework's cost of a route, routed like the control
route.

The route reads the body and answers pre-encoded bytes. It must be matched at the cost ``POST /v1/control`` is:
the router walks the app's routes in order, about 2 us per route it passes in the app, so a route appended after
the v1, v2 and health routers (as these benchmarks did before 2026-12-14) paid about 22 us more routing than the
control route, the first of the v1 router, and made the control route's own work look that much smaller. Here
the constant route is the only route of a router included just before the v1 router: both pass the same
FastAPI documentation routes and enter an included router, and the control route also passes the constant's
router (one failed match, about 2 us counted against the control route: conservative).
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi import APIRouter, FastAPI, Request, Response

from service.routes_v1 import router as v1_router

__all__ = ["CONSTANT_PATH", "add_constant_route", "include_before_v1"]

CONSTANT_PATH = "/bench/constant"


def _is_v1(route: object) -> bool:
    """The v1 router as the app holds it: an included-router node (FastAPI >= 0.16x) or its first route."""
    return getattr(route, "original_router", None) is v1_router or getattr(route, "path", None) == "/v1/control"


def include_before_v1(app: FastAPI, router: APIRouter) -> None:
    """Include ``router`` in ``app`` just before the v1 router, so that its routes are matched at the control
    route's cost; raises ``RuntimeError`` if ``app`` has no v1 router."""
    app.include_router(router)
    routes = app.router.routes
    added = routes.pop()
    index = next((i for i, route in enumerate(routes) if _is_v1(route)), None)
    if index is None:
        raise RuntimeError("the app has no v1 router to place the benchmark's routes before")
    routes.insert(index, added)


def add_constant_route(app: FastAPI, answer: Callable[[Request], bytes]) -> None:
    """Add ``POST /bench/constant`` answering ``answer(request)`` (called per request; cache inside it), routed
    just before the v1 router (:func:`include_before_v1`)."""
    router = APIRouter()

    @router.post(CONSTANT_PATH, include_in_schema=False)
    async def constant(request: Request) -> Response:
        await request.body()
        return Response(answer(request), media_type="application/json")

    include_before_v1(app, router)
