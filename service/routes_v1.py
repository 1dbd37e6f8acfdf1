"""The v1 API: control (one, batch), model metadata, reload. Thin: parse, delegate, encode.

The control routes read the raw body, decode it with msgspec (see ``service.control``) and answer orjson-encoded
bytes; their request and response models are the documented contract in the OpenAPI schema (``openapi_extra``,
``response_model``).
"""

from __future__ import annotations

from typing import Any

import anyio
import orjson
from fastapi import APIRouter, Request, Response

from service.body import read_body
from service.control import answer_batch, answer_one
from service.deps import API_KEY_PARAMETER, CallerDep, RegistryDep, hot_context
from service.errors import ModelLoadError
from service.policy import example_request
from service.schemas import (
    BatchControlResponse,
    ControlRequest,
    ControlResponse,
    ErrorResponse,
    ModelInfo,
    ModelList,
    ReloadResponse,
)

__all__ = ["router"]

router = APIRouter(prefix="/v1", tags=["v1"])

_JSON = "application/json"
_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "Malformed JSON, or not a JSON object.",
        401: "Missing or unknown X-API-Key.",
        403: "The key may not use this model.",
        404: "Unknown model.",
        413: "Body over the size limit (1 MiB by default).",
        422: "A field of the wrong shape or type, a non-finite value, or lower > upper; the detail names it.",
        503: "No model is loaded.",
    }.items()
}


def _body_schema(name: str) -> dict[str, Any]:
    return {"requestBody": {"required": True, "content": {_JSON: {"schema": {"$ref": f"#/components/schemas/{name}"}}}},
            "parameters": [API_KEY_PARAMETER]}


def _encode(payload: Any) -> Response:
    return Response(orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY), media_type=_JSON)


@router.post("/control", response_model=ControlResponse, responses=_ERRORS,
             openapi_extra=_body_schema("ControlRequest"), summary="The control trajectory for one building")
async def control(request: Request) -> Response:
    """Body: a ControlRequest. Answers a ControlResponse: N x nu controls inside the input bounds."""
    ctx = hot_context(request)
    body = await read_body(request, limit=ctx.settings.max_body_bytes)
    state = request.scope["state"]
    payload = answer_one(body, registry=ctx.registry, caller=ctx.caller, metrics=ctx.metrics,
                         request_id=state["request_id"], state=state)
    return _encode(payload)


@router.post("/control/batch", response_model=BatchControlResponse, responses=_ERRORS,
             openapi_extra=_body_schema("BatchControlRequest"), summary="Many control trajectories in one call")
async def control_batch(request: Request) -> Response:
    """Body: a BatchControlRequest. One onnxruntime call per model; errors name ``requests[i].<field>``."""
    ctx = hot_context(request)
    body = await read_body(request, limit=ctx.settings.max_body_bytes)
    state = request.scope["state"]
    payload = answer_batch(body, registry=ctx.registry, caller=ctx.caller, metrics=ctx.metrics,
                           request_id=state["request_id"], max_batch=ctx.settings.max_batch, state=state)
    return _encode(payload)


@router.get("/models", response_model=ModelList, responses=_ERRORS, summary="The models this key may use")
async def list_models(caller: CallerDep, registry: RegistryDep) -> ModelList:
    """Every loaded model the caller may use, with its dimensions, names, units and limits."""
    allowed = [p.info for p in registry.all() if "*" in caller.models or p.name in caller.models]
    return ModelList(models=allowed)


@router.get("/models/{name}", response_model=ModelInfo, responses=_ERRORS, summary="One model's contract")
async def model_info(name: str, request: Request, caller: CallerDep, registry: RegistryDep) -> ModelInfo:
    """The model's dimensions, names, units, input limits, version and sha256."""
    policy = registry.get(name, visible=caller.models)
    request.scope["state"]["model"] = policy.name
    caller.require_model(policy.name)
    return policy.info


@router.get("/models/{name}/example", response_model=ControlRequest, responses=_ERRORS,
             summary="A valid ControlRequest for this model (its probe), to try the API")
async def model_example(name: str, request: Request, caller: CallerDep, registry: RegistryDep) -> ControlRequest:
    """Past outputs 21 degC, past inputs the model's past_input_default, comfort band [20, 23] degC, the physical
    input limits, zero disturbances (past and forecast): POST it to /v1/control as is."""
    policy = registry.get(name, visible=caller.models)
    request.scope["state"]["model"] = policy.name
    caller.require_model(policy.name)
    return example_request(policy)


@router.post("/models/{name}/reload", response_model=ReloadResponse, responses=_ERRORS,
             summary="Load the model's file again and swap it in (admin key)")
async def reload_model(name: str, request: Request, caller: CallerDep, registry: RegistryDep) -> ReloadResponse:
    """Checks the file (metadata, graph, a finite probe) before swapping; a bad file is refused (422) and the old
    model keeps serving. Requests in flight finish on the model they started with."""
    caller.require_admin()
    caller.require_model(name)  # an admin key limited to some models reloads only those
    serving = name in {policy.name for policy in registry.all()}
    if serving:  # a metrics label only for names that are models: any caller can send any name
        request.scope["state"]["model"] = name
    try:
        new, old = await anyio.to_thread.run_sync(registry.reload, name)
    except ModelLoadError as error:
        keeps = "the loaded model keeps serving" if serving else "no model of that name was loaded"
        raise ModelLoadError(f"reload refused, {keeps}: {error}") from None
    request.scope["state"]["model"] = new.name
    return ReloadResponse(model=new.info, previous_sha256=old.sha256 if old else None)
