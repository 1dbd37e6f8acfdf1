"""``previous_controls``: the service feeds the graph the caller's previous answer advanced one step, and answers a
request without one by ``cold_start_passes`` runs, each from the last run's answer."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import binary_infer_body, random_request, write_policy_onnx

NY, NU, ND, P, N = 2, 3, 1, 4, 6
NUDGE = np.float32(0.01)


def _serve(tmp_path: Path, *, passes: int = 3):
    write_policy_onnx(tmp_path / "policy.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, kind="warm_start",
                      cold_start_passes=passes)
    return serve_in_process(create_app(Settings(model_dir=tmp_path)))


def _body(seed: int = 0, **fields) -> dict:
    body = random_request(ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, seed=seed)
    body.update(fields)
    return body


def test_the_previous_answer_is_advanced_one_step_into_the_graph(tmp_path: Path) -> None:
    previous = 0.4 + 0.01 * np.arange(N * NU).reshape(N, NU)  # inside every random bound, each entry its own
    body = _body(input_lower=np.zeros((N, NU)).tolist(), input_upper=np.ones((N, NU)).tolist(),
                 previous_controls=previous.tolist())
    with _serve(tmp_path) as client:
        response = client.post("/v1/control", json=body)
    assert response.status_code == 200, response.text
    advanced = np.vstack([previous[1:], previous[-1:]]).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(response.json()["controls"], dtype=np.float32), advanced + NUDGE)


def test_a_request_without_one_gets_the_passes_of_the_metadata(tmp_path: Path) -> None:
    body = _body(seed=1)
    lower = np.asarray(body["input_lower"], dtype=np.float32)
    for passes in (1, 3):
        with _serve(tmp_path / str(passes), passes=passes) as client:
            answer = client.post("/v1/control", json=body).json()
            info = client.get("/v1/models/policy").json()
        assert info["cold_start_passes"] == passes
        expected = lower  # the first run has no start (the fixture answers input_lower)
        for _ in range(passes - 1):
            expected = expected + NUDGE  # each further run starts from the last answer, not advanced
        # float32 bounds that round below those sent are met as sent: within 1e-6, while a pass moves 0.01
        np.testing.assert_allclose(np.asarray(answer["controls"], dtype=np.float32), expected, atol=1e-6)


def test_a_batch_gives_the_passes_only_to_its_requests_without_one(tmp_path: Path) -> None:
    previous = np.full((N, NU), 0.5)
    bodies = [_body(seed=2), _body(seed=3, previous_controls=previous.tolist()), _body(seed=4)]
    with _serve(tmp_path) as client:
        batch = client.post("/v1/control/batch", json={"requests": bodies})
        alone = [client.post("/v1/control", json=body).json()["controls"] for body in bodies]
    assert batch.status_code == 200, batch.text
    answers = [np.asarray(r["controls"], dtype=np.float32) for r in batch.json()["responses"]]
    for answer, one in zip(answers, alone, strict=True):
        np.testing.assert_array_equal(answer, np.asarray(one, dtype=np.float32))
    np.testing.assert_allclose(answers[0], np.asarray(bodies[0]["input_lower"], dtype=np.float32) + 2 * NUDGE,
                               atol=1e-6)
    warm = np.clip(np.float32(0.5) + NUDGE, np.asarray(bodies[1]["input_lower"], dtype=np.float32),
                   np.asarray(bodies[1]["input_upper"], dtype=np.float32))
    np.testing.assert_allclose(answers[1], warm, atol=1e-6)


@pytest.mark.parametrize(("previous", "message"), [
    (np.zeros((N - 1, NU)).tolist(), rf"previous_controls: expected shape \({N}, {NU}\)"),
    (np.zeros((N, NU + 1)).tolist(), rf"previous_controls: expected shape \({N}, {NU}\)"),
    ([[1e39] * NU] * N, r"previous_controls\[0\]\[0\]: expected a number within float32's range "
                        r"\(\|x\| <= 3.4e38\), got 1e\+39"),
    ([["a"] * NU] * N, r"previous_controls"),
])
def test_a_bad_previous_answer_is_refused_naming_the_field(tmp_path: Path, previous, message) -> None:
    with _serve(tmp_path) as client:
        response = client.post("/v1/control", json=_body(previous_controls=previous))
    assert response.status_code == 422
    assert response.json()["detail"].startswith("previous_controls")
    assert re.search(message, response.json()["detail"]), response.json()["detail"]


def test_the_v2_metadata_lists_the_previous_answer_as_optional(tmp_path: Path) -> None:
    with _serve(tmp_path) as client:
        inputs = {t["name"]: t for t in client.get("/v2/models/policy").json()["inputs"]}
    assert inputs["previous_controls"]["shape"] == [-1, N, NU]
    assert inputs["previous_controls"]["optional"] is True


def test_v2_binary_tensors_carry_none_as_nan_and_refuse_inf(tmp_path: Path) -> None:
    """A binary ``previous_controls`` may mark a row without a start by NaN, anywhere in it (the row dropped by
    the advance too); such rows get the cold passes, the others the advanced start; inf is refused."""
    previous = np.full((N, NU), 0.5)
    partial = previous.copy()
    partial[0, 0] = np.nan  # the row the advance drops: still none
    bodies = [_body(seed=5, previous_controls=np.full((N, NU), np.nan).tolist()),
              _body(seed=6, previous_controls=previous.tolist()),
              _body(seed=7, previous_controls=partial.tolist())]
    with _serve(tmp_path) as client:
        content, headers = binary_infer_body(bodies, binary_output=False)
        response = client.post("/v2/models/policy/infer", content=content, headers=headers)
        bad = [dict(b) for b in bodies]
        bad[1]["previous_controls"] = np.where(np.arange(NU) == 1, np.inf, previous).tolist()
        content, headers = binary_infer_body(bad, binary_output=False)
        refused = client.post("/v2/models/policy/infer", content=content, headers=headers)
    assert response.status_code == 200, response.text
    (output,) = response.json()["outputs"]
    answers = np.asarray(output["data"], dtype=np.float32).reshape(3, N, NU)
    for row in (0, 2):  # no start: three runs, input_lower, then two nudges
        np.testing.assert_allclose(answers[row], np.asarray(bodies[row]["input_lower"], np.float32) + 2 * NUDGE,
                                   atol=1e-6)
    warm = np.clip(np.float32(0.5) + NUDGE, np.asarray(bodies[1]["input_lower"], np.float32),
                   np.asarray(bodies[1]["input_upper"], np.float32))
    np.testing.assert_allclose(answers[1], warm, atol=1e-6)
    assert refused.status_code == 422
    assert refused.json()["error"] == "batch row 1: previous_controls[0][1]: expected a finite number, got inf"
