"""The Open Inference Protocol (KServe V2) over REST, so that standard inference clients work.

``POST /v2/models/{name}/infer`` takes the graph's named input tensors (FP32, shape (B, time, dim); data flat in
row-major order, nested, or raw bytes with the binary tensor data extension, see ``service.oip``) and answers
``controls`` (FP32, (B, N, nu)), clipped into the input bounds like v1; ``parameters`` say how many entries were
clipped and which rows got the fallback. Errors answer ``{"error": message}`` as the protocol asks. Readiness is
200 when true, 400 when false. The protocol's ``/versions/{version}`` forms of the model routes answer for the
version the model is served at (its metadata's ``model_version``) and 404 (not ready: 400) for any other.

Extensions (listed in ``GET /v2``, exactly these): the binary tensor data, the model configuration
(``GET /v2/models/{name}/config``, from the ONNX metadata) and the statistics (``GET /v2/models/stats`` and
``GET /v2/models/{name}/stats``, from the service's metrics). ``POST /v2/repository/index`` lists the models as
the model repository extension does; its load and unload are not served (``POST /v1/models/{name}/reload``
reloads), so that extension is not listed.
"""

from __future__ import annotations

from typing import Any

import orjson
from fastapi import APIRouter, Request, Response

from service import __version__
from service.auth import Caller
from service.body import read_body
from service.control import predict_arrays
from service.decoding import OPTIONAL_TENSORS
from service.deps import API_KEY_PARAMETER, CallerDep, MetricsDep, RegistryDep, SettingsDep, hot_context
from service.errors import ModelLoadError, ModelNotFound, NoModelLoaded
from service.metrics import Metrics, Totals
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR
from service.oip import HEADER_LENGTH, decode_index_request, encode_response, parse_infer_request
from service.policy import OnnxPolicy
from service.registry import ModelRegistry
from service.schemas import (
    V2BatchStatistics,
    V2Duration,
    V2InferResponse,
    V2InferStatistics,
    V2LiveResponse,
    V2ModelConfig,
    V2ModelMetadata,
    V2ModelStatistics,
    V2ReadyResponse,
    V2RepositoryModel,
    V2ServerMetadata,
    V2StatisticsResponse,
    V2TensorConfig,
    V2TensorMetadata,
)

__all__ = ["router"]

router = APIRouter(prefix="/v2", tags=["v2 (Open Inference Protocol)"])

_ERROR = {"content": {"application/json": {"schema": {"type": "object", "properties": {"error": {"type": "string"}}}}},
          "description": "The protocol's error object."}
_ERRORS: dict[int | str, dict[str, Any]] = {code: _ERROR for code in (400, 401, 403, 404, 413, 415, 422, 503)}

EXTENSIONS: tuple[str, ...] = ("binary_tensor_data", "model_configuration", "statistics")
"""The protocol extensions served, in the names of Triton's server metadata."""


@router.get("", response_model=V2ServerMetadata, summary="Server metadata")
async def server_metadata() -> V2ServerMetadata:
    """Server name, version and protocol extensions."""
    return V2ServerMetadata(name="dpc-service", version=__version__, extensions=list(EXTENSIONS))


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


@router.post("/repository/index", response_model=list[V2RepositoryModel], responses=_ERRORS,
             response_model_exclude_none=True,
             summary="The models of the model directory: READY, or UNAVAILABLE with the reason")
async def repository_index(request: Request, caller: CallerDep, registry: RegistryDep,
                           settings: SettingsDep) -> list[V2RepositoryModel]:
    """Every model file the key may use: loaded (READY, at its version) or not loaded at start-up (UNAVAILABLE,
    with the reason). Body (optional): ``{"ready": true}`` lists only the READY ones."""
    ready_only = decode_index_request(await read_body(request, limit=settings.max_body_bytes))
    visible = caller.models
    entries = [V2RepositoryModel(name=p.name, version=p.version, state="READY") for p in registry.all()]
    if not ready_only:
        loaded = {p.name for p in registry.all()}
        entries += [V2RepositoryModel(name=name, state="UNAVAILABLE", reason=reason)
                    for name, reason in registry.load_errors.items() if name != "*" and name not in loaded]
    return sorted((e for e in entries if "*" in visible or e.name in visible), key=lambda e: e.name)


@router.get("/models/stats", response_model=V2StatisticsResponse, responses=_ERRORS,
            summary="Inference statistics of every model the key may use")
async def all_statistics(caller: CallerDep, registry: RegistryDep, metrics: MetricsDep) -> V2StatisticsResponse:
    """Counts and cumulative times since the process started, per model (per worker with several workers)."""
    policies = [p for p in registry.all() if "*" in caller.models or p.name in caller.models]
    return V2StatisticsResponse(model_stats=[_statistics(p, metrics) for p in policies])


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
    policy = _policy(name, version, caller=caller, registry=registry)
    inputs, outputs = _tensor_metadata(policy)
    return V2ModelMetadata(name=policy.name, versions=[policy.version], platform="onnxruntime_onnx", inputs=inputs,
                           outputs=outputs)


def _policy(name: str, version: str | None, *, caller: Caller, registry: ModelRegistry) -> OnnxPolicy:
    policy = registry.get(name, visible=caller.models)
    caller.require_model(policy.name)
    _require_version(policy, version)
    return policy


@router.get("/models/{name}/config", response_model=V2ModelConfig, responses=_ERRORS, response_model_exclude_none=True,
            summary="Model configuration: tensors, dims, max batch, platform")
async def model_config(name: str, caller: CallerDep, registry: RegistryDep, settings: SettingsDep) -> V2ModelConfig:
    """The model configuration extension, from the ONNX metadata; dims without the batch dimension."""
    return _config(_policy(name, None, caller=caller, registry=registry), max_batch=settings.max_batch)


@router.get("/models/{name}/versions/{version}/config", response_model=V2ModelConfig, responses=_ERRORS,
            response_model_exclude_none=True, summary="Model configuration at a version (404 unless the loaded one)")
async def model_version_config(name: str, version: str, caller: CallerDep, registry: RegistryDep,
                               settings: SettingsDep) -> V2ModelConfig:
    """As GET /v2/models/{name}/config, for the version the model is served at."""
    return _config(_policy(name, version, caller=caller, registry=registry), max_batch=settings.max_batch)


def _config(policy: OnnxPolicy, *, max_batch: int) -> V2ModelConfig:
    inputs = [V2TensorConfig(name=name, data_type="TYPE_FP32", dims=list(policy.shapes[name]),
                             optional=name in OPTIONAL_TENSORS) for name in INPUT_TENSORS]
    outputs = [V2TensorConfig(name=OUTPUT_TENSOR, data_type="TYPE_FP32", dims=[policy.horizon, policy.nu])]
    parameters = {"model_version": policy.version, "sha256": policy.sha256,
                  "sampling_time_s": repr(policy.info.sampling_time_s)}
    return V2ModelConfig(name=policy.name, platform="onnxruntime_onnx", backend="onnxruntime",
                         max_batch_size=max_batch, input=inputs, output=outputs,
                         parameters={key: {"string_value": value} for key, value in parameters.items()})


@router.get("/models/{name}/stats", response_model=V2StatisticsResponse, responses=_ERRORS,
            summary="Inference statistics of one model")
async def model_statistics(name: str, caller: CallerDep, registry: RegistryDep,
                           metrics: MetricsDep) -> V2StatisticsResponse:
    """Counts and cumulative times since the process started (per worker with several workers)."""
    policy = _policy(name, None, caller=caller, registry=registry)
    return V2StatisticsResponse(model_stats=[_statistics(policy, metrics)])


@router.get("/models/{name}/versions/{version}/stats", response_model=V2StatisticsResponse, responses=_ERRORS,
            summary="Inference statistics of one model at a version (404 unless the loaded one)")
async def model_version_statistics(name: str, version: str, caller: CallerDep, registry: RegistryDep,
                                   metrics: MetricsDep) -> V2StatisticsResponse:
    """As GET /v2/models/{name}/stats, for the version the model is served at."""
    policy = _policy(name, version, caller=caller, registry=registry)
    return V2StatisticsResponse(model_stats=[_statistics(policy, metrics)])


def _duration(totals: Totals) -> V2Duration:
    return V2Duration(count=totals.count, ns=round(totals.seconds * 1e9))


def _statistics(policy: OnnxPolicy, metrics: Metrics) -> V2ModelStatistics:
    stats = metrics.model_statistics(policy.name)
    zero = V2Duration(count=0, ns=0)
    infer = V2InferStatistics(success=_duration(stats.success), fail=_duration(stats.failure), queue=zero,
                              compute_input=zero, compute_infer=_duration(stats.executions), compute_output=zero,
                              cache_hit=zero, cache_miss=zero)
    batches = [V2BatchStatistics(batch_size=size, compute_input=zero, compute_infer=_duration(totals),
                                 compute_output=zero) for size, totals in stats.batches.items()]
    return V2ModelStatistics(name=policy.name, version=policy.version, last_inference=stats.last_inference_ms,
                             inference_count=stats.trajectories, execution_count=stats.executions.count,
                             inference_stats=infer, batch_stats=batches)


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
    parsed = parse_infer_request(body, header_length=request.headers.get(HEADER_LENGTH), policy=policy,
                                 max_batch=ctx.settings.max_batch)
    out = predict_arrays(policy, parsed.arrays, row_prefix=lambda row: f"batch row {row}: ", metrics=ctx.metrics)
    request_id = parsed.request_id or request.scope["state"]["request_id"]
    content, headers = encode_response(policy, out, request_id=request_id, binary=parsed.binary_output)
    media_type = "application/octet-stream" if parsed.binary_output else "application/json"
    return Response(content, media_type=media_type, headers=headers)
