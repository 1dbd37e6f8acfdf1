"""The app in-process (``tests/fixtures/in_process.py``): its lifespan, its wiring, what serving imports."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx

REPO = Path(__file__).resolve().parents[1]


def test_lifespan_loads_every_onnx_file_by_stem(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "house_a.onnx", ny=2, nu=1, nd=1)
    write_policy_onnx(tmp_path / "house_b.onnx", ny=3, nu=2, nd=2, past_window=4, horizon=8)
    (tmp_path / "notes.txt").write_text("not a model")
    app = create_app(Settings(model_dir=tmp_path))
    assert app.state.registry.names() == []  # nothing loads before the lifespan runs
    with serve_in_process(app) as client:
        models = client.get("/v1/models").json()["models"]
    assert [(m["name"], m["ny"], m["nu"], m["nd"], m["past_window"], m["horizon"]) for m in models] == [
        ("house_a", 2, 1, 1, 32, 32), ("house_b", 3, 2, 2, 4, 8)]


def test_request_id_is_echoed_or_generated(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        body = random_request(ny=2, nu=1, nd=1)
        given = client.post("/v1/control", json=body, headers={"X-Request-ID": "bms-42"})
        fresh = client.post("/v1/control", json=body)
        own = client.post("/v1/control", json={**body, "request_id": "from-body"}, headers={"X-Request-ID": "hdr"})
    assert (given.headers["x-request-id"], given.json()["request_id"]) == ("bms-42", "bms-42")
    assert len(fresh.headers["x-request-id"]) == 32 and fresh.json()["request_id"] == fresh.headers["x-request-id"]
    assert (own.headers["x-request-id"], own.json()["request_id"]) == ("hdr", "from-body")


def test_access_log_is_json_with_the_request_id(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import json

    from service.logs import JsonFormatter

    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client, caplog.at_level("INFO"):
        client.post("/v1/control", json=random_request(ny=2, nu=1, nd=1), headers={"X-Request-ID": "abc-1"})
    records = [r for r in caplog.records if r.name == "service.access"]
    assert len(records) == 1
    line = json.loads(JsonFormatter().format(records[0]))
    assert (line["route"], line["status"], line["model"], line["method"]) == ("/v1/control", 200, "policy", "POST")
    assert line["duration_ms"] > 0 and line["level"] == "INFO" and line["request_id"] == "abc-1"
    startup = [json.loads(JsonFormatter().format(r)) for r in caplog.records if r.name == "service.registry"]
    assert startup and all("request_id" not in entry for entry in startup)  # start-up lines belong to no request


def test_openapi_documents_the_raw_body_routes(tmp_path: Path) -> None:
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        spec = client.get("/openapi.json").json()
    post = spec["paths"]["/v1/control"]["post"]
    assert post["requestBody"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ControlRequest"}
    assert post["responses"]["200"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ControlResponse"}
    assert [p["name"] for p in post["parameters"]] == ["X-API-Key"]
    assert [p["name"] for p in spec["paths"]["/v1/models/{name}"]["get"]["parameters"]] == ["name", "X-API-Key"]
    fields = spec["components"]["schemas"]["ControlRequest"]["properties"]
    assert "degC" in fields["past_outputs"]["description"] and "(P, ny)" in fields["past_outputs"]["description"]
    batch = spec["components"]["schemas"]["BatchControlRequest"]["properties"]["requests"]
    assert batch["items"] == {"$ref": "#/components/schemas/ControlRequest"}
    assert "V2InferRequest" in spec["components"]["schemas"]


def test_serving_imports_no_torch_training_or_emulator(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    script = textwrap.dedent(f"""
        import os, sys
        os.environ["DPC_MODEL_DIR"] = {str(tmp_path)!r}
        import service.__main__, service.app  # the two entry points
        from service.main import create_app
        from tests.fixtures.in_process import serve_in_process
        from tests.fixtures.onnx_models import random_request
        body = random_request(ny=2, nu=1, nd=1)
        with serve_in_process(create_app()) as client:
            assert client.post("/v1/control", json=body).status_code == 200
            assert client.get("/readyz").status_code == 200
        bad = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "training", "emulator"))
        print("BAD", bad)
    """)
    # tests.fixtures.onnx_models imports onnx (the builder), which is not torch; run the app in a fresh interpreter
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60,
                            check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "BAD []" in result.stdout, result.stdout


def test_module_surfaces_are_small() -> None:
    import service.auth
    import service.body
    import service.control
    import service.decoding
    import service.encoding
    import service.errors
    import service.main
    import service.metrics
    import service.oip
    import service.policy
    import service.registry
    import service.schemas
    import service.settings

    assert service.main.__all__ == ["create_app"]
    assert service.settings.__all__ == ["ENV_PREFIX", "Settings"]
    assert set(service.policy.__all__) == {"FALLBACKS", "OnnxPolicy", "PolicyOutputs", "example_request",
                                           "float32_inside", "probe_inputs"}
    assert service.encoding.__all__ == ["CHUNK_BYTES", "ENCODINGS", "RequestDecodingMiddleware"]
    for module in (service.auth, service.body, service.control, service.decoding, service.encoding, service.errors,
                   service.metrics, service.oip, service.registry, service.schemas):
        assert all(hasattr(module, name) for name in module.__all__), module.__name__


def test_settings_come_from_dpc_environment_variables(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    monkeypatch.setenv("DPC_MODEL_DIR", str(tmp_path))
    monkeypatch.setenv("DPC_MAX_BODY_BYTES", "2048")
    monkeypatch.setenv("DPC_FALLBACK", "lower")
    settings = Settings()
    assert (settings.model_dir, settings.max_body_bytes, settings.fallback) == (tmp_path, 2048, "lower")
    with serve_in_process(create_app()) as client:
        response = client.post("/v1/control", json=random_request(ny=2, nu=1, nd=1))
    assert response.status_code == 413 and response.json()["detail"].startswith("body: expected at most 2048 bytes")


def test_bad_settings_name_the_field(monkeypatch: pytest.MonkeyPatch) -> None:
    import pydantic

    monkeypatch.setenv("DPC_FALLBACK", "zero")
    with pytest.raises(pydantic.ValidationError, match="fallback"):
        Settings()
    monkeypatch.delenv("DPC_FALLBACK")
    with pytest.raises(pydantic.ValidationError, match=r"log_level must be one of \['DEBUG'"):
        Settings(log_level="loud")


def test_command_line_help_and_checks(capsys: pytest.CaptureFixture[str]) -> None:
    from service.__main__ import build_parser, main

    help_text = build_parser().format_help()
    for option in ("--model-dir", "--host", "--port", "--workers", "--api-keys-file", "--log-level"):
        assert option in help_text
    with pytest.raises(SystemExit) as stop:
        main(["--workers", "0"])
    assert stop.value.code == 2 and "--workers must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["--port", "99999"])
    assert stop.value.code == 2 and "--port must be a TCP port from 1 to 65535, got 99999" in capsys.readouterr().err


@pytest.mark.parametrize(("env", "message"), [
    ({"DPC_FALLBACK": "foo"}, "DPC_FALLBACK: Input should be 'midpoint', 'lower' or 'upper' (got 'foo')"),
    ({"DPC_MAX_BATCH": "0"}, "DPC_MAX_BATCH: Input should be greater than or equal to 1 (got '0')"),
    ({"DPC_LOG_LEVEL": "bogus"}, "DPC_LOG_LEVEL: Value error, log_level must be one of ['DEBUG', 'INFO', 'WARNING', "
                                 "'ERROR', 'CRITICAL'], got 'bogus'"),
    ({"DPC_API_KEYS_FILE": "/nonexistent/keys.json"}, "api_keys_file /nonexistent/keys.json: cannot read it"),
    ({"DPC_API_KEYS": "[{\"key\": 1}]"}, "DPC_API_KEYS"),
], ids=["fallback", "batch", "log-level", "keys-file", "keys-text"])
def test_bad_settings_stop_the_command_before_uvicorn_starts_workers(env: dict[str, str], message: str,
                                                                      monkeypatch: pytest.MonkeyPatch,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """With several workers uvicorn restarts a worker that fails at start-up without end: the command checks the
    settings once, before, and exits 2 naming the variable."""
    import uvicorn

    from service.__main__ import main

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("uvicorn must not start with bad settings")

    monkeypatch.setattr(uvicorn, "run", never)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert main(["--workers", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("python -m service: error: ") and message in err and err[-1] == "\n" and err.count("\n") == 1


def test_host_port_and_workers_default_to_their_environment_variables(monkeypatch: pytest.MonkeyPatch,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    import uvicorn

    from service.__main__ import main

    calls: list[dict[str, object]] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kwargs: calls.append(kwargs))
    monkeypatch.setenv("DPC_MODEL_DIR", "artifacts")
    monkeypatch.setenv("DPC_HOST", "127.0.0.2")
    monkeypatch.setenv("DPC_PORT", "18131")
    monkeypatch.setenv("DPC_WORKERS", "2")
    assert main([]) == 0 and main(["--port", "9000", "--host", "127.0.0.3", "--workers", "1"]) == 0
    assert [(c["host"], c["port"], c["workers"]) for c in calls] == [("127.0.0.2", 18131, 2), ("127.0.0.3", 9000, 1)]
    for variable in ("DPC_HOST", "DPC_PORT", "DPC_WORKERS"):  # empty is unset: the loopback default, not ''
        monkeypatch.setenv(variable, "")
    assert main([]) == 0 and (calls[-1]["host"], calls[-1]["port"], calls[-1]["workers"]) == ("127.0.0.1", 8000, 1)
    # as the image's CMD passes them: --port "$DPC_PORT" with the variables empty
    assert main(["--host", "", "--port", "", "--workers", ""]) == 0
    assert (calls[-1]["host"], calls[-1]["port"], calls[-1]["workers"]) == ("127.0.0.1", 8000, 1)
    monkeypatch.setenv("DPC_PORT", "eighty")
    with pytest.raises(SystemExit) as stop:
        main([])
    assert stop.value.code == 2 and "DPC_PORT: expected an integer, got 'eighty'" in capsys.readouterr().err


def test_the_docs_page_needs_no_outside_host(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1, past_window=4, horizon=5)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        page = client.get("/docs").text
        sources = re.findall(r'(?:href|src)="([^"]+)"', page)
        assert sources == ["/static-offline-docs/swagger-ui.css", "/static-offline-docs/favicon.png",
                           "/static-offline-docs/swagger-ui-bundle.js"]
        assert all(client.get(source).status_code == 200 for source in sources)
        assert '"validatorUrl": null' in page  # Swagger UI's default sends the document to a public validator
        assert client.get("/redoc").status_code == 404
        example = client.get("/openapi.json").json()["paths"]["/v1/control"]["post"]["requestBody"]["content"][
            "application/json"]["examples"]["policy"]["value"]
        probe = client.get("/v1/models/policy/example").json()
        assert example == {field: value for field, value in probe.items() if value is not None}
        assert example["model"] == "policy" and example["past_outputs"] == [[21.0, 21.0]] * 4
        assert client.post("/v1/control", json=example).status_code == 200


def test_the_docs_example_is_left_out_with_api_keys(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1, past_window=4, horizon=5)
    keys = '{"keys": [{"name": "bms", "key": "bms-secret-1", "models": ["policy"]}]}'
    with serve_in_process(create_app(Settings(model_dir=tmp_path, api_keys=keys))) as client:
        content = client.get("/openapi.json").json()["paths"]["/v1/control"]["post"]["requestBody"]["content"]
        assert content == {"application/json": {"schema": {"$ref": "#/components/schemas/ControlRequest"}}}
