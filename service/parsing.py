"""Request bodies to numpy, fast: orjson, then one ``np.array`` call per field for a whole batch.

FastAPI's default path (JSON decode, pydantic validation of nested float lists, ``jsonable_encoder``) costs
several times the inference, so the control routes read the raw body here and check the same rules as
``service.schemas`` by hand. Every error names the field (``requests[3].past_outputs``), what was expected and
what was got.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import orjson
from starlette.requests import ClientDisconnect, Request

from service.errors import BadRequest, ClientDisconnected, InvalidInput, PayloadTooLarge
from service.model_contract import INPUT_TENSORS

__all__ = [
    "CONTROL_FIELDS",
    "OPTIONAL_TENSORS",
    "check_fields",
    "json_type",
    "may_hold_booleans",
    "parse_object",
    "read_body",
    "scope_header",
    "shape_of",
    "stack_field",
    "string_field",
]

OPTIONAL_TENSORS: frozenset[str] = frozenset({"past_inputs", "past_disturbances", "input_lower", "input_upper"})
"""Inputs a request may leave out; the policy fills them in (``OnnxPolicy.predict``): the input bounds with the
model's physical limits, ``past_inputs`` with its ``past_input_default``, ``past_disturbances`` with row 0 of the
request's ``disturbance_forecast``."""
CONTROL_FIELDS: frozenset[str] = frozenset({*INPUT_TENSORS, "model", "request_id"})
"""The fields of a ControlRequest."""


def scope_header(scope: Mapping[str, Any], name: bytes) -> str | None:
    """The first value of the header ``name`` (lower case, as ASGI servers give the names) in an ASGI scope, as
    ``request.headers.get`` finds it, without building the ``Headers`` object."""
    for key, value in scope["headers"]:
        if key == name:
            return value.decode("latin-1")
    return None


async def read_body(request: Request, *, limit: int) -> bytes:
    """The request body; raises :class:`PayloadTooLarge` as soon as it is over ``limit`` bytes and
    :class:`ClientDisconnected` if the client goes away before the end."""
    declared = scope_header(request.scope, b"content-length")
    if declared is not None and declared.isascii() and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"body: expected at most {limit} bytes, got {int(declared)}")
    chunks: list[bytes] = []
    size = 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"body: expected at most {limit} bytes, got more")
            chunks.append(chunk)
    except ClientDisconnect:
        raise ClientDisconnected(f"body: the client closed the connection after {size} bytes") from None
    return b"".join(chunks)


def parse_object(body: bytes) -> dict[str, Any]:
    """The body as a JSON object; raises :class:`BadRequest` for malformed JSON or another JSON value."""
    try:
        value = orjson.loads(body)
    except orjson.JSONDecodeError as error:
        if error.msg.startswith("number is infinity"):  # valid JSON grammar, but no float64 holds it (1e400)
            raise BadRequest(f"body: the number at character {error.pos} is beyond float64's range (|x| <= "
                             f"1.8e308); expected finite numbers") from None
        raise BadRequest(f"body: malformed JSON ({error})") from None
    if not isinstance(value, dict):
        raise BadRequest(f"body: expected a JSON object, got {json_type(value)}")
    return value


def json_type(value: Any) -> str:
    """What a decoded JSON value is, for error messages: 'an object', 'an array', 'a string', 'null', ..."""
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", int: "a number",
             float: "a number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def string_field(obj: Mapping[str, Any], field: str, *, max_length: int, prefix: str = "") -> str | None:
    """``obj[field]`` if a string of at most ``max_length`` characters, None if absent or null."""
    value = obj.get(field)
    if value is None:
        return None
    if not isinstance(value, str):
        raise InvalidInput(f"{prefix}{field}: expected a string, got {json_type(value)}")
    if len(value) > max_length:
        raise InvalidInput(f"{prefix}{field}: expected at most {max_length} characters, got {len(value)}")
    return value


def check_fields(obj: Mapping[str, Any], *, allowed: frozenset[str], prefix: str = "") -> None:
    """Raise :class:`InvalidInput` naming the first field of ``obj`` not in ``allowed``."""
    unknown = [key for key in obj if key not in allowed]
    if unknown:
        raise InvalidInput(f"{prefix}{unknown[0]}: unknown field; expected only {sorted(allowed)}")


def shape_of(value: Any) -> str:
    """The shape of a nested list as text, e.g. ``(31, 6)`` or ``(4, 1, 1)``, or why it has none (ragged, not a
    list)."""
    if not isinstance(value, list):
        return json_type(value)
    dims, level = [len(value)], value
    while level and isinstance(level[0], list):
        lengths = {len(row) if isinstance(row, list) else -1 for row in level}
        if len(lengths) != 1:
            return f"a ragged list of {len(value)} rows" if len(dims) == 1 else \
                f"a ragged list below shape ({', '.join(map(str, dims))})"
        dims.append(lengths.pop())
        level = [item for row in level for item in row]
    return f"({dims[0]},)" if len(dims) == 1 else f"({', '.join(map(str, dims))})"


def _check_matrix(value: Any, label: str, shape: tuple[int, int]) -> np.ndarray:
    """One (time, dim) field, checked element by element, with a precise message on the first fault."""
    expected = f"expected shape {shape}"
    if not isinstance(value, list) or len(value) != shape[0]:
        raise InvalidInput(f"{label}: {expected}, got {shape_of(value)}")
    for t, row in enumerate(value):
        if not isinstance(row, list) or len(row) != shape[1]:
            got = f"{len(row)} entries" if isinstance(row, list) else json_type(row)
            raise InvalidInput(f"{label}: {expected}, got {shape_of(value)} (row {t}: {got})")
        for j, item in enumerate(row):
            if isinstance(item, bool) or not isinstance(item, int | float):
                raise InvalidInput(f"{label}[{t}][{j}]: expected a number, got {json_type(item)}")
    return np.asarray(value, dtype=np.float64)


def may_hold_booleans(body: bytes) -> bool:
    """Whether a JSON body might hold ``true``/``false`` (numpy would take them for 1 and 0): one C-level scan."""
    return b"true" in body or b"false" in body


def stack_field(items: Sequence[Mapping[str, Any]], field: str, shape: tuple[int, int], *,
                prefixes: Sequence[str], default: np.ndarray | None = None, strict: bool = False) -> np.ndarray | None:
    """``field`` of every item stacked into a (B, time, dim) numeric array (float64 or int; the policy casts it).

    ``default`` (time, dim), or (B, time, dim) with one row per item, fills the items that leave the field out (only
    for ``OPTIONAL_TENSORS``; zeros if None); returns None when every item leaves an optional field out. ``strict``
    checks every element's type in Python (needed when the body may hold booleans, see :func:`may_hold_booleans`).
    Raises :class:`InvalidInput` naming ``prefixes[i] + field``.
    """
    values = [item.get(field) for item in items]
    missing = [i for i, value in enumerate(values) if value is None]
    if missing:
        if field not in OPTIONAL_TENSORS:
            raise InvalidInput(f"{prefixes[missing[0]]}{field}: required, expected shape {shape}, got nothing")
        if len(missing) == len(values):
            return None
        fill = np.zeros(shape) if default is None else np.asarray(default)
        values = [(fill if fill.ndim == 2 else fill[i]).tolist() if value is None else value
                  for i, value in enumerate(values)]
    try:
        stacked = np.array(values)  # one C call for the whole batch; dtype tells numbers from anything else
    except (ValueError, TypeError):
        stacked = None
    if stacked is not None and stacked.shape == (len(values), *shape) and stacked.dtype.kind in "fiu":
        if strict:
            for value, prefix in zip(values, prefixes, strict=True):
                _check_matrix(value, f"{prefix}{field}", shape)
        return stacked
    for value, prefix in zip(values, prefixes, strict=True):  # slow path: find the first bad item, say why
        _check_matrix(value, f"{prefix}{field}", shape)
    raise InvalidInput(f"{prefixes[0]}{field}: expected numbers of shape {shape}")  # e.g. integers too big for a float
