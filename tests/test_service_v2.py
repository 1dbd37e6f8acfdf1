"""The Open Inference Protocol (KServe V2) routes: metadata, readiness, infer equal to v1, errors as {"error"}."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import orjson
import pytest

from service.main import create_app
from service.model_contract import INPUT_TENSORS
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import binary_infer_body, random_request, write_policy_onnx

NY, NU, ND, P, N = 3, 2, 2, 6, 10


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    model_dir = tmp_path_factory.mktemp("v2")
    write_policy_onnx(model_dir / "policy.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, gain=2.0,
                      model_version="7")
    with serve_in_process(create_app(Settings(model_dir=model_dir))) as served:
        yield served


def _bodies(count: int) -> list[dict]:
    return [random_request(ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, seed=s) for s in range(count)]


SENT = tuple(name for name in INPUT_TENSORS if name != "previous_controls")
"""The tensors of a request from ``random_request`` (no previous answer)."""


def _infer_body(bodies: list[dict], *, flat: bool = True, names: tuple[str, ...] = SENT) -> dict:
    inputs = []
    for name in names:
        array = np.asarray([b[name] for b in bodies], dtype=np.float32)
        data = array.ravel().tolist() if flat else array.tolist()
        inputs.append({"name": name, "datatype": "FP32", "shape": list(array.shape), "data": data})
    return {"id": "req-1", "inputs": inputs, "outputs": [{"name": "controls"}]}


def test_server_and_model_metadata(client: httpx.Client) -> None:
    assert client.get("/v2").json() == {"name": "dpc-service", "version": "0.1.0",
                                        "extensions": ["binary_tensor_data", "model_configuration", "statistics"]}
    assert client.get("/v2/health/live").json() == {"live": True}
    assert client.get("/v2/health/ready").json() == {"ready": True}
    meta = client.get("/v2/models/policy").json()
    assert (meta["name"], meta["versions"], meta["platform"]) == ("policy", ["7"], "onnxruntime_onnx")
    assert [(t["name"], t["shape"], t["optional"]) for t in meta["inputs"]] == [
        ("past_outputs", [-1, P, NY], False), ("past_inputs", [-1, P, NU], True),
        ("past_disturbances", [-1, P, ND], True), ("output_lower", [-1, N, NY], False),
        ("output_upper", [-1, N, NY], False), ("input_lower", [-1, N, NU], True), ("input_upper", [-1, N, NU], True),
        ("disturbance_forecast", [-1, N, ND], False), ("previous_controls", [-1, N, NU], True)]
    assert meta["outputs"] == [{"name": "controls", "datatype": "FP32", "shape": [-1, N, NU], "optional": False}]


def test_model_readiness_is_200_or_4xx(client: httpx.Client) -> None:
    assert client.get("/v2/models/policy/ready").status_code == 200
    missing = client.get("/v2/models/nope/ready")
    assert (missing.status_code, missing.json()) == (400, {"ready": False})


@pytest.mark.parametrize("flat", [True, False], ids=["flat-data", "nested-data"])
def test_infer_equals_the_v1_batch_route(client: httpx.Client, flat: bool) -> None:
    bodies = _bodies(3)
    answer = client.post("/v2/models/policy/infer", json=_infer_body(bodies, flat=flat)).json()
    v1 = client.post("/v1/control/batch", json={"requests": bodies}).json()["responses"]
    (output,) = answer["outputs"]
    assert (answer["model_name"], answer["model_version"], answer["id"]) == ("policy", "7", "req-1")
    assert (output["name"], output["datatype"], output["shape"]) == ("controls", "FP32", [3, N, NU])
    controls = np.asarray(output["data"]).reshape(output["shape"])
    np.testing.assert_allclose(controls, [r["controls"] for r in v1], atol=1e-6)
    assert answer["parameters"]["clipped"] == sum(r["clipped"] for r in v1) > 0
    assert answer["parameters"]["fallback_rows"] == []


def test_infer_without_input_bounds_uses_the_physical_limits(client: httpx.Client) -> None:
    bodies = _bodies(2)
    names = tuple(n for n in SENT if n not in ("input_lower", "input_upper"))
    output = client.post("/v2/models/policy/infer", json=_infer_body(bodies, names=names)).json()["outputs"][0]
    controls = np.asarray(output["data"])
    assert controls.min() >= 0.0 and controls.max() <= 1.0 and {0.0, 1.0} <= set(controls.tolist())


def test_infer_without_the_past_inputs_and_disturbances_equals_v1_without_them(client: httpx.Client) -> None:
    """Left out, they get the documented defaults, as on /v1; sent, they reach the graph (another answer)."""
    bodies = _bodies(2)
    names = tuple(n for n in SENT if n not in ("past_inputs", "past_disturbances"))
    output = client.post("/v2/models/policy/infer", json=_infer_body(bodies, names=names)).json()["outputs"][0]
    without = [{k: v for k, v in b.items() if k not in ("past_inputs", "past_disturbances")} for b in bodies]
    v1 = client.post("/v1/control/batch", json={"requests": without}).json()["responses"]
    controls = np.asarray(output["data"]).reshape(2, N, NU)
    np.testing.assert_allclose(controls, [r["controls"] for r in v1], atol=1e-6)
    full = client.post("/v2/models/policy/infer", json=_infer_body(bodies)).json()["outputs"][0]
    assert np.abs(np.asarray(full["data"]).reshape(2, N, NU) - controls).max() > 1e-3


def _with(body: dict, index: int | str, **changes: object) -> dict:
    """``body`` with the changes to its tensor ``index`` (a position, or the tensor's name)."""
    if isinstance(index, str):
        index = INPUT_TENSORS.index(index)
    body["inputs"][index] = {**body["inputs"][index], **changes}
    return body


V2_ERRORS = [
    ("wrong-shape", lambda b: _with(b, 0, shape=[1, P + 1, NY]),
     f"past_outputs.shape: expected [B, {P}, {NY}] with B >= 1, got [1, {P + 1}, {NY}]"),
    ("too-few-values", lambda b: _with(b, "output_lower", data=[20.0] * 5),
     f"output_lower.data: expected {N * NY} values for shape [1, {N}, {NY}], got 5"),
    ("datatype", lambda b: _with(b, 0, datatype="INT8"), "past_outputs.datatype: expected one of ['FP32', 'FP64']"),
    ("unknown-tensor", lambda b: _with(b, 0, name="weather"), "inputs[0].name: expected one of ['past_outputs'"),
    ("strings", lambda b: _with(b, "disturbance_forecast", data=["x"] * (N * ND)),
     "disturbance_forecast.data: expected numbers, got strings"),
    ("missing", lambda b: {**b, "inputs": b["inputs"][1:]}, "inputs: missing tensors ['past_outputs']"),
    ("batch-mismatch", lambda b: _with(b, "disturbance_forecast", shape=[2, N, ND], data=[0.0] * (2 * N * ND)),
     "inputs: expected one batch size B for every tensor"),
    ("bad-output", lambda b: {**b, "outputs": [{"name": "u"}]}, "outputs: the only output is 'controls'"),
    ("lower-above-upper", lambda b: _with(b, "output_lower", data=[30.0] * (N * NY)),
     "batch row 0: output_lower[0][0] = 30 is above output_upper[0][0] = 23; expected lower <= upper"),
    ("past-inputs-shape", lambda b: _with(b, "past_inputs", shape=[1, P, NU + 1]),
     f"past_inputs.shape: expected [B, {P}, {NU}] with B >= 1, got [1, {P}, {NU + 1}]"),
    ("past-disturbances-shape", lambda b: _with(b, "past_disturbances", shape=[1, P - 1, ND]),
     f"past_disturbances.shape: expected [B, {P}, {ND}] with B >= 1, got [1, {P - 1}, {ND}]"),
    ("past-inputs-values", lambda b: _with(b, "past_inputs", data=[0.5] * (P * NU - 1)),
     f"past_inputs.data: expected {P * NU} values for shape [1, {P}, {NU}], got {P * NU - 1}"),
    ("past-disturbances-strings", lambda b: _with(b, "past_disturbances", data=["x"] * (P * ND)),
     "past_disturbances.data: expected numbers, got strings"),
    ("past-inputs-too-big", lambda b: _with(b, "past_inputs", datatype="FP64", data=[1e39] * (P * NU)),
     "batch row 0: past_inputs[0][0]: expected a number within float32's range (|x| <= 3.4e38), got 1e+39"),
    ("missing-with-optional", lambda b: {**b, "inputs": [t for t in b["inputs"] if t["name"] != "output_upper"]},
     "inputs: missing tensors ['output_upper']; expected ['past_outputs', 'past_inputs', 'past_disturbances', "
     "'output_lower', 'output_upper', 'input_lower', 'input_upper', 'disturbance_forecast', 'previous_controls'] "
     "(past_inputs/past_disturbances/input_lower/input_upper/previous_controls optional)"),
]


@pytest.mark.parametrize(("edit", "message"), [c[1:] for c in V2_ERRORS], ids=[c[0] for c in V2_ERRORS])
def test_infer_errors_use_the_protocol_error_object(client: httpx.Client, edit, message: str) -> None:
    response = client.post("/v2/models/policy/infer", json=edit(_infer_body(_bodies(1))))
    assert response.status_code == 422
    assert set(response.json()) == {"error"} and response.json()["error"].startswith(message), response.json()


def test_infer_on_an_unknown_model_is_a_404(client: httpx.Client) -> None:
    response = client.post("/v2/models/nope/infer", json=_infer_body(_bodies(1)))
    assert response.status_code == 404
    assert response.json() == {"error": "model 'nope' is not loaded; expected one of ['policy']"}


def test_binary_tensor_extension_both_ways_equals_json(client: httpx.Client) -> None:
    bodies = _bodies(4)
    content, headers = binary_infer_body(bodies)
    response = client.post("/v2/models/policy/infer", content=content, headers=headers)
    assert response.status_code == 200, response.text[:300]
    size = int(response.headers["inference-header-content-length"])
    head = orjson.loads(response.content[:size])
    (output,) = head["outputs"]
    assert output["shape"] == [4, N, NU] and output["parameters"] == {"binary_data_size": 4 * N * NU * 4}
    controls = np.frombuffer(response.content[size:], dtype="<f4").reshape(output["shape"])
    json_answer = client.post("/v2/models/policy/infer", json=_infer_body(bodies)).json()["outputs"][0]
    np.testing.assert_allclose(controls, np.asarray(json_answer["data"]).reshape(4, N, NU), atol=1e-7)
    text, text_headers = binary_infer_body(bodies, binary_output=False)
    as_json = client.post("/v2/models/policy/infer", content=text, headers=text_headers).json()["outputs"][0]
    np.testing.assert_allclose(as_json["data"], controls.ravel(), atol=1e-7)


def test_binary_tensor_extension_errors(client: httpx.Client) -> None:
    content, headers = binary_infer_body(_bodies(1))
    short = client.post("/v2/models/policy/infer", content=content[:-4], headers=headers)
    assert short.status_code == 422
    before = P * NY + P * NU + P * ND + N * NY * 2 + N * NU * 2  # the tensors before the forecast, in order
    offset, total = before * 4, (before + N * ND) * 4 - 4
    assert short.json()["error"] == (f"disturbance_forecast.parameters.binary_data_size: {N * ND * 4} bytes from "
                                     f"byte {offset} of the binary data, which holds only {total} (expected the "
                                     "tensors' bytes after the JSON part, in the order of inputs)")
    extra = client.post("/v2/models/policy/infer", content=content + b"\0" * 8, headers=headers)
    assert extra.status_code == 422 and extra.json()["error"].startswith("binary data: the tensors' binary_data_")
    bad_header = client.post("/v2/models/policy/infer", content=content,
                             headers={**headers, "Inference-Header-Content-Length": str(len(content) + 1)})
    assert bad_header.status_code == 400
    assert bad_header.json()["error"].startswith("Inference-Header-Content-Length: expected the byte size")
    size = int(headers["Inference-Header-Content-Length"])
    no_header = client.post("/v2/models/policy/infer", content=content[:size])
    assert no_header.status_code == 422
    assert no_header.json()["error"] == ("past_outputs.parameters.binary_data_size: given, but the request has no "
                                         "Inference-Header-Content-Length header")


def _binary_with_size(content: bytes, headers: dict[str, str], size: object) -> tuple[bytes, dict[str, str]]:
    """The binary body with the first tensor's binary_data_size replaced by ``size`` (the header length updated)."""
    split = int(headers["Inference-Header-Content-Length"])
    head = orjson.loads(content[:split])
    head["inputs"][0]["parameters"]["binary_data_size"] = size
    json_part = orjson.dumps(head)
    return json_part + content[split:], {**headers, "Inference-Header-Content-Length": str(len(json_part))}


@pytest.mark.parametrize("size", [float(P * NY * 4), True], ids=["float", "boolean"])
def test_a_binary_data_size_that_is_not_an_integer_is_a_422(client: httpx.Client, size: object) -> None:
    body, headers = _binary_with_size(*binary_infer_body(_bodies(1)), size)
    response = client.post("/v2/models/policy/infer", content=body, headers=headers)
    assert response.status_code == 422
    assert response.json()["error"] == (f"past_outputs.parameters.binary_data_size: expected the integer "
                                        f"{P * NY * 4} (bytes of FP32 [1, {P}, {NY}]), got {size!r}")


@pytest.mark.parametrize("length", ["\u00b2", "1\u00b9", "-1", " 12"], ids=["superscript", "digit-superscript",
                                                                            "negative", "space"])
def test_a_header_length_that_is_not_ascii_digits_is_a_400(client: httpx.Client, length: str) -> None:
    content, _ = binary_infer_body(_bodies(1))
    response = client.post("/v2/models/policy/infer", content=content,
                           headers={"Inference-Header-Content-Length": length.encode("latin-1")})
    assert response.status_code == 400
    assert response.json()["error"] == ("Inference-Header-Content-Length: expected the byte size of the JSON part, "
                                        f"at most {len(content)}, got {length!r}")


def test_booleans_among_numbers_in_json_data_are_refused(client: httpx.Client) -> None:
    body = _infer_body(_bodies(1))
    data = list(body["inputs"][0]["data"])
    data[0] = True
    response = client.post("/v2/models/policy/infer", json=_with(body, 0, data=data))
    assert response.status_code == 422
    assert response.json()["error"] == "past_outputs.data: expected numbers, got booleans"


def test_parameters_that_are_not_an_object_are_ignored(client: httpx.Client) -> None:
    body = _infer_body(_bodies(1))
    plain = client.post("/v2/models/policy/infer", json=body).json()["outputs"]
    odd = {**_with(body, 0, parameters="binary"), "parameters": [1], "outputs": [{"name": "controls", "parameters": 2}]}
    answer = client.post("/v2/models/policy/infer", json=odd)
    assert answer.status_code == 200 and answer.json()["outputs"] == plain


def test_the_versioned_routes_answer_for_the_served_version_only(client: httpx.Client) -> None:
    body = _infer_body(_bodies(2))
    assert client.get("/v2/models/policy/versions/7").json() == client.get("/v2/models/policy").json()
    assert client.get("/v2/models/policy/versions/7/ready").status_code == 200
    versioned = client.post("/v2/models/policy/versions/7/infer", json=body).json()
    assert versioned["outputs"] == client.post("/v2/models/policy/infer", json=body).json()["outputs"]
    wrong = "model 'policy' is served at version '7', not '8'"
    assert client.get("/v2/models/policy/versions/8").status_code == 404
    assert client.get("/v2/models/policy/versions/8").json() == {"error": wrong}
    infer_wrong = client.post("/v2/models/policy/versions/8/infer", json=body)
    assert (infer_wrong.status_code, infer_wrong.json()) == (404, {"error": wrong})
    not_ready = client.get("/v2/models/policy/versions/8/ready")
    assert (not_ready.status_code, not_ready.json()) == (400, {"ready": False})


def test_the_body_may_name_the_route_s_model_and_version(client: httpx.Client) -> None:
    body = _infer_body(_bodies(2))
    plain = client.post("/v2/models/policy/infer", json=body).json()["outputs"]
    for extra in ({"model_name": "policy"}, {"model_name": "policy", "model_version": "7"}, {"model_version": "7"}):
        named = client.post("/v2/models/policy/infer", json={**body, **extra})
        assert named.status_code == 200 and named.json()["outputs"] == plain, extra
    versioned = client.post("/v2/models/policy/versions/7/infer", json={**body, "model_name": "policy"})
    assert versioned.json()["outputs"] == plain


NAMING_ERRORS = [
    ("other-model", {"model_name": "house"}, 400, "model_name: expected 'policy', the model of the route, got 'house'"),
    ("other-version", {"model_version": "8"}, 400,
     "model_version: expected '7', the version model 'policy' is served at, got '8'"),
    ("version-as-number", {"model_version": 7}, 422, "model_version: expected a string, got a number"),
    ("unknown-field", {"model": "policy"}, 422,
     "model: unknown field; expected only ['id', 'inputs', 'model_name', 'model_version', 'outputs', 'parameters']"),
]


@pytest.mark.parametrize(("extra", "status", "message"), [c[1:] for c in NAMING_ERRORS],
                         ids=[c[0] for c in NAMING_ERRORS])
def test_a_body_that_names_another_model_is_refused(client: httpx.Client, extra: dict, status: int,
                                                    message: str) -> None:
    response = client.post("/v2/models/policy/infer", json={**_infer_body(_bodies(1)), **extra})
    assert (response.status_code, response.json()) == (status, {"error": message})


def test_every_v2_error_uses_the_protocol_error_object(client: httpx.Client) -> None:
    unknown = client.get("/v2/models/policy/nothing")
    assert (unknown.status_code, unknown.json()) == (404, {"error": "GET /v2/models/policy/nothing: no such route; "
                                                                    "the Open Inference Protocol routes of this "
                                                                    "server are listed at /docs"})
    method = client.delete("/v2/models/policy/infer")
    assert (method.status_code, method.json()) == (405, {"error": "DELETE /v2/models/policy/infer: method not "
                                                                  "allowed; expected POST"})
    assert method.headers["allow"] == "POST"
    assert client.get("/v1/nothing").json() == {"detail": "Not Found"}  # v1 keeps FastAPI's shape


def test_the_model_configuration_follows_the_metadata_and_the_batch_limit(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, model_version="7")
    with serve_in_process(create_app(Settings(model_dir=tmp_path, max_batch=2))) as limited:
        config = limited.get("/v2/models/policy/config").json()
        assert (config["max_batch_size"], config["platform"]) == (2, "onnxruntime_onnx")
        assert {t["name"]: (t["dims"], t["optional"]) for t in config["input"]} == {
            "past_outputs": ([P, NY], False), "past_inputs": ([P, NU], True), "past_disturbances": ([P, ND], True),
            "output_lower": ([N, NY], False), "output_upper": ([N, NY], False),
            "input_lower": ([N, NU], True), "input_upper": ([N, NU], True), "disturbance_forecast": ([N, ND], False),
            "previous_controls": ([N, NU], True)}
        assert limited.post("/v2/models/policy/infer", json=_infer_body(_bodies(2))).status_code == 200
        over = limited.post("/v2/models/policy/infer", json=_infer_body(_bodies(3)))
        assert (over.status_code, over.json()) == (422, {"error": "inputs: batch size B = 3 is over the most this "
                                                                  "service takes in one call, 2 (max_batch_size in "
                                                                  "GET /v2/models/policy/config)"})
        assert limited.get("/v2/models/policy/versions/8/config").json() == {
            "error": "model 'policy' is served at version '7', not '8'"}


def test_index_and_statistics_show_only_the_key_s_models(tmp_path: Path) -> None:
    for name in ("house_a", "house_b"):
        write_policy_onnx(tmp_path / f"{name}.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N)
    (tmp_path / "house_c.onnx").write_bytes(b"broken")
    keys = ('{"keys": [{"name": "a", "key": "key-house-a", "models": ["house_a", "house_c"]}, '
            '{"name": "ops", "key": "key-ops-all", "models": ["*"]}]}')
    with serve_in_process(create_app(Settings(model_dir=tmp_path, api_keys=keys))) as keyed:
        a, ops = {"X-API-Key": "key-house-a"}, {"X-API-Key": "key-ops-all"}
        index = keyed.post("/v2/repository/index", headers=a).json()
        assert [(m["name"], m["state"]) for m in index] == [("house_a", "READY"), ("house_c", "UNAVAILABLE")]
        assert keyed.post("/v2/repository/index", headers=a, json={"ready": True}).json() == [
            {"name": "house_a", "version": "test-1", "state": "READY"}]
        assert [m["name"] for m in keyed.post("/v2/repository/index", headers=ops).json()] == [
            "house_a", "house_b", "house_c"]
        assert [m["name"] for m in keyed.get("/v2/models/stats", headers=a).json()["model_stats"]] == ["house_a"]
        hidden = keyed.get("/v2/models/house_b/stats", headers=a)
        assert (hidden.status_code, hidden.json()) == (403, {"error": "API key 'a' may not use model 'house_b'; it may "
                                                                      "use ['house_a', 'house_c']"})
        bad = keyed.post("/v2/repository/index", headers=a, json={"ready": "yes"})
        assert (bad.status_code, bad.json()) == (422, {"error": "ready: expected true or false, got a string"})
        unauthenticated = keyed.post("/v2/repository/index")
        assert unauthenticated.status_code == 401 and set(unauthenticated.json()) == {"error"}


def test_statistics_count_requests_executions_and_rows(client: httpx.Client) -> None:
    def stats() -> dict:
        (model,) = client.get("/v2/models/policy/stats").json()["model_stats"]
        return model

    before = stats()
    assert client.post("/v2/models/policy/infer", json=_infer_body(_bodies(3))).status_code == 200
    assert client.post("/v1/control", json=_bodies(1)[0]).status_code == 200
    bad = client.post("/v2/models/policy/infer", json={**_infer_body(_bodies(1)), "model_name": "house"})
    assert bad.status_code == 400
    after = stats()
    assert after["inference_count"] - before["inference_count"] == 4
    assert after["execution_count"] - before["execution_count"] == 2
    gained = {kind: after["inference_stats"][kind]["count"] - before["inference_stats"][kind]["count"]
              for kind in ("success", "fail", "compute_infer", "queue")}
    assert gained == {"success": 2, "fail": 1, "compute_infer": 2, "queue": 0}
    sizes = {b["batch_size"]: b["compute_infer"]["count"] for b in after["batch_stats"]}
    old_sizes = {b["batch_size"]: b["compute_infer"]["count"] for b in before["batch_stats"]}
    assert sizes.get(3, 0) - old_sizes.get(3, 0) == 1 and sizes.get(1, 0) - old_sizes.get(1, 0) == 1
    assert client.get("/v2/models/stats").json()["model_stats"] == [after]


def test_infer_fallback_is_counted_and_logged_as_on_v1(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=2, nd=1, kind="nan_if_negative_past")
    body = random_request(ny=2, nu=2, nd=1)
    body["past_outputs"][0][0] = -1.0  # poisons this request's network output
    with caplog.at_level("WARNING"), serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        answer = client.post("/v2/models/policy/infer", json=_infer_body([body]))
        metrics = client.get("/metrics").text
    assert answer.status_code == 200
    assert answer.json()["parameters"]["fallback_rows"] == [0]
    assert 'dpc_fallback_trajectories_total{model="policy"} 1' in metrics
    assert [(r.levelname, r.getMessage()) for r in caplog.records if r.name == "service.control"] == [
        ("WARNING", "network output not finite: answered with the fallback")]


@pytest.mark.parametrize(("shape", "got"), [(None, "nothing"), ([1, True, 3], "[1, true, 3]"), ("x", '"x"')],
                         ids=["absent", "boolean", "string"])
def test_a_bad_shape_is_named_in_json_spelling(client: httpx.Client, shape: object, got: str) -> None:
    body = _infer_body(_bodies(1))
    body["inputs"][0]["shape"] = shape
    answer = client.post("/v2/models/policy/infer", json=body)
    assert answer.status_code == 422
    assert answer.json()["error"] == f"past_outputs.shape: expected [B, {P}, {NY}] with B >= 1, got {got}"


def test_a_missing_tensor_name_is_said_to_be_missing(client: httpx.Client) -> None:
    body = _infer_body(_bodies(1))
    del body["inputs"][0]["name"]
    answer = client.post("/v2/models/policy/infer", json=body)
    assert answer.status_code == 422
    assert answer.json()["error"].endswith(", got nothing")
