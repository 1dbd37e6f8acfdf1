"""POST /v1/models/{name}/reload: check the new file, swap atomically, refuse a bad file, never drop a request."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.errors import ModelLoadError
from service.main import create_app
from service.model_contract import INPUT_TENSORS
from service.registry import ModelRegistry
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx

DIMS = {"ny": 2, "nu": 2, "nd": 1}


def test_reload_swaps_in_the_new_file(tmp_path: Path) -> None:
    path = write_policy_onnx(tmp_path / "policy.onnx", **DIMS, model_version="v1")
    body = random_request(**DIMS)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        before = client.post("/v1/control", json=body).json()
        write_policy_onnx(path, **DIMS, model_version="v2", seed=7)
        reloaded = client.post("/v1/models/policy/reload")
        after = client.post("/v1/control", json=body).json()
        info = client.get("/v1/models/policy").json()
    assert reloaded.status_code == 200
    assert reloaded.json()["previous_sha256"] == before["model"]["sha256"]
    assert reloaded.json()["model"]["version"] == "v2" == info["version"] == after["model"]["version"]
    assert after["model"]["sha256"] == info["sha256"] != before["model"]["sha256"]
    assert not np.allclose(before["controls"], after["controls"])  # another law answers now


def test_reload_loads_a_file_added_after_start(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "a.onnx", **DIMS)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        write_policy_onnx(tmp_path / "b.onnx", **DIMS)
        response = client.post("/v1/models/b/reload")
        names = [m["name"] for m in client.get("/v1/models").json()["models"]]
    assert response.status_code == 200 and response.json()["previous_sha256"] is None
    assert names == ["a", "b"]


def test_reload_of_a_bad_file_that_never_loaded_says_nothing_keeps_serving(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "a.onnx", **DIMS)
    (tmp_path / "b.onnx").write_bytes(b"not a graph")
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        refused = client.post("/v1/models/b/reload")
    assert refused.status_code == 422
    assert refused.json()["detail"].startswith("reload refused, no model of that name was loaded: model 'b': ")


def _garbage(path: Path) -> None:
    path.write_bytes(b"this is not an onnx file")


BAD_FILES = [
    ("metadata-missing-key", lambda p: write_policy_onnx(p, **DIMS, metadata_overrides={"nu": None}),
     "model 'policy': ONNX metadata is missing keys ['nu']"),
    ("metadata-wrong-schema", lambda p: write_policy_onnx(p, **DIMS, metadata_overrides={"dpc_schema_version": "9"}),
     "model 'policy': metadata 'dpc_schema_version' is '9', expected '3'"),
    ("metadata-disagrees-with-graph", lambda p: write_policy_onnx(p, **DIMS, metadata_overrides={
        "horizon": "16"}), "model 'policy': output_lower has shape ['batch', 32, 2], expected [batch, 16, 2]"),
    ("output-too-wide", lambda p: write_policy_onnx(p, **DIMS, kind="wrong_shape"),
     "model 'policy': controls has shape ['batch', 32, 3], expected [batch, 32, 2] from the metadata"),
    ("probe-not-finite", lambda p: write_policy_onnx(p, **DIMS, kind="nan"),
     "model 'policy': probe output is not finite (64 of 64 entries)"),
    ("not-onnx", _garbage, "model 'policy': "),  # then the path and onnxruntime's words
]


@pytest.mark.parametrize(("write_bad", "reason"), [c[1:] for c in BAD_FILES], ids=[c[0] for c in BAD_FILES])
def test_a_bad_file_is_refused_and_the_old_model_keeps_serving(tmp_path: Path, write_bad, reason: str) -> None:
    path = write_policy_onnx(tmp_path / "policy.onnx", **DIMS)
    body = random_request(**DIMS)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        before = client.post("/v1/control", json=body).json()
        write_bad(path)
        refused = client.post("/v1/models/policy/reload")
        after = client.post("/v1/control", json=body)
        metrics = client.get("/metrics").text
    assert refused.status_code == 422
    assert refused.json()["detail"].startswith(f"reload refused, the loaded model keeps serving: {reason}")
    if write_bad is _garbage:
        assert "policy.onnx is not a loadable ONNX graph" in refused.json()["detail"]
    assert after.status_code == 200 and after.json() == {**before, "request_id": after.json()["request_id"]}
    assert 'dpc_http_errors_total{route="/v1/models/{name}/reload",status="422"} 1' in metrics


@pytest.mark.parametrize("name", ["missing", "..%2Fpolicy", "sub%2Fpolicy", "x" * 300],
                         ids=["missing", "dot-dot", "sub-dir", "name-too-long"])
def test_reload_of_no_such_file_is_a_404_and_adds_no_metrics_series(tmp_path: Path, name: str) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", **DIMS)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        response = client.post(f"/v1/models/{name}/reload")
        metrics = client.get("/metrics").text
    assert response.status_code == 404
    assert name.replace("%2F", "/") not in metrics and "model=\"\"} 1" in metrics  # no series per name sent


def test_unknown_methods_share_one_metrics_label(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", **DIMS)
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        for method in ("ZZ1", "ZZ2", "ZZ3"):
            client.request(method, "/v1/control")
        metrics = client.get("/metrics").text
    assert 'dpc_http_requests_total{route="/v1/control",method="other",status="405",model=""} 3' in metrics
    assert "ZZ" not in metrics


def test_policies_in_use_keep_working_across_reloads(tmp_path: Path) -> None:
    """Threads predicting while the main thread reloads: nothing fails, every answer comes from a whole model."""
    path = write_policy_onnx(tmp_path / "policy.onnx", **DIMS, model_version="v0")
    registry = ModelRegistry(tmp_path)
    registry.load_all()
    body = random_request(**DIMS)
    arrays = {k: np.asarray([body[k]], dtype=np.float32) for k in INPUT_TENSORS if k in body}
    errors: list[BaseException] = []
    versions: set[str] = set()
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                policy = registry.get("policy")
                out = policy.predict(arrays)
                if not np.isfinite(out.controls).all():
                    raise AssertionError("non-finite controls")
                versions.add(policy.version)
            except BaseException as error:  # collected and asserted below
                errors.append(error)

    threads = [threading.Thread(target=serve) for _ in range(3)]
    for thread in threads:
        thread.start()
    for version in range(1, 6):
        write_policy_onnx(path, **DIMS, model_version=f"v{version}", seed=version)
        registry.reload("policy")
    write_policy_onnx(path, **DIMS, kind="nan")
    with pytest.raises(ModelLoadError):
        registry.reload("policy")
    stop.set()
    for thread in threads:
        thread.join()
    assert errors == []
    assert registry.get("policy").version == "v5" and "v0" in versions


def test_requests_in_flight_during_an_http_reload_all_answer(tmp_path: Path) -> None:
    path = write_policy_onnx(tmp_path / "policy.onnx", **DIMS, kind="slow", delay_iterations=300,
                             model_version="old")
    app = create_app(Settings(model_dir=tmp_path, access_log=False))
    body = random_request(**DIMS)

    async def scenario() -> tuple[list[httpx.Response], httpx.Response]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as client:
                write_policy_onnx(path, **DIMS, kind="slow", delay_iterations=300, model_version="new", seed=3)
                calls = [client.post("/v1/control", json=body) for _ in range(30)]
                calls.insert(10, client.post("/v1/models/policy/reload"))
                answers = await asyncio.gather(*calls)
        return [a for i, a in enumerate(answers) if i != 10], answers[10]

    controls, reload = asyncio.run(scenario())
    assert reload.status_code == 200, reload.text
    assert [r.status_code for r in controls] == [200] * 30
    versions = [r.json()["model"]["version"] for r in controls]
    assert set(versions) <= {"old", "new"} and versions[0] == "old"
