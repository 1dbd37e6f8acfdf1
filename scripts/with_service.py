#!/usr/bin/env python3
"""Run a command against a freshly started inference service, then stop the service.

    python scripts/with_service.py --model-dir artifacts -- python -m emulator loop --url {url} --out reports/dpc

Starts ``python -m service`` on a free loopback port, waits until ``/readyz`` answers 200, runs the command with
every ``{url}`` replaced by the service's base URL, stops the service (SIGTERM, then SIGKILL) and exits with the
command's exit code. Standard library only: the service runs in its own process.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path


class ServiceStartError(RuntimeError):
    """The service did not become ready in time, or exited during start-up."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def wait_ready(url: str, process: subprocess.Popen[bytes], *, timeout_s: float) -> None:
    """Poll ``url`` (``/readyz``) until it answers 200; raise :class:`ServiceStartError` if the process exits, if
    it answers another status (the service answers only once its models are loaded, so that is final: the message
    holds the answer, which says why per model) or on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise ServiceStartError(f"the service exited with code {process.returncode} during start-up")
        try:
            with urllib.request.urlopen(url, timeout=1.0) as response:
                if response.status == 200:
                    return
        except urllib.error.HTTPError as error:
            body = error.read().decode("utf-8", "replace")[:2000]
            raise ServiceStartError(f"the service started but {url} answered {error.code}: {body}") from None
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.2)
    raise ServiceStartError(f"{url} did not answer 200 within {timeout_s:.0f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model-dir", type=Path, required=True, help="directory of *.onnx policies to serve")
    parser.add_argument("--host", default="127.0.0.1", help="loopback address to bind (default 127.0.0.1)")
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes (default 1)")
    parser.add_argument("--ready-timeout", type=float, default=60.0, help="seconds to wait for /readyz (default 60)")
    parser.add_argument("--log", type=Path, default=None, help="file for the service's log (default: stderr)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command; {url} is substituted")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to run after --")
    port = free_port(args.host)
    url = f"http://{args.host}:{port}"
    if args.log:
        args.log.parent.mkdir(parents=True, exist_ok=True)
    log = open(args.log, "ab") if args.log else None  # noqa: SIM115 - closed in finally
    service = subprocess.Popen(
        [sys.executable, "-m", "service", "--model-dir", str(args.model_dir), "--host", args.host,
         "--port", str(port), "--workers", str(args.workers)],
        stdout=log, stderr=log, env=os.environ.copy(),
    )
    try:
        wait_ready(f"{url}/readyz", service, timeout_s=args.ready_timeout)
        print(f"service ready at {url} (pid {service.pid})", file=sys.stderr)
        return subprocess.call([part.replace("{url}", url) for part in command])
    except ServiceStartError as error:
        where = f"; the service's log: {args.log}" if args.log else ""
        print(f"error: {error}{where}", file=sys.stderr)
        return 1
    except OSError as error:  # the command cannot be run
        print(f"error: cannot run {command[0]!r}: {error.strerror}", file=sys.stderr)
        return 127
    finally:
        service.send_signal(signal.SIGTERM)
        try:
            service.wait(timeout=15)
        except subprocess.TimeoutExpired:
            service.kill()
            service.wait()
        if log:
            log.close()


if __name__ == "__main__":
    sys.exit(main())
