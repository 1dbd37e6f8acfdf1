"""Hostile input against the service in-process: a table of cases, each with the status and message it must get.

None may reach a 500, and none may be let in where it does not belong (no 2xx without the right key, no model
name that escapes the model directory, no non-finite number into the network). Two models and three keys:
``bms-a`` may use ``house_a`` only, ``admin-a`` may use and reload ``house_a`` only, ``ops`` may do everything.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx

P, N = 4, 8
DIMS = {"house_a": (2, 2, 1), "house_b": (3, 1, 2)}
"""(ny, nu, nd) per served model."""
KEYS = {"bms-a": "bms-a-key-0123456789", "admin-a": "admin-a-key-0123456789", "ops": "ops-key-0123456789"}
KEYS_JSON = json.dumps({"keys": [
    {"name": "bms-a", "key": KEYS["bms-a"], "models": ["house_a"]},
    {"name": "admin-a", "key": KEYS["admin-a"], "models": ["house_a"], "admin": True},
    {"name": "ops", "key": KEYS["ops"], "models": ["*"], "admin": True},
]})
MIB = 1 << 20


def body_for(dims_of: str | None = "house_a", **changes: Any) -> dict[str, Any]:
    """A valid ControlRequest for model ``dims_of`` (no ``model`` field and house_a's dimensions if None), with
    fields replaced by ``changes`` (which may replace ``model`` itself)."""
    ny, nu, nd = DIMS[dims_of or "house_a"]
    body = random_request(ny=ny, nu=nu, nd=nd, past_window=P, horizon=N, seed=7, model=dims_of)
    body.update(changes)
    return body


def nested(depth: int) -> bytes:
    """A JSON body of ``depth`` nested arrays."""
    return b"[" * depth + b"]" * depth


def control_with(field_name: str, value: Any, model: str = "house_a") -> bytes:
    """A house_a request with one field's raw JSON text replaced (to send what json.dumps cannot)."""
    text = json.dumps(body_for(model, **{field_name: "__HERE__"}))
    return text.replace('"__HERE__"', value if isinstance(value, str) else json.dumps(value)).encode()


@dataclass(frozen=True)
class Case:
    """One hostile request and what it must get."""

    id: str
    """pytest id."""
    method: str
    """HTTP method."""
    path: str
    """URL path, already percent-encoded where the case needs it."""
    status: int
    """The exact status expected."""
    detail: str
    """A substring the error message must contain ("" for a 2xx)."""
    key: str | None = "ops"
    """Name of the key to send (see KEYS), a literal header value when not a key name, or None for no header."""
    body: bytes | dict[str, Any] | None = None
    """JSON object (sent as JSON) or raw bytes."""
    headers: dict[str, str] = field(default_factory=dict)
    """Extra headers."""


a, b = "house_a", "house_b"
CASES: list[Case] = [
    # sizes and nesting
    Case("huge-body-2MiB", "POST", "/v1/control", 413, "expected at most 1048576 bytes",
         body=b'{"past_outputs": [' + b"21.0," * (2 * MIB // 5) + b"21.0]}"),
    Case("huge-body-batch-2MiB", "POST", "/v1/control/batch", 413, "expected at most 1048576 bytes",
         body=json.dumps({"requests": [body_for()] * 4000}).encode()),
    Case("huge-body-v2-2MiB", "POST", f"/v2/models/{a}/infer", 413, "expected at most 1048576 bytes",
         body=b'{"inputs": [' + b"1.0," * (MIB // 2) + b"1.0]}"),
    Case("huge-array-under-limit", "POST", "/v1/control", 422, "past_outputs: expected shape (4, 2), got (40000, 2)",
         body=body_for(past_outputs=[[21.0, 21.0]] * 40_000)),
    Case("batch-over-max-batch", "POST", "/v1/control/batch", 422, "expected a list of 1 to 1024",
         body={"requests": [{}] * 1025}),
    Case("deep-json-100k", "POST", "/v1/control", 400, "malformed JSON", body=nested(100_000)),
    Case("deep-json-in-field", "POST", "/v1/control", 422, "past_outputs: expected shape (4, 2)",
         body=control_with("past_outputs", nested(500).decode())),
    Case("deep-json-v2-data", "POST", f"/v2/models/{a}/infer", 422, "past_outputs.data: expected numbers",
         body={"inputs": [{"name": "past_outputs", "datatype": "FP32", "shape": [1, P, 2],
                           "data": json.loads(nested(200))}]}),
    Case("malformed-json", "POST", "/v1/control", 400, "malformed JSON", body=b'{"past_outputs": [[1,'),
    Case("json-array-not-object", "POST", "/v1/control", 400, "expected a JSON object, got an array", body=b"[]"),
    Case("empty-body", "POST", "/v1/control", 400, "malformed JSON", body=b""),
    Case("invalid-utf8", "POST", "/v1/control", 400, "malformed JSON", body=b'{"model": "\xff\xfe"}'),
    # numbers
    Case("string-for-number", "POST", "/v1/control", 422, "past_outputs[0][1]: expected a number, got a string",
         body=body_for(past_outputs=[[21.0, "21.5"]] + [[21.0, 21.0]] * (P - 1))),
    Case("null-for-number", "POST", "/v1/control", 422, "output_lower[0][0]: expected a number, got null",
         body=body_for(output_lower=[[None, 20.0]] + [[20.0, 20.0]] * (N - 1))),
    Case("object-for-matrix", "POST", "/v1/control", 422, "disturbance_forecast: expected shape (8, 1), got an object",
         body=body_for(disturbance_forecast={"0": [1.0]})),
    Case("string-for-matrix", "POST", "/v1/control", 422, "past_outputs: expected shape (4, 2), got a string",
         body=body_for(past_outputs="21")),
    Case("number-for-model", "POST", "/v1/control", 422, "model: expected a string, got a number",
         body=body_for(model=1)),
    Case("1e308", "POST", "/v1/control", 422,
         "past_outputs[0][0]: expected a number within float32's range (|x| <= 3.4e38), got 1e+308",
         body=body_for(past_outputs=[[1e308, 21.0]] + [[21.0, 21.0]] * (P - 1))),
    Case("-1e308-bound", "POST", "/v1/control", 422,
         "input_lower[0][0]: expected a number within float32's range (|x| <= 3.4e38), got -1e+308",
         body=body_for(input_lower=[[-1e308, 0.0]] + [[0.0, 0.0]] * (N - 1))),
    Case("3.5e38-over-float32", "POST", "/v1/control", 422,
         "disturbance_forecast[2][0]: expected a number within float32's range",
         body=body_for(disturbance_forecast=[[0.0]] * 2 + [[3.5e38]] + [[0.0]] * (N - 3))),
    Case("1e400-literal", "POST", "/v1/control", 400, "is beyond float64's range (|x| <= 1.8e308); expected finite",
         body=control_with("past_outputs", "[[1e400]]")),
    Case("NaN-literal", "POST", "/v1/control", 400, "malformed JSON",
         body=control_with("past_outputs", "[[NaN, 21.0]]")),
    Case("Infinity-literal", "POST", "/v1/control", 400, "malformed JSON",
         body=control_with("past_outputs", "[[Infinity, 21.0]]")),
    Case("1e308-v2-fp64", "POST", f"/v2/models/{a}/infer", 422,
         "past_outputs[0][0]: expected a number within float32's range (|x| <= 3.4e38), got 1e+308",
         body={"inputs": [
             {"name": "past_outputs", "datatype": "FP64", "shape": [1, P, 2], "data": [1e308] + [21.0] * (2 * P - 1)},
             {"name": "output_lower", "datatype": "FP32", "shape": [1, N, 2], "data": [20.0] * (2 * N)},
             {"name": "output_upper", "datatype": "FP32", "shape": [1, N, 2], "data": [23.0] * (2 * N)},
             {"name": "disturbance_forecast", "datatype": "FP32", "shape": [1, N, 1], "data": [0.0] * N}]}),
    Case("-0.0-everywhere", "POST", "/v1/control", 200, "",
         body=body_for(past_outputs=[[-0.0, -0.0]] * P, output_lower=[[-0.0, -0.0]] * N,
                       output_upper=[[-0.0, -0.0]] * N, input_lower=[[-0.0, -0.0]] * N,
                       input_upper=[[-0.0, -0.0]] * N, disturbance_forecast=[[-0.0]] * N)),
    Case("1e30-past-outputs-clipped", "POST", "/v1/control", 200, "",
         body=body_for(past_outputs=[[1e30, -1e30]] * P)),
    Case("int-2**64-1", "POST", "/v1/control", 200, "",
         body=control_with("disturbance_forecast", "[[18446744073709551615]" + ",[0]" * (N - 1) + "]")),
    Case("lower-above-upper", "POST", "/v1/control", 422,
         "output_lower[3][1] = 24 is above output_upper[3][1] = 23; expected lower <= upper",
         body=body_for(output_lower=[[20.0, 20.0]] * 3 + [[20.0, 24.0]] + [[20.0, 20.0]] * (N - 4))),
    Case("bounds-outside-physical", "POST", "/v1/control", 422, "does not meet the model's physical limits [0, 1]",
         body=body_for(input_lower=[[2.0, 0.0]] * N, input_upper=[[3.0, 1.0]] * N)),
    # empty and missing
    Case("empty-object-two-models", "POST", "/v1/control", 422, "model: required when several models are loaded",
         body={}),
    Case("only-model", "POST", "/v1/control", 422, "past_outputs: required, expected shape (4, 2), got nothing",
         body={"model": "house_a"}),
    Case("empty-arrays", "POST", "/v1/control", 422, "past_outputs: expected shape (4, 2), got (0,)",
         body=body_for(past_outputs=[], output_lower=[], output_upper=[], disturbance_forecast=[])),
    Case("empty-rows", "POST", "/v1/control", 422, "past_outputs: expected shape (4, 2), got (4, 0)",
         body=body_for(past_outputs=[[]] * P)),
    Case("ragged-rows", "POST", "/v1/control", 422, "got a ragged list of 4 rows (row 2: 3 entries)",
         body=body_for(past_outputs=[[21.0, 21.0]] * 2 + [[21.0, 21.0, 21.0], [21.0, 21.0]])),
    Case("empty-batch", "POST", "/v1/control/batch", 422, "requests: expected a list of 1 to 1024",
         body={"requests": []}),
    Case("v2-empty-inputs", "POST", f"/v2/models/{a}/infer", 422, "inputs: expected a list of tensors",
         body={"inputs": []}),
    Case("unknown-field", "POST", "/v1/control", 422, "horizon: unknown field", body=body_for(horizon=99)),
    Case("request-id-too-long", "POST", "/v1/control", 422, "request_id: expected at most 128 characters, got 129",
         body=body_for(request_id="x" * 129)),
    # model names
    Case("unknown-model", "POST", "/v1/control", 404, "model 'house_c' is not loaded",
         body=body_for(a, model="house_c")),
    Case("model-omitted-two-loaded", "POST", "/v1/control", 422, "model: required when several models are loaded",
         body=body_for(None)),
    Case("model-empty-string", "POST", "/v1/control", 404, "model '' is not loaded", body=body_for(a, model="")),
    Case("model-file-name", "POST", "/v1/control", 404, "model 'house_a.onnx' is not loaded",
         body=body_for(a, model="house_a.onnx")),
    Case("model-dotdot", "POST", "/v1/control", 404, "model '../house_a' is not loaded",
         body=body_for(a, model="../house_a")),
    Case("model-dotdot-encoded", "POST", "/v1/control", 404, "model '..%2fhouse_a' is not loaded",
         body=body_for(a, model="..%2fhouse_a")),
    Case("model-absolute", "POST", "/v1/control", 404, "model '/etc/passwd' is not loaded",
         body=body_for(a, model="/etc/passwd")),
    Case("model-nul-byte", "POST", "/v1/control", 404, "is not loaded", body=body_for(a, model="house_a\x00")),
    Case("model-name-300-chars", "POST", "/v1/control", 422, "model: expected at most 256 characters, got 300",
         body=body_for(a, model="m" * 300)),
    Case("path-dotdot-info", "GET", "/v1/models/..%2Fhouse_a", 404, ""),
    Case("path-dotdot-reload", "POST", "/v1/models/..%2F..%2Fetc%2Fpasswd/reload", 404, ""),
    Case("path-dot-dot-reload", "POST", "/v1/models/%2e%2e/reload", 404, "model '..': no file"),
    Case("path-file-name-reload", "POST", "/v1/models/house_a.onnx/reload", 404, "model 'house_a.onnx': no file"),
    Case("path-nul-reload", "POST", "/v1/models/house_a%00/reload", 404, ""),
    Case("path-backslash-reload", "POST", "/v1/models/..%5Chouse_a/reload", 404, "no file"),
    Case("path-dotdot-v2-infer", "POST", "/v2/models/..%2Fhouse_a/infer", 404, "", body={"inputs": []}),
    Case("path-unknown-v2-infer", "POST", "/v2/models/house_c/infer", 404, "model 'house_c' is not loaded",
         body={"inputs": []}),
    # keys
    Case("no-key-control", "POST", "/v1/control", 401, "missing X-API-Key header", key=None, body=body_for()),
    Case("no-key-models", "GET", "/v1/models", 401, "missing X-API-Key header", key=None),
    Case("no-key-reload", "POST", f"/v1/models/{a}/reload", 401, "missing X-API-Key header", key=None),
    Case("no-key-v2-infer", "POST", f"/v2/models/{a}/infer", 401, "missing X-API-Key header", key=None,
         body={"inputs": []}),
    Case("no-key-v2-metadata", "GET", f"/v2/models/{a}", 401, "missing X-API-Key header", key=None),
    Case("empty-key", "POST", "/v1/control", 401, "missing X-API-Key header", key="", body=body_for()),
    Case("wrong-key", "POST", "/v1/control", 401, "unknown X-API-Key", key="not-a-key-0123456789", body=body_for()),
    Case("key-prefix", "POST", "/v1/control", 401, "unknown X-API-Key", key=KEYS["ops"][:-1], body=body_for()),
    Case("key-with-space", "POST", "/v1/control", 401, "unknown X-API-Key", key=KEYS["ops"] + " x", body=body_for()),
    Case("bearer-not-key", "POST", "/v1/control", 401, "missing X-API-Key header", key=None, body=body_for(),
         headers={"Authorization": f"Bearer {KEYS['ops']}"}),
    Case("key-for-other-model", "POST", "/v1/control", 403, "API key 'bms-a' may not use model 'house_b'",
         key="bms-a", body=body_for(b)),
    Case("key-for-other-model-batch", "POST", "/v1/control/batch", 403, "may not use model 'house_b'", key="bms-a",
         body={"requests": [body_for(a), body_for(b)]}),
    Case("key-for-other-model-info", "GET", f"/v1/models/{b}", 403, "may not use model 'house_b'", key="bms-a"),
    Case("key-for-other-model-v2", "POST", f"/v2/models/{b}/infer", 403, "may not use model 'house_b'", key="bms-a",
         body={"inputs": []}),
    Case("key-for-other-model-v2-meta", "GET", f"/v2/models/{b}", 403, "may not use model 'house_b'", key="bms-a"),
    Case("key-for-other-model-v2-ready", "GET", f"/v2/models/{b}/ready", 403, "may not use model 'house_b'",
         key="bms-a"),
    Case("non-admin-reload", "POST", f"/v1/models/{a}/reload", 403, "'bms-a' is not an admin key", key="bms-a"),
    Case("admin-reload-other-model", "POST", f"/v1/models/{b}/reload", 403,
         "API key 'admin-a' may not use model 'house_b'", key="admin-a"),
    Case("unknown-model-hides-others", "POST", "/v1/control", 404, "expected one of ['house_a']", key="bms-a",
         body=body_for(a, model="house_c")),
    Case("own-model-allowed", "POST", "/v1/control", 200, "", key="bms-a", body=body_for(a)),
    Case("own-model-header-lowercase", "POST", "/v1/control", 200, "", key=None, body=body_for(a),
         headers={"x-api-key": KEYS["bms-a"]}),
    Case("admin-reload-own-model", "POST", f"/v1/models/{a}/reload", 200, "", key="admin-a"),
    Case("health-needs-no-key", "GET", "/healthz", 200, "", key=None),
]


def send(client: httpx.Client, case: Case) -> httpx.Response:
    """Send ``case`` through ``client``."""
    headers = dict(case.headers)
    if case.key is not None:
        headers["X-API-Key"] = KEYS.get(case.key, case.key)
    if isinstance(case.body, dict):
        content = json.dumps(case.body).encode()
        headers.setdefault("Content-Type", "application/json")
    else:
        content = case.body
    return client.request(case.method, case.path, content=content, headers=headers)


def serve_hostile(model_dir: Path) -> Any:
    """The app with both models and the three keys, in-process."""
    for name, (ny, nu, nd) in DIMS.items():
        write_policy_onnx(model_dir / f"{name}.onnx", ny=ny, nu=nu, nd=nd, past_window=P, horizon=N, gain=2.0,
                          seed=len(name))
    return serve_in_process(create_app(Settings(model_dir=model_dir, api_keys=KEYS_JSON, access_log=False)))


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    with serve_hostile(tmp_path_factory.mktemp("models")) as http:
        yield http


def error_text(response: httpx.Response) -> str:
    """The error message of a v1 (``detail``) or v2 (``error``) answer."""
    body = response.json()
    return str(body.get("detail", body.get("error", "")))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_request_gets_its_status_and_message(client: httpx.Client, case: Case) -> None:
    response = send(client, case)
    assert response.status_code == case.status, (response.status_code, response.text[:500])
    if case.status >= 400:
        assert case.detail in error_text(response), response.text[:500]
        assert error_text(response) != "internal error"
    if case.status == 200 and case.path == "/v1/control":
        body = case.body if isinstance(case.body, dict) else json.loads(case.body or b"{}")
        # float32 text on the wire; inside the bounds as sent (float64), see docs/reliability.md
        controls = np.asarray(response.json()["controls"], dtype=np.float32).astype(np.float64)
        assert controls.shape == (N, DIMS[body["model"]][1]) and np.isfinite(controls).all()
        lower = np.maximum(np.asarray(body["input_lower"], np.float64), 0.0)
        upper = np.minimum(np.asarray(body["input_upper"], np.float64), 1.0)
        assert np.all(controls >= lower) and np.all(controls <= upper)


def test_the_table_covers_every_kind_of_case() -> None:
    ids = {c.id for c in CASES}
    assert len(ids) == len(CASES)  # unique ids
    statuses = {c.status for c in CASES}
    assert statuses == {200, 400, 401, 403, 404, 413, 422}
    assert sum(c.status in (401, 403) for c in CASES) >= 15


def test_after_the_whole_table_the_service_still_serves_and_counted_no_5xx(tmp_path: Path) -> None:
    with serve_hostile(tmp_path) as http:
        statuses = [send(http, case).status_code for case in CASES]
        after = http.post("/v1/control", json=body_for(a), headers={"X-API-Key": KEYS["bms-a"]})
        metrics = http.get("/metrics").text
    assert statuses == [c.status for c in CASES]
    assert after.status_code == 200 and np.isfinite(after.json()["controls"]).all()
    errors = [line for line in metrics.splitlines() if line.startswith("dpc_http_errors_total{")]
    assert errors and not [line for line in errors if 'status="5' in line]
    counted = sum(float(line.rsplit(" ", 1)[1]) for line in errors)
    assert counted == sum(c.status >= 400 for c in CASES)


def test_models_list_shows_only_the_keys_models(client: httpx.Client) -> None:
    listed = client.get("/v1/models", headers={"X-API-Key": KEYS["bms-a"]})
    everything = client.get("/v1/models", headers={"X-API-Key": KEYS["ops"]})
    assert [m["name"] for m in listed.json()["models"]] == ["house_a"]
    assert [m["name"] for m in everything.json()["models"]] == ["house_a", "house_b"]
