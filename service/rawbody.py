"""The control routes' fast path: JSON bodies to float32 arrays without a Python list per row.

The reference path (``service.parsing``) decodes the whole body with orjson, which builds a Python list for every
row and a float for every number, then converts each field with ``np.array``: for a batch of 64 requests that is
70,000 floats, 12,000 lists and 4 ms. Here msgspec decodes the ControlRequest structure (field names, the string
fields) and hands each numeric field back as its JSON text (``msgspec.Raw``) without parsing it. The numeric
texts of all the requests are joined into one text and checked with two C-level byte scans:

* after deleting number characters and whitespace, the brackets and commas left must be exactly those of the
  expected shapes (``[[,,],[,,]]`` per field and request), so no row is ragged and no field is of another shape;
* no other character may be left, so the numbers hold no string, object, ``true``, ``false`` or ``null``.

The numbers are then parsed by simdjson, in chunks of about 32 kB of text (each a JSON array, so that the parser's
document stays in cache), straight into a float64 buffer (``as_buffer`` flattens the nested rows without a Python
object per number: 14 ns per number against 33 ns for orjson's Python floats packed by ``struct``), and cast to
float32 once.

The fast path never raises for a bad body: whatever it is not sure of (not JSON, an unknown field, a wrong type,
a wrong shape, a non-number, a string over its length limit, a magnitude >= 2**53, where an integer's float64 and
float32 roundings could differ, or anything not finite) makes it answer None, and the caller runs the reference
path, which gives the precise error. For the bodies the fast path accepts, both paths give the same arrays: both
number parsers round correctly to float64 (msgspec has checked the JSON grammar of every number), and below 2**53
float64 holds the value closely enough for one rounding to float32.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import lru_cache

import msgspec
import numpy as np
import orjson
import simdjson

from service.model_contract import INPUT_TENSORS
from service.parsing import OPTIONAL_TENSORS

__all__ = ["FLOAT64_FIELDS", "RawBatch", "RawRequest", "decode_batch", "decode_request", "stack_raw"]

_ABSENT = msgspec.Raw()
_NULL = msgspec.Raw(b"null")
_NUMBER_AND_SPACE = b"0123456789.eE+- \t\n\r"
"""Characters deleted before the brackets and commas are compared with the expected pattern."""
_EXACT = float(2**53)
"""Magnitudes below this are integers or floats that float64 holds exactly enough for one float32 rounding."""


class RawRequest(msgspec.Struct, forbid_unknown_fields=True):
    """A ControlRequest with its numeric fields as JSON text (empty when absent)."""

    past_outputs: msgspec.Raw = _ABSENT
    past_inputs: msgspec.Raw = _ABSENT
    past_disturbances: msgspec.Raw = _ABSENT
    output_lower: msgspec.Raw = _ABSENT
    output_upper: msgspec.Raw = _ABSENT
    input_lower: msgspec.Raw = _ABSENT
    input_upper: msgspec.Raw = _ABSENT
    disturbance_forecast: msgspec.Raw = _ABSENT
    model: str | None = None
    request_id: str | None = None


class RawBatch(msgspec.Struct, forbid_unknown_fields=True):
    """A BatchControlRequest of :class:`RawRequest`."""

    requests: list[RawRequest]


_REQUEST_DECODER = msgspec.json.Decoder(RawRequest)
_BATCH_DECODER = msgspec.json.Decoder(RawBatch)
_DECODE_ERRORS = (msgspec.MsgspecError, ValueError, RecursionError)  # msgspec raises all three for bad bodies


def decode_request(body: bytes) -> RawRequest | None:
    """The body as a :class:`RawRequest`, or None if it is not one (the reference path says why)."""
    try:
        return _REQUEST_DECODER.decode(body)
    except _DECODE_ERRORS:
        return None


def decode_batch(body: bytes) -> RawBatch | None:
    """The body as a :class:`RawBatch`, or None if it is not one (the reference path says why)."""
    try:
        return _BATCH_DECODER.decode(body)
    except _DECODE_ERRORS:
        return None


@lru_cache(maxsize=16)  # each shorter than the body it checks (<= 1 MiB); callers keep to a few batch sizes
def _delimiters(shapes: tuple[tuple[int, int], ...], batch: int) -> bytes:
    """The brackets and commas of ``batch`` JSON matrices of each shape in turn, joined by commas:
    ``[[,,],[,,]],[[,,],[,,]]`` for ((2, 3),) and a batch of 2."""
    matrices = [b"[" + b",".join([b"[" + b"," * (dim - 1) + b"]"] * time_steps) + b"]" for time_steps, dim in shapes]
    return b",".join(matrix for matrix in matrices for _ in range(batch))


@lru_cache(maxsize=16)
def _item_sizes(shapes: tuple[tuple[int, int], ...]) -> tuple[int, int]:
    """(shortest text, numbers) of one item's JSON matrices of ``shapes``, each with the comma joining it to the
    next: a (T, D) matrix is 1 + 2T + TD brackets and commas around TD numbers of at least one character each."""
    return sum(2 + 2 * t + 2 * t * d for t, d in shapes), sum(t * d for t, d in shapes)


_PARSE_CHUNK_BYTES = 32_768
"""Numeric text handed to one simdjson parse, so that its document (about 16 bytes per number) stays in the core's
cache: for a batch of 64 requests (450 kB of numeric text) ``stack_raw`` took 3.2 ms with one parse and 1.6 ms
in 16-32 kB chunks in a tight loop (2.3 ms in 64-128 kB chunks), and the batch route over HTTP, where 8
connections' bodies compete for the cache, answered 12,700-16,400 trajectories/s against 9,700-11,000 with one
parse, side by side (docs/benchmarks.md, "Service"); a single request is one chunk either way."""


def _parse_numbers(texts: Sequence[bytes]) -> np.ndarray | None:
    """The numbers of ``texts``, each a JSON array of (nested arrays of) numbers, flattened in order: (n,) float64;
    None if simdjson refuses one (a float out of float64's range: ValueError; an integer beyond 64 bits:
    RuntimeError; any other value: TypeError), and the reference path answers. Parsed in chunks of about
    ``_PARSE_CHUNK_BYTES`` of text."""
    parser = simdjson.Parser()  # one per call: a parser holds its last document and is not reentrant
    parts: list[np.ndarray] = []
    start = 0
    while start < len(texts):
        stop, size = start, 0
        while stop < len(texts) and (stop == start or size + len(texts[stop]) <= _PARSE_CHUNK_BYTES):
            size += len(texts[stop]) + 1
            stop += 1
        chunk = b"".join((b"[", b",".join(texts[start:stop]), b"]"))
        try:
            parts.append(np.frombuffer(parser.parse(chunk).as_buffer(of_type="d"), dtype=np.float64))  # a copy
        except (ValueError, TypeError, RuntimeError):
            return None
        start = stop
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


FLOAT64_FIELDS = frozenset({"output_lower", "output_upper", "input_lower", "input_upper"})
"""Fields handed on in float64: the policy checks lower <= upper on the bounds as sent (float32 rounds 0.50000001
and 0.5 alike) and its float32 controls against the input bounds as sent (a bound float32 cannot hold, such as
0.2000000049, would otherwise be met only as its nearest float32, 0.2)."""


def stack_raw(items: Sequence[RawRequest], shapes: Mapping[str, tuple[int, int]],
              defaults: Mapping[str, np.ndarray]) -> dict[str, np.ndarray | None] | None:
    """Every input field of ``items`` stacked into an array (B, time, dim) of finite values (magnitudes below
    2**53): float32, the bounds float64 (:data:`FLOAT64_FIELDS`); or None if not sure.

    ``shapes`` gives (time, dim) per field of ``INPUT_TENSORS``; ``defaults`` (time, dim) fills the items that
    leave an optional field out; an optional field that every item leaves out is None (the policy fills it in). A
    required field left out, an optional one left out by some items only and without a default here
    (``past_disturbances``, whose default is each request's own forecast row), or anything else :func:`stack_raw`
    is not sure of, answers None.
    """
    batch = len(items)
    texts: list[msgspec.Raw | bytes] = []
    present: list[str] = []
    for field in INPUT_TENSORS:
        raws: list[msgspec.Raw | bytes] = [getattr(item, field) for item in items]
        if not all(raws) or _NULL in raws:  # an absent field is an empty Raw; null counts as absent
            if field not in OPTIONAL_TENSORS:
                return None
            absent = [i for i, raw in enumerate(raws) if not raw or raw == _NULL]
            if len(absent) == batch:
                continue
            default = defaults.get(field)
            if default is None:
                return None
            fill = orjson.dumps(default.tolist())
            for i in absent:
                raws[i] = fill
        texts += raws
        present.append(field)
    text = b",".join(texts)
    matrices = tuple(shapes[field] for field in present)
    shortest, numbers = _item_sizes(matrices)
    if len(text) < batch * shortest - 1:  # cannot match; so the pattern built below is never longer than the body
        return None
    if text.translate(None, _NUMBER_AND_SPACE) != _delimiters(matrices, batch):
        return None
    flat = _parse_numbers(texts)  # type: ignore[arg-type]  # msgspec.Raw is a buffer, like bytes
    if flat is None or flat.size != batch * numbers:
        return None
    if not np.abs(flat).max() < _EXACT:  # NaN fails the comparison
        return None
    values = flat.astype(np.float32)
    arrays: dict[str, np.ndarray | None] = dict.fromkeys(INPUT_TENSORS)
    start = 0
    for field in present:
        time_steps, dim = shapes[field]
        end = start + batch * time_steps * dim
        source = flat if field in FLOAT64_FIELDS else values
        arrays[field] = source[start:end].reshape(batch, time_steps, dim)
        start = end
    return arrays
