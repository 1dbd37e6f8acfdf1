"""The HTTP API's request and response models: the wire format, defined once.

The emulator's client imports these (pydantic only). Arrays are nested JSON lists in the order (time, dim); the
dimensions P (past window), N (horizon), ny, nu and nd come from the served model (``GET /v1/models/{name}``).
Temperatures are in degC; inputs and disturbances are in the units the model's metadata lists.

These models are what the OpenAPI document at ``/docs`` shows and what clients build and parse. The routes with a
request body decode it with msgspec Structs that mirror them field for field (``service.control``,
``service.oip``; tests/test_service_decoding.py checks the mirror), since pydantic takes about 1.6 times as long
for the numbers of a batch (see docs/service.md, "How a request body is read").
"""

from __future__ import annotations

from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

MODEL_NAME_MAX = 256
"""Longest ``model`` name a request may give, characters."""
REQUEST_ID_MAX = 128
"""Longest ``request_id`` a request may give, characters."""

__all__ = [
    "FALLBACK_NAMES",
    "MODEL_NAME_MAX",
    "REQUEST_ID_MAX",
    "BatchControlRequest",
    "BatchControlResponse",
    "ControlRequest",
    "ControlResponse",
    "ErrorResponse",
    "FallbackName",
    "HealthResponse",
    "ModelInfo",
    "ModelList",
    "ModelRef",
    "ReloadResponse",
    "V2BatchStatistics",
    "V2Duration",
    "V2InferRequest",
    "V2InferResponse",
    "V2InferStatistics",
    "V2LiveResponse",
    "V2ModelConfig",
    "V2ModelMetadata",
    "V2ModelStatistics",
    "V2ReadyResponse",
    "V2RepositoryModel",
    "V2RequestedOutput",
    "V2ServerMetadata",
    "V2StatisticsResponse",
    "V2Tensor",
    "V2TensorConfig",
    "V2TensorMetadata",
]

FallbackName = Literal["midpoint", "lower", "upper"]
FALLBACK_NAMES: tuple[str, ...] = get_args(FallbackName)
"""The safe trajectories the service may answer with when the network's output is not finite (see settings)."""

Matrix = list[list[float]]


class ControlRequest(BaseModel):
    """One call of the control law: the measured past, the comfort band, the input bounds and the forecast."""

    model_config = ConfigDict(extra="forbid")

    model: str | None = Field(
        default=None,
        max_length=MODEL_NAME_MAX,
        description="Name of the policy (file stem of its .onnx); may be omitted when exactly one model is loaded.",
        examples=["policy"],
    )
    past_outputs: Matrix = Field(
        description="Measured zone air temperatures, degC, shape (P, ny), oldest row first, last row = now.",
    )
    past_inputs: Matrix | None = Field(
        default=None,
        description="Inputs applied over the past P steps, input units, shape (P, nu), oldest row first: row i acted "
        "from the time of past_outputs row i-1 to the time of past_outputs row i, so the last row is the input "
        "applied over the last step (the one that led to the current measurement). Optional: without it the "
        "service uses the model's past_input_default on every row and the state estimate is of lower quality.",
    )
    past_disturbances: Matrix | None = Field(
        default=None,
        description="Measured disturbances over the same P steps as past_inputs (row i = over the step of "
        "past_inputs row i), their units, shape (P, nd), in the model's disturbance order. Optional: without it the "
        "service uses row 0 of disturbance_forecast on every row and the state estimate is of lower quality.",
    )
    output_lower: Matrix = Field(description="Lower comfort bound for the next N steps, degC, shape (N, ny).")
    output_upper: Matrix = Field(description="Upper comfort bound for the next N steps, degC, shape (N, ny).")
    input_lower: Matrix | None = Field(
        default=None,
        description="Lower input bound for the next N steps, input units (e.g. degC, kg/s), shape (N, nu); "
        "default: the model's physical input_min on every step.",
    )
    input_upper: Matrix | None = Field(
        default=None,
        description="Upper input bound for the next N steps, input units (e.g. degC, kg/s), shape (N, nu); "
        "default: the model's physical input_max on every step.",
    )
    disturbance_forecast: Matrix = Field(
        description="Forecast of the measured disturbances for the next N steps, their units "
        "(e.g. degC, W/m2), shape (N, nd).",
    )
    previous_controls: Matrix | None = Field(
        default=None,
        description="The controls this model answered to your previous call, one sampling step ago, as answered, "
        "shape (N, nu). Optional: the network's refinement then also starts from that answer advanced one step, "
        "beside the policy's own trajectory, and answers whichever ends with the lower loss; without it the "
        "service runs the network cold_start_passes times instead, which takes that many times as long.",
    )
    request_id: str | None = Field(
        default=None,
        max_length=REQUEST_ID_MAX,
        description="Caller's id, echoed in the response and the logs; default: the X-Request-ID header or a new id.",
    )


class ModelRef(BaseModel):
    """Which model answered."""

    name: str = Field(description="Model name (file stem of its .onnx).")
    version: str = Field(description="The model_version written by the exporter.")
    sha256: str = Field(description="SHA-256 of the .onnx file served, hex.")


class ControlResponse(BaseModel):
    """The control trajectory, inside the request's input bounds."""

    controls: Matrix = Field(
        description="Control trajectory, input units, shape (N, nu); row 0 is the action to apply now. Every entry "
        "lies inside [input_lower, input_upper] as sent (and the model's physical limits). The numbers are float32, "
        "written as the shortest text that reads back as the same float32; where no float32 lies between the two "
        "bounds, the entry is the float32 nearest to the lower one.",
    )
    model: ModelRef = Field(description="The model that answered.")
    clipped: int = Field(ge=0, description="Number of entries of the network's output clipped into the input bounds.")
    fallback: FallbackName | None = Field(
        default=None,
        description="null when the network's output was used; otherwise the network's output was not finite and "
        "`controls` is this safe trajectory instead: 'midpoint' of the bounds, or the 'lower' or 'upper' bound.",
    )
    request_id: str = Field(description="The request's id (from the body, the X-Request-ID header, or generated).")


class BatchControlRequest(BaseModel):
    """Several control calls answered in one round trip (one onnxruntime call per model)."""

    model_config = ConfigDict(extra="forbid")

    requests: list[ControlRequest] = Field(min_length=1, description="The calls, answered in this order.")


class BatchControlResponse(BaseModel):
    """The answers, in the order of the requests."""

    responses: list[ControlResponse] = Field(description="One response per request, same order.")


class ModelInfo(BaseModel):
    """A served model's contract: dimensions, names, units, limits and identity."""

    name: str = Field(description="Model name (file stem of its .onnx).")
    version: str = Field(description="The model_version written by the exporter.")
    sha256: str = Field(description="SHA-256 of the .onnx file served, hex.")
    past_window: int = Field(description="P: rows of past_outputs, past_inputs and past_disturbances, steps.")
    horizon: int = Field(description="N: rows of the bounds, the forecast and the controls, steps.")
    sampling_time_s: float = Field(description="Time between two rows, s.")
    ny: int = Field(description="Number of outputs (zone temperatures).")
    nu: int = Field(description="Number of inputs (actuators).")
    nd: int = Field(description="Number of measured disturbances.")
    output_names: list[str] = Field(description="Output names, in column order.")
    output_units: list[str] = Field(description="Output units, in column order (degC).")
    input_names: list[str] = Field(description="Input names, in column order.")
    input_units: list[str] = Field(description="Input units, in column order.")
    input_min: list[float] = Field(description="Physical lower limit of each input, input units.")
    input_max: list[float] = Field(description="Physical upper limit of each input, input units.")
    past_input_default: list[float] = Field(
        description="What the service fills in on every row of past_inputs when a request leaves it out, input units "
        "(the mean applied input of the identification data)."
    )
    cold_start_passes: int = Field(
        description="Runs of the network for a request without previous_controls (the first from the policy's "
        "trajectory, each further one from the last run's answer); 1 for a network without a refinement."
    )
    disturbance_names: list[str] = Field(description="Disturbance names, in column order.")
    disturbance_units: list[str] = Field(description="Disturbance units, in column order.")


class ModelList(BaseModel):
    """The models loaded, by name."""

    models: list[ModelInfo] = Field(description="Every loaded model, sorted by name.")


class ReloadResponse(BaseModel):
    """A model was loaded again, checked, and swapped in."""

    model: ModelInfo = Field(description="The model now serving.")
    previous_sha256: str | None = Field(description="SHA-256 of the file served before, hex; null if none was.")


class ErrorResponse(BaseModel):
    """Every error of the v1 API and the health routes (the v2 routes answer ``{"error": ...}``)."""

    detail: str = Field(description="What was wrong, naming the field with the expected and the actual value.")


class HealthResponse(BaseModel):
    """Liveness or readiness."""

    status: Literal["ok", "unavailable"] = Field(description="'ok', or 'unavailable' with the reason in `models`.")
    models: dict[str, str] = Field(
        default_factory=dict, description="Per model: 'ok' or why it does not answer its probe."
    )


# Open Inference Protocol (KServe V2) --------------------------------------------------------------------------------


class V2ServerMetadata(BaseModel):
    """``GET /v2``."""

    name: str = Field(description="Server name.")
    version: str = Field(description="Server version.")
    extensions: list[str] = Field(description="Supported protocol extensions.")


class V2LiveResponse(BaseModel):
    """``GET /v2/health/live``."""

    live: bool = Field(description="True while the process serves requests.")


class V2ReadyResponse(BaseModel):
    """``GET /v2/health/ready`` and ``GET /v2/models/{name}/ready``."""

    ready: bool = Field(description="True when the server (or the model) answers a probe inference.")


class V2TensorMetadata(BaseModel):
    """One graph input or output."""

    name: str = Field(description="Tensor name, as in the ONNX graph.")
    datatype: str = Field(description="Element type, e.g. 'FP32'.")
    shape: list[int] = Field(description="Shape (batch, time, dim); -1 marks the dynamic batch dimension.")
    optional: bool = Field(default=False, description="True for an input an infer request may leave out (the "
                           "service fills it in as for /v1/control).")


class V2ModelMetadata(BaseModel):
    """``GET /v2/models/{name}``."""

    name: str = Field(description="Model name.")
    versions: list[str] = Field(description="The model_version served.")
    platform: str = Field(description="'onnxruntime_onnx'.")
    inputs: list[V2TensorMetadata] = Field(description="Graph inputs; units as in GET /v1/models/{name}.")
    outputs: list[V2TensorMetadata] = Field(description="Graph outputs.")


class V2Tensor(BaseModel):
    """A tensor on the wire: shape, element type and row-major data (flat or nested)."""

    name: str = Field(description="Tensor name: one of the graph's inputs, or 'controls'.")
    shape: list[int] = Field(description="Shape (batch, time, dim).")
    datatype: str = Field(description="'FP32' (FP64 is accepted on input and cast).")
    data: list[Any] = Field(description="Values in row-major order, physical units (degC, input units, ...).")
    parameters: dict[str, Any] | None = Field(default=None, description="Unused.")


class V2RequestedOutput(BaseModel):
    """An output the caller asks for."""

    name: str = Field(description="'controls'.")
    parameters: dict[str, Any] | None = Field(default=None, description="Unused.")


class V2InferRequest(BaseModel):
    """``POST /v2/models/{name}/infer``: the graph's named inputs; the optional ones may be left out."""

    id: str | None = Field(default=None, description="Request id, echoed.")
    model_name: str | None = Field(default=None, max_length=MODEL_NAME_MAX, description="The route's model, if "
                                   "given (the kserve SDK sends it); another name is refused with a 400.")
    model_version: str | None = Field(default=None, max_length=MODEL_NAME_MAX, description="The version the "
                                      "model is served at, if given; another is refused with a 400.")
    parameters: dict[str, Any] | None = Field(default=None, description="Unused.")
    inputs: list[V2Tensor] = Field(description="past_outputs, output_lower, output_upper, disturbance_forecast and "
                                   "optionally past_inputs, past_disturbances, input_lower, input_upper (defaults "
                                   "as in /v1/control), each (B, time, dim) with one B.")
    outputs: list[V2RequestedOutput] | None = Field(default=None, description="Only 'controls' exists.")


class V2InferResponse(BaseModel):
    """The controls, clipped into the input bounds; parameters tell how many entries were clipped."""

    model_name: str = Field(description="Model name.")
    model_version: str = Field(description="The model_version served.")
    id: str = Field(description="Request id.")
    parameters: dict[str, Any] = Field(description="'clipped': entries clipped into the bounds; 'fallback_rows': "
                                       "batch rows answered with the fallback because the output was not finite.")
    outputs: list[V2Tensor] = Field(description="'controls', FP32, shape (B, N, nu), input units.")


class V2TensorConfig(BaseModel):
    """One graph input or output in the model configuration (Triton's ``ModelInput``/``ModelOutput``)."""

    name: str = Field(description="Tensor name, as in the ONNX graph.")
    data_type: str = Field(description="'TYPE_FP32'.")
    dims: list[int] = Field(description="Shape without the batch dimension: (time, dim).")
    optional: bool | None = Field(default=None, description="Inputs: whether a request may leave it out.")


class V2ModelConfig(BaseModel):
    """``GET /v2/models/{name}/config``: the model configuration extension, from the ONNX metadata."""

    name: str = Field(description="Model name.")
    platform: str = Field(description="'onnxruntime_onnx'.")
    backend: str = Field(description="'onnxruntime'.")
    max_batch_size: int = Field(description="Most batch rows one infer call takes (DPC_MAX_BATCH).")
    input: list[V2TensorConfig] = Field(description="Graph inputs; units as in GET /v1/models/{name}.")
    output: list[V2TensorConfig] = Field(description="Graph outputs.")
    parameters: dict[str, dict[str, str]] = Field(description="The model's identity and time base as "
                                                  "{'string_value': ...}: model_version, sha256, sampling_time_s.")


class V2RepositoryModel(BaseModel):
    """One entry of ``POST /v2/repository/index``."""

    name: str = Field(description="Model name (file stem of its .onnx).")
    version: str | None = Field(default=None, description="The model_version served (READY models).")
    state: Literal["READY", "UNAVAILABLE"] = Field(description="READY: loaded and served; UNAVAILABLE: its file "
                                                   "did not load, see reason.")
    reason: str | None = Field(default=None, description="Why the file did not load (UNAVAILABLE).")


class V2Duration(BaseModel):
    """A count and its cumulative duration."""

    count: int = Field(description="How many.")
    ns: int = Field(description="Their cumulative duration, ns.")


class V2InferStatistics(BaseModel):
    """Inference statistics of one model, in the statistics extension's names."""

    success: V2Duration = Field(description="Inference requests answered (status < 400), request in to answer out.")
    fail: V2Duration = Field(description="Inference requests for the model answered with an error.")
    queue: V2Duration = Field(description="Not measured apart: zero.")
    compute_input: V2Duration = Field(description="Not measured apart (inside compute_infer): zero.")
    compute_infer: V2Duration = Field(description="Predict calls: input checks, onnxruntime, clipping.")
    compute_output: V2Duration = Field(description="Not measured apart (inside compute_infer): zero.")
    cache_hit: V2Duration = Field(description="No response cache: zero.")
    cache_miss: V2Duration = Field(description="No response cache: zero.")


class V2BatchStatistics(BaseModel):
    """Predict calls of one batch size."""

    batch_size: int = Field(description="Batch rows of the calls.")
    compute_input: V2Duration = Field(description="Not measured apart: zero.")
    compute_infer: V2Duration = Field(description="Predict calls of this size and their time.")
    compute_output: V2Duration = Field(description="Not measured apart: zero.")


class V2ModelStatistics(BaseModel):
    """One model's statistics since the process (worker) started."""

    name: str = Field(description="Model name.")
    version: str = Field(description="The model_version served now.")
    last_inference: int = Field(description="End of the last inference, ms since the Unix epoch; 0: none yet.")
    inference_count: int = Field(description="Batch rows inferred (control trajectories).")
    execution_count: int = Field(description="Predict calls (one per request and model).")
    inference_stats: V2InferStatistics = Field(description="Counts and cumulative times.")
    batch_stats: list[V2BatchStatistics] = Field(description="Predict calls per batch size.")
    memory_usage: list[dict[str, Any]] = Field(default_factory=list, description="Not reported: empty.")


class V2StatisticsResponse(BaseModel):
    """``GET /v2/models/stats`` and ``GET /v2/models/{name}/stats``: the statistics extension."""

    model_stats: list[V2ModelStatistics] = Field(description="Per model, sorted by name.")
