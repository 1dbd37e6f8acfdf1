#!/usr/bin/env python3
"""Run a command against a freshly started inference service, then stop the service.

    python scripts/with_service.py --model-dir artifacts -- python -m emulator loop --url {url} --out reports/dpc

Starts ``python -m service`` on a free loopback port, waits until ``/readyz`` answers 200, runs the command with
every ``{url}`` replaced by the service's base URL, stops the service (SIGTERM, then SIGKILL) and exits with the
command's exit code (128 + N if a signal N ended it). Standard library only: the service runs in its own process.

Signals: the service and the command run in their own sessions, so that a Ctrl-C in the terminal reaches this
script alone. A SIGINT or SIGTERM to it is passed to the command once, and the script waits for the command to
finish its own handling (``emulator loop`` writes the report of the steps so far) before it stops the service;
before the command has started, the signal stops the service and ends the script (130 or 143).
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


class _Stopped(Exception):
    """A SIGINT or SIGTERM came before the command started."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _exit_code(returncode: int) -> int:
    """A process's exit code as a shell reports it: 128 + N for a process ended by signal N."""
    return 128 - returncode if returncode < 0 else returncode


def _loopback_ipv4(host: str) -> str:
    """``host`` if it is an IPv4 loopback address (``localhost`` is 127.0.0.1); raises ValueError otherwise."""
    import ipaddress

    if host == "localhost":
        return "127.0.0.1"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        address = None
    if address is None or address.version != 4:
        raise ValueError(f"--host: expected an IPv4 loopback address such as 127.0.0.1, got {host!r}")
    if not address.is_loopback:
        raise ValueError(f"--host: expected an IPv4 loopback address such as 127.0.0.1 (the service runs open, "
                         f"without API keys, for the command alone), got {host!r}")
    return host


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
    try:
        host = _loopback_ipv4(args.host)
    except ValueError as error:
        parser.error(str(error))
    if args.log is not None and args.log.is_dir():
        parser.error(f"--log: expected a file for the service's log, got the directory {args.log}")
    port = free_port(host)
    url = f"http://{host}:{port}"
    if args.log:
        args.log.parent.mkdir(parents=True, exist_ok=True)
    log = open(args.log, "ab") if args.log else None  # noqa: SIM115 - closed in finally
    running: list[subprocess.Popen[bytes]] = []  # the command, once started

    def on_signal(signum: int, frame: object) -> None:
        if not running:
            raise _Stopped(signum)
        if running[0].poll() is None:
            running[0].send_signal(signum)  # once: the command is in its own session, the terminal's goes here

    previous = {signum: signal.signal(signum, on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
    service = subprocess.Popen(
        [sys.executable, "-m", "service", "--model-dir", str(args.model_dir), "--host", host,
         "--port", str(port), "--workers", str(args.workers)],
        stdout=log, stderr=log, env=os.environ.copy(), start_new_session=True,
    )
    try:
        wait_ready(f"{url}/readyz", service, timeout_s=args.ready_timeout)
        print(f"service ready at {url} (pid {service.pid})", file=sys.stderr)
        running.append(subprocess.Popen([part.replace("{url}", url) for part in command], start_new_session=True))
        return _exit_code(running[0].wait())
    except _Stopped as stop:
        print(f"stopped by {stop} before the command started", file=sys.stderr)
        return 128 + stop.signum
    except ServiceStartError as error:
        where = f"; the service's log: {args.log}" if args.log else ""
        print(f"error: {error}{where}", file=sys.stderr)
        return 1
    except OSError as error:  # the command cannot be run
        print(f"error: cannot run {command[0]!r}: {error.strerror}", file=sys.stderr)
        return 127
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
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
