"""The service benchmarks' constant route: answered as given, and routed just before the v1 router (so that
"control minus constant" holds no routing cost; see benchmarks/constant_route.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi import FastAPI

from benchmarks.constant_route import CONSTANT_PATH, add_constant_route
from service.main import create_app
from service.routes_v1 import router as v1_router
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx


def _route_paths(app: FastAPI) -> list[str]:
    """Each top-level route's path, an included router's as its first route's path."""
    paths = []
    for route in app.router.routes:
        original = getattr(route, "original_router", None)
        paths.append(original.routes[0].path if original is not None else route.path)  # type: ignore[attr-defined]
    return paths


def test_the_constant_route_answers_its_bytes_and_is_routed_just_before_v1(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    app = create_app(Settings(model_dir=tmp_path))
    add_constant_route(app, lambda request: b'{"constant": true}')
    paths = _route_paths(app)
    assert paths.index(CONSTANT_PATH) + 1 == paths.index(v1_router.routes[0].path)
    with serve_in_process(app) as client:
        body = random_request(ny=2, nu=1, nd=1)
        constant = client.post(CONSTANT_PATH, json=body)
        control = client.post("/v1/control", json=body)
    assert (constant.status_code, constant.content) == (200, b'{"constant": true}')
    assert control.status_code == 200 and len(control.json()["controls"]) == 32


def test_an_app_without_the_v1_router_is_refused() -> None:
    with pytest.raises(RuntimeError, match="no v1 router"):
        add_constant_route(FastAPI(), lambda request: b"{}")
