"""The request decoders (service/decoding.py): each msgspec Struct mirrors its pydantic model, and msgspec's
refusals still read as service.decoding expects (the API tests check the messages callers get)."""

from __future__ import annotations

import msgspec
import msgspec.inspect
import pytest
from pydantic import BaseModel

from service.control import BatchBody, ControlBody
from service.decoding import split_error, type_error
from service.model_contract import INPUT_TENSORS
from service.oip import InferBody, OutputBody, TensorBody
from service.schemas import BatchControlRequest, ControlRequest, V2InferRequest, V2RequestedOutput, V2Tensor

MIRRORS = [(ControlBody, ControlRequest), (BatchBody, BatchControlRequest), (InferBody, V2InferRequest),
           (TensorBody, V2Tensor), (OutputBody, V2RequestedOutput)]


@pytest.mark.parametrize(("struct", "model"), MIRRORS, ids=[struct.__name__ for struct, _ in MIRRORS])
def test_each_decoder_has_exactly_its_models_fields(struct: type[msgspec.Struct], model: type[BaseModel]) -> None:
    assert struct.__struct_fields__ == tuple(model.model_fields)
    assert struct.__struct_config__.forbid_unknown_fields == (struct is not OutputBody)


def test_the_numeric_fields_are_the_graph_inputs() -> None:
    fields = msgspec.inspect.type_info(ControlBody).fields
    assert {field.name for field in fields if isinstance(field.type, msgspec.inspect.RawType)} == set(INPUT_TENSORS)


REFUSALS = [
    (list[list[float]], b"[[1.5, true]]", ("Expected `float`, got `bool`", "[0][1]"), ("float", "a boolean")),
    (ControlBody, b'{"model": 3}', ("Expected `str | null`, got `int`", ".model"), ("str | null", "a number")),
    (BatchBody, b'{"requests": [{}, {"x": 1}]}', ("Object contains unknown field `x`", ".requests[1]"), None),
    (list[float], b"[1e400]", ("Number out of range", "[0]"), None),
    (InferBody, b"[]", ("Expected `object`, got `array`", ""), ("object", "an array")),
]


@pytest.mark.parametrize(("type_", "body", "split", "typed"), REFUSALS, ids=["element", "string", "unknown-field",
                                                                           "range", "not-an-object"])
def test_msgspec_refusals_are_read_as_expected(type_: type, body: bytes, split: tuple[str, str],
                                               typed: tuple[str, str] | None) -> None:
    with pytest.raises(msgspec.ValidationError) as refusal:
        msgspec.json.decode(body, type=type_)
    assert split_error(refusal.value) == split
    assert type_error(split[0]) == typed
