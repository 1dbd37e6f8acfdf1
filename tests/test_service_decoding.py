"""The request decoders (service/decoding.py): each msgspec Struct mirrors its pydantic model, and each kind of
msgspec's refusal is still worded as the service words its errors (an upgrade of msgspec that rewords them fails
here first; the API tests check the messages callers get)."""

from __future__ import annotations

from collections.abc import Callable

import msgspec
import msgspec.inspect
import pytest
from pydantic import BaseModel

from service.control import BatchBody, ControlBody
from service.decoding import BodyDecoder, matrix, numbers
from service.errors import ServiceError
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


def _refusal(decode: Callable[[], object]) -> tuple[int, str]:
    with pytest.raises(ServiceError) as refusal:
        decode()
    return refusal.value.status_code, str(refusal.value)


_ONE = BodyDecoder(ControlBody, objects={"": ControlBody})
_BATCH = BodyDecoder(BatchBody, objects={"": BatchBody, "requests[]": ControlBody})
REFUSALS = {  # each of msgspec's kinds of refusal, as service.decoding reads its text
    "element": (lambda: matrix(msgspec.Raw(b"[[1.5, true]]"), (1, 2), "f"), 422, "f[0][1]: expected a number, got a "
                "boolean"),
    "string": (lambda: _ONE.decode(b'{"model": 3}'), 422, "model: expected a string, got a number"),
    "unknown-field": (lambda: _BATCH.decode(b'{"requests": [{}, {"x": 1}]}'), 422,
                      f"requests[1].x: unknown field; expected only {sorted(ControlBody.__struct_fields__)}"),
    "range": (lambda: matrix(msgspec.Raw(b"[[1, 1e400]]"), (1, 2), "f"), 400,
              "body: the number at f[0][1] is beyond float64's range (|x| <= 1.8e308); expected finite numbers"),
    "not-an-object": (lambda: _ONE.decode(b"[]"), 400, "body: expected a JSON object, got an array"),
    "data": (lambda: numbers(msgspec.Raw(b'[1, [2, "x"]]'), "d.data"), 422, "d.data: expected numbers, got strings"),
}


@pytest.mark.parametrize(("decode", "status", "message"), list(REFUSALS.values()), ids=list(REFUSALS))
def test_msgspec_refusals_are_worded_as_the_service_words_errors(decode: Callable[[], object], status: int,
                                                                 message: str) -> None:
    assert _refusal(decode) == (status, message)
