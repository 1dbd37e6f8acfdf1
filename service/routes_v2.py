"""The Open Inference Protocol (KServe V2) over REST, so that standard inference clients work.

``POST /v2/models/{name}/infer`` takes the graph's named input tensors (FP32, shape (B, time, dim); data flat in
row-major order, nested, or raw bytes with the binary tensor data extension, see ``service.oip``) and answers
``controls`` (FP32, (B, N, nu)), clipped into the input bounds like v1; ``parameters`` say how many entries were
clipped and which rows got the fallback. Errors answer ``{"error": message}`` as the protocol asks. Readiness is
200 when true, 400 when false. The protocol's ``/versions/{version}`` forms of the model routes answer for the
version the model is served at (its metadata's ``model_version``) and 404 (not ready: 400) for any other.
"""

from __future__ import annotations

import time
from typing import Any

import orjson
from fastapi import APIRouter, Request, Response

from service import __version__
from service.auth import Caller
from service.deps import API_KEY_PARAMETER, CallerDep, RegistryDep, hot_context
from service.errors import ModelLoadError, ModelNotFound, NoModelLoaded
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR
from service.oip import HEADER_LENGTH, encode_response, parse_infer_request
from service.parsing import OPTIONAL_TENSORS, read_body
from service.policy import OnnxPolicy
from service.registry import ModelRegistry
from service.schemas import (
    V2InferResponse,
    V2LiveResponse,
    V2ModelMetadata,
    V2ReadyResponse,
    V2ServerMetadata,
    V2TensorMetadata,
)

__all__ = ["router"]

router = APIRouter(prefix="/v2", tags=["v2 (Open Inference Protocol)"])

_ERROR = {"content": {"application/json": {"schema": {"type": "object", "properties": {"error": {"type": "string"}}}}},
          "description": "The protocol's error object."}
_ERRORS: dict[int | str, dict[str, Any]] = {code: _ERROR for code in (400, 401, 403, 404, 413, 422, 503)}


@router.get("", response_model=V2ServerMetadata, summary="Server metadata")
async def server_metadata() -> V2ServerMetadata:
    """Server name, version and protocol extensions."""
    return V2ServerMetadata(name="dpc-service", version=__version__, extensions=["binary_tensor_data"])


@router.get("/health/live", response_model=V2LiveResponse, summary="Liveness")
async def live() -> V2LiveResponse:
    """Always live while the process answers."""
    return V2LiveResponse(live=True)


@router.get("/health/ready", response_model=V2ReadyResponse, responses={400: {"model": V2ReadyResponse}},
            summary="Readiness: every loaded model answers its probe (400 when not ready)")
async def ready(registry: RegistryDep) -> Response:
    """Ready when at least one model is loaded and every loaded model answers its probe."""
    policies = registry.all()
    ok = bool(policies) and all(_answers_probe(p) for p in policies)
    return Response(orjson.dumps({"ready": ok}), status_code=200 if ok else 400, media_type="application/json")


def _answers_probe(policy: OnnxPolicy) -> bool:
    try:
        policy.probe()
    except ModelLoadError:  # the reason is in /readyz
        return False
    return True


def _tensor_metadata(policy: OnnxPolicy) -> tuple[list[V2TensorMetadata], list[V2TensorMetadata]]:
    inputs = [V2TensorMetadata(name=name, datatype="FP32", shape=[-1, *policy.shapes[name]],
                               optional=name in OPTIONAL_TENSORS) for name in INPUT_TENSORS]
    outputs = [V2TensorMetadata(name=OUTPUT_TENSOR, datatype="FP32", shape=[-1, policy.horizon, policy.nu])]
    return inputs, outputs


def _require_version(policy: OnnxPolicy, version: str | None) -> None:
    """Raise :class:`ModelNotFound` unless ``version`` is None (the protocol's unversioned routes) or the loaded
    model's version (one version per model is served: the file's)."""
    if version is not None and version != policy.version:
        raise ModelNotFound(f"model {policy.name!r} is served at version {policy.version!r}, not {version!r}")


@router.get("/models/{name}", response_model=V2ModelMetadata, responses=_ERRORS, summary="Model metadata")
async def model_metadata(name: str, caller: CallerDep, registry: RegistryDep) -> V2ModelMetadata:
    """The graph's tensors with their shapes (-1: the batch dimension); units are in GET /v1/models/{name}."""
    return _model_metadata(name, None, caller=caller, registry=registry)


@router.get("/models/{name}/versions/{version}", response_model=V2ModelMetadata, responses=_ERRORS,
            summary="Model metadata at a version (404 unless the loaded one)")
async def model_version_metadata(name: str, version: str, caller: CallerDep,
                                 registry: RegistryDep) -> V2ModelMetadata:
    """As GET /v2/models/{name}, for the version the model is served at."""
    return _model_metadata(name, version, caller=caller, registry=registry)


def _model_metadata(name: str, version: str | None, *, caller: Caller, registry: ModelRegistry) -> V2ModelMetadata:
    policy = registry.get(name, visible=caller.models)
    caller.require_model(policy.name)
    _require_version(policy, version)
    inputs, outputs = _tensor_metadata(policy)
    return V2ModelMetadata(name=policy.name, versions=[policy.version], platform="onnxruntime_onnx", inputs=inputs,
                           outputs=outputs)


@router.get("/models/{name}/ready", response_model=V2ReadyResponse, responses={400: {"model": V2ReadyResponse}},
            summary="Model readiness (400 when not ready)")
async def model_ready(name: str, caller: CallerDep, registry: RegistryDep) -> Response:
    """200 when the model is loaded and answers its probe, 400 otherwise."""
    return _model_ready(name, None, caller=caller, registry=registry)


@router.get("/models/{name}/versions/{version}/ready", response_model=V2ReadyResponse,
            responses={400: {"model": V2ReadyResponse}}, summary="Model readiness at a version (400 when not ready)")
async def model_version_ready(name: str, version: str, caller: CallerDep, registry: RegistryDep) -> Response:
    """200 when the model is loaded at this version and answers its probe, 400 otherwise."""
    return _model_ready(name, version, caller=caller, registry=registry)


def _model_ready(name: str, version: str | None, *, caller: Caller, registry: ModelRegistry) -> Response:
    try:
        policy = registry.get(name)
    except (ModelNotFound, NoModelLoaded):
        ok = False
    else:
        caller.require_model(policy.name)
        ok = version in (None, policy.version) and _answers_probe(policy)
    return Response(orjson.dumps({"ready": ok}), status_code=200 if ok else 400, media_type="application/json")


_INFER_BODY = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"$ref": "#/components/schemas/V2InferRequest"}}}}, "parameters": [API_KEY_PARAMETER]}


@router.post("/models/{name}/infer", response_model=V2InferResponse, responses=_ERRORS, openapi_extra=_INFER_BODY,
             summary="Inference on the graph's named input tensors")
async def infer(name: str, request: Request) -> Response:
    """Controls for a batch of the graph's named input tensors, clipped into the input bounds (JSON or binary)."""
    return await _infer(name, None, request)


@router.post("/models/{name}/versions/{version}/infer", response_model=V2InferResponse, responses=_ERRORS,
             openapi_extra=_INFER_BODY, summary="Inference at a version (404 unless the loaded one)")
async def infer_version(name: str, version: str, request: Request) -> Response:
    """As POST /v2/models/{name}/infer, for the version the model is served at."""
    return await _infer(name, version, request)


async def _infer(name: str, version: str | None, request: Request) -> Response:
    ctx = hot_context(request)
    body = await read_body(request, limit=ctx.settings.max_body_bytes)
    policy = ctx.registry.get(name, visible=ctx.caller.models)
    request.scope["state"]["model"] = policy.name
    ctx.caller.require_model(policy.name)
    _require_version(policy, version)
    parsed = parse_infer_request(body, header_length=request.headers.get(HEADER_LENGTH), policy=policy)
    start = time.perf_counter()
    out = policy.predict(parsed.arrays, row_prefix=lambda row: f"batch row {row}: ")
    ctx.metrics.observe_inference(model=policy.name, seconds=time.perf_counter() - start,
                                  trajectories=int(out.controls.shape[0]), clipped=int(out.clipped.sum()),
                                  fallbacks=int(out.fallback.sum()))
    request_id = parsed.request_id or request.scope["state"]["request_id"]
    content, headers = encode_response(policy, out, request_id=request_id, binary=parsed.binary_output)
    media_type = "application/octet-stream" if parsed.binary_output else "application/json"
    return Response(content, media_type=media_type, headers=headers)
