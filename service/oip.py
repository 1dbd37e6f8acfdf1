"""Open Inference Protocol (KServe V2) codec: infer request bodies to arrays, controls to response bodies.

Both wire forms of the protocol are read:

* JSON: every tensor carries ``data`` (flat row-major or nested);
* the binary tensor data extension: the ``Inference-Header-Content-Length`` header gives the size of the JSON
  part, the raw little-endian tensors follow it in the order of ``inputs``, each tensor saying its size in
  ``parameters.binary_data_size`` instead of carrying ``data``. No float goes through JSON, so this is the form
  for high throughput.

The body may name the model and its version (``model_name``, ``model_version``, as the kserve SDK and Triton's
clients send them); they must be those of the route, else a 400 says which is served.

The response is JSON, or binary (same extension) when the request asks for it with
``outputs[i].parameters.binary_data`` or ``parameters.binary_data_output``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from service.errors import BadRequest, InvalidInput
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR
from service.parsing import OPTIONAL_TENSORS, check_fields, may_hold_booleans, parse_object, string_field
from service.policy import OnnxPolicy, PolicyOutputs
from service.schemas import MODEL_NAME_MAX, REQUEST_ID_MAX

__all__ = ["HEADER_LENGTH", "InferRequest", "encode_response", "parse_infer_request"]

HEADER_LENGTH = "inference-header-content-length"
"""The binary extension's header: bytes of the JSON part of the body."""

_DATATYPES: dict[str, np.dtype] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
_KINDS = {"U": "strings", "O": "null or objects", "b": "booleans"}
_TENSOR_FIELDS = frozenset({"name", "shape", "datatype", "data", "parameters"})
_REQUEST_FIELDS = frozenset({"id", "model_name", "model_version", "parameters", "inputs", "outputs"})


@dataclass(frozen=True)
class InferRequest:
    """A parsed infer request."""

    request_id: str | None
    """The request's ``id``, if given."""
    arrays: dict[str, np.ndarray | None]
    """(B, time, dim) float32 per graph input; None for an optional input left out."""
    binary_output: bool
    """Whether the controls are to be answered as binary tensor data."""


def _json_part(body: bytes, header_length: str | None) -> tuple[bytes, memoryview | None]:
    if header_length is None:
        return body, None
    if not (header_length.isascii() and header_length.isdigit()) or int(header_length) > len(body):
        raise BadRequest(f"Inference-Header-Content-Length: expected the byte size of the JSON part, at most "
                         f"{len(body)}, got {header_length!r}")
    size = int(header_length)
    return body[:size], memoryview(body)[size:]


def _shape(label: str, shape: Any, expected: tuple[int, int]) -> list[int]:
    if (not isinstance(shape, list) or len(shape) != 3 or not all(type(s) is int for s in shape)
            or shape[0] < 1 or tuple(shape[1:]) != expected):
        raise InvalidInput(f"{label}.shape: expected [B, {expected[0]}, {expected[1]}] with B >= 1, got {shape!r}")
    return shape


def _tensor(index: int, tensor: Any, policy: OnnxPolicy, *, strict: bool, binary: memoryview | None,
            offset: int) -> tuple[str, np.ndarray, int]:
    """(name, float32 array, bytes of binary data used) of one input tensor."""
    label = f"inputs[{index}]"
    if not isinstance(tensor, dict):
        raise InvalidInput(f"{label}: expected a tensor object, got {type(tensor).__name__}")
    check_fields(tensor, allowed=_TENSOR_FIELDS, prefix=f"{label}.")
    name = tensor.get("name")
    if name not in INPUT_TENSORS:
        raise InvalidInput(f"{label}.name: expected one of {list(INPUT_TENSORS)}, got {name!r}")
    datatype = tensor.get("datatype")
    if datatype not in _DATATYPES:
        raise InvalidInput(f"{name}.datatype: expected one of {list(_DATATYPES)}, got {datatype!r}")
    shape = _shape(name, tensor.get("shape"), policy.shapes[name])
    count = math.prod(shape)
    parameters = tensor.get("parameters") or {}
    size = parameters.get("binary_data_size") if isinstance(parameters, dict) else None
    if size is not None:
        expected = count * _DATATYPES[datatype].itemsize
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
    values = tensor.get("data")
    try:
        data = np.array(values)
    except (ValueError, TypeError):
        raise InvalidInput(f"{name}.data: expected numbers, flat or nested, got a ragged list") from None
    if data.dtype.kind not in "fiu" or (strict and _holds_boolean(values)):  # numpy reads true among numbers as 1
        raise InvalidInput(f"{name}.data: expected numbers, got {_KINDS.get(data.dtype.kind, 'booleans')}")
    if data.size != count:
        raise InvalidInput(f"{name}.data: expected {count} values for shape {shape}, got {data.size}")
    return name, data.reshape(shape), 0  # float64 or int: the policy casts to float32 and refuses what overflows


def _holds_boolean(value: Any) -> bool:
    """Whether a decoded JSON value holds ``true`` or ``false`` anywhere in its (nested) lists."""
    if isinstance(value, list):
        return any(_holds_boolean(item) for item in value)
    return isinstance(value, bool)


def _wants_binary(obj: Mapping[str, Any]) -> bool:
    outputs = obj.get("outputs")
    if outputs is not None and (not isinstance(outputs, list) or any(
            not isinstance(o, dict) or o.get("name") != OUTPUT_TENSOR for o in outputs)):
        raise InvalidInput(f"outputs: the only output is {OUTPUT_TENSOR!r}, got {outputs!r}")
    parameters = obj.get("parameters")
    if isinstance(parameters, dict) and parameters.get("binary_data_output") is True:
        return True
    return any(isinstance(o.get("parameters"), dict) and o["parameters"].get("binary_data") is True
               for o in outputs or [])


def _check_model(obj: Mapping[str, Any], policy: OnnxPolicy) -> None:
    """``model_name`` and ``model_version``, if given, are the route's model and the version it is served at."""
    name = string_field(obj, "model_name", max_length=MODEL_NAME_MAX)
    if name is not None and name != policy.name:
        raise BadRequest(f"model_name: expected {policy.name!r}, the model of the route, got {name!r}")
    version = string_field(obj, "model_version", max_length=MODEL_NAME_MAX)
    if version is not None and version != policy.version:
        raise BadRequest(f"model_version: expected {policy.version!r}, the version model {policy.name!r} is served "
                         f"at, got {version!r}")


def parse_infer_request(body: bytes, *, header_length: str | None, policy: OnnxPolicy,
                        max_batch: int | None = None) -> InferRequest:
    """Parse and check an infer body against ``policy``, with at most ``max_batch`` rows; raises BadRequest /
    InvalidInput naming the field."""
    json_part, binary = _json_part(body, header_length)
    obj = parse_object(json_part)
    check_fields(obj, allowed=_REQUEST_FIELDS)
    _check_model(obj, policy)
    tensors = obj.get("inputs")
    if not isinstance(tensors, list) or not tensors:
        raise InvalidInput(f"inputs: expected a list of tensors named {list(INPUT_TENSORS)}")
    strict = may_hold_booleans(json_part)
    arrays: dict[str, np.ndarray | None] = dict.fromkeys(INPUT_TENSORS)
    offset = 0
    for index, tensor in enumerate(tensors):
        name, array, used = _tensor(index, tensor, policy, strict=strict, binary=binary, offset=offset)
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
    return InferRequest(request_id=string_field(obj, "id", max_length=REQUEST_ID_MAX), arrays=arrays,
                        binary_output=_wants_binary(obj))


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
