"""Liveness, readiness and the Prometheus metrics; no API key needed."""

from __future__ import annotations

import orjson
from fastapi import APIRouter, Response

from service.deps import MetricsDep, RegistryDep
from service.errors import ModelLoadError
from service.schemas import HealthResponse

__all__ = ["router"]

router = APIRouter(tags=["health"])

PROMETHEUS_TEXT = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/healthz", response_model=HealthResponse, summary="Liveness: the process answers")
async def healthz() -> HealthResponse:
    """Always ok while the process answers."""
    return HealthResponse(status="ok")


@router.get("/readyz", response_model=HealthResponse, responses={503: {"model": HealthResponse}},
            summary="Readiness: at least one model is loaded and every loaded model answers a probe (else 503)")
async def readyz(registry: RegistryDep) -> Response:
    """Per model 'ok' or why not (probe failure, or the file did not load at start-up); 503 unless ready."""
    models: dict[str, str] = {name: f"not loaded: {error}" for name, error in registry.load_errors.items()}
    answering = 0
    for policy in registry.all():
        try:
            policy.probe()
        except ModelLoadError as error:
            models[policy.name] = str(error)
        else:
            models[policy.name] = "ok"
            answering += 1
    if not registry.all():
        models.setdefault("*", f"no model loaded from {registry.model_dir}")
    ok = answering > 0 and answering == len(registry.all())
    body = HealthResponse(status="ok" if ok else "unavailable", models=models).model_dump()
    return Response(orjson.dumps(body), status_code=200 if ok else 503, media_type="application/json")


@router.get("/metrics", response_class=Response, summary="Prometheus metrics (text exposition format)",
            responses={200: {"content": {PROMETHEUS_TEXT: {}}, "description": "The metrics."}})
async def metrics(metrics: MetricsDep) -> Response:
    """Counters and histograms in the Prometheus text format, version 0.0.4."""
    return Response(metrics.render(), media_type=PROMETHEUS_TEXT)
