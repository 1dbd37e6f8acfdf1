"""POST /v1/control and /v1/control/batch: the controls are onnxruntime's output clipped into the bounds."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from service.main import create_app
from service.model_contract import INPUT_TENSORS
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx

# (ny, nu, nd, past_window, horizon): the built-in house's size, a tiny building, one with P != N
DIMS = [(6, 7, 3, 32, 32), (1, 1, 1, 32, 32), (3, 2, 4, 5, 12)]
DIM_IDS = ["6zones", "1zone", "P5-N12"]


def _reference(path: Path, bodies: list[dict], *, lower: np.ndarray | None = None,
               upper: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """onnxruntime's own output for the bodies and that output clipped into the bodies' input bounds."""
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {}
    for name in INPUT_TENSORS:
        if name in bodies[0]:
            feed[name] = np.asarray([b[name] for b in bodies], dtype=np.float32)
        elif name in ("input_lower", "input_upper"):
            default = lower if name == "input_lower" else upper
            horizon = len(bodies[0]["output_lower"])
            feed[name] = np.broadcast_to(default, (len(bodies), horizon, len(default))).astype(np.float32)
        elif name == "previous_controls":  # none
            feed[name] = np.full_like(feed["input_lower"], np.nan)
        else:
            raise ValueError(f"_reference needs {name} in the bodies")
    raw = session.run(None, feed)[0]
    return raw, np.clip(raw, feed["input_lower"], feed["input_upper"])


@pytest.fixture(params=DIMS, ids=DIM_IDS)
def served(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[httpx.Client, Path, tuple[int, ...]]]:
    ny, nu, nd, p, n = request.param
    path = write_policy_onnx(tmp_path / "policy.onnx", ny=ny, nu=nu, nd=nd, past_window=p, horizon=n, gain=1.5)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        yield client, path, request.param


def test_controls_are_onnxruntime_output_clipped_into_the_bounds(served) -> None:
    client, path, (ny, nu, nd, p, n) = served
    body = random_request(ny=ny, nu=nu, nd=nd, past_window=p, horizon=n, seed=3)
    response = client.post("/v1/control", json=body)
    assert response.status_code == 200, response.text
    answer = response.json()
    controls = np.asarray(answer["controls"], dtype=np.float32)
    raw, expected = _reference(path, [body])
    assert controls.shape == (n, nu)
    np.testing.assert_allclose(controls, expected[0], rtol=0, atol=1e-6)
    lower, upper = np.asarray(body["input_lower"], np.float32), np.asarray(body["input_upper"], np.float32)
    assert np.all(controls >= lower) and np.all(controls <= upper)
    assert answer["clipped"] == int(np.count_nonzero(raw[0] != expected[0])) > 0  # the gain makes clipping happen
    assert answer["fallback"] is None
    assert answer["model"]["name"] == "policy" and len(answer["model"]["sha256"]) == 64


def test_omitted_input_bounds_default_to_the_physical_limits(tmp_path: Path) -> None:
    lo, hi = [20.0, 0.0], [70.0, 0.3]
    path = write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=2, nd=1, input_min=lo, input_max=hi, gain=30.0)
    body = random_request(ny=2, nu=2, nd=1, with_input_bounds=False)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        answer = client.post("/v1/control", json=body).json()
    controls = np.asarray(answer["controls"])
    _, expected = _reference(path, [body], lower=np.asarray(lo), upper=np.asarray(hi))
    np.testing.assert_allclose(controls, expected[0], atol=1e-5)
    assert np.all(controls >= np.asarray(lo)) and np.all(controls <= np.asarray(hi) + 1e-7)
    assert {controls[:, 0].min(), controls[:, 0].max()} & {20.0, 70.0}  # gain 30 pushes the supply onto a limit


def test_bounds_beyond_the_physical_limits_are_narrowed_to_them(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1, gain=50.0)  # limits [0, 1]
    body = random_request(ny=2, nu=1, nd=1)
    body["input_lower"] = [[-5.0]] * 32
    body["input_upper"] = [[5.0]] * 32
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        controls = np.asarray(client.post("/v1/control", json=body).json()["controls"])
    assert controls.min() >= 0.0 and controls.max() <= 1.0 and controls.max() - controls.min() > 0.5


def test_controls_stay_inside_bounds_float32_cannot_hold(tmp_path: Path) -> None:
    """0.2000000049 and 0.5999999951 have no float32: the nearest ones, 0.2 and 0.6, lie outside them. The answer's
    numbers (float32, the shortest text that reads back as the same float32) must still lie inside."""
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1, gain=50.0)  # limits [0, 1], saturating outputs
    bodies = [random_request(ny=2, nu=1, nd=1, seed=seed) for seed in range(4)]
    for body in bodies:
        body["input_lower"], body["input_upper"] = [[0.2000000049]] * 32, [[0.5999999951]] * 32
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        single = [client.post("/v1/control", json=body).json() for body in bodies]
        batch = client.post("/v1/control/batch", json={"requests": bodies}).json()["responses"]
    for answer in [*single, *batch]:
        controls = np.asarray(answer["controls"], dtype=np.float32).astype(np.float64)
        assert answer["clipped"] > 0  # some reach a bound
        assert controls.min() >= 0.2000000049 and controls.max() <= 0.5999999951


@pytest.mark.parametrize("fallback", ["midpoint", "lower", "upper"])
def test_non_finite_network_output_answers_the_documented_fallback(tmp_path: Path, fallback: str) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=2, nd=1, kind="nan_if_negative_past")
    body = random_request(ny=2, nu=2, nd=1)
    body["past_outputs"][0][0] = -1.0  # poisons this request's network output
    with serve_in_process(create_app(Settings(model_dir=tmp_path, fallback=fallback))) as client:
        answer = client.post("/v1/control", json=body).json()
        metrics = client.get("/metrics").text
    lower, upper = np.asarray(body["input_lower"]), np.asarray(body["input_upper"])
    expected = {"midpoint": (lower + upper) / 2, "lower": lower, "upper": upper}[fallback]
    np.testing.assert_allclose(answer["controls"], expected, atol=1e-6)
    assert answer["fallback"] == fallback and answer["clipped"] == 0
    assert 'dpc_fallback_trajectories_total{model="policy"} 1' in metrics


def test_a_model_whose_output_is_always_nan_still_answers_finite_controls(tmp_path: Path) -> None:
    from service.model_contract import decode_metadata
    from service.policy import OnnxPolicy

    path = write_policy_onnx(tmp_path / "nan.onnx", ny=2, nu=2, nd=1, kind="nan")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    # built without load(), whose probe refuses this model (tested in test_service_reload.py)
    policy = OnnxPolicy(name="nan", session=session, path=path, sha256="0" * 64,
                        metadata=decode_metadata(session.get_modelmeta().custom_metadata_map))
    body = random_request(ny=2, nu=2, nd=1)
    arrays = {k: np.asarray([body[k]], dtype=np.float32) for k in INPUT_TENSORS if k in body}
    out = policy.predict(arrays)
    assert np.isfinite(out.controls).all() and out.fallback.tolist() == [True] and out.clipped.tolist() == [0]


def test_model_may_be_omitted_only_when_one_is_loaded(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "a.onnx", ny=2, nu=1, nd=1)
    write_policy_onnx(tmp_path / "b.onnx", ny=2, nu=1, nd=1, seed=1)
    body = random_request(ny=2, nu=1, nd=1)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        ambiguous = client.post("/v1/control", json=body)
        chosen = client.post("/v1/control", json={**body, "model": "b"})
        unknown = client.post("/v1/control", json={**body, "model": "c"})
    assert ambiguous.status_code == 422
    assert ambiguous.json()["detail"] == "model: required when several models are loaded, expected one of ['a', 'b']"
    assert chosen.status_code == 200 and chosen.json()["model"]["name"] == "b"
    assert unknown.status_code == 404
    assert unknown.json()["detail"] == "model 'c' is not loaded; expected one of ['a', 'b']"


def test_an_unknown_or_missing_model_in_a_batch_names_its_item(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "a.onnx", ny=2, nu=1, nd=1)
    write_policy_onnx(tmp_path / "b.onnx", ny=2, nu=1, nd=1, seed=1)
    body = random_request(ny=2, nu=1, nd=1)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        unknown = client.post("/v1/control/batch", json={"requests": [{**body, "model": "a"}, {**body, "model": "c"}]})
        missing = client.post("/v1/control/batch", json={"requests": [{**body, "model": "a"}, body]})
    assert unknown.status_code == 404
    assert unknown.json()["detail"] == "requests[1].model 'c' is not loaded; expected one of ['a', 'b']"
    assert missing.status_code == 422
    assert missing.json()["detail"] == "requests[1].model: required when several models are loaded, expected one " \
        "of ['a', 'b']"


def test_batch_answers_in_order_with_one_call_per_model(tmp_path: Path) -> None:
    path_a = write_policy_onnx(tmp_path / "a.onnx", ny=3, nu=2, nd=2, gain=2.0)
    path_b = write_policy_onnx(tmp_path / "b.onnx", ny=2, nu=1, nd=1, seed=5)
    items = [random_request(ny=3, nu=2, nd=2, seed=s, model="a") if s % 3 else
             random_request(ny=2, nu=1, nd=1, seed=s, model="b") for s in range(9)]
    items[4]["request_id"] = "mine"
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        response = client.post("/v1/control/batch", json={"requests": items}, headers={"X-Request-ID": "batch-7"})
        metrics = client.get("/metrics").text
    assert response.status_code == 200, response.text
    answers = response.json()["responses"]
    assert [a["model"]["name"] for a in answers] == [item["model"] for item in items]
    assert [a["request_id"] for a in answers][3:6] == ["batch-7-3", "mine", "batch-7-5"]
    for name, path in (("a", path_a), ("b", path_b)):
        rows = [i for i, item in enumerate(items) if item["model"] == name]
        raw, expected = _reference(path, [items[i] for i in rows])
        for k, i in enumerate(rows):
            np.testing.assert_allclose(answers[i]["controls"], expected[k], atol=1e-6)
            assert answers[i]["clipped"] == int(np.count_nonzero(raw[k] != expected[k]))
    assert 'dpc_trajectories_total{model="a"} 6' in metrics and 'dpc_trajectories_total{model="b"} 3' in metrics


def test_a_batch_error_names_the_index_in_the_request_and_nothing_is_predicted(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "a.onnx", ny=3, nu=2, nd=2, past_window=5, horizon=4, gain=2.0)
    write_policy_onnx(tmp_path / "b.onnx", ny=3, nu=2, nd=2, past_window=5, horizon=4, seed=3)
    items = [random_request(ny=3, nu=2, nd=2, past_window=5, horizon=4, seed=s, model="ab"[s % 2]) for s in range(6)]
    items[5]["past_inputs"][2] = [0.5, "on"]  # model "b": the third item of its group
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        response = client.post("/v1/control/batch", json={"requests": items})
        metrics = client.get("/metrics").text
    assert response.status_code == 422
    assert response.json()["detail"] == "requests[5].past_inputs[2][1]: expected a number, got a string"
    assert "dpc_trajectories_total{" not in metrics  # model a's requests were decoded, not predicted


def _integers(body: dict) -> None:
    body["output_lower"] = [[20] * 3] * 32
    body["past_outputs"][0] = [21, -0, 2**60]


def _zero_forecast(body: dict) -> None:
    body["disturbance_forecast"][0][0] = 0.0


def _exponents(raw: bytes) -> bytes:
    """The band's numbers (20.0, 23.0) with exponents, the forecast's first 0.0 as -0.0."""
    raw = re.sub(rb"(?<=[\[ ])20\.0(?=[,\]])", b"2.0E1", raw)
    raw = re.sub(rb"(?<=[\[ ])23\.0(?=[,\]])", b"2300e-2", raw)
    return raw.replace(b'"disturbance_forecast": [[0.0', b'"disturbance_forecast": [[-0.0')


SPELLINGS = {  # the same request, as the answer to it must show: (edit of the body, edit of its JSON text)
    "indented": (None, lambda raw: json.dumps(json.loads(raw), indent=2).encode()),
    "spaces-everywhere": (None, lambda raw: raw.replace(b",", b" ,\t").replace(b"[", b"[\n ").replace(b"]", b" ]")),
    "exponents-and-signed-zero": (_zero_forecast, _exponents),
    "null-input-bounds": (lambda body: body.update(input_lower=None, input_upper=None), lambda raw: raw),
    "integers": (_integers, lambda raw: raw),
    "duplicate-key-last-wins": (lambda body: body.update(past_outputs=[[0.0] * 3] * 32),
                                lambda raw: raw[:-1] + b', "past_outputs": ' + json.dumps([[22.5] * 3] * 32).encode()
                                + b"}"),
}


@pytest.mark.parametrize(("edit", "reformat"), list(SPELLINGS.values()), ids=list(SPELLINGS))
def test_any_json_spelling_of_a_request_gets_the_same_answer(tmp_path: Path, edit, reformat) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=3, nu=2, nd=2, gain=2.0)
    body = random_request(ny=3, nu=2, nd=2, seed=4)
    if edit is not None:
        edit(body)
    raw = reformat(json.dumps(body).encode())
    meant = json.loads(raw)  # what the text says, in Python's reading of JSON (last key wins)
    meant = {key: value for key, value in meant.items() if value is not None}
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        spelled = client.post("/v1/control", content=raw)
        batch = client.post("/v1/control/batch", content=b'{"requests": [' + raw + b"]}")
        plain = client.post("/v1/control", json=meant)
    assert spelled.status_code == batch.status_code == plain.status_code == 200, spelled.text
    assert spelled.json()["controls"] == batch.json()["responses"][0]["controls"] == plain.json()["controls"]


def test_batch_falls_back_only_on_the_rows_whose_output_is_not_finite(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=2, nd=1, kind="nan_if_negative_past")
    items = [random_request(ny=2, nu=2, nd=1, seed=s) for s in range(4)]
    items[2]["past_outputs"][5][1] = -3.0
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        answers = client.post("/v1/control/batch", json={"requests": items}).json()["responses"]
    assert [a["fallback"] for a in answers] == [None, None, "midpoint", None]
    assert all(np.isfinite(a["controls"]).all() for a in answers)


def test_batch_mixes_given_and_default_input_bounds(tmp_path: Path) -> None:
    path = write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1, gain=3.0)
    given = random_request(ny=2, nu=1, nd=1, seed=1)
    default = random_request(ny=2, nu=1, nd=1, seed=2, with_input_bounds=False)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        answers = client.post("/v1/control/batch", json={"requests": [given, default]}).json()["responses"]
    _, expected_given = _reference(path, [given])
    _, expected_default = _reference(path, [default], lower=np.zeros(1), upper=np.ones(1))
    np.testing.assert_allclose(answers[0]["controls"], expected_given[0], atol=1e-6)
    np.testing.assert_allclose(answers[1]["controls"], expected_default[0], atol=1e-6)


def test_single_and_batch_routes_agree(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=3, nu=2, nd=2)
    items = [random_request(ny=3, nu=2, nd=2, seed=s) for s in range(5)]
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        singles = [client.post("/v1/control", json=item).json()["controls"] for item in items]
        batch = client.post("/v1/control/batch", json={"requests": items}).json()["responses"]
    np.testing.assert_allclose([b["controls"] for b in batch], singles, atol=1e-5)


def test_the_example_request_of_a_model_is_answered(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "house.onnx", ny=3, nu=2, nd=2, past_window=4, horizon=6, input_min=[20, 0],
                      input_max=[70, 1], past_input_default=[41.5, 0.25])
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        example = client.get("/v1/models/house/example").json()
        answer = client.post("/v1/control", json=example)
        info = client.get("/v1/models/house").json()
    assert example["model"] == "house" and np.shape(example["past_outputs"]) == (4, 3)
    assert example["past_inputs"] == [[41.5, 0.25]] * 4 and example["past_disturbances"] == [[0.0, 0.0]] * 4
    assert example["input_lower"] == [[20.0, 0.0]] * 6 and example["input_upper"] == [[70.0, 1.0]] * 6
    assert answer.status_code == 200 and np.shape(answer.json()["controls"]) == (6, 2)
    assert info["past_input_default"] == [41.5, 0.25] and info["past_window"] == 4


def _without_past(body: dict) -> dict:
    return {k: v for k, v in body.items() if k not in ("past_inputs", "past_disturbances")}


@pytest.mark.parametrize("route", ["/v1/control", "/v1/control/batch"])
def test_a_request_without_the_past_inputs_and_disturbances_gets_the_documented_defaults(tmp_path: Path,
                                                                                         route: str) -> None:
    """Answered, with past_inputs = the model's past_input_default and past_disturbances = the forecast's row 0 on
    every row: the affine law reads both, so the answer equals the one to a request that sends exactly those."""
    path = write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=2, nd=2, past_window=6, horizon=5, gain=0.3,
                             input_min=[20.0, 0.0], input_max=[70.0, 0.5], past_input_default=[44.0, 0.125])
    body = random_request(ny=2, nu=2, nd=2, past_window=6, horizon=5, seed=4, input_min=[20.0, 0.0],
                          input_max=[70.0, 0.5])
    bare = _without_past(body)
    spelled_out = {**bare, "past_inputs": [[44.0, 0.125]] * 6,
                   "past_disturbances": [body["disturbance_forecast"][0]] * 6}
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        answers = []
        for item in (bare, spelled_out, body):
            response = client.post(route, json={"requests": [item]} if route.endswith("batch") else item)
            assert response.status_code == 200, response.text
            answers.append(response.json()["responses"][0] if route.endswith("batch") else response.json())
    _, expected = _reference(path, [spelled_out])
    np.testing.assert_allclose(answers[0]["controls"], expected[0], atol=1e-5)
    assert answers[0]["controls"] == answers[1]["controls"] and answers[0]["fallback"] is None
    _, sent = _reference(path, [body])  # the fields as sent reach the graph: another answer
    np.testing.assert_allclose(answers[2]["controls"], sent[0], atol=1e-5)
    assert np.abs(np.asarray(answers[2]["controls"]) - expected[0]).max() > 1e-3


def test_a_batch_mixing_given_and_left_out_past_fields_fills_each_request_on_its_own(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=2, nd=2, past_window=6, horizon=5, gain=0.3)
    items = [random_request(ny=2, nu=2, nd=2, past_window=6, horizon=5, seed=s) for s in range(4)]
    items[1] = _without_past(items[1])
    items[2] = {k: v for k, v in items[2].items() if k != "past_disturbances"}  # past_inputs given
    items[3] = {k: v for k, v in items[3].items() if k != "past_inputs"}
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        singles = [client.post("/v1/control", json=item).json()["controls"] for item in items]
        batch = client.post("/v1/control/batch", json={"requests": items}).json()["responses"]
    np.testing.assert_allclose([b["controls"] for b in batch], singles, atol=1e-6)
    assert len({str(s) for s in singles}) == 4
