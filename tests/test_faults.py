"""Faults, against a real ``python -m service`` process (uvicorn) on a free loopback port.

* a policy file replaced by a corrupt or truncated one and reloaded: refused, the old model keeps serving;
* reload while 50 clients are running: no failed request, both versions answer;
* the service killed mid-run: the closed-loop client falls back to the rule-based controller, counts every such
  step, and uses the service again once it is back;
* an empty model directory: live, not ready, a clear log line; an unreadable, missing or non-directory model
  directory, or an unreadable model file: live, not ready, an error naming the directory and the reason;
  logs on a full disk (stderr on /dev/full): the service still serves;
* SIGTERM: the request in flight finishes; under load no 5xx and no partial answer, only refused connections.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np
import pytest

from emulator.control.client import ControlClient
from emulator.control.observation import Observation
from emulator.control.rbc import RuleBasedController
from emulator.loop.comfort import ComfortConfig, comfort_bounds
from emulator.loop.harness import run_loop
from emulator.loop.trajectory import TrajectoryWriter, kpis_from_trajectory, read_trajectory, trajectory_columns
from tests.fixtures.onnx_models import random_request, write_policy_onnx
from tests.fixtures.toy_plant import toy_disturbances, toy_plant

REPO = Path(__file__).resolve().parents[1]
DIMS = {"ny": 2, "nu": 2, "nd": 1, "past_window": 4, "horizon": 8}
START_TIMEOUT_S = 60.0


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def without_dac_override() -> list[str]:
    """A command prefix that makes root obey file permissions (drops CAP_DAC_*), or [] when not root."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv: file permissions cannot be enforced")
    return [setpriv, "--bounding-set", "-dac_override,-dac_read_search"]


class ServiceProcess:
    """``python -m service`` on ``127.0.0.1:<port>``; its JSON logs (stderr) go to ``log_path``."""

    def __init__(self, model_dir: Path, *, log_path: Path | None, env: dict[str, str] | None = None,
                 prefix: Sequence[str] = (), port: int | None = None) -> None:
        self.model_dir = model_dir
        self.log_path = log_path
        self.port = port if port is not None else free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.prefix = list(prefix)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("DPC_")} | (env or {})
        self.process: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    def start(self) -> ServiceProcess:
        """Start the process (on the same port as before, when restarted) and wait until ``/healthz`` answers."""
        self._log = open(self.log_path, "ab") if self.log_path is not None else open(os.devnull, "wb")  # noqa: SIM115
        command = [*self.prefix, sys.executable, "-m", "service", "--model-dir", str(self.model_dir),
                   "--host", "127.0.0.1", "--port", str(self.port)]
        self.process = subprocess.Popen(command, cwd=REPO, env=self.env, stdout=self._log, stderr=self._log)
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"the service exited with {self.process.returncode}: {self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                time.sleep(0.05)
        raise RuntimeError(f"the service did not answer /healthz within {START_TIMEOUT_S} s: {self.log_tail()}")

    def kill(self) -> None:
        """SIGKILL: no shutdown at all."""
        self.signal(signal.SIGKILL)
        self.wait()

    def _running(self) -> subprocess.Popen[bytes]:
        if self.process is None:
            raise RuntimeError("the service was never started; call start() first")
        return self.process

    def signal(self, sig: signal.Signals) -> None:
        """Send ``sig`` to the process."""
        self._running().send_signal(sig)

    def wait(self, timeout: float = 30.0) -> int:
        """Wait for the process to exit; its return code."""
        code = self._running().wait(timeout)
        if self._log is not None:
            self._log.close()
        return code

    def stop(self) -> None:
        """SIGTERM, then SIGKILL if it is still running after 15 s."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.wait(15.0)
        except subprocess.TimeoutExpired:
            self.kill()

    def logs(self) -> list[dict[str, Any]]:
        """The JSON log lines written so far."""
        if self.log_path is None:
            raise RuntimeError("this service writes no log file (log_path=None)")
        lines = self.log_path.read_text(errors="replace").splitlines()
        return [json.loads(line) for line in lines if line.startswith("{")]

    def log_tail(self) -> str:
        """The last 2,000 characters of the log, for error messages."""
        return self.log_path.read_text(errors="replace")[-2000:] if self.log_path is not None else ""

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def write_model(path: Path, **kwargs: Any) -> Path:
    return write_policy_onnx(path, **DIMS, gain=2.0, **kwargs)


def control_body() -> dict[str, Any]:
    body = random_request(ny=DIMS["ny"], nu=DIMS["nu"], nd=DIMS["nd"], past_window=DIMS["past_window"],
                          horizon=DIMS["horizon"], seed=1)
    return {**body, "request_id": "fault-test"}


# Corrupt or truncated policy files -------------------------------------------------------------------------------

def _truncated(good: bytes, tmp: Path) -> bytes:
    return good[: len(good) // 2]


def _garbage(good: bytes, tmp: Path) -> bytes:
    return np.random.default_rng(0).bytes(len(good))


def _flipped(good: bytes, tmp: Path) -> bytes:
    return good[:16] + bytes(b ^ 0xFF for b in good[16:64]) + good[64:]


def _from_builder(**kwargs: Any) -> Any:
    def build(good: bytes, tmp: Path) -> bytes:
        return write_model(tmp / "bad.onnx", **kwargs).read_bytes()
    return build


CORRUPTIONS = {
    "empty": (lambda good, tmp: b"", "is not a loadable ONNX graph"),
    "truncated-half": (_truncated, "is not a loadable ONNX graph"),
    "random-bytes": (_garbage, "is not a loadable ONNX graph"),
    "header-flipped": (_flipped, "is not a loadable ONNX graph"),
    "output-off-contract": (_from_builder(kind="wrong_shape"), "controls has shape"),
    "probe-not-finite": (_from_builder(kind="nan"), "probe output is not finite"),
    "metadata-missing-key": (_from_builder(metadata_overrides={"horizon": None}), "missing keys ['horizon']"),
    "metadata-bad-schema": (_from_builder(metadata_overrides={"dpc_schema_version": "99"}),
                            "'dpc_schema_version' is '99'"),
    "metadata-numeric-names": (_from_builder(metadata_overrides={"output_names": "[1, 2]"}),
                               "'output_names' must be a list of strings, got [1, 2]"),
    "metadata-nan-sampling-time": (_from_builder(metadata_overrides={"sampling_time_s": "nan"}),
                                   "'sampling_time_s' must be a finite number > 0, got 'nan'"),
    "metadata-boolean-limit": (_from_builder(metadata_overrides={"input_min": "[true, 0.0]"}),
                               "input limits for 'input_0' must be finite numbers"),
}


@pytest.fixture(scope="module")
def reload_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServiceProcess, bytes]]:
    root = tmp_path_factory.mktemp("reload")
    good = write_model(root / "models" / "policy.onnx").read_bytes()
    with ServiceProcess(root / "models", log_path=root / "service.log") as service:
        yield service, good


@pytest.mark.parametrize("corruption", list(CORRUPTIONS), ids=list(CORRUPTIONS))
def test_a_corrupt_policy_file_is_refused_on_reload_and_the_old_one_keeps_serving(
        reload_service: tuple[ServiceProcess, bytes], tmp_path: Path, corruption: str) -> None:
    service, good = reload_service
    make, reason = CORRUPTIONS[corruption]
    with httpx.Client(base_url=service.url, timeout=10.0) as http:
        before = http.post("/v1/control", json=control_body()).json()
        (service.model_dir / "policy.onnx").write_bytes(make(good, tmp_path))  # in place, as a failed copy leaves it
        refused = http.post("/v1/models/policy/reload")
        after = http.post("/v1/control", json=control_body())
        ready = http.get("/readyz")
    assert refused.status_code == 422
    assert refused.json()["detail"].startswith("reload refused, the loaded model keeps serving: model 'policy'")
    assert reason in refused.json()["detail"]
    assert after.status_code == 200 and after.json() == before
    assert ready.status_code == 200 and ready.json()["models"] == {"policy": "ok"}


def test_a_good_file_after_refused_ones_reloads(reload_service: tuple[ServiceProcess, bytes]) -> None:
    service, good = reload_service
    newer = write_model(service.model_dir.parent / "v2.onnx", model_version="v2", seed=5)
    os.replace(newer, service.model_dir / "policy.onnx")
    with httpx.Client(base_url=service.url, timeout=10.0) as http:
        served_before = http.get("/v1/models/policy").json()["sha256"]
        reloaded = http.post("/v1/models/policy/reload")
        answer = http.post("/v1/control", json=control_body()).json()
    assert reloaded.status_code == 200, reloaded.text
    assert reloaded.json()["previous_sha256"] == served_before
    assert answer["model"]["version"] == "v2" and answer["model"]["sha256"] == reloaded.json()["model"]["sha256"]
    refusals = [e for e in service.logs() if e.get("msg") == "request" and e.get("status") == 422]
    assert len(refusals) >= len(CORRUPTIONS)
    assert not [e for e in service.logs() if e.get("level") == "ERROR" and e.get("msg") == "unexpected error"]


# Reload under load ------------------------------------------------------------------------------------------------

async def _clients_during_reloads(url: str, *, clients: int, reloads: int, versions: dict[str, Path],
                                  model_dir: Path) -> tuple[Counter[Any], Counter[str], list[int], list[int]]:
    """``clients`` loops of POST /v1/control while the served file is swapped and reloaded ``reloads`` times;
    returns (statuses, answers per model version, reload statuses, answers so far at each reload)."""
    statuses: Counter[Any] = Counter()
    served: Counter[str] = Counter()
    reload_statuses: list[int] = []
    answered_at_reload: list[int] = []
    body = json.dumps(control_body()).encode()
    stop = asyncio.Event()
    limits = httpx.Limits(max_connections=clients + 2, max_keepalive_connections=clients + 2)
    async with httpx.AsyncClient(base_url=url, timeout=30.0, limits=limits) as http:
        async def client() -> None:
            while not stop.is_set():
                try:
                    response = await http.post("/v1/control", content=body,
                                               headers={"Content-Type": "application/json"})
                except httpx.HTTPError as error:
                    statuses[type(error).__name__] += 1
                    continue
                statuses[response.status_code] += 1
                if response.status_code == 200:
                    served[response.json()["model"]["version"]] += 1

        tasks = [asyncio.create_task(client()) for _ in range(clients)]
        await asyncio.sleep(0.5)
        names = sorted(versions)
        for i in range(reloads):
            shutil.copyfile(versions[names[i % len(names)]], model_dir / "policy.tmp")
            os.replace(model_dir / "policy.tmp", model_dir / "policy.onnx")
            answered_at_reload.append(sum(served.values()))
            reload_statuses.append((await http.post("/v1/models/policy/reload")).status_code)
            await asyncio.sleep(0.1)
        stop.set()
        await asyncio.gather(*tasks)
    return statuses, served, reload_statuses, answered_at_reload


@pytest.mark.slow
def test_reload_while_50_clients_run_fails_no_request(tmp_path: Path) -> None:
    versions = {v: write_model(tmp_path / f"{v}.onnx", model_version=v, seed=i) for i, v in enumerate(("v1", "v2"))}
    (tmp_path / "models").mkdir()
    shutil.copyfile(versions["v1"], tmp_path / "models" / "policy.onnx")
    service = ServiceProcess(tmp_path / "models", log_path=tmp_path / "service.log", env={"DPC_ACCESS_LOG": "false"})
    with service:
        statuses, served, reloads, answered = asyncio.run(_clients_during_reloads(
            service.url, clients=50, reloads=10, versions=versions, model_dir=tmp_path / "models"))
    assert reloads == [200] * 10
    assert set(statuses) == {200}, statuses
    assert all(a < b for a, b in zip(answered, answered[1:], strict=False)), answered  # served through every swap
    assert set(served) == {"v1", "v2"} and sum(served.values()) == statuses[200]


# The service killed mid-run ---------------------------------------------------------------------------------------

class KillsTheServiceMidRun:
    """The DPC client, but the service is SIGKILLed before step ``kill_at`` and restarted before ``restart_at``."""

    name = "dpc"

    def __init__(self, client: ControlClient, service: ServiceProcess, *, kill_at: int, restart_at: int) -> None:
        self.client, self.service, self.kill_at, self.restart_at = client, service, kill_at, restart_at

    @property
    def last_fallback(self) -> bool:
        return self.client.last_fallback

    def step(self, obs: Observation) -> np.ndarray:
        if obs.k == self.kill_at:
            self.service.kill()
        if obs.k == self.restart_at:
            self.service.start()
        return self.client.step(obs)


@pytest.mark.slow
def test_the_client_falls_back_while_the_service_is_killed_and_recovers(tmp_path: Path) -> None:
    env, hyd, building = toy_plant(("living", "bedroom"))
    n, p = 32, 4
    names = {"output_names": json.dumps(list(env.zone_names)), "input_names": json.dumps(list(hyd.input_names)),
             "input_units": json.dumps(list(hyd.input_units)),
             "disturbance_names": json.dumps(["ambient_temperature"]), "disturbance_units": json.dumps(["degC"])}
    write_policy_onnx(tmp_path / "models" / "policy.onnx", ny=len(env.zone_names), nu=hyd.nu, nd=1,
                      past_window=p, horizon=n, gain=0.0, input_min=hyd.u_min.tolist(),
                      input_max=hyd.u_max.tolist(), metadata_overrides=names)
    steps, warmup, kill_at, restart_at = 14, 2, 3, 9
    dist = toy_disturbances(warmup + steps + n)
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=ComfortConfig())
    columns = trajectory_columns(env.zone_names, hyd.input_names, hyd.input_units, dist.measured_names,
                                 dist.measured_units)
    service = ServiceProcess(tmp_path / "models", log_path=tmp_path / "service.log")
    with service, httpx.Client(base_url=service.url) as http:
        client = ControlClient.connect(http, model="policy", fallback=RuleBasedController(hyd, ts=env.ts),
                                       zone_names=env.zone_names, measured_names=("ambient_temperature",),
                                       u_min=hyd.u_min, u_max=hyd.u_max, ts=env.ts, timeout_s=5.0, retries=1)
        controller = KillsTheServiceMidRun(client, service, kill_at=kill_at, restart_at=restart_at)
        with TrajectoryWriter(tmp_path / "run" / "trajectory.csv", columns) as writer:
            run_loop(building, dist, controller, writer, lower=lower, upper=upper, steps=steps, horizon=n,
                     u_min=hyd.u_min, u_max=hyd.u_max, warmup=RuleBasedController(hyd, ts=env.ts),
                     warmup_steps=warmup, progress=False)
    frame = read_trajectory(tmp_path / "run" / "trajectory.csv")
    down = restart_at - kill_at
    assert client.fallback_steps == down
    assert sum(client.fallback_reasons.values()) == down
    assert all(reason.startswith("transport:") for reason in client.fallback_reasons), client.fallback_reasons
    flags = frame["fallback"].to_numpy(int).tolist()
    assert flags == [0] * kill_at + [1] * down + [0] * (steps - restart_at)
    kpis = kpis_from_trajectory(frame, ts=env.ts)
    assert kpis.fallback_steps == down and kpis.input_violations == 0 and kpis.steps == steps
    assert np.isfinite(frame.to_numpy(float)).all()


# Start-up with a bad model directory ------------------------------------------------------------------------------

def test_an_empty_model_dir_is_live_not_ready_with_a_clear_log(tmp_path: Path) -> None:
    (tmp_path / "models").mkdir()
    service = ServiceProcess(tmp_path / "models", log_path=tmp_path / "service.log")
    with service, httpx.Client(base_url=service.url) as http:
        live, ready, v2_ready = http.get("/healthz"), http.get("/readyz"), http.get("/v2/health/ready")
        control = http.post("/v1/control", json=control_body())
    assert live.status_code == 200 and live.json()["status"] == "ok"
    assert ready.status_code == 503
    assert ready.json() == {"status": "unavailable", "models": {"*": f"no model loaded from {tmp_path / 'models'}"}}
    assert v2_ready.status_code == 400 and v2_ready.json() == {"ready": False}
    assert control.status_code == 503 and "no model is loaded" in control.json()["detail"]
    warnings = [e for e in service.logs() if e["level"] == "WARNING" and e["logger"] == "service.registry"]
    assert [(e["msg"], e["model_dir"]) for e in warnings] == [
        ("no model loaded: control routes answer 503", str(tmp_path / "models"))]


def _unreadable_dir(root: Path) -> Path:
    write_model(root / "models" / "policy.onnx")
    (root / "models").chmod(0o000)
    return root / "models"


def _not_a_dir(root: Path) -> Path:
    (root / "models").write_bytes(b"a file, not a directory")
    return root / "models"


def _missing(root: Path) -> Path:
    return root / "no-such-dir"


BAD_DIRS = {"unreadable": (_unreadable_dir, "Permission denied"), "not-a-directory": (_not_a_dir, "Not a directory"),
            "missing": (_missing, "No such file or directory")}


@pytest.mark.parametrize("bad", list(BAD_DIRS), ids=list(BAD_DIRS))
def test_a_bad_model_dir_at_start_up_gives_a_clear_error(tmp_path: Path, bad: str) -> None:
    make, reason = BAD_DIRS[bad]
    (tmp_path / "work").mkdir()
    model_dir = make(tmp_path / "work")
    prefix = without_dac_override() if bad == "unreadable" else []
    service = ServiceProcess(model_dir, log_path=tmp_path / "service.log", prefix=prefix)
    try:
        with service, httpx.Client(base_url=service.url) as http:
            live, ready = http.get("/healthz"), http.get("/readyz")
    finally:
        if model_dir.is_dir() or bad == "unreadable":
            model_dir.chmod(0o755)
    assert live.status_code == 200
    assert ready.status_code == 503 and reason in ready.json()["models"]["*"], ready.text
    errors = [e for e in service.logs() if e["level"] == "ERROR" and e["logger"] == "service.registry"]
    assert len(errors) == 1, service.log_tail()
    assert errors[0]["model_dir"] == str(model_dir) and reason in errors[0]["error"], errors


def _unreadable_file(path: Path) -> list[str]:
    path.chmod(0o000)
    return without_dac_override()


def _truncated_file(path: Path) -> list[str]:
    path.write_bytes(path.read_bytes()[:1000])  # what a copy onto a full disk leaves
    return []


def _numeric_names_file(path: Path) -> list[str]:
    write_model(path, metadata_overrides={"output_names": "[1, 2]"})  # loads in onnxruntime, wrong in its metadata
    return []


BAD_FILES = {"unreadable": (_unreadable_file, "cannot read ", "Permission denied"),
             "truncated": (_truncated_file, "", "is not a loadable ONNX graph"),
             "numeric-names": (_numeric_names_file, "", "'output_names' must be a list of strings")}


@pytest.mark.parametrize("bad", list(BAD_FILES), ids=list(BAD_FILES))
def test_a_bad_model_file_at_start_up_is_not_loaded_and_says_why(tmp_path: Path, bad: str) -> None:
    make, start, reason = BAD_FILES[bad]
    write_model(tmp_path / "models" / "other.onnx")
    prefix = make(write_model(tmp_path / "models" / "policy.onnx"))
    service = ServiceProcess(tmp_path / "models", log_path=tmp_path / "service.log", prefix=prefix)
    with service, httpx.Client(base_url=service.url) as http:
        ready = http.get("/readyz")
        served = http.post("/v1/control", json={**control_body(), "model": "other"})
        refused = http.post("/v1/control", json={**control_body(), "model": "policy"})
    assert ready.status_code == 200 and ready.json()["models"]["other"] == "ok"  # ready: one model answers
    assert ready.json()["models"]["policy"].startswith(f"not loaded: model 'policy': {start}")
    assert reason in ready.json()["models"]["policy"]
    assert served.status_code == 200  # the good model next to it serves
    assert refused.status_code == 404 and refused.json()["detail"] == "model 'policy' is not loaded; expected one " \
        "of ['other']"
    errors = [e for e in service.logs() if e["level"] == "ERROR"]
    assert [(e["msg"], e["model"]) for e in errors] == [("model not loaded", "policy")]
    assert reason in errors[0]["error"]


def test_logs_on_a_full_disk_do_not_stop_the_service(tmp_path: Path) -> None:
    write_model(tmp_path / "models" / "policy.onnx")
    service = ServiceProcess(tmp_path / "models", log_path=Path("/dev/full"))
    with service, httpx.Client(base_url=service.url) as http:
        answers = [http.post("/v1/control", json=control_body()) for _ in range(20)]
        ready = http.get("/readyz")
    assert [a.status_code for a in answers] == [200] * 20 and ready.status_code == 200


# Keep-alive -------------------------------------------------------------------------------------------------------

CLIENT_IDLE_S = 5.0
"""httpx's default keep-alive expiry: a pooled connection idle for up to this long is reused."""


def _get_healthz(sock: socket.socket) -> bytes:
    """GET /healthz on an open connection; the status line, or b"" when the server had closed the connection."""
    try:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = sock.recv(4096)
            if not chunk:
                return b""
            data += chunk
    except (ConnectionResetError, BrokenPipeError):
        return b""
    head, body = data.split(b"\r\n\r\n", 1)
    lengths = [line.split(b":")[1] for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")]
    length = int(lengths[0])
    while len(body) < length:
        body += sock.recv(4096)
    return head.split(b"\r\n", 1)[0]


def test_an_idle_keep_alive_connection_outlives_the_clients_idle_timeout(tmp_path: Path) -> None:
    """Otherwise the server closes a pooled connection just as a client reuses it, and that request fails with a
    ReadError without ever reaching the app (seen once in a 10-minute soak)."""
    (tmp_path / "models").mkdir()
    service = ServiceProcess(tmp_path / "models", log_path=tmp_path / "service.log")
    with service, socket.create_connection(("127.0.0.1", service.port), timeout=10.0) as sock:
        first = _get_healthz(sock)
        time.sleep(CLIENT_IDLE_S + 1.0)
        second = _get_healthz(sock)
    assert first == b"HTTP/1.1 200 OK"
    assert second == b"HTTP/1.1 200 OK"  # the connection was still open after the client's idle timeout


# SIGTERM ------------------------------------------------------------------------------------------------------------

def test_sigterm_lets_the_request_in_flight_finish(tmp_path: Path) -> None:
    write_model(tmp_path / "models" / "policy.onnx", kind="slow", delay_iterations=30_000)
    service = ServiceProcess(tmp_path / "models", log_path=tmp_path / "service.log").start()
    with httpx.Client(base_url=service.url, timeout=60.0) as http:
        started = time.perf_counter()
        http.post("/v1/control", json=control_body())
        one_request_s = time.perf_counter() - started
        result: dict[str, Any] = {}
        sender = threading.Thread(target=lambda: result.update(r=http.post("/v1/control", json=control_body())))
        sender.start()
        time.sleep(min(0.2, one_request_s / 3))  # the request is being computed
        service.signal(signal.SIGTERM)
        sender.join(60.0)
        code = service.wait(30.0)
    assert one_request_s > 0.1  # the slow model leaves time to send SIGTERM during the request
    assert result["r"].status_code == 200 and len(result["r"].json()["controls"]) == DIMS["horizon"]
    assert code in (0, -signal.SIGTERM)  # uvicorn re-raises the signal once it has shut down
    messages = [e["msg"] for e in service.logs()]
    assert messages.index("service stopping") < messages.index("Application shutdown complete.")
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{service.url}/healthz", timeout=2.0)


def test_sigterm_under_load_gives_no_5xx_and_no_partial_answer(tmp_path: Path) -> None:
    write_model(tmp_path / "models" / "policy.onnx")
    service = ServiceProcess(tmp_path / "models", log_path=None, env={"DPC_ACCESS_LOG": "false"}).start()
    outcomes: Counter[Any] = Counter()
    stop = threading.Event()
    body = control_body()

    def client() -> None:
        with httpx.Client(base_url=service.url, timeout=30.0) as http:
            while not stop.is_set():
                try:
                    response = http.post("/v1/control", json=body)
                except httpx.TransportError as error:
                    outcomes[type(error).__name__] += 1
                    time.sleep(0.01)
                    continue
                try:
                    complete = len(response.json()["controls"]) == DIMS["horizon"]
                except (ValueError, KeyError):
                    complete = False
                outcomes[response.status_code if complete else f"partial {response.status_code}"] += 1

    threads = [threading.Thread(target=client) for _ in range(12)]
    for thread in threads:
        thread.start()
    time.sleep(1.0)
    service.signal(signal.SIGTERM)
    code = service.wait(30.0)
    time.sleep(0.2)
    stop.set()
    for thread in threads:
        thread.join(30.0)
    assert outcomes[200] > 0 and code in (0, -signal.SIGTERM)
    assert set(outcomes) <= {200, "ConnectError", "ReadError", "RemoteProtocolError"}, outcomes
    assert outcomes["ConnectError"] > 0  # the clients kept trying after the shutdown and were refused
