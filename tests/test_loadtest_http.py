"""The load-test command against a real uvicorn server (``python -m service``) on a free loopback port, a few
seconds per run, with a small ONNX policy of the toy plant's interface."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from emulator.__main__ import main
from emulator.control.client import ControlClient
from emulator.control.rbc import RuleBasedController
from emulator.loadtest.engine import FleetConfig, LoadConfig, LoadResult, make_fleet, open_client, run_fleet
from emulator.loadtest.report import summarize
from emulator.loop.comfort import ComfortConfig
from emulator.plant.disturbances import load_disturbances
from emulator.plant.envelope import load_envelope, save_envelope
from emulator.plant.hydronics import Hydronics
from tests.fixtures.live_service import live_service
from tests.fixtures.toy_plant import ZONES, toy_disturbances, toy_plant, write_toy_policy

pytestmark = pytest.mark.slow  # starting the server process takes seconds on a busy machine


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The base URL of ``python -m service`` serving the toy policy; stopped afterwards."""
    root = tmp_path_factory.mktemp("server")
    write_toy_policy(root / "models" / "policy.onnx")
    with live_service(root / "models", log=root / "service.log") as service:
        yield service.url


@pytest.fixture(scope="module")
def plant_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The toy plant's envelope and two days of its weather, as files for ``--envelope``/``--disturbances``."""
    root = tmp_path_factory.mktemp("plant")
    env, _, _ = toy_plant(ZONES)
    save_envelope(env, root / "envelope.npz")
    np.savez(root / "disturbances.npz", D=toy_disturbances(2 * 96 + 64).values)
    return root / "envelope.npz", root / "disturbances.npz"


def _loadtest(url: str, plant_files: tuple[Path, Path], out: Path, *extra: str) -> dict:
    envelope, disturbances = plant_files
    code = main(["loadtest", "--url", url, "--envelope", str(envelope), "--disturbances", str(disturbances),
                 "--days", "1", "--warmup-h", "2", "--buildings", "6", "--out", str(out), "--no-progress", *extra])
    assert code == 0
    return json.loads((out / "report.json").read_text())


@pytest.mark.parametrize("mode", [["--as-fast-as-possible"], ["--as-fast-as-possible", "--batch", "--batch-size",
                                                              "3"], ["--step-interval", "0.1"]],
                         ids=["as-fast-as-possible", "batch", "fixed-rate"])
def test_loadtest_against_uvicorn(server: str, plant_files: tuple[Path, Path], tmp_path: Path,
                                  mode: list[str]) -> None:
    report = _loadtest(server, plant_files, tmp_path / "load", "--duration", "1.5", *mode)
    sent = report["requests"]["sent"]
    assert sent >= 6 and report["requests"]["ok"] == sent
    assert report["requests"]["answered_by_status"] == {"200": sent} and report["requests"]["errors_by_type"] == {}
    assert report["outside_bounds"] == 0 and report["outside_bounds_entries"] == 0
    assert report["throughput_rps"] == pytest.approx(sent / report["elapsed_s"])
    assert 0 < report["latency_ms"]["p50"] <= report["latency_ms"]["p99"] <= report["latency_ms"]["max"]
    assert len(report["buildings"]) == 6 and sum(b["steps"] for b in report["buildings"]) == sent
    assert all(b["fallback_steps"] == 0 and b["input_violations"] == 0 for b in report["buildings"])
    # the run stopped by itself: nothing sent after the 1.5 s budget
    assert report["elapsed_s"] < 1.5 + 5.0
    if "--batch" in mode:
        assert report["requests"]["http_calls"] < sent
    if "--step-interval" in mode:  # 1.5 s at one step per 0.1 s: at most 15 requests per building
        assert max(b["requests"] for b in report["buildings"]) <= 15
    assert (tmp_path / "load" / "latency.png").stat().st_size > 10_000


def test_a_dead_service_is_counted_as_connection_errors(plant_files: tuple[Path, Path], server: str,
                                                        tmp_path: Path) -> None:
    """The contract is read from the live server; then the load goes to a port where nothing listens."""
    report = _loadtest_dead(server, plant_files)
    sent = report["requests"]["sent"]
    assert sent >= 6 and report["requests"]["ok"] == 0 and report["requests"]["answered_by_status"] == {}
    assert report["requests"]["errors_by_type"] == {"ConnectError": sent}
    assert report["fleet"]["fallback_steps"] == sent  # every step ran on the buildings' rule-based controllers


def _loadtest_dead(server: str, plant_files: tuple[Path, Path]) -> dict:
    envelope = load_envelope(plant_files[0])
    hyd = Hydronics.for_envelope(envelope)
    dist = load_disturbances(plant_files[1], envelope, steps=96, horizon=40)
    with httpx.Client(base_url=server) as http:
        template = ControlClient.connect(http, model=None, fallback=RuleBasedController(hyd, ts=envelope.ts),
                                         zone_names=envelope.zone_names, measured_names=dist.measured_names,
                                         u_min=hyd.u_min, u_max=hyd.u_max, ts=envelope.ts)
    fleet = make_fleet(template, envelope, hyd, dist, comfort=ComfortConfig(),
                       config=FleetConfig(buildings=3, warmup_h=2.0))

    async def go() -> LoadResult:
        async with open_client(f"http://127.0.0.1:{_free_port()}", timeout_s=1.0) as http:
            return await run_fleet(fleet, http, config=LoadConfig(duration_s=10.0, max_requests=12,
                                                                  as_fast_as_possible=True))

    return summarize(asyncio.run(go()), ts=envelope.ts)


@pytest.mark.parametrize("signum", [2, 15], ids=["SIGINT", "SIGTERM"])
def test_a_stopped_command_writes_the_report_so_far(server: str, plant_files: tuple[Path, Path], tmp_path: Path,
                                                     signum: int) -> None:
    import signal

    envelope, disturbances = plant_files
    out = tmp_path / "load"
    before = _control_requests(server)
    process = subprocess.Popen([sys.executable, "-m", "emulator", "loadtest", "--url", server, "--envelope",
                                str(envelope), "--disturbances", str(disturbances), "--days", "1", "--warmup-h", "2",
                                "--buildings", "3", "--duration", "60", "--step-interval", "0.05", "--out", str(out),
                                "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    while _control_requests(server) < before + 3 and time.monotonic() < deadline:  # the load has begun
        time.sleep(0.1)
    process.send_signal(signal.Signals(signum))
    stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 130, stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] is False and report["requests"]["sent"] == report["requests"]["ok"] > 0
    assert "STOPPED before its budget" in stdout and "the report holds the requests answered so far" in stderr
    assert "Traceback" not in stderr


def _control_requests(server: str) -> float:
    """POST /v1/control requests the server has answered with 200 so far (its /metrics)."""
    text = httpx.get(f"{server}/metrics", timeout=5.0).text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith('dpc_http_requests_total{route="/v1/control",') and 'status="200"' in line)
