"""``python -m service`` in its own process on a free loopback port, for tests that drive it over real HTTP.

    with live_service(model_dir, log=tmp_path / "service.log") as server:
        httpx.get(f"{server.url}/readyz")

The context waits until ``/readyz`` answers 200 (failing the test with the log if the process exits or does not
get ready within a minute) and stops the process afterwards (SIGTERM, then SIGKILL).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

__all__ = ["LiveService", "live_service"]

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class LiveService:
    """A running service."""

    url: str
    """Its base URL, ``http://127.0.0.1:<port>``."""
    host: str
    """``127.0.0.1:<port>``, as tritonclient takes it."""
    pid: int
    """The server's process id (one worker: the process that answers)."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def live_service(model_dir: Path, *, log: Path, ready_timeout_s: float = 60.0) -> Iterator[LiveService]:
    """Serve ``model_dir`` with ``python -m service`` (open, one worker) until the context ends."""
    port = _free_port()
    with log.open("wb") as log_file:
        process = subprocess.Popen([sys.executable, "-m", "service", "--model-dir", str(model_dir), "--host",
                                    "127.0.0.1", "--port", str(port), "--log-level", "WARNING"], cwd=REPO,
                                   stdout=log_file, stderr=log_file)
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + ready_timeout_s
            while True:
                if process.poll() is not None:
                    pytest.fail(f"the service exited with {process.returncode}: {log.read_text()[-2000:]}")
                try:
                    if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    pytest.fail(f"the service did not become ready within {ready_timeout_s:.0f} s")
                time.sleep(0.2)
            yield LiveService(url=url, host=f"127.0.0.1:{port}", pid=process.pid)
        finally:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
