"""The control routes' fast path (service/rawbody.py): the same arrays as the reference path, or it declines.

The reference path (service/parsing.py, orjson objects checked field by field) stays the one that gives every
error; these tests check that the fast path builds bit-identical arrays for the bodies it accepts, declines every
body it is not sure of, and that a declined body is answered by the reference path and counted once.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest

from service.main import create_app
from service.model_contract import INPUT_TENSORS
from service.parsing import stack_field
from service.rawbody import FLOAT64_FIELDS, decode_batch, decode_request, stack_raw
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx

NY, NU, ND, P, N = 3, 2, 2, 5, 4
SHAPES = {"past_outputs": (P, NY), "past_inputs": (P, NU), "past_disturbances": (P, ND), "output_lower": (N, NY),
          "output_upper": (N, NY), "input_lower": (N, NU), "input_upper": (N, NU), "disturbance_forecast": (N, ND)}
DEFAULTS = {"past_inputs": np.broadcast_to(np.float32([0.3, 35.0]), (P, NU)),
            "input_lower": np.broadcast_to(np.float32([0.0, 20.0]), (N, NU)),
            "input_upper": np.broadcast_to(np.float32([1.0, 70.0]), (N, NU))}


def _body(seed: int = 0, **kwargs: Any) -> dict[str, Any]:
    return random_request(ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, seed=seed, **kwargs)


def _reference(bodies: list[dict[str, Any]]) -> dict[str, np.ndarray | None]:
    """The reference path's arrays in the fast path's dtypes: float32, the four bound fields float64 (the policy
    judges lower <= upper on them as sent and rounds the input bounds inwards itself)."""
    prefixes = [f"requests[{i}]." for i in range(len(bodies))]
    arrays = {}
    for field in INPUT_TENSORS:
        stacked = stack_field(bodies, field, SHAPES[field], prefixes=prefixes, default=DEFAULTS.get(field))
        dtype = np.float64 if field in FLOAT64_FIELDS else np.float32
        arrays[field] = None if stacked is None else stacked.astype(dtype)
    return arrays


def _fast(body: bytes, *, batch: bool = False) -> dict[str, np.ndarray | None] | None:
    if batch:
        decoded = decode_batch(body)
        items = decoded.requests if decoded is not None else None
    else:
        item = decode_request(body)
        items = [item] if item is not None else None
    return None if items is None else stack_raw(items, SHAPES, DEFAULTS)


def _assert_identical(fast: dict[str, np.ndarray | None] | None, reference: dict[str, np.ndarray | None]) -> None:
    assert fast is not None
    for field in INPUT_TENSORS:
        expected = reference[field]
        if expected is None:
            assert fast[field] is None, field
        else:
            got = fast[field]
            assert got is not None and got.dtype == expected.dtype and got.shape == expected.shape, field
            assert got.tobytes() == expected.tobytes(), field  # bit for bit, the sign of zero included


def _set_cell(field: str, t: int, j: int, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(body: dict[str, Any]) -> None:
        body[field][t][j] = value
    return edit


def _integers(body: dict[str, Any]) -> None:
    body["output_lower"] = [[20] * NY] * N
    body["past_outputs"][0] = [21, -0, 2**52]


ACCEPTED: dict[str, tuple[Callable[[dict[str, Any]], None] | None, Callable[[bytes], bytes]]] = {
    "compact": (None, lambda raw: raw),
    "indented": (None, lambda raw: orjson.dumps(orjson.loads(raw), option=orjson.OPT_INDENT_2)),
    "spaces-everywhere": (None, lambda raw: raw.replace(b",", b" ,\t").replace(b"[", b"[\n ").replace(b"]", b" ]")),
    "integers": (_integers, lambda raw: raw),
    "exponents-and-signed-zero": (_set_cell("past_outputs", 1, 2, 0.0), lambda raw: raw.replace(
        b"0.0", b"-0.0", 1).replace(b"20.0,", b"2.0E1,", 1).replace(b"23.0,", b"2300e-2,", 1)),
    "no-input-bounds": (lambda body: [body.pop("input_lower"), body.pop("input_upper")], lambda raw: raw),
    "null-input-bounds": (lambda body: body.update(input_lower=None, input_upper=None), lambda raw: raw),
    "model-and-request-id": (lambda body: body.update(model="house", request_id="bms-1"), lambda raw: raw),
    "duplicate-key-last-wins": (None, lambda raw: raw[:-1] + b',"past_outputs":' + orjson.dumps(
        [[float(t + j) for j in range(NY)] for t in range(P)]) + b"}"),
}


@pytest.mark.parametrize("edit, reformat", list(ACCEPTED.values()), ids=list(ACCEPTED))
def test_fast_path_arrays_equal_the_reference_arrays(edit, reformat) -> None:
    body = _body(seed=4)
    if edit is not None:
        edit(body)
    raw = reformat(orjson.dumps(body))
    _assert_identical(_fast(raw), _reference([orjson.loads(raw)]))


def test_a_batch_mixing_given_and_left_out_bounds_gets_the_limits_for_those_left_out() -> None:
    bodies = [_body(seed=1), _body(seed=2, with_input_bounds=False), _body(seed=3)]
    bodies[2]["input_upper"] = None
    raw = orjson.dumps({"requests": bodies})
    fast = _fast(raw, batch=True)
    _assert_identical(fast, _reference(orjson.loads(raw)["requests"]))
    assert fast is not None and fast["input_upper"] is not None
    np.testing.assert_array_equal(fast["input_lower"][1], DEFAULTS["input_lower"])
    np.testing.assert_array_equal(fast["input_upper"][1:], np.broadcast_to(DEFAULTS["input_upper"], (2, N, NU)))


def test_left_out_past_fields_on_the_fast_path() -> None:
    """Left out by every item: None (the policy fills them in). past_inputs left out by some items: the model's
    default for those, as the reference path. past_disturbances left out by some items only: declined, since its
    default is each request's own forecast row (the reference path fills it in)."""
    bare = orjson.dumps(_body(seed=1, with_past=False))
    fast = _fast(bare)
    assert fast is not None and fast["past_inputs"] is None and fast["past_disturbances"] is None
    bodies = [_body(seed=1), _body(seed=2)]
    del bodies[1]["past_inputs"]
    raw = orjson.dumps({"requests": bodies})
    fast = _fast(raw, batch=True)
    _assert_identical(fast, _reference(orjson.loads(raw)["requests"]))
    assert fast is not None
    np.testing.assert_array_equal(fast["past_inputs"][1], DEFAULTS["past_inputs"])
    np.testing.assert_array_equal(fast["past_inputs"][0], np.float32(bodies[0]["past_inputs"]))
    del bodies[1]["past_disturbances"]
    assert _fast(orjson.dumps({"requests": bodies}), batch=True) is None


def _drop(field: str) -> Callable[[dict[str, Any]], None]:
    return lambda body: body.pop(field)


def _ragged(body: dict[str, Any]) -> None:
    body["past_outputs"][1].append(body["past_outputs"][0].pop())  # same count of numbers, one row longer


DECLINED: dict[str, Callable[[dict[str, Any]], None]] = {
    "string-number": _set_cell("past_outputs", 2, 1, "21.5"),
    "boolean": _set_cell("output_upper", 0, 0, True),
    "null-number": _set_cell("disturbance_forecast", 3, 1, None),
    "nested-deeper": _set_cell("output_lower", 1, 1, [20.0]),
    "object-number": _set_cell("input_lower", 0, 0, {"v": 0.1}),
    "ragged-same-count": _ragged,
    "row-missing": lambda body: body["output_lower"].pop(),
    "required-field-missing": _drop("disturbance_forecast"),
    "required-field-null": lambda body: body.update(past_outputs=None),
    "unknown-field": lambda body: body.update(horizon=32),
    "model-not-a-string": lambda body: body.update(model=7),
    "two-to-the-53": _set_cell("past_outputs", 0, 0, 2**53),
    "minus-huge-float": _set_cell("past_outputs", 0, 0, -1e300),
    "flat-list": lambda body: body.update(past_outputs=sum(body["past_outputs"], [])),
}


@pytest.mark.parametrize("edit", list(DECLINED.values()), ids=list(DECLINED))
def test_fast_path_declines_what_it_is_not_sure_of(edit) -> None:
    body = _body(seed=5)
    edit(body)
    assert _fast(orjson.dumps(body)) is None
    assert _fast(orjson.dumps({"requests": [_body(seed=6), body]}), batch=True) is None


@pytest.mark.parametrize("raw", [b"{", b"[1]", b'{"past_outputs": [[1e400]]}', b'{"a": 1, "a": 2}',
                                 '{"model": "\udc00"}'.encode("utf-8", "surrogatepass"), b'{"requests": {}}'],
                         ids=["truncated", "array", "infinite-literal", "unknown-field", "bad-utf8", "not-a-list"])
def test_undecodable_bodies_are_declined(raw: bytes) -> None:
    assert _fast(raw) is None and _fast(raw, batch=True) is None


@pytest.fixture
def two_models(tmp_path: Path) -> Path:
    write_policy_onnx(tmp_path / "a.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, gain=2.0)
    write_policy_onnx(tmp_path / "b.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, seed=3)
    return tmp_path


def test_a_declined_body_is_answered_by_the_reference_path_and_counted_once(two_models: Path) -> None:
    plain = [_body(seed=s, model="a" if s % 2 else "b") for s in range(4)]
    huge = [dict(item) for item in plain]
    huge[3] = {**plain[3], "past_outputs": [[2**60] * NY] + plain[3]["past_outputs"][1:]}  # model "a"
    as_float = [dict(item) for item in huge]
    as_float[3] = {**huge[3], "past_outputs": [[float(2**60)] * NY] + huge[3]["past_outputs"][1:]}
    with serve_in_process(create_app(Settings(model_dir=two_models))) as client:
        declined = client.post("/v1/control/batch", json={"requests": huge})
        accepted = client.post("/v1/control/batch", json={"requests": as_float})
        single = client.post("/v1/control", json=huge[3])
        metrics = client.get("/metrics").text
    assert declined.status_code == accepted.status_code == single.status_code == 200, declined.text
    controls = [r["controls"] for r in accepted.json()["responses"]]
    assert [r["controls"] for r in declined.json()["responses"]] == controls
    assert single.json()["controls"] == accepted.json()["responses"][3]["controls"]
    assert 'dpc_trajectories_total{model="a"} 5' in metrics and 'dpc_trajectories_total{model="b"} 4' in metrics


@pytest.mark.parametrize(("integer", "status"), [(b"123456789012345678901234567890", 200),
                                                  (b"-9223372036854775809", 200), (b"9" * 400, 400)],
                         ids=["30-digits", "below-int64", "400-digits-infinite"])
def test_integers_beyond_64_bits_are_declined_and_answered_by_the_reference_path(integer: bytes, status: int,
                                                                                 two_models: Path) -> None:
    body = _body(seed=3, model="a")
    body["past_outputs"][0][0] = 0.125  # a unique token to replace with the integer's digits
    raw = orjson.dumps(body).replace(b"0.125", integer, 1)
    assert _fast(raw) is None
    assert _fast(b'{"requests": [' + raw + b"]}", batch=True) is None
    with serve_in_process(create_app(Settings(model_dir=two_models))) as client:
        single = client.post("/v1/control", content=raw)
        batch = client.post("/v1/control/batch", content=b'{"requests": [' + raw + b"]}")
    # the reference path reads the integer as a float (orjson), or refuses it when that float is infinite
    assert single.status_code == batch.status_code == status, single.text
    if status == 200:
        assert single.json()["controls"] == batch.json()["responses"][0]["controls"]
    else:
        assert single.json()["detail"].endswith("is beyond float64's range (|x| <= 1.8e308); expected finite numbers")


def test_errors_of_declined_bodies_are_the_reference_messages(two_models: Path) -> None:
    ragged = _body(seed=1, model="a")
    _ragged(ragged)
    infinite = orjson.dumps(_body(seed=2, model="b")).replace(b"[[", b"[[1e400,", 1)
    with serve_in_process(create_app(Settings(model_dir=two_models))) as client:
        batch = client.post("/v1/control/batch", json={"requests": [_body(seed=0, model="b"), ragged]})
        literal = client.post("/v1/control", content=infinite)
        metrics = client.get("/metrics").text
    assert batch.status_code == 422
    assert batch.json()["detail"] == (f"requests[1].past_outputs: expected shape ({P}, {NY}), got a ragged list "
                                      f"of {P} rows (row 0: {NY - 1} entries)")
    assert literal.status_code == 400
    assert literal.json()["detail"] == ("body: the number at character 18 is beyond float64's range (|x| <= "
                                        "1.8e308); expected finite numbers")
    # as before the fast path: the reference path predicts model b's group before it finds item 1 ragged
    assert [line for line in metrics.splitlines() if line.startswith("dpc_trajectories_total{")] == [
        'dpc_trajectories_total{model="b"} 1']


def test_a_fast_path_batch_error_names_the_index_in_the_request_not_in_its_model_group(two_models: Path) -> None:
    items = [_body(seed=s, model="a" if s % 2 else "b") for s in range(6)]
    items[5]["output_lower"][2][1] = 23.5  # model "a": the third item of its group; upper is 23 everywhere
    with serve_in_process(create_app(Settings(model_dir=two_models))) as client:
        response = client.post("/v1/control/batch", json={"requests": items})
    assert response.status_code == 422
    assert response.json()["detail"] == ("requests[5].output_lower[2][1] = 23.5 is above output_upper[2][1] = 23; "
                                         "expected lower <= upper")


@pytest.mark.parametrize("chunk_bytes", [64, 700, 1 << 20], ids=["a-field-per-chunk", "some-fields", "one-chunk"])
def test_numbers_parsed_in_chunks_equal_the_reference_and_a_bad_one_in_a_late_chunk_declines(
        chunk_bytes: int, monkeypatch: pytest.MonkeyPatch) -> None:
    import service.rawbody

    monkeypatch.setattr(service.rawbody, "_PARSE_CHUNK_BYTES", chunk_bytes)
    bodies = [_body(seed=seed) for seed in range(40)]
    raw = orjson.dumps({"requests": bodies})
    _assert_identical(_fast(raw, batch=True), _reference(bodies))
    # a float beyond float64's range in the last request's last field: declined, so the reference path answers
    last = raw.rindex(b'"disturbance_forecast":[[') + len(b'"disturbance_forecast":[[')
    overflow = raw[:last] + b"1e999" + raw[raw.index(b",", last):]
    assert _fast(overflow, batch=True) is None
    assert service.rawbody._parse_numbers([b"[1,2]", b"[[3.5]]", b"[1e999]"]) is None
    numbers = service.rawbody._parse_numbers([b"[1,2]", b"[[3.5],[-0.0]]", b"[4]"])
    assert numbers is not None and numbers.tolist() == [1.0, 2.0, 3.5, -0.0, 4.0]


def test_a_batch_too_short_for_its_shapes_is_declined_before_its_pattern_is_built() -> None:
    from service.rawbody import _delimiters

    tiny = {"past_outputs": [[0]], "output_lower": [[0]], "output_upper": [[0]], "disturbance_forecast": [[0]]}
    _delimiters.cache_clear()
    assert _fast(orjson.dumps({"requests": [tiny] * 50}), batch=True) is None
    assert _delimiters.cache_info().currsize == 0
    ones = {field: [[1] * dim] * time_steps for field, (time_steps, dim) in SHAPES.items()}
    shortest = orjson.dumps({"requests": [ones] * 3})  # one digit per number: exactly the shortest text that fits
    fast = _fast(shortest, batch=True)
    assert fast is not None and all(np.all(array == 1.0) for array in fast.values() if array is not None)


def test_a_batch_item_over_a_string_limit_gets_the_reference_message(two_models: Path) -> None:
    items = [_body(seed=s, model="a") for s in range(3)]
    items[2]["request_id"] = "r" * 129
    with serve_in_process(create_app(Settings(model_dir=two_models))) as client:
        response = client.post("/v1/control/batch", json={"requests": items})
        items[2]["request_id"] = "r" * 128
        accepted = client.post("/v1/control/batch", json={"requests": items})
    assert response.status_code == 422
    assert response.json()["detail"] == "requests[2].request_id: expected at most 128 characters, got 129"
    assert accepted.status_code == 200 and accepted.json()["responses"][2]["request_id"] == "r" * 128


def test_the_raw_request_has_exactly_the_control_request_fields() -> None:
    from service.parsing import CONTROL_FIELDS
    from service.rawbody import RawRequest
    from service.schemas import ControlRequest

    assert set(RawRequest.__struct_fields__) == CONTROL_FIELDS == set(ControlRequest.model_fields)


def test_the_fast_path_hands_every_bound_on_as_sent_and_the_rest_in_float32() -> None:
    """The policy judges lower <= upper on the bounds as sent and meets the input bounds as sent, so the four bound
    fields must keep numbers float32 cannot hold (23.0000001); the other fields are float32."""
    body = _body(seed=3)
    sent = {"output_lower": 23.0000001, "output_upper": 23.0000002, "input_lower": 0.2000000049,
            "input_upper": 0.2000000051}
    for field, value in sent.items():
        body[field][1][0] = value
    fast = _fast(orjson.dumps(body))
    assert fast is not None
    for field, value in sent.items():
        array = fast[field]
        assert array is not None and array.dtype == np.float64 and array[0, 1, 0] == value, field
    for field in ("past_outputs", "disturbance_forecast"):
        array = fast[field]
        assert array is not None and array.dtype == np.float32, field
