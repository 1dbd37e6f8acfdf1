"""Request bodies decoded with msgspec, and its refusals worded as the rest of the service words its errors.

Each route family has one decoder, a msgspec Struct that mirrors its pydantic model in ``service.schemas`` field
for field (``service.control``: ``ControlBody``, ``BatchBody``; ``service.oip``: ``InferBody``;
tests/test_service_decoding.py checks the mirror). A body is decoded in two steps:

1. :class:`BodyDecoder`: the JSON grammar, the field names (an unknown one is refused), the strings, the nesting.
   The numeric fields stay JSON text (``msgspec.Raw``) until the model, and so their shapes, is known.
2. :func:`matrix`: one numeric field with a msgspec decoder of the model's exact (time, dim): numbers only (a
   boolean, a numeric string or null is refused), finite float64, the lengths checked in C. The routes then make
   one float64 array per field.

msgspec says what it refused and where (``Expected `str | null`, got `int` - at `$.requests[3].model```); the
errors raised here name the field with what was expected and what was got (``requests[3].model: expected a
string, got a number``). A body that is not JSON at all is a 400 before any other fault in it, as from a parser
that reads the whole body first. A number beyond float64's range (``1e400``) is a 400 too, found where its field is
decoded (or at once if the structure is at fault as well).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from functools import lru_cache
from typing import Annotated, Any, Generic, TypeVar

import msgspec

from service.errors import BadRequest, InvalidInput, ServiceError

__all__ = ["ABSENT", "OPTIONAL_TENSORS", "BodyDecoder", "is_absent", "matrix", "numbers", "untyped", "within"]

T = TypeVar("T")

OPTIONAL_TENSORS: frozenset[str] = frozenset({"past_inputs", "past_disturbances", "input_lower", "input_upper",
                                              "previous_controls"})
"""Inputs a request may leave out; the policy fills them in (``OnnxPolicy.predict``): the input bounds with the
model's physical limits, ``past_inputs`` with its ``past_input_default``, ``past_disturbances`` with row 0 of the
request's ``disturbance_forecast``, ``previous_controls`` with none (NaN)."""

ABSENT = msgspec.Raw()
"""The value of a ``msgspec.Raw`` field the body leaves out (empty, so false)."""
_NULL = msgspec.Raw(b"null")

_AT = re.compile(r"(?s)(?P<what>.*?)(?: - at `\$(?P<path>[^`]*)`)?")
_TYPE = re.compile(r"Expected `(?P<expected>[^`]+)`, got `(?P<got>[^`]+)`")
_UNKNOWN = re.compile(r"Object contains unknown field `(?P<field>.*)`")
_GOT = {"int": "a number", "float": "a number", "str": "a string", "bool": "a boolean", "null": "null",
        "array": "an array", "object": "an object"}
"""msgspec's names of JSON values, in the service's words."""
_EXPECTED = {"str": "a string", "bool": "true or false", "int": "an integer", "float": "a number",
             "array": "an array", "object": "an object"}
"""msgspec's names of the types it expected (less `` | null``), in the service's words."""
_NUMBERS = msgspec.json.Decoder(list[float | list[float | list[float]]])
_KINDS = {"a string": "strings", "a boolean": "booleans", "null": "null or objects", "an object": "null or objects",
          "an array": "arrays nested deeper than (B, time, dim)", "a number": "a single number"}
"""What a tensor's data held instead of numbers, as the messages say it."""


def is_absent(raw: msgspec.Raw) -> bool:
    """Whether a ``msgspec.Raw`` field was left out or is null (the two mean the same in every request)."""
    return not raw or raw == _NULL


def within(value: str | None, label: str, limit: int) -> str | None:
    """``value`` if None or at most ``limit`` characters; else :class:`InvalidInput` naming ``label``."""
    if value is not None and len(value) > limit:
        raise InvalidInput(f"{label}: expected at most {limit} characters, got {len(value)}")
    return value


def _json_type(value: Any) -> str:
    """What a decoded JSON value is, for error messages: 'an object', 'an array', 'a string', 'null', ..."""
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", int: "a number",
             float: "a number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def _shape_of(value: Any) -> str:
    """The shape of a nested list as text, e.g. ``(31, 6)`` or ``(4, 1, 1)``, or why it has none (ragged, not a
    list)."""
    if not isinstance(value, list):
        return _json_type(value)
    dims, level = [len(value)], value
    while level and isinstance(level[0], list):
        lengths = {len(row) if isinstance(row, list) else -1 for row in level}
        if len(lengths) != 1:
            return f"a ragged list of {len(value)} rows" if len(dims) == 1 else \
                f"a ragged list below shape ({', '.join(map(str, dims))})"
        dims.append(lengths.pop())
        level = [item for row in level for item in row]
    return f"({dims[0]},)" if len(dims) == 1 else f"({', '.join(map(str, dims))})"


def _split(error: Exception) -> tuple[str, str]:
    """(what msgspec refused, where): the path is ``.requests[3].model``, ``[0][1]``, or '' for the value itself."""
    text = str(error)
    match = _AT.fullmatch(text)
    return (match["what"], match["path"] or "") if match else (text, "")


def _type_error(what: str) -> tuple[str, str] | None:
    """(the type msgspec expected, what it got, in the service's words) of an ``Expected `x`, got `y``` refusal;
    None for any other (``Number out of range``, a length)."""
    match = _TYPE.fullmatch(what)
    return None if match is None else (match["expected"], _GOT.get(match["got"], match["got"]))


def _beyond_float64(where: str) -> BadRequest:
    """The 400 of a number no float64 holds (``1e400``), at ``where`` (a field, or '' if not known)."""
    number = f"the number at {where}" if where else "a number"
    return BadRequest(f"body: {number} is beyond float64's range (|x| <= 1.8e308); expected finite numbers")


def untyped(raw: bytes, where: str) -> Any:
    """``raw`` decoded as any JSON value (to say what is wrong with it); raises :class:`BadRequest` for text that
    is not JSON (invalid UTF-8 in a string) or a number beyond float64's range."""
    try:
        return msgspec.json.decode(raw)
    except msgspec.ValidationError as error:  # decoding untyped, the only refusal is a number out of range
        raise _beyond_float64(where + _split(error)[1] if where else "") from None
    except (msgspec.DecodeError, RecursionError) as error:  # DecodeError: after its subclass ValidationError
        raise BadRequest(f"body: malformed JSON ({error})") from None


class BodyDecoder(Generic[T]):
    """A msgspec decoder of one route's body whose errors name the field.

    ``objects`` gives the Struct at each path of the body ('' for the body itself, ``requests[]`` for every item
    of ``requests``), whose fields an unknown one is refused against; ``expected`` says what a field is where its
    type would not (``{"requests[]": "a ControlRequest object"}``).
    """

    def __init__(self, type_: type[T], *, objects: Mapping[str, type[msgspec.Struct]],
                 expected: Mapping[str, str] | None = None) -> None:
        self._decoder = msgspec.json.Decoder(type_)
        self._fields = {path: sorted(struct.__struct_fields__) for path, struct in objects.items()}
        self._expected = dict(expected or {})

    def decode(self, body: bytes, *, expected: Mapping[str, str] | None = None) -> T:
        """``body`` decoded; raises :class:`BadRequest` (not JSON, not a JSON object, a number beyond float64) or
        :class:`InvalidInput` naming the field. ``expected`` adds to the constructor's."""
        try:
            return self._decoder.decode(body)
        except msgspec.ValidationError as error:
            untyped(body, "")  # a fault of the grammar or a number beyond float64 first, wherever it is
            raise self._refused(error, {**self._expected, **(expected or {})}) from None
        except (msgspec.DecodeError, RecursionError) as error:
            raise BadRequest(f"body: malformed JSON ({error})") from None

    def _refused(self, error: msgspec.ValidationError, expected: Mapping[str, str]) -> ServiceError:
        what, path = _split(error)
        field = path.removeprefix(".")
        pattern = re.sub(r"\[\d+\]", "[]", field)
        unknown = _UNKNOWN.fullmatch(what)
        if unknown is not None:
            prefix = f"{field}." if field else ""
            return InvalidInput(f"{prefix}{unknown['field']}: unknown field; expected only {self._fields[pattern]}")
        typed = _type_error(what)
        if typed is None:  # none of the Structs' types refuses anything else
            return InvalidInput(f"{field or 'body'}: {what}")
        wanted, got = typed
        if not field:
            return BadRequest(f"body: expected a JSON object, got {got}")
        wanted = expected.get(pattern) or _EXPECTED.get(wanted.removesuffix(" | null"), f"`{wanted}`")
        return InvalidInput(f"{field}: expected {wanted}, got {got}")


@lru_cache(maxsize=64)  # one per shape of a loaded model's inputs
def _matrix_decoder(shape: tuple[int, int]) -> msgspec.json.Decoder[list[list[float]]]:
    time_steps, dim = shape
    row = Annotated[list[float], msgspec.Meta(min_length=dim, max_length=dim)]
    return msgspec.json.Decoder(Annotated[list[row], msgspec.Meta(min_length=time_steps, max_length=time_steps)])


def matrix(raw: msgspec.Raw, shape: tuple[int, int], label: str) -> list[list[float]]:
    """The JSON text ``raw`` of the field ``label`` as ``shape`` = (time, dim) rows of finite floats.

    Raises :class:`InvalidInput` for another shape, said before any wrong element (``past_outputs: expected shape
    (32, 6), got (31, 6)``), or a value that is not a number (``past_outputs[3][1]: expected a number, got a
    string``); :class:`BadRequest` for a number beyond float64's range.
    """
    try:
        return _matrix_decoder(shape).decode(raw)
    except msgspec.DecodeError as error:  # and its subclass ValidationError
        raise _matrix_fault(raw, shape, label, error) from None


def _matrix_fault(raw: msgspec.Raw, shape: tuple[int, int], label: str, error: Exception) -> ServiceError:
    """The first fault, in the order the contract names them: the number of rows, then row by row its length and
    its elements (msgspec's refusal is the first wrong element, or row, in the text)."""
    value = untyped(raw, label)
    expected = f"expected shape {shape}"
    if not isinstance(value, list) or len(value) != shape[0]:
        return InvalidInput(f"{label}: {expected}, got {_shape_of(value)}")
    what, path = _split(error)
    refused_row = int(path[1:path.index("]")]) if path.startswith("[") else len(value) - 1
    for t, row in enumerate(value[:refused_row + 1]):
        if not isinstance(row, list) or len(row) != shape[1]:
            got = f"{len(row)} entries" if isinstance(row, list) else _json_type(row)
            return InvalidInput(f"{label}: {expected}, got {_shape_of(value)} (row {t}: {got})")
    typed = _type_error(what)
    if typed is None:  # an integer no float64 holds (400 digits): "Number out of range"
        return _beyond_float64(label + path)
    return InvalidInput(f"{label}{path}: expected a number, got {typed[1]}")


def numbers(raw: msgspec.Raw, label: str) -> list[Any]:
    """The JSON text ``raw`` of the field ``label`` (absent: null) as numbers, flat or nested up to three deep (a
    tensor's data, (B, time, dim)). Raises :class:`InvalidInput` for anything else (``past_outputs.data: expected
    numbers, got strings``), :class:`BadRequest` for a number beyond float64's range."""
    raw = _NULL if is_absent(raw) else raw
    try:
        return _NUMBERS.decode(raw)
    except msgspec.DecodeError as error:  # and its subclass ValidationError
        untyped(raw, label)  # text that is not JSON, a float beyond float64: a 400
        what, path = _split(error)
        typed = _type_error(what)
        if typed is None:  # an integer no float64 holds
            raise _beyond_float64(label + path) from None
        raise InvalidInput(f"{label}: expected numbers, got {_KINDS.get(typed[1], typed[1])}") from None
