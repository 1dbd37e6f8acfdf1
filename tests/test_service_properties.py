"""Properties of the service's validation core, by hypothesis (derandomized), over the HTTP API in-process.

* Any finite, in-shape request (lower <= upper, input bounds that meet the model's physical limits, numbers
  anywhere in +-1e30) gets a 200 with N x nu finite controls inside the effective input bounds, for networks that
  need clipping and for one that answers NaN (the fallback), through the single and the batch route.
* Any malformed request (one mutation of a valid one: a field dropped, a shape changed, a non-number, an
  overflow, lower > upper, an unknown field or model, truncated JSON) gets a 4xx whose message names the field.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import write_policy_onnx

MAGNITUDE = 1e30
"""Largest |value| generated: finite in float32 (3.4e38) with room for the network's arithmetic."""
SETTINGS = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@dataclass(frozen=True)
class Model:
    """A served test model: dimensions and physical input limits."""

    name: str
    ny: int
    nu: int
    nd: int
    past_window: int
    horizon: int
    input_min: tuple[float, ...]
    input_max: tuple[float, ...]
    kind: str = "affine"


MODELS = (
    Model("three_zones", ny=3, nu=2, nd=2, past_window=4, horizon=6, input_min=(20.0, 0.0), input_max=(80.0, 0.5)),
    Model("one_zone", ny=1, nu=1, nd=1, past_window=1, horizon=3, input_min=(-5.0,), input_max=(5.0,)),
    Model("nan_if_cold", ny=2, nu=3, nd=1, past_window=2, horizon=5, input_min=(0.0, 0.0, 10.0),
          input_max=(1.0, 2.0, 10.0), kind="nan_if_negative_past"),
)
BY_NAME = {m.name: m for m in MODELS}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    model_dir = tmp_path_factory.mktemp("models")
    for m in MODELS:
        write_policy_onnx(model_dir / f"{m.name}.onnx", ny=m.ny, nu=m.nu, nd=m.nd, past_window=m.past_window,
                          horizon=m.horizon, kind=m.kind, gain=3.0, seed=m.ny, input_min=m.input_min,
                          input_max=m.input_max)
    with serve_in_process(create_app(Settings(model_dir=model_dir, access_log=False))) as http:
        yield http


def finite(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    """float64 arrays of ``shape`` with every value in [-MAGNITUDE, MAGNITUDE] (zeros, -0.0, tiny values too)."""
    return hnp.arrays(np.float64, shape, elements=st.floats(-MAGNITUDE, MAGNITUDE, allow_nan=False))


unit = st.floats(0.0, 1.0)


@st.composite
def requests(draw: st.DrawFn, model: Model) -> dict[str, Any]:
    """A valid ControlRequest for ``model``: finite, in shape, lower <= upper, input bounds meeting the limits."""
    n, p = model.horizon, model.past_window
    a, b = draw(finite((n, model.ny))), draw(finite((n, model.ny)))
    body: dict[str, Any] = {
        "model": model.name,
        "past_outputs": draw(finite((p, model.ny))).tolist(),
        "output_lower": np.minimum(a, b).tolist(),
        "output_upper": np.maximum(a, b).tolist(),
        "disturbance_forecast": draw(finite((n, model.nd))).tolist(),
    }
    if draw(st.booleans()):
        lo, hi = np.asarray(model.input_min), np.asarray(model.input_max)
        span = np.maximum(hi - lo, 1.0)
        r1, r2 = (draw(hnp.arrays(np.float64, (n, model.nu), elements=unit)) for _ in range(2))
        lower = (lo - 2 * span) + r1 * (hi - (lo - 2 * span))  # below or inside the limits, never above hi
        floor = np.maximum(lower, lo)
        upper = floor + r2 * (hi + 2 * span - floor)  # at or above max(lower, lo)
        body["input_lower"], body["input_upper"] = lower.tolist(), upper.tolist()
    return body


def effective_bounds(model: Model, body: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The bounds every control must lie in, float64, as the caller wrote them: request bounds and limits."""
    lo, hi = np.asarray(model.input_min, np.float64), np.asarray(model.input_max, np.float64)
    lower = np.asarray(body.get("input_lower", np.broadcast_to(lo, (model.horizon, model.nu))), np.float64)
    upper = np.asarray(body.get("input_upper", np.broadcast_to(hi, (model.horizon, model.nu))), np.float64)
    return np.maximum(lower, lo), np.minimum(upper, hi)


def check_answer(model: Model, body: dict[str, Any], answer: dict[str, Any]) -> None:
    """The answer's controls are (N, nu), finite, inside the effective bounds as written (float64; where no float32
    lies between them, the float32 nearest to the lower one); its counts are consistent."""
    controls = np.asarray(answer["controls"], dtype=np.float32).astype(np.float64)  # float32 text on the wire
    lower, upper = effective_bounds(model, body)
    assert controls.shape == (model.horizon, model.nu)
    assert np.isfinite(controls).all()
    nearest = lower.astype(np.float32)
    smallest_above = np.where(nearest < lower, np.nextafter(nearest, np.float32(np.inf)), nearest)
    no_float32 = smallest_above > upper  # the band is narrower than float32 can resolve there
    inside = (controls >= lower) & (controls <= upper)
    assert np.all(inside | (no_float32 & (controls == nearest))), (controls, lower, upper)
    assert 0 <= answer["clipped"] <= model.horizon * model.nu
    assert answer["model"]["name"] == model.name
    cold = np.min(np.asarray(body["past_outputs"], np.float32)) < 0  # as the network sees it: -1e-300 is -0.0
    if model.kind == "nan_if_negative_past" and cold:
        assert answer["fallback"] == "midpoint" and answer["clipped"] == 0
        np.testing.assert_allclose(controls, 0.5 * (lower + upper), rtol=1e-6, atol=1e-30)
    else:
        assert answer["fallback"] is None


@pytest.mark.parametrize("model", MODELS, ids=[m.name for m in MODELS])
def test_any_finite_in_shape_request_gets_controls_inside_the_bounds(client: httpx.Client, model: Model) -> None:
    seen: Counter[str] = Counter()

    @SETTINGS
    @given(body=requests(model))
    def check(body: dict[str, Any]) -> None:
        response = client.post("/v1/control", json=body)
        assert response.status_code == 200, response.text[:500]
        answer = response.json()
        check_answer(model, body, answer)
        seen["fallback" if answer["fallback"] else "network"] += 1
        seen["clipped"] += answer["clipped"] > 0

    check()
    assert seen["network"] > 0 and seen["clipped"] > 0, seen  # the cases reached the network and its clipping
    if model.kind == "nan_if_negative_past":
        assert seen["fallback"] > 0, seen


def test_any_finite_batch_gets_controls_inside_each_requests_bounds(client: httpx.Client) -> None:
    batch = st.lists(st.sampled_from(MODELS).flatmap(requests), min_size=1, max_size=6)

    @settings(SETTINGS, max_examples=60)
    @given(bodies=batch)
    def check(bodies: list[dict[str, Any]]) -> None:
        response = client.post("/v1/control/batch", json={"requests": bodies})
        assert response.status_code == 200, response.text[:500]
        answers = response.json()["responses"]
        assert len(answers) == len(bodies)
        for body, answer in zip(bodies, answers, strict=True):
            check_answer(BY_NAME[body["model"]], body, answer)

    check()


# Malformed requests ---------------------------------------------------------------------------------------------

MATRICES = ("past_outputs", "output_lower", "output_upper", "input_lower", "input_upper", "disturbance_forecast")
REQUIRED = ("past_outputs", "output_lower", "output_upper", "disturbance_forecast")
NOT_NUMBERS = st.one_of(st.text(max_size=5), st.none(), st.booleans(), st.just({}), st.just([1.0]))
MUTATIONS = ("drop", "rows", "columns", "not_number", "overflow", "swap", "unknown_field", "unknown_model",
             "truncate", "not_object", "long_id")


def _with_rows(body: dict[str, Any]) -> dict[str, Any]:
    """``body`` with explicit input bounds (the model's limits), so every matrix field can be mutated."""
    m = BY_NAME[body["model"]]
    body.setdefault("input_lower", [list(m.input_min) for _ in range(m.horizon)])
    body.setdefault("input_upper", [list(m.input_max) for _ in range(m.horizon)])
    return body


@st.composite
def malformed(draw: st.DrawFn) -> tuple[str, bytes, int, str]:
    """(mutation, body bytes, expected status, text the message must contain): one mutation of a valid request."""
    model = draw(st.sampled_from(MODELS))
    body = _with_rows(draw(requests(model)))
    kind = draw(st.sampled_from(MUTATIONS))
    field = draw(st.sampled_from(MATRICES))
    t = draw(st.integers(0, len(body[field]) - 1))
    j = draw(st.integers(0, len(body[field][0]) - 1))
    status, text = 422, ""
    if kind == "drop":
        field = draw(st.sampled_from(REQUIRED))
        del body[field]
        text = f"{field}: required"
    elif kind == "rows":
        rows = body[field]
        body[field] = rows + rows[:1] if draw(st.booleans()) or len(rows) == 1 else rows[:-1]
        text = f"{field}: expected shape"
    elif kind == "columns":
        body[field][t] = body[field][t] + [0.0]
        text = f"{field}: expected shape"
    elif kind == "not_number":
        body[field][t][j] = draw(NOT_NUMBERS)
        text = f"{field}[{t}][{j}]: expected a number"
    elif kind == "overflow":
        body[field][t][j] = draw(st.sampled_from((1e39, -1e39, 1e308, -1.7e308)))
        text = f"{field}[{t}][{j}]: expected a number within float32's range (|x| <= 3.4e38), got "
    elif kind == "swap":
        lower_name, upper_name = draw(st.sampled_from((("output_lower", "output_upper"),
                                                       ("input_lower", "input_upper"))))
        t, j = t % len(body[lower_name]), j % len(body[lower_name][0])
        upper = body[upper_name][t][j]
        body[lower_name][t][j] = upper + 1.0 + abs(upper) * 1e-3  # above the upper bound, in float32 too
        text = f"{lower_name}[{t}][{j}] = "
    elif kind == "unknown_field":
        name = "x_" + draw(st.text(st.characters(codec="ascii", categories=("L",)), min_size=1, max_size=8))
        body[name] = 1
        text = f"{name}: unknown field"
    elif kind == "unknown_model":
        body["model"] = draw(st.text(max_size=20).filter(lambda s: s not in BY_NAME))
        status, text = 404, "is not loaded"
    elif kind == "long_id":
        body["request_id"] = "r" * draw(st.integers(129, 1000))
        text = "request_id: expected at most 128 characters"
    elif kind == "truncate":
        raw = json.dumps(body).encode()
        return kind, raw[: draw(st.integers(0, len(raw) - 1))], 400, "body: malformed JSON"
    else:  # not_object
        value = draw(st.one_of(st.lists(st.integers(), max_size=3), st.text(max_size=5), st.integers(), st.none()))
        return kind, json.dumps(value).encode(), 400, "body: expected a JSON object"
    return kind, json.dumps(body).encode(), status, text


def test_any_malformed_request_gets_a_4xx_naming_the_field(client: httpx.Client) -> None:
    seen: Counter[str] = Counter()

    @given(case=malformed())
    @settings(SETTINGS, max_examples=300)
    def check(case: tuple[str, bytes, int, str]) -> None:
        kind, raw, status, text = case
        response = client.post("/v1/control", content=raw, headers={"Content-Type": "application/json"})
        assert response.status_code == status, (kind, response.text[:500])
        detail = response.json()["detail"]
        assert text in detail, (kind, detail)
        seen[kind] += 1

    check()
    assert set(seen) == set(MUTATIONS), seen


GOOD = {"model": "one_zone", "past_outputs": [[21.0]], "output_lower": [[20.0]] * 3, "output_upper": [[23.0]] * 3,
        "disturbance_forecast": [[0.0]] * 3}
"""A valid request for the one_zone model."""


@given(case=malformed(), position=st.integers(0, 3), size=st.integers(1, 4))
@settings(SETTINGS, max_examples=100)
def test_a_malformed_item_in_a_batch_is_named_by_its_index(client: httpx.Client, case: tuple[str, bytes, int, str],
                                                           position: int, size: int) -> None:
    kind, raw, status, text = case
    if kind == "truncate":
        response = client.post("/v1/control/batch", content=b'{"requests": [' + raw,
                               headers={"Content-Type": "application/json"})
        assert response.status_code == 400 and "body: malformed JSON" in response.json()["detail"]
        return
    item = json.loads(raw)
    index = min(position, size - 1)
    items = [GOOD] * size
    items[index] = item
    response = client.post("/v1/control/batch", json={"requests": items})
    detail = response.json()["detail"]
    if kind == "not_object":
        assert response.status_code == 422, response.text[:500]
        assert f"requests[{index}]: expected a ControlRequest object" in detail
    else:
        assert response.status_code == status, (kind, response.text[:500])
        assert text in detail, (kind, detail)
        assert status == 404 or f"requests[{index}]." in detail, (kind, detail)
