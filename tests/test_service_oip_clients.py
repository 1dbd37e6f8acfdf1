"""The official Open Inference Protocol clients against a live ``python -m service`` on a loopback port.

tritonclient's HTTP client (sync and aio) runs for real: health, metadata, model configuration, repository
index, statistics, and infer with JSON, binary tensors and compressed bodies both ways, each compared with
/v1/control. The kserve SDK (0.21) cannot be installed beside the project (it pins pandas < 3, protobuf < 7 and
python-dateutil < 3), so the exact bodies its ``InferenceRESTClient.infer`` sent are pinned in
``tests/data/kserve_0_21/`` (captured from the SDK by ``capture.py`` there, in a virtualenv of its own) and
replayed. A gzip bomb must cost the server neither time nor memory.
"""

from __future__ import annotations

import asyncio
import gzip
import json
import struct
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
import tritonclient.http.aio as triton_aio
from tritonclient.utils import InferenceServerException

from service.model_contract import INPUT_TENSORS
from tests.fixtures.live_service import LiveService, live_service
from tests.fixtures.onnx_models import random_request, write_policy_onnx

pytestmark = pytest.mark.slow  # starting the server process takes seconds on a busy machine

NY, NU, ND, P, N = 3, 2, 2, 6, 10
KSERVE_BODIES = Path(__file__).parent / "data" / "kserve_0_21"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveService]:
    root = tmp_path_factory.mktemp("oip")
    write_policy_onnx(root / "models" / "policy.onnx", ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, gain=2.0,
                      model_version="7")
    (root / "models" / "broken.onnx").write_bytes(b"not an onnx graph")
    with live_service(root / "models", log=root / "service.log") as live:
        yield live


@pytest.fixture()
def client(server: LiveService) -> Iterator[triton.InferenceServerClient]:
    with triton.InferenceServerClient(server.host) as triton_client:
        yield triton_client


def _bodies(count: int, seed: int = 0) -> list[dict]:
    """Control requests whose numbers are float32 values, as the clients' FP32 tensors send them (a bound float32
    cannot hold is met as sent on /v1, one float32 step inside the nearest float32), each with a previous answer
    (the middle of its input bounds)."""
    bodies = [random_request(ny=NY, nu=NU, nd=ND, past_window=P, horizon=N, seed=seed + s) for s in range(count)]
    for body in bodies:
        body["previous_controls"] = (0.5 * (np.asarray(body["input_lower"]) + body["input_upper"])).tolist()
    return [{name: np.asarray(body[name], dtype=np.float32).astype(np.float64).tolist() for name in INPUT_TENSORS}
            for body in bodies]


def _v1_controls(server: LiveService, bodies: list[dict]) -> np.ndarray:
    answer = httpx.post(f"{server.url}/v1/control/batch", json={"requests": bodies})
    assert answer.status_code == 200, answer.text
    return np.asarray([r["controls"] for r in answer.json()["responses"]], dtype=np.float32)


def _inputs(bodies: list[dict], *, binary: bool, module=triton) -> list:
    inputs = []
    for name in INPUT_TENSORS:
        array = np.asarray([b[name] for b in bodies], dtype=np.float32)
        tensor = module.InferInput(name, list(array.shape), "FP32")
        tensor.set_data_from_numpy(array, binary_data=binary)
        inputs.append(tensor)
    return inputs


def test_health_and_metadata(client: triton.InferenceServerClient) -> None:
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("policy") and client.is_model_ready("policy", "7")
    assert not client.is_model_ready("broken") and not client.is_model_ready("policy", "8")
    assert client.get_server_metadata() == {"name": "dpc-service", "version": "0.1.0",
                                            "extensions": ["binary_tensor_data", "model_configuration", "statistics"]}
    meta = client.get_model_metadata("policy")
    assert (meta["name"], meta["versions"], meta["platform"]) == ("policy", ["7"], "onnxruntime_onnx")
    assert [(t["name"], t["shape"]) for t in meta["inputs"]] == [
        ("past_outputs", [-1, P, NY]), ("past_inputs", [-1, P, NU]), ("past_disturbances", [-1, P, ND]),
        ("output_lower", [-1, N, NY]), ("output_upper", [-1, N, NY]),
        ("input_lower", [-1, N, NU]), ("input_upper", [-1, N, NU]), ("disturbance_forecast", [-1, N, ND]),
        ("previous_controls", [-1, N, NU])]


def test_model_configuration(client: triton.InferenceServerClient) -> None:
    config = client.get_model_config("policy")
    assert {k: v for k, v in config.items() if k not in ("input", "parameters")} == {
        "name": "policy", "platform": "onnxruntime_onnx", "backend": "onnxruntime", "max_batch_size": 1024,
        "output": [{"name": "controls", "data_type": "TYPE_FP32", "dims": [N, NU]}]}
    assert config["input"] == [
        {"name": "past_outputs", "data_type": "TYPE_FP32", "dims": [P, NY], "optional": False},
        {"name": "past_inputs", "data_type": "TYPE_FP32", "dims": [P, NU], "optional": True},
        {"name": "past_disturbances", "data_type": "TYPE_FP32", "dims": [P, ND], "optional": True},
        {"name": "output_lower", "data_type": "TYPE_FP32", "dims": [N, NY], "optional": False},
        {"name": "output_upper", "data_type": "TYPE_FP32", "dims": [N, NY], "optional": False},
        {"name": "input_lower", "data_type": "TYPE_FP32", "dims": [N, NU], "optional": True},
        {"name": "input_upper", "data_type": "TYPE_FP32", "dims": [N, NU], "optional": True},
        {"name": "disturbance_forecast", "data_type": "TYPE_FP32", "dims": [N, ND], "optional": False},
        {"name": "previous_controls", "data_type": "TYPE_FP32", "dims": [N, NU], "optional": True}]
    assert config["parameters"]["model_version"] == {"string_value": "7"}
    assert config["parameters"]["sampling_time_s"] == {"string_value": "900.0"}
    assert client.get_model_config("policy", "7") == config


def test_repository_index_lists_loaded_and_broken_files(client: triton.InferenceServerClient) -> None:
    broken, policy = client.get_model_repository_index()
    assert policy == {"name": "policy", "version": "7", "state": "READY"}
    assert (broken["name"], broken["state"]) == ("broken", "UNAVAILABLE")
    assert broken["reason"].startswith("model 'broken': ") and "is not a loadable ONNX graph" in broken["reason"]


def test_errors_reach_the_client_with_their_message(client: triton.InferenceServerClient) -> None:
    cases = [
        (lambda: client.get_model_config("nope"), "404", "model 'nope' is not loaded; expected one of ['policy']"),
        (lambda: client.get_model_config("policy", "8"), "404",
         "model 'policy' is served at version '7', not '8'"),
        (lambda: client.get_inference_statistics("nope"), "404",
         "model 'nope' is not loaded; expected one of ['policy']"),
        (lambda: client.load_model("policy"), "404",
         "POST /v2/repository/models/policy/load: no such route; the Open Inference Protocol routes of this server "
         "are listed at /docs"),
    ]
    for call, status, message in cases:
        with pytest.raises(InferenceServerException) as raised:
            call()
        assert (raised.value.status(), raised.value.message()) == (status, message)
    wrong = _inputs(_bodies(1), binary=False)
    wrong[0] = triton.InferInput("past_outputs", [1, P + 1, NY], "FP32")
    wrong[0].set_data_from_numpy(np.zeros((1, P + 1, NY), dtype=np.float32), binary_data=False)
    with pytest.raises(InferenceServerException) as raised:
        client.infer("policy", wrong)
    assert (raised.value.status(), raised.value.message()) == (
        "422", f"past_outputs.shape: expected [B, {P}, {NY}] with B >= 1, got [1, {P + 1}, {NY}]")


INFER_CASES = {
    "json": {"binary": False, "binary_output": False},
    "binary": {"binary": True, "binary_output": True},
    "json-in-binary-out": {"binary": False, "binary_output": True},
    "gzip-request-binary": {"binary": True, "binary_output": True, "request_compression_algorithm": "gzip"},
    "gzip-request-json": {"binary": False, "binary_output": False, "request_compression_algorithm": "gzip"},
    "deflate-request": {"binary": True, "binary_output": False, "request_compression_algorithm": "deflate"},
    "gzip-both-ways": {"binary": False, "binary_output": False, "request_compression_algorithm": "gzip",
                       "response_compression_algorithm": "gzip"},
}


@pytest.mark.parametrize("case", list(INFER_CASES), ids=list(INFER_CASES))
def test_infer_equals_v1_control(server: LiveService, client: triton.InferenceServerClient, case: str) -> None:
    options = dict(INFER_CASES[case])
    binary, binary_output = options.pop("binary"), options.pop("binary_output")
    bodies = _bodies(3, seed=10)
    result = client.infer("policy", _inputs(bodies, binary=binary), request_id="triton-1",
                          outputs=[triton.InferRequestedOutput("controls", binary_data=binary_output)], **options)
    answer = result.get_response()
    assert (answer["model_name"], answer["model_version"], answer["id"]) == ("policy", "7", "triton-1")
    controls = result.as_numpy("controls")
    assert controls.dtype == np.float32 and controls.shape == (3, N, NU)
    np.testing.assert_array_equal(controls, _v1_controls(server, bodies))
    assert answer["parameters"]["fallback_rows"] == []


def test_a_large_answer_is_gzip_compressed_when_asked(server: LiveService) -> None:
    bodies = _bodies(40)
    asked = httpx.post(f"{server.url}/v1/control/batch", json={"requests": bodies},
                       headers={"Accept-Encoding": "gzip"})
    plain = httpx.post(f"{server.url}/v1/control/batch", json={"requests": bodies},
                       headers={"Accept-Encoding": "identity"})
    assert asked.headers["content-encoding"] == "gzip" and "content-encoding" not in plain.headers
    assert int(asked.headers["content-length"]) < int(plain.headers["content-length"]) / 2
    controls = [[r["controls"] for r in answer.json()["responses"]] for answer in (asked, plain)]
    assert controls[0] == controls[1] and len(controls[0]) == 40


def test_the_aio_client(server: LiveService) -> None:
    bodies = _bodies(2, seed=20)

    async def run() -> tuple[bool, dict, np.ndarray]:
        async with triton_aio.InferenceServerClient(server.host) as aio_client:
            ready = await aio_client.is_model_ready("policy")
            stats = await aio_client.get_inference_statistics("policy")
            result = await aio_client.infer("policy", _inputs(bodies, binary=True, module=triton_aio),
                                            request_compression_algorithm="gzip",
                                            response_compression_algorithm="gzip")
            return ready, stats, result.as_numpy("controls")

    ready, stats, controls = asyncio.run(run())
    assert ready and stats["model_stats"][0]["name"] == "policy"
    np.testing.assert_array_equal(controls, _v1_controls(server, bodies))


def test_statistics_count_the_inferences(client: triton.InferenceServerClient) -> None:
    (before,) = client.get_inference_statistics("policy")["model_stats"]
    client.infer("policy", _inputs(_bodies(4, seed=30), binary=True))
    bad = _inputs(_bodies(1), binary=False)[:-2]  # disturbance_forecast (and previous_controls) left out
    with pytest.raises(InferenceServerException):
        client.infer("policy", bad)
    (after,) = client.get_inference_statistics("policy")["model_stats"]
    assert (after["name"], after["version"]) == ("policy", "7")
    assert after["inference_count"] - before["inference_count"] == 4
    assert after["execution_count"] - before["execution_count"] == 1
    stats, old = after["inference_stats"], before["inference_stats"]
    assert stats["success"]["count"] - old["success"]["count"] == 1
    assert stats["fail"]["count"] - old["fail"]["count"] == 1
    assert stats["compute_infer"]["count"] == after["execution_count"]
    assert 0 < stats["compute_infer"]["ns"] < stats["success"]["ns"]  # the predict call is part of the request
    assert stats["queue"] == {"count": 0, "ns": 0}
    batch_four = [b for b in after["batch_stats"] if b["batch_size"] == 4]
    assert len(batch_four) == 1 and batch_four[0]["compute_infer"]["count"] >= 1
    assert abs(after["last_inference"] / 1e3 - time.time()) < 60
    everything = client.get_inference_statistics()["model_stats"]
    assert [m["name"] for m in everything] == ["policy"]


@pytest.mark.parametrize("kind", ["json", "binary"])
def test_the_bodies_the_kserve_sdk_sends(server: LiveService, kind: str) -> None:
    """kserve 0.21's ``InferenceRESTClient.infer(url, InferRequest(model_name="policy", ...))`` sent exactly
    these bytes (the model's probe request, id "kserve-1"), model_name included."""
    recorded = json.loads((KSERVE_BODIES / f"infer_{kind}.json").read_text())
    body = (KSERVE_BODIES / f"infer_{kind}.body").read_bytes()
    head = json.loads(body[:int(recorded["headers"].get("inference-header-content-length", len(body)))])
    assert (head["model_name"], head["id"], sorted(head)) == ("policy", "kserve-1", ["id", "inputs", "model_name"])
    answer = httpx.request(recorded["method"], server.url + recorded["path"], content=body,
                           headers=recorded["headers"])
    assert answer.status_code == 200, answer.text
    result = answer.json()
    assert (result["model_name"], result["model_version"], result["id"]) == ("policy", "7", "kserve-1")
    example = httpx.get(f"{server.url}/v1/models/policy/example").json()
    v1 = httpx.post(f"{server.url}/v1/control", json=example).json()["controls"]
    np.testing.assert_array_equal(np.asarray(result["outputs"][0]["data"], dtype=np.float32).reshape(1, N, NU),
                                  np.asarray([v1], dtype=np.float32))
    other = body.replace(b'"model_name":"policy"', b'"model_name":"others"', 1)  # same length: the header holds
    refused = httpx.post(server.url + recorded["path"], content=other, headers=recorded["headers"])
    assert (refused.status_code, refused.json()) == (
        400, {"error": "model_name: expected 'policy', the model of the route, got 'others'"})


def _rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS in /proc/{pid}/status")


def _gzip_of_zeros(size: int, *, piece: int = 16 << 20) -> bytes:
    """A valid gzip member of ``size`` zero bytes (a multiple of ``piece``), built in well under a second: one piece
    compressed with a full flush (which resets the window, so every piece compresses to the same bytes), repeated,
    then the trailer's CRC-32 and size."""
    zeros = bytes(piece)
    encoder = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = encoder.compress(zeros) + encoder.flush(zlib.Z_FULL_FLUSH)
    crc = 0
    for _ in range(size // piece):
        crc = zlib.crc32(zeros, crc)
    header = b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff"
    return b"".join([header, block * (size // piece), encoder.flush(), struct.pack("<II", crc, size & 0xFFFFFFFF)])


def test_a_gzip_bomb_is_refused_at_once_without_memory(server: LiveService) -> None:
    bomb = _gzip_of_zeros(1 << 30)  # 1 GiB of zeros: about 1 MB as sent, under the limit of 1 MiB
    small_bomb = _gzip_of_zeros(64 << 20)  # 64 MiB in 64 kB
    assert len(bomb) < 1 << 20 and len(small_bomb) < 70_000 and gzip.decompress(small_bomb) == bytes(64 << 20)
    rss_before = _rss_bytes(server.pid)
    for body, path in ((bomb, "/v2/models/policy/infer"), (small_bomb, "/v1/control"), (bomb, "/v1/control/batch")):
        start = time.perf_counter()
        answer = httpx.post(server.url + path, content=body, timeout=30,
                            headers={"Content-Encoding": "gzip", "Content-Type": "application/json"})
        seconds = time.perf_counter() - start
        key = "error" if path.startswith("/v2") else "detail"
        assert (answer.status_code, answer.json()) == (413, {key: "body: expected at most 1048576 bytes once "
                                                               "decoded (Content-Encoding: gzip), got more"})
        assert seconds < 2.0, f"{path}: {seconds:.2f} s"
    grown = _rss_bytes(server.pid) - rss_before
    assert grown < 16 << 20, f"the server grew by {grown / 2**20:.1f} MiB"
    nested = gzip.compress(small_bomb)  # a bomb in a bomb: one layer is decoded, the JSON parser meets gzip bytes
    answer = httpx.post(f"{server.url}/v1/control", content=nested, headers={"Content-Encoding": "gzip"})
    assert answer.status_code == 400 and answer.json()["detail"].startswith("body: malformed JSON")
    twice = httpx.post(f"{server.url}/v1/control", content=nested, headers={"Content-Encoding": "gzip, gzip"})
    assert (twice.status_code, twice.json()) == (415, {"detail": "Content-Encoding: expected one of ['identity', "
                                                                 "'gzip', 'x-gzip', 'deflate'], got 'gzip, gzip'"})
