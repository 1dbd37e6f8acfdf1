"""Check a built service image from the inside: run by ``scripts/build-image`` through ``buildah run``.

Standard library only (it runs on the image's own Python, which has no test tools). It starts the image's command
on a free loopback port, waits for ``/readyz``, asks ``/v1/models`` for the first model's dimensions and limits,
POSTs one ``/v1/control`` request built from them, and checks the answer (status 200, N x nu controls, each inside
the requested input bounds, finite). Then it runs the image's HEALTHCHECK command against the running server,
checks that the process is not root and that ``import torch`` fails, and stops the server with SIGTERM.

    python /smoke/smoke_check.py --command '["sh", "-c", "exec python -m service ..."]' --healthcheck '[...]'

Exits 0 when every check passed, 1 with the failed check on stderr otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from typing import Any

__all__ = ["SmokeError", "control_request", "main"]


class SmokeError(RuntimeError):
    """A check of the image failed; the message says which one, with what was expected and what was seen."""


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _http(method: str, url: str, body: dict[str, Any] | None = None, *, timeout_s: float = 10.0) -> tuple[int, Any]:
    """One HTTP call; returns (status, decoded JSON body or None)."""
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            status, raw = response.status, response.read()
    except urllib.error.HTTPError as error:
        status, raw = error.code, error.read()
    try:
        return status, json.loads(raw) if raw else None
    except json.JSONDecodeError:
        return status, raw.decode(errors="replace")


def _wait_ready(base: str, server: subprocess.Popen[bytes], *, timeout_s: float) -> None:
    """Poll ``/readyz`` until 200; raises :class:`SmokeError` if the server exits or the time runs out."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SmokeError(f"the service exited with code {server.returncode} before /readyz answered 200")
        try:
            status, body = _http("GET", f"{base}/readyz", timeout_s=2.0)
        except OSError as error:
            last = f"{type(error).__name__}: {error}"
        else:
            if status == 200:
                return
            last = f"status {status}: {body}"
        time.sleep(0.5)
    raise SmokeError(f"/readyz did not answer 200 within {timeout_s:.0f} s; last: {last}")


def control_request(info: dict[str, Any]) -> dict[str, Any]:
    """A valid ``/v1/control`` body for a model described by ``GET /v1/models`` (``info`` is one entry).

    Past outputs at 21 degC, comfort band [20, 23] degC, disturbances 0, input bounds the inner 80 % of the
    model's physical limits (so that clipping into the request's bounds, not the model's, is what is checked).
    """
    horizon, past, ny, nd = info["horizon"], info["past_window"], info["ny"], info["nd"]
    lower = [lo + 0.1 * (hi - lo) for lo, hi in zip(info["input_min"], info["input_max"], strict=True)]
    upper = [lo + 0.9 * (hi - lo) for lo, hi in zip(info["input_min"], info["input_max"], strict=True)]
    return {
        "model": info["name"],
        "past_outputs": [[21.0] * ny for _ in range(past)],
        "output_lower": [[20.0] * ny for _ in range(horizon)],
        "output_upper": [[23.0] * ny for _ in range(horizon)],
        "input_lower": [list(lower) for _ in range(horizon)],
        "input_upper": [list(upper) for _ in range(horizon)],
        "disturbance_forecast": [[0.0] * nd for _ in range(horizon)],
        "request_id": "image-smoke-check",
    }


def _check_control(base: str) -> str:
    """Ask for the models, POST one control request, check the answer; returns a one-line summary."""
    status, listing = _http("GET", f"{base}/v1/models")
    if status != 200 or not isinstance(listing, dict) or not listing.get("models"):
        raise SmokeError(f"GET /v1/models: expected 200 with at least one model, got {status}: {listing}")
    info = listing["models"][0]
    body = control_request(info)
    status, answer = _http("POST", f"{base}/v1/control", body)
    if status != 200 or not isinstance(answer, dict):
        raise SmokeError(f"POST /v1/control: expected 200, got {status}: {answer}")
    controls = answer["controls"]
    if len(controls) != info["horizon"] or any(len(row) != info["nu"] for row in controls):
        raise SmokeError(f"controls: expected {info['horizon']} rows of {info['nu']}, got "
                         f"{len(controls)} rows of {sorted({len(row) for row in controls})}")
    for t, (row, lo_row, hi_row) in enumerate(zip(controls, body["input_lower"], body["input_upper"], strict=True)):
        for j, (u, lo, hi) in enumerate(zip(row, lo_row, hi_row, strict=True)):
            if not (math.isfinite(u) and lo - 1e-5 <= u <= hi + 1e-5):
                raise SmokeError(f"controls[{t}][{j}] = {u} is not finite inside the input bounds [{lo}, {hi}]")
    if answer.get("request_id") != body["request_id"]:
        raise SmokeError(f"request_id: expected {body['request_id']!r}, got {answer.get('request_id')!r}")
    return (f"POST /v1/control on model {info['name']!r}: 200, {len(controls)}x{info['nu']} controls inside the "
            f"bounds, {answer.get('clipped')} entries clipped")


def _check_no_torch() -> str:
    """``import torch`` must fail in the image (the service image installs only the .[service] extra)."""
    result = subprocess.run([sys.executable, "-c", "import torch"], capture_output=True, text=True, check=False)
    if result.returncode == 0:
        raise SmokeError("'import torch' succeeded in the service image; expected ModuleNotFoundError")
    if "ModuleNotFoundError" not in result.stderr:
        raise SmokeError(f"'import torch' failed, but not with ModuleNotFoundError: {result.stderr.strip()[-200:]}")
    return "import torch: ModuleNotFoundError"


def _check_healthcheck(healthcheck: list[str], env: dict[str, str]) -> str:
    """Run the image's HEALTHCHECK test (``["CMD", ...]`` or ``["CMD-SHELL", "..."]``) against the server."""
    if not healthcheck or healthcheck[0] not in ("CMD", "CMD-SHELL"):
        raise SmokeError(f"HEALTHCHECK: expected a test starting with CMD or CMD-SHELL, got {healthcheck}")
    argv = healthcheck[1:] if healthcheck[0] == "CMD" else ["/bin/sh", "-c", healthcheck[1]]
    result = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=30, check=False)
    if result.returncode != 0:
        raise SmokeError(f"HEALTHCHECK exited {result.returncode}, expected 0: {result.stderr.strip()[-300:]}")
    return "HEALTHCHECK: exit 0"


def main(argv: list[str] | None = None) -> int:
    """Run every check; returns 0 when all passed, 1 otherwise."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--command", required=True, help="the image's command as a JSON list (entrypoint + cmd)")
    parser.add_argument("--healthcheck", required=True, help="the image's HEALTHCHECK test as a JSON list")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for /readyz (default 120)")
    parser.add_argument("--allow-root", action="store_true",
                        help="skip the non-root check (when checking a venv outside the image)")
    args = parser.parse_args(argv)
    port = _free_port()
    env = {**os.environ, "DPC_HOST": "127.0.0.1", "DPC_PORT": str(port)}
    base = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(json.loads(args.command), env=env)
    try:
        _wait_ready(base, server, timeout_s=args.timeout)
        if os.getuid() == 0 and not args.allow_root:
            raise SmokeError("the service runs as uid 0; expected the image's non-root USER")
        lines = [f"uid {os.getuid()}" + (": not root" if os.getuid() != 0 else ": root allowed"), _check_control(base),
                 _check_healthcheck(json.loads(args.healthcheck), env), _check_no_torch()]
    except SmokeError as error:
        print(f"smoke check FAILED: {error}", file=sys.stderr)
        return 1
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
    for line in lines:
        print(f"smoke check ok: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
