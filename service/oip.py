"""Open Inference Protocol (KServe V2) codec: infer request bodies to arrays, controls to response bodies.

Both wire forms of the protocol are read:

* JSON: every tensor carries ``data`` (flat row-major or nested);
* the binary tensor data extension: the ``Inference-Header-Content-Length`` header gives the size of the JSON
  part, the raw little-endian tensors follow it in the order of ``inputs``, each tensor saying its size in
  ``parameters.binary_data_size`` instead of carrying ``data``. No float goes through JSON, so this is the form
  for high throughput.

The body may name the model and its version (``model_name``, ``model_version``, as the kserve SDK and Triton's
clients send them); they must be those of the route, else a 400 says which is served.

The JSON (part of the) body is decoded with :class:`InferBody`, a msgspec Struct mirroring
``service.schemas.V2InferRequest``; each tensor's ``shape`` and ``data`` once its name gives the model's shape
(see ``service.decoding``).

The response is JSON, or binary (same extension) when the request asks for it with
``outputs[i].parameters.binary_data`` or ``parameters.binary_data_output``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np
import orjson

from service.decoding import ABSENT, OPTIONAL_TENSORS, BodyDecoder, is_absent, numbers, untyped, within
from service.errors import BadRequest, InvalidInput
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR
from service.policy import OnnxPolicy, PolicyOutputs
from service.schemas import MODEL_NAME_MAX, REQUEST_ID_MAX

__all__ = ["HEADER_LENGTH", "InferBody", "InferRequest", "OutputBody", "TensorBody", "decode_index_request",
           "encode_response", "parse_infer_request"]

HEADER_LENGTH = "inference-header-content-length"
"""The binary extension's header: bytes of the JSON part of the body."""

_DATATYPES: dict[str, np.dtype] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}


class TensorBody(msgspec.Struct, forbid_unknown_fields=True):
    """A V2Tensor as decoded: ``shape`` and ``data`` kept as JSON text until its name gives the expected shape.
    ``parameters`` other than an object are ignored, as they always were."""

    name: str | None = None
    shape: msgspec.Raw = ABSENT
    datatype: str | None = None
    data: msgspec.Raw = ABSENT
    parameters: Any = None


class OutputBody(msgspec.Struct):
    """A V2RequestedOutput as decoded (other fields ignored)."""

    name: str | None = None
    parameters: Any = None


class InferBody(msgspec.Struct, forbid_unknown_fields=True):
    """A V2InferRequest as decoded."""

    id: str | None = None
    model_name: str | None = None
    model_version: str | None = None
    parameters: Any = None
    inputs: list[TensorBody] | None = None
    outputs: list[OutputBody] | None = None


class _IndexBody(msgspec.Struct, forbid_unknown_fields=True):
    """The body of ``POST /v2/repository/index``."""

    ready: bool = False


_INPUTS = f"a list of tensors named {list(INPUT_TENSORS)}"
_DECODER = BodyDecoder(InferBody, objects={"": InferBody, "inputs[]": TensorBody}, expected={
    "inputs": _INPUTS, "inputs[]": "a tensor object", "inputs[].name": f"one of {list(INPUT_TENSORS)}",
    "inputs[].datatype": f"one of {list(_DATATYPES)}", "outputs": f"a list of outputs named {OUTPUT_TENSOR!r}",
    "outputs[]": "an output object"})
_INDEX_DECODER = BodyDecoder(_IndexBody, objects={"": _IndexBody})
_SHAPE = msgspec.json.Decoder(list[int])


@dataclass(frozen=True)
class InferRequest:
    """A parsed infer request."""

    request_id: str | None
    """The request's ``id``, if given."""
    arrays: dict[str, np.ndarray | None]
    """(B, time, dim) per graph input (float64 from JSON, the datatype's from binary data); None for an optional
    input left out."""
    binary_output: bool
    """Whether the controls are to be answered as binary tensor data."""


def decode_index_request(body: bytes) -> bool:
    """Whether a ``POST /v2/repository/index`` body (``{"ready": true}``, or nothing) asks for READY models only."""
    return _INDEX_DECODER.decode(body).ready if body.strip() else False


def _json_part(body: bytes, header_length: str | None) -> tuple[bytes, memoryview | None]:
    if header_length is None:
        return body, None
    if not (header_length.isascii() and header_length.isdigit()) or int(header_length) > len(body):
        raise BadRequest(f"Inference-Header-Content-Length: expected the byte size of the JSON part, at most "
                         f"{len(body)}, got {header_length!r}")
    size = int(header_length)
    return body[:size], memoryview(body)[size:]


def _as_json(value: Any) -> str:
    """A decoded JSON value spelt as JSON for an error message (``[1, true]``, ``"x"``), or ``nothing`` if absent."""
    if value is None:
        return "nothing"
    if isinstance(value, list):
        return "[" + ", ".join("null" if v is None else _as_json(v) for v in value) + "]"
    return msgspec.json.encode(value).decode()


def _shape(name: str, raw: msgspec.Raw, expected: tuple[int, int]) -> list[int]:
    """The tensor's ``shape``: [B, time, dim] with B >= 1 and (time, dim) the model's."""
    message = f"{name}.shape: expected [B, {expected[0]}, {expected[1]}] with B >= 1, got "
    try:
        shape = None if is_absent(raw) else _SHAPE.decode(raw)
    except msgspec.DecodeError:
        raise InvalidInput(f"{message}{_as_json(untyped(raw, f'{name}.shape'))}") from None
    if shape is None or len(shape) != 3 or shape[0] < 1 or tuple(shape[1:]) != expected:
        raise InvalidInput(f"{message}{_as_json(shape)}")
    return shape


def _data(name: str, raw: msgspec.Raw, shape: list[int]) -> np.ndarray:
    """The tensor's JSON ``data``, flat or nested, as a float64 array of ``shape``."""
    label = f"{name}.data"
    values = numbers(raw, label)
    try:
        data = np.array(values, dtype=np.float64)
    except ValueError:
        raise InvalidInput(f"{label}: expected numbers, flat or nested, got a ragged list") from None
    count = math.prod(shape)
    if data.size != count:
        raise InvalidInput(f"{label}: expected {count} values for shape {shape}, got {data.size}")
    return data.reshape(shape)  # float64: the policy casts to float32 and refuses what overflows


def _tensor(index: int, tensor: TensorBody, policy: OnnxPolicy, *, binary: memoryview | None,
            offset: int) -> tuple[str, np.ndarray, int]:
    """(name, array, bytes of binary data used) of one input tensor."""
    name = tensor.name
    if name not in INPUT_TENSORS:
        raise InvalidInput(f"inputs[{index}].name: expected one of {list(INPUT_TENSORS)}, got {_as_json(name)}")
    datatype = tensor.datatype
    if datatype not in _DATATYPES:
        raise InvalidInput(f"{name}.datatype: expected one of {list(_DATATYPES)}, got {datatype!r}")
    shape = _shape(name, tensor.shape, policy.shapes[name])
    size = _parameter(tensor.parameters, "binary_data_size")
    if size is None:
        return name, _data(name, tensor.data, shape), 0
    expected = math.prod(shape) * _DATATYPES[datatype].itemsize
    if binary is None:
        raise InvalidInput(f"{name}.parameters.binary_data_size: given, but the request has no "
                           "Inference-Header-Content-Length header")
    if type(size) is not int or size != expected:  # 32.0 or true would compare equal and then not slice
        raise InvalidInput(f"{name}.parameters.binary_data_size: expected the integer {expected} (bytes of "
                           f"{datatype} {shape}), got {size!r}")
    if offset + size > len(binary):
        raise InvalidInput(f"{name}.parameters.binary_data_size: {size} bytes from byte {offset} of the binary "
                           f"data, which holds only {len(binary)} (expected the tensors' bytes after the JSON "
                           f"part, in the order of inputs)")
    data = np.frombuffer(binary[offset:offset + size], dtype=_DATATYPES[datatype])
    return name, data.reshape(shape), size  # FP64 stays float64: the policy meets the bounds as sent


def _parameter(parameters: Any, key: str) -> Any:
    """``parameters[key]``, or None if absent or ``parameters`` is not an object."""
    return parameters.get(key) if isinstance(parameters, dict) else None


def _wants_binary(request: InferBody) -> bool:
    outputs = request.outputs
    if outputs is not None and any(output.name != OUTPUT_TENSOR for output in outputs):
        raise InvalidInput(f"outputs: the only output is {OUTPUT_TENSOR!r}, got "
                           f"{[output.name for output in outputs]!r}")
    if _parameter(request.parameters, "binary_data_output") is True:
        return True
    return any(_parameter(output.parameters, "binary_data") is True for output in outputs or [])


def _check_model(request: InferBody, policy: OnnxPolicy) -> None:
    """``model_name`` and ``model_version``, if given, are the route's model and the version it is served at."""
    name = within(request.model_name, "model_name", MODEL_NAME_MAX)
    if name is not None and name != policy.name:
        raise BadRequest(f"model_name: expected {policy.name!r}, the model of the route, got {name!r}")
    version = within(request.model_version, "model_version", MODEL_NAME_MAX)
    if version is not None and version != policy.version:
        raise BadRequest(f"model_version: expected {policy.version!r}, the version model {policy.name!r} is served "
                         f"at, got {version!r}")


def parse_infer_request(body: bytes, *, header_length: str | None, policy: OnnxPolicy,
                        max_batch: int | None = None) -> InferRequest:
    """Decode and check an infer body against ``policy``, with at most ``max_batch`` rows; raises BadRequest /
    InvalidInput naming the field."""
    json_part, binary = _json_part(body, header_length)
    request = _DECODER.decode(json_part)
    _check_model(request, policy)
    if not request.inputs:
        raise InvalidInput(f"inputs: expected {_INPUTS}")
    arrays: dict[str, np.ndarray | None] = dict.fromkeys(INPUT_TENSORS)
    offset = 0
    for index, tensor in enumerate(request.inputs):
        name, array, used = _tensor(index, tensor, policy, binary=binary, offset=offset)
        offset += used
        if arrays[name] is not None:
            raise InvalidInput(f"inputs: tensor {name!r} given twice")
        arrays[name] = array
    if binary is not None and offset != len(binary):
        raise InvalidInput(f"binary data: the tensors' binary_data_size add up to {offset} bytes, the body holds "
                           f"{len(binary)}")
    missing = [n for n in INPUT_TENSORS if arrays[n] is None and n not in OPTIONAL_TENSORS]
    if missing:
        raise InvalidInput(f"inputs: missing tensors {missing}; expected {list(INPUT_TENSORS)} "
                           f"({'/'.join(n for n in INPUT_TENSORS if n in OPTIONAL_TENSORS)} optional)")
    batch = {n: a.shape[0] for n, a in arrays.items() if a is not None}
    if len(set(batch.values())) != 1:
        raise InvalidInput(f"inputs: expected one batch size B for every tensor, got {batch}")
    size = next(iter(batch.values()))
    if max_batch is not None and size > max_batch:
        raise InvalidInput(f"inputs: batch size B = {size} is over the most this service takes in one call, "
                           f"{max_batch} (max_batch_size in GET /v2/models/{policy.name}/config)")
    return InferRequest(request_id=within(request.id, "id", REQUEST_ID_MAX), arrays=arrays,
                        binary_output=_wants_binary(request))


def encode_response(policy: OnnxPolicy, out: PolicyOutputs, *, request_id: str,
                    binary: bool) -> tuple[bytes, dict[str, str]]:
    """The response body and its extra headers (the binary extension's header when ``binary``)."""
    output: dict[str, Any] = {"name": OUTPUT_TENSOR, "datatype": "FP32", "shape": list(out.controls.shape)}
    raw = b""
    if binary:
        raw = np.ascontiguousarray(out.controls, dtype="<f4").tobytes()
        output["parameters"] = {"binary_data_size": len(raw)}
    else:
        output["data"] = out.controls.ravel()
    payload = {
        "model_name": policy.name,
        "model_version": policy.version,
        "id": request_id,
        "parameters": {"clipped": int(out.clipped.sum()), "fallback_rows": np.flatnonzero(out.fallback).tolist(),
                       "fallback": policy.fallback},
        "outputs": [output],
    }
    head = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
    if not binary:
        return head, {}
    return head + raw, {"Inference-Header-Content-Length": str(len(head))}
