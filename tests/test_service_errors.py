"""Bad input gets a 4xx whose detail names the field with expected and actual values; the service keeps serving."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import orjson
import pytest

from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx

NY, NU, ND = 3, 2, 2


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    model_dir = tmp_path_factory.mktemp("models")
    write_policy_onnx(model_dir / "policy.onnx", ny=NY, nu=NU, nd=ND)
    with serve_in_process(create_app(Settings(model_dir=model_dir))) as served:
        yield served


def _body() -> dict[str, Any]:
    return random_request(ny=NY, nu=NU, nd=ND, seed=1)


def _set(field: str, value: Any) -> Callable[[dict], None]:
    def edit(body: dict) -> None:
        body[field] = value
    return edit


def _set_cell(field: str, t: int, j: int, value: Any) -> Callable[[dict], None]:
    def edit(body: dict) -> None:
        body[field][t][j] = value
    return edit


def _drop_row(field: str) -> Callable[[dict], None]:
    def edit(body: dict) -> None:
        body[field].pop()
    return edit


def _drop_cell(field: str, t: int) -> Callable[[dict], None]:
    def edit(body: dict) -> None:
        body[field][t].pop()
    return edit


def _lower_above_upper(body: dict) -> None:
    body["output_lower"][7][1] = 24.0  # upper is 23 everywhere


def _input_lower_above_upper(body: dict) -> None:
    body["input_lower"][2][0], body["input_upper"][2][0] = 0.9, 0.1


def _output_lower_above_upper_below_float32_step(body: dict) -> None:
    body["output_lower"][5][2], body["output_upper"][5][2] = 23.0000001, 23.0  # one float32 both


def _input_lower_above_upper_below_float32_step(body: dict) -> None:
    body["input_lower"][1][1], body["input_upper"][1][1] = 0.50000001, 0.5  # one float32 both


def _outside_physical_limits(body: dict) -> None:
    body["input_lower"][0][1], body["input_upper"][0][1] = 2.0, 3.0  # limits are [0, 1]


BAD_BODIES = [
    ("short-past", _drop_row("past_outputs"), 422, "past_outputs: expected shape (32, 3), got (31, 3)"),
    ("ragged", _drop_cell("output_upper", 4), 422,
     "output_upper: expected shape (32, 3), got a ragged list of 32 rows (row 4: 2 entries)"),
    ("wide-forecast", _set("disturbance_forecast", [[0.0] * 3] * 32), 422,
     "disturbance_forecast: expected shape (32, 2), got (32, 3)"),
    ("scalar", _set("output_lower", 20.0), 422, "output_lower: expected shape (32, 3), got a number"),
    ("three-d", _set("past_outputs", [[[21.0] * 3]] * 4), 422, "past_outputs: expected shape (32, 3), got (4, 1, 3)"),
    ("three-d-rows", _set("past_outputs", [[[21.0]] * 3] * 32), 422,
     "past_outputs[0][0]: expected a number, got an array"),
    ("string", _set_cell("past_outputs", 3, 1, "warm"), 422, "past_outputs[3][1]: expected a number, got a string"),
    ("string-before-a-short-row", lambda body: [_set_cell("output_lower", 2, 0, "x")(body),
                                                _drop_cell("output_lower", 5)(body)], 422,
     "output_lower[2][0]: expected a number, got a string"),
    ("short-row-before-a-string", lambda body: [_drop_cell("output_lower", 2)(body),
                                                _set_cell("output_lower", 5, 0, "x")(body)], 422,
     "output_lower: expected shape (32, 3), got a ragged list of 32 rows (row 2: 2 entries)"),
    ("numeric-string", _set_cell("past_outputs", 0, 0, "21.5"), 422,
     "past_outputs[0][0]: expected a number, got a string"),
    ("null-cell", _set_cell("input_upper", 31, 1, None), 422, "input_upper[31][1]: expected a number, got null"),
    ("boolean", _set_cell("disturbance_forecast", 0, 0, True), 422,
     "disturbance_forecast[0][0]: expected a number, got a boolean"),
    ("overflows-float32", _set_cell("past_outputs", 30, 2, 1e39), 422,
     "past_outputs[30][2]: expected a number within float32's range (|x| <= 3.4e38), got 1e+39"),
    ("bound-overflows-float32", _set_cell("input_upper", 3, 1, -1e39), 422,
     "input_upper[3][1]: expected a number within float32's range (|x| <= 3.4e38), got -1e+39"),
    ("missing", lambda body: body.pop("output_upper"), 422,
     "output_upper: required, expected shape (32, 3), got nothing"),
    ("unknown-field", _set("disturbances", []), 422, "disturbances: unknown field; expected only ["),
    ("model-not-string", _set("model", 3), 422, "model: expected a string, got a number"),
    ("output-lower-above-upper", _lower_above_upper, 422,
     "output_lower[7][1] = 24 is above output_upper[7][1] = 23; expected lower <= upper"),
    ("input-lower-above-upper", _input_lower_above_upper, 422,
     "input_lower[2][0] = 0.9 is above input_upper[2][0] = 0.1; expected lower <= upper"),
    ("output-lower-above-upper-within-a-float32-step", _output_lower_above_upper_below_float32_step, 422,
     "output_lower[5][2] = 23.0000001 is above output_upper[5][2] = 23; expected lower <= upper"),
    ("input-lower-above-upper-within-a-float32-step", _input_lower_above_upper_below_float32_step, 422,
     "input_lower[1][1] = 0.50000001 is above input_upper[1][1] = 0.5; expected lower <= upper"),
    ("outside-physical-limits", _outside_physical_limits, 422,
     "input_lower/input_upper[0][1] = [2, 3] does not meet the model's physical limits [0, 1] of 'input_1'"),
    ("unknown-model", _set("model", "other"), 404, "model 'other' is not loaded; expected one of ['policy']"),
    ("short-past-inputs", _drop_row("past_inputs"), 422, "past_inputs: expected shape (32, 2), got (31, 2)"),
    ("wide-past-inputs", _set("past_inputs", [[0.5] * 3] * 32), 422,
     "past_inputs: expected shape (32, 2), got (32, 3)"),
    ("ragged-past-disturbances", _drop_cell("past_disturbances", 9), 422,
     "past_disturbances: expected shape (32, 2), got a ragged list of 32 rows (row 9: 1 entries)"),
    ("past-disturbances-of-the-horizon", _set("past_disturbances", [[0.0] * 2] * 33), 422,
     "past_disturbances: expected shape (32, 2), got (33, 2)"),
    ("scalar-past-inputs", _set("past_inputs", 0.5), 422, "past_inputs: expected shape (32, 2), got a number"),
    ("string-past-input", _set_cell("past_inputs", 31, 1, "on"), 422,
     "past_inputs[31][1]: expected a number, got a string"),
    ("boolean-past-disturbance", _set_cell("past_disturbances", 0, 1, False), 422,
     "past_disturbances[0][1]: expected a number, got a boolean"),
    ("past-input-overflows-float32", _set_cell("past_inputs", 4, 0, 1e39), 422,
     "past_inputs[4][0]: expected a number within float32's range (|x| <= 3.4e38), got 1e+39"),
]


@pytest.mark.parametrize(("edit", "status", "detail"), [case[1:] for case in BAD_BODIES],
                         ids=[case[0] for case in BAD_BODIES])
def test_bad_body_is_refused_with_its_field_named(client: httpx.Client, edit, status: int, detail: str) -> None:
    body = _body()
    edit(body)
    response = client.post("/v1/control", json=body)
    assert response.status_code == status
    assert response.json()["detail"].startswith(detail), response.json()["detail"]
    assert client.post("/v1/control", json=_body()).status_code == 200  # and the service keeps serving


RAW_BODIES = [
    ("malformed", b'{"past_outputs": [[1, 2', 400, "body: malformed JSON ("),
    ("nan-literal", b'{"past_outputs": [[NaN]]}', 400, "body: malformed JSON ("),
    ("array", b"[1, 2, 3]", 400, "body: expected a JSON object, got an array"),
    ("empty", b"", 400, "body: malformed JSON ("),
]


@pytest.mark.parametrize(("raw", "status", "detail"), [case[1:] for case in RAW_BODIES],
                         ids=[case[0] for case in RAW_BODIES])
@pytest.mark.parametrize("route", ["/v1/control", "/v1/control/batch"])
def test_unparseable_body_is_a_400(client: httpx.Client, route: str, raw: bytes, status: int, detail: str) -> None:
    response = client.post(route, content=raw, headers={"content-type": "application/json"})
    assert response.status_code == status
    assert response.json()["detail"].startswith(detail)


BEYOND = "is beyond float64's range (|x| <= 1.8e308); expected finite numbers"
BEYOND_FLOAT64 = [
    ("single", "/v1/control", b'{"past_outputs": [[1e999]]}', f"body: the number at past_outputs[0][0] {BEYOND}"),
    ("batch-item", "/v1/control/batch", b'{"requests": [{"past_outputs": [[-1e400]]}]}',
     f"body: the number at requests[0].past_outputs[0][0] {BEYOND}"),
    ("before-an-unknown-field", "/v1/control/batch", b'{"past_outputs": [[1e999]]}', f"body: a number {BEYOND}"),
]


@pytest.mark.parametrize(("route", "raw", "detail"), [case[1:] for case in BEYOND_FLOAT64],
                         ids=[case[0] for case in BEYOND_FLOAT64])
def test_a_number_beyond_float64_is_a_400(client: httpx.Client, route: str, raw: bytes, detail: str) -> None:
    response = client.post(route, content=raw, headers={"content-type": "application/json"})
    assert (response.status_code, response.json()) == (400, {"detail": detail})


@pytest.mark.parametrize(("digits", "status"), [("123456789012345678901234567890", 200),
                                                ("-9223372036854775809", 200), ("9" * 400, 400)],
                         ids=["30-digits", "below-int64", "400-digits"])
def test_integers_beyond_64_bits_are_read_as_floats(client: httpx.Client, digits: str, status: int) -> None:
    body = _body()
    body["past_outputs"][0][0] = 0.125  # a unique token to replace with the integer's digits
    raw = orjson.dumps(body).replace(b"0.125", digits.encode(), 1)
    single = client.post("/v1/control", content=raw)
    batch = client.post("/v1/control/batch", content=b'{"requests": [' + raw + b"]}")
    assert single.status_code == batch.status_code == status, single.text
    if status == 200:
        assert single.json()["controls"] == batch.json()["responses"][0]["controls"]
        body["past_outputs"][0][0] = float(digits)
        assert client.post("/v1/control", json=body).json()["controls"] == single.json()["controls"]
    else:
        assert single.json()["detail"] == f"body: the number at past_outputs[0][0] {BEYOND}"
        assert batch.json()["detail"] == f"body: the number at requests[0].past_outputs[0][0] {BEYOND}"


def test_body_over_one_mebibyte_is_a_413(client: httpx.Client) -> None:
    raw = orjson.dumps({**_body(), "request_id": "x"}) + b" " * (1 << 20)
    response = client.post("/v1/control", content=raw, headers={"content-type": "application/json"})
    assert response.status_code == 413
    assert response.json()["detail"] == f"body: expected at most {1 << 20} bytes, got {len(raw)}"


def test_body_over_the_limit_without_content_length_is_a_413(client: httpx.Client) -> None:
    def chunks() -> Iterator[bytes]:
        for _ in range(20):
            yield b" " * 65536

    response = client.post("/v1/control", content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413
    assert response.json()["detail"] == f"body: expected at most {1 << 20} bytes, got more"


BAD_BATCHES = [
    ("not-a-list", {"requests": {}}, "requests: expected a list of 1 to 1024 ControlRequest objects, got an object"),
    ("empty", {"requests": []}, "requests: expected a list of 1 to 1024 ControlRequest objects, got 0 entries"),
    ("item-not-object", {"requests": [1]}, "requests[0]: expected a ControlRequest object, got a number"),
    ("item-null", {"requests": [None]}, "requests[0]: expected a ControlRequest object, got null"),
    ("extra-key", {"requests": [{}], "model": "policy"}, "model: unknown field; expected only ['requests']"),
]


@pytest.mark.parametrize(("body", "detail"), [case[1:] for case in BAD_BATCHES], ids=[c[0] for c in BAD_BATCHES])
def test_bad_batch_is_refused(client: httpx.Client, body: dict, detail: str) -> None:
    response = client.post("/v1/control/batch", json=body)
    assert response.status_code == 422
    assert response.json()["detail"] == detail


def test_batch_error_names_the_request_index(client: httpx.Client) -> None:
    items = [_body() for _ in range(4)]
    items[2]["past_outputs"][1] = [20.0, 21.0]
    response = client.post("/v1/control/batch", json={"requests": items})
    assert response.status_code == 422
    assert response.json()["detail"] == ("requests[2].past_outputs: expected shape (32, 3), got a ragged list of "
                                         "32 rows (row 1: 2 entries)")
    items[2] = _body()
    items[3]["output_lower"][0][0] = 30.0
    detail = client.post("/v1/control/batch", json={"requests": items}).json()["detail"]
    assert detail == "requests[3].output_lower[0][0] = 30 is above output_upper[0][0] = 23; expected lower <= upper"


def test_a_batch_item_over_a_string_limit_is_named(client: httpx.Client) -> None:
    items = [_body() for _ in range(3)]
    items[2]["request_id"] = "r" * 129
    response = client.post("/v1/control/batch", json={"requests": items})
    items[2]["request_id"] = "r" * 128
    accepted = client.post("/v1/control/batch", json={"requests": items})
    assert response.status_code == 422
    assert response.json()["detail"] == "requests[2].request_id: expected at most 128 characters, got 129"
    assert accepted.status_code == 200 and accepted.json()["responses"][2]["request_id"] == "r" * 128


def test_batch_over_max_batch_is_refused(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=1, nu=1, nd=1, past_window=2, horizon=2)
    items = [random_request(ny=1, nu=1, nd=1, past_window=2, horizon=2, seed=s) for s in range(3)]
    with serve_in_process(create_app(Settings(model_dir=tmp_path, max_batch=2))) as client:
        response = client.post("/v1/control/batch", json={"requests": items})
    assert response.status_code == 422
    assert response.json()["detail"] == "requests: expected a list of 1 to 2 ControlRequest objects, got 3 entries"


@pytest.mark.parametrize("model_files", [0, 1], ids=["empty-dir", "only-a-broken-file"])
def test_no_model_loaded_is_a_503_on_control_and_readyz(tmp_path: Path, model_files: int) -> None:
    if model_files:
        write_policy_onnx(tmp_path / "broken.onnx", ny=2, nu=1, nd=1, metadata_overrides={"horizon": None})
    body = random_request(ny=2, nu=1, nd=1)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        control = client.post("/v1/control", json=body)
        batch = client.post("/v1/control/batch", json={"requests": [body]})
        ready = client.get("/readyz")
        live = client.get("/healthz")
    assert control.status_code == batch.status_code == ready.status_code == 503
    assert control.json()["detail"] == "no model is loaded; see GET /readyz and the service log"
    assert ready.json()["status"] == "unavailable"
    if model_files:
        assert ready.json()["models"]["broken"].startswith("not loaded: model 'broken': ONNX metadata is missing keys "
                                                           "['horizon']")
    assert live.status_code == 200 and live.json()["status"] == "ok"


def test_unexpected_errors_are_a_fixed_500_detail(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=3, nu=2, nd=2)
    app = create_app(Settings(model_dir=tmp_path))

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("secret internals")

    monkeypatch.setattr("service.routes_v1.answer_one", broken)
    with serve_in_process(app) as client:
        response = client.post("/v1/control", json=_body())
        metrics = client.get("/metrics").text
        still_serving = client.get("/v1/models").status_code
    assert response.status_code == 500 and response.json() == {"detail": "internal error"}
    assert "secret" not in response.text and still_serving == 200
    assert 'dpc_http_errors_total{route="/v1/control",status="500"} 1' in metrics


@pytest.mark.parametrize("route", ["/v1/control", "/v1/control/batch", "/v2/models/policy/infer"])
def test_a_client_gone_mid_body_is_a_499_not_a_server_error(tmp_path: Path, route: str,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    import asyncio

    write_policy_onnx(tmp_path / "policy.onnx", ny=NY, nu=NU, nd=ND)
    app = create_app(Settings(model_dir=tmp_path))
    messages = [{"type": "http.request", "body": b'{"past_outputs": [', "more_body": True},
                {"type": "http.disconnect"}]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": route, "raw_path": route.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"content-type", b"application/json"), (b"content-length", b"5000")],
             "client": ("127.0.0.1", 50000), "server": ("127.0.0.1", 8000)}

    async def call() -> None:
        async with app.router.lifespan_context(app):
            await app(scope, receive, send)

    with caplog.at_level("INFO"):
        asyncio.run(call())
    assert sent[0]["status"] == 499
    assert not [r for r in caplog.records if r.levelname == "ERROR"]  # no traceback, no "unexpected error"
    counted_route = "/v2/models/{name}/infer" if route.startswith("/v2") else route
    assert app.state.metrics.errors.values == {(counted_route, "499"): 1.0}
