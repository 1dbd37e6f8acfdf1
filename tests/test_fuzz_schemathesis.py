"""Fuzzing the service with schemathesis against its own OpenAPI schema, in-process through the ASGI app.

Every operation of ``/openapi.json`` gets schema-valid and schema-violating requests (hypothesis, derandomized).
Each answer must not be a 5xx, must have a documented status and content type, and must match the documented
response schema; a schema-violating request must be refused with a 4xx. Schema-valid requests may still be refused
(422): the schema cannot say that ``past_outputs`` has P rows of ny numbers, so schemathesis's
``positive_data_acceptance`` check does not apply. Over 1,000 cases in all (see ``EXAMPLES``, ``DEFAULT_EXAMPLES``).

A second pass serves the same app with API keys: no generated request may get a 2xx from a route that needs a key
(the fuzzer cannot know one).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import positive_data_acceptance

from service.main import create_app
from service.settings import Settings
from tests.fixtures.onnx_models import write_policy_onnx

pytestmark = pytest.mark.slow

EXAMPLES = {
    "POST /v1/control": 160,
    "POST /v1/control/batch": 50,
    "POST /v2/models/{name}/infer": 120,
}
"""Cases for the operations with a request body; hypothesis builds their nested arrays, which costs time."""
DEFAULT_EXAMPLES = 120
"""Cases for every other operation that takes input (path, header); those without any (``GET /healthz``...) have
exactly one."""
KEYED_EXAMPLES = 10
"""Cases per operation in the pass with API keys."""
KEY = "fuzz-admin-key-0123456789"


def operations() -> dict[str, int]:
    """Cases per operation (``METHOD /path``) of the app's OpenAPI document (no model needed to build it)."""
    spec = create_app(Settings(model_dir=Path("no-models"), api_keys=None, api_keys_file=None)).openapi()
    cases = {}
    for path, item in spec["paths"].items():
        for method, definition in item.items():
            label = f"{method.upper()} {path}"
            takes_input = bool(definition.get("parameters") or definition.get("requestBody"))
            cases[label] = EXAMPLES.get(label, DEFAULT_EXAMPLES) if takes_input else 1
    return cases


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "label" in metafunc.fixturenames:
        labels = list(operations())
        metafunc.parametrize("label", labels, ids=labels)


def _schema(model_dir: Path, **settings_kwargs: Any) -> schemathesis.BaseSchema:
    write_policy_onnx(model_dir / "policy.onnx", ny=2, nu=2, nd=1, past_window=2, horizon=3, gain=2.0)
    app = create_app(Settings(model_dir=model_dir, access_log=False, **settings_kwargs))
    return schemathesis.openapi.from_asgi("/openapi.json", app)


@pytest.fixture(scope="module")
def open_schema(tmp_path_factory: pytest.TempPathFactory) -> schemathesis.BaseSchema:
    """The service without keys (every route reachable), one small model called ``policy``."""
    return _schema(tmp_path_factory.mktemp("fuzz-open"))


@pytest.fixture(scope="module")
def keyed_schema(tmp_path_factory: pytest.TempPathFactory) -> schemathesis.BaseSchema:
    """The same service with one admin key."""
    keys = json.dumps({"keys": [{"name": "ops", "key": KEY, "models": ["*"], "admin": True}]})
    return _schema(tmp_path_factory.mktemp("fuzz-keyed"), api_keys=keys)


def _fuzz(schema: schemathesis.BaseSchema, label: str, examples: int,
          validate: Callable[[schemathesis.Case], None]) -> int:
    """Run ``validate`` on ``examples`` generated cases (positive and negative) of one operation; returns the count."""
    method, path = label.split(" ", 1)
    operation = schema[path][method]
    strategy = st.one_of(operation.as_strategy(GenerationMode.POSITIVE), operation.as_strategy(GenerationMode.NEGATIVE))
    ran = 0

    @given(case=strategy)
    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
    def run(case: schemathesis.Case) -> None:
        nonlocal ran
        ran += 1
        validate(case)

    run()
    return ran


def test_no_5xx_and_every_answer_matches_the_schema(open_schema: schemathesis.BaseSchema, label: str) -> None:
    cases = operations()[label]
    ran = _fuzz(open_schema, label, cases,
                lambda case: case.call_and_validate(excluded_checks=[positive_data_acceptance]))
    assert ran == cases


def test_no_generated_request_is_let_in_without_a_key(keyed_schema: schemathesis.BaseSchema, label: str) -> None:
    method, path = label.split(" ", 1)
    parameters = keyed_schema.raw_schema["paths"][path][method.lower()].get("parameters", [])
    needs_key = any(p["in"] == "header" and p["name"].lower() == "x-api-key" for p in parameters)
    statuses: list[int] = []

    def validate(case: schemathesis.Case) -> None:
        response = case.call()
        statuses.append(response.status_code)
        assert response.status_code < 500, (response.status_code, response.text[:300])
        if needs_key:
            assert not 200 <= response.status_code < 300, (case.headers, response.status_code, response.text[:300])

    _fuzz(keyed_schema, label, min(KEYED_EXAMPLES, operations()[label]), validate)
    if needs_key:
        assert statuses.count(401) >= len(statuses) // 2, statuses  # most are refused for the key itself


def test_the_fuzzing_budget_is_over_1000_cases_and_covers_every_route() -> None:
    cases = operations()
    assert sum(cases.values()) >= 1000, cases
    assert set(EXAMPLES) <= set(cases)
    assert {"GET /healthz", "GET /readyz", "GET /metrics", "GET /v2/health/ready"} <= {k for k, v in cases.items()
                                                                                        if v == 1}
    assert sum(v == DEFAULT_EXAMPLES for v in cases.values()) >= 5  # models, model, reload, v2 model, v2 ready
