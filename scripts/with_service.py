#!/usr/bin/env python3
"""Run a command against a freshly started inference service, then stop the service.

    python scripts/with_service.py --model-dir artifacts -- python -m emulator loop --url {url} --out reports/dpc

Starts ``python -m service`` on a free loopback port, waits until ``/readyz`` answers 200, runs the command with
every ``{url}`` replaced by the service's base URL, stops the service (SIGTERM, then SIGKILL) and exits with the
command's exit code (128 + N if a signal N ended it). Standard library only: the service runs in its own process.

Signals: the service and the command share this script's process group, so a terminal's Ctrl-C (SIGINT to the
group) or hang-up reaches all three, as before: the service shuts down at once, and the script waits for the
command to finish its own handling (``emulator loop`` writes the report of the steps so far, which needs no
service). A SIGINT is taken for such a Ctrl-C and not passed on; to stop the script alone, send it SIGTERM or
SIGHUP: that is passed to the command and waited for, then the service is stopped. A second signal of the same
kind kills the command (SIGKILL). A signal before the command started stops the service and ends the script (128 +
the signal). Signals ignored when the script starts (``nohup``) stay ignored, for the children too.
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


def stop_service(process: subprocess.Popen[bytes], *, timeout_s: float = 15.0) -> None:
    """SIGTERM, then SIGKILL if ``process`` has not exited within ``timeout_s``; returns once it has."""
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def wait_ready(url: str, process: subprocess.Popen[bytes], *, timeout_s: float,
               stopped: list[int] | None = None) -> None:
    """Poll ``url`` (``/readyz``) until it answers 200; raise :class:`ServiceStartError` if the process exits, if
    it answers another status (the service answers only once its models are loaded, so that is final: the message
    holds the answer, which says why per model) or on timeout, and :class:`_Stopped` as soon as ``stopped`` (the
    signals received) is not empty."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stopped:
            raise _Stopped(stopped[0])
        if process.poll() is not None:
            raise ServiceStartError(f"the service exited with code {process.returncode} during start-up")
        try:
            with urllib.request.urlopen(url, timeout=1.0) as response:
                if response.status == 200:
                    if stopped:  # came with this poll's answer
                        raise _Stopped(stopped[0])
                    return
        except urllib.error.HTTPError as error:
            body = error.read().decode("utf-8", "replace")[:2000]
            raise ServiceStartError(f"the service started but {url} answered {error.code}: {body}") from None
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.2)
    raise ServiceStartError(f"{url} did not answer 200 within {timeout_s:.0f} s")


_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _Stopped(Exception):
    """A signal came before the command started."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGINT, SIGTERM and SIGHUP while the script runs (those not ignored at its start). The handler never raises
    (a signal can land inside ``Popen``, after the fork, where an exception would lose the child): it records the
    signal and, once the command runs, acts on it. The first SIGTERM or SIGHUP is passed on, the first SIGINT is
    not (a Ctrl-C sent it to the whole process group, the command included); a second signal of a kind kills the
    command."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self.command: subprocess.Popen[bytes] | None = None
        self.seen: dict[int, int] = {}  # signals acted on, by number

    def __enter__(self) -> _Signals:
        self.previous = {signum: signal.signal(signum, self._on_signal) for signum in _SIGNALS
                         if signal.getsignal(signum) is not signal.SIG_IGN}  # nohup's ignored SIGHUP stays so
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)

    def _on_signal(self, signum: int, frame: object) -> None:
        self.received.append(signum)
        if self.command is not None:
            self._act(signum, group_sent=True)

    def started(self, command: subprocess.Popen[bytes]) -> None:
        """The command runs: act on the signals that came while it was being started (it may have missed them)."""
        missed = list(self.received)
        self.command = command
        for signum in missed:
            self._act(signum, group_sent=False)

    def _act(self, signum: int, *, group_sent: bool) -> None:
        command = self.command
        if command is None or command.poll() is not None:
            return
        self.seen[signum] = self.seen.get(signum, 0) + 1
        if self.seen[signum] == 1:
            if not (group_sent and signum == signal.SIGINT):
                command.send_signal(signum)
        else:
            print(f"{signal.Signals(signum).name} again: killing the command", file=sys.stderr)
            command.kill()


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
    with _Signals() as signals:
        service: subprocess.Popen[bytes] | None = None
        try:
            service = subprocess.Popen(
                [sys.executable, "-m", "service", "--model-dir", str(args.model_dir), "--host", host,
                 "--port", str(port), "--workers", str(args.workers)],
                stdout=log, stderr=log, env=os.environ.copy(),
            )
            wait_ready(f"{url}/readyz", service, timeout_s=args.ready_timeout, stopped=signals.received)
            print(f"service ready at {url} (pid {service.pid})", file=sys.stderr)
            child = subprocess.Popen([part.replace("{url}", url) for part in command])
            signals.started(child)
            return _exit_code(child.wait())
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
            if service is not None:
                stop_service(service)
            if log:
                log.close()


if __name__ == "__main__":
    sys.exit(main())
