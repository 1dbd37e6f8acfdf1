"""The Open Inference Protocol (KServe V2) over REST, so that standard inference clients work.

``POST /v2/models/{name}/infer`` takes the graph's named input tensors (FP32, shape (B, time, dim), data flat in
row-major order or nested) and answers ``controls`` (FP32, (B, N, nu), flat), clipped into the input bounds like
v1; ``parameters`` say how many entries were clipped and which rows got the fallback. Errors answer
``{"error": message}`` as the protocol asks. Readiness is 200 when true, 400 when false.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import orjson
from fastapi import APIRouter, Request, Response

from service import __version__
from service.deps import API_KEY_PARAMETER, CallerDep, RegistryDep, hot_context
from service.errors import InvalidInput, ModelNotFound, NoModelLoaded
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR
from service.parsing import (
    OPTIONAL_TENSORS,
    check_fields,
    may_hold_booleans,
    parse_object,
    read_body,
    string_field,
)
from service.policy import OnnxPolicy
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

_DATATYPES = {"FP32": np.float32, "FP64": np.float64}
_KINDS = {"U": "strings", "O": "null or objects", "b": "booleans"}
_ERROR = {"content": {"application/json": {"schema": {"type": "object", "properties": {"error": {"type": "string"}}}}},
          "description": "The protocol's error object."}
_ERRORS: dict[int | str, dict[str, Any]] = {code: _ERROR for code in (400, 401, 403, 404, 413, 422, 503)}


@router.get("", response_model=V2ServerMetadata, summary="Server metadata")
async def server_metadata() -> V2ServerMetadata:
    return V2ServerMetadata(name="dpc-service", version=__version__, extensions=[])


@router.get("/health/live", response_model=V2LiveResponse, summary="Liveness")
async def live() -> V2LiveResponse:
    return V2LiveResponse(live=True)


@router.get("/health/ready", response_model=V2ReadyResponse, responses={400: {"model": V2ReadyResponse}},
            summary="Readiness: every loaded model answers its probe (400 when not ready)")
async def ready(registry: RegistryDep) -> Response:
    policies = registry.all()
    ok = bool(policies) and all(_answers_probe(p) for p in policies)
    return Response(orjson.dumps({"ready": ok}), status_code=200 if ok else 400, media_type="application/json")


def _answers_probe(policy: OnnxPolicy) -> bool:
    try:
        policy.probe()
    except Exception:  # any failure means not ready; the reason is in /readyz
        return False
    return True


def _tensor_metadata(policy: OnnxPolicy) -> tuple[list[V2TensorMetadata], list[V2TensorMetadata]]:
    inputs = [V2TensorMetadata(name=name, datatype="FP32", shape=[-1, *policy.shapes[name]]) for name in INPUT_TENSORS]
    outputs = [V2TensorMetadata(name=OUTPUT_TENSOR, datatype="FP32", shape=[-1, policy.horizon, policy.nu])]
    return inputs, outputs


@router.get("/models/{name}", response_model=V2ModelMetadata, responses=_ERRORS, summary="Model metadata")
async def model_metadata(name: str, caller: CallerDep, registry: RegistryDep) -> V2ModelMetadata:
    policy = registry.get(name, visible=caller.models)
    caller.require_model(policy.name)
    inputs, outputs = _tensor_metadata(policy)
    return V2ModelMetadata(name=policy.name, versions=[policy.version], platform="onnxruntime_onnx", inputs=inputs,
                           outputs=outputs)


@router.get("/models/{name}/ready", response_model=V2ReadyResponse, responses={400: {"model": V2ReadyResponse}},
            summary="Model readiness (400 when not ready)")
async def model_ready(name: str, caller: CallerDep, registry: RegistryDep) -> Response:
    try:
        policy = registry.get(name)
    except (ModelNotFound, NoModelLoaded):
        ok = False
    else:
        caller.require_model(policy.name)
        ok = _answers_probe(policy)
    return Response(orjson.dumps({"ready": ok}), status_code=200 if ok else 400, media_type="application/json")


def _parse_tensor(index: int, tensor: Any, policy: OnnxPolicy, *, strict: bool) -> tuple[str, np.ndarray]:
    label = f"inputs[{index}]"
    if not isinstance(tensor, dict):
        raise InvalidInput(f"{label}: expected a tensor object, got {type(tensor).__name__}")
    check_fields(tensor, allowed=frozenset({"name", "shape", "datatype", "data", "parameters"}), prefix=f"{label}.")
    name = tensor.get("name")
    if name not in INPUT_TENSORS:
        raise InvalidInput(f"{label}.name: expected one of {list(INPUT_TENSORS)}, got {name!r}")
    label = f"{name}"
    datatype = tensor.get("datatype")
    if datatype not in _DATATYPES:
        raise InvalidInput(f"{label}.datatype: expected one of {list(_DATATYPES)}, got {datatype!r}")
    shape = tensor.get("shape")
    expected = policy.shapes[name]
    if (not isinstance(shape, list) or len(shape) != 3 or not all(isinstance(s, int) for s in shape)
            or shape[0] < 1 or tuple(shape[1:]) != expected):
        raise InvalidInput(f"{label}.shape: expected [B, {expected[0]}, {expected[1]}] with B >= 1, got {shape!r}")
    try:
        data = np.array(tensor.get("data"))
    except (ValueError, TypeError):
        raise InvalidInput(f"{label}.data: expected numbers, flat or nested, got a ragged list") from None
    if data.dtype.kind not in "fiu" or (strict and any(isinstance(x, bool) for x in data.astype(object).ravel())):
        raise InvalidInput(f"{label}.data: expected numbers, got {_KINDS.get(data.dtype.kind, 'booleans')}")
    if data.size != math.prod(shape):
        raise InvalidInput(f"{label}.data: expected {math.prod(shape)} values for shape {shape}, got {data.size}")
    with np.errstate(over="ignore"):  # too big for float32: inf, refused by the finiteness check
        return name, data.reshape(shape).astype(np.float32)


@router.post("/models/{name}/infer", response_model=V2InferResponse, responses=_ERRORS,
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": {"$ref": "#/components/schemas/V2InferRequest"}}}}, "parameters": [API_KEY_PARAMETER]},
             summary="Inference on the graph's named input tensors")
async def infer(name: str, request: Request) -> Response:
    ctx = hot_context(request)
    body = await read_body(request, limit=ctx.settings.max_body_bytes)
    obj = parse_object(body)
    policy = ctx.registry.get(name, visible=ctx.caller.models)
    request.scope["state"]["model"] = policy.name
    ctx.caller.require_model(policy.name)
    check_fields(obj, allowed=frozenset({"id", "parameters", "inputs", "outputs"}))
    request_id = string_field(obj, "id") or request.scope["state"]["request_id"]
    tensors = obj.get("inputs")
    if not isinstance(tensors, list) or not tensors:
        raise InvalidInput(f"inputs: expected a list of tensors named {list(INPUT_TENSORS)}")
    arrays: dict[str, np.ndarray | None] = dict.fromkeys(INPUT_TENSORS)
    for index, tensor in enumerate(tensors):
        tensor_name, array = _parse_tensor(index, tensor, policy, strict=may_hold_booleans(body))
        if arrays[tensor_name] is not None:
            raise InvalidInput(f"inputs: tensor {tensor_name!r} given twice")
        arrays[tensor_name] = array
    missing = [n for n in INPUT_TENSORS if arrays[n] is None and n not in OPTIONAL_TENSORS]
    if missing:
        raise InvalidInput(f"inputs: missing tensors {missing}; expected {list(INPUT_TENSORS)} "
                           f"(input_lower/input_upper optional)")
    batch = {n: a.shape[0] for n, a in arrays.items() if a is not None}
    if len(set(batch.values())) != 1:
        raise InvalidInput(f"inputs: expected one batch size B for every tensor, got {batch}")
    outputs = obj.get("outputs")
    if outputs is not None and (not isinstance(outputs, list) or any(
            not isinstance(o, dict) or o.get("name") != OUTPUT_TENSOR for o in outputs)):
        raise InvalidInput(f"outputs: the only output is {OUTPUT_TENSOR!r}, got {outputs!r}")
    start = time.perf_counter()
    out = policy.predict(arrays, row_prefix=lambda row: f"batch row {row}: ")
    ctx.metrics.observe_inference(model=policy.name, seconds=time.perf_counter() - start,
                              trajectories=int(out.controls.shape[0]), clipped=int(out.clipped.sum()),
                              fallbacks=int(out.fallback.sum()))
    payload = {
        "model_name": policy.name,
        "model_version": policy.version,
        "id": request_id,
        "parameters": {"clipped": int(out.clipped.sum()), "fallback_rows": np.flatnonzero(out.fallback).tolist(),
                       "fallback": policy.fallback},
        "outputs": [{"name": OUTPUT_TENSOR, "datatype": "FP32", "shape": list(out.controls.shape),
                     "data": out.controls.ravel()}],
    }
    return Response(orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")
