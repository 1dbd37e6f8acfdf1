"""The scripts of the deployment: deploy/train-policy (the trainer image's entry point), deploy/smoke_check.py
(the check run inside the built image) and scripts/build-image's argument handling (the build itself needs root,
minutes and the network: it is run on its own, see docs/deployment.md)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import pytest

from tests.fixtures.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
TRAIN_POLICY = ROOT / "deploy" / "train-policy"
SMOKE_CHECK = ROOT / "deploy" / "smoke_check.py"
BUILD_IMAGE = ROOT / "scripts" / "build-image"

# A stand-in for `python` that records each call and writes the file named by --out, as the real commands do.
FAKE_PYTHON = """#!/bin/sh
echo "$*" >> "$FAKE_LOG"
out=""
while [ "$#" -gt 0 ]; do
    if [ "$1" = "--out" ]; then out=$2; fi
    shift
done
[ -n "$out" ] && mkdir -p "$(dirname "$out")" && echo "made by fake python" > "$out"
exit 0
"""


@pytest.fixture()
def fake_python(tmp_path: Path) -> dict[str, str]:
    """An environment whose ``python`` is FAKE_PYTHON, logging to ``tmp_path / "calls.log"``."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    script = bin_dir / "python"
    script.write_text(FAKE_PYTHON)
    script.chmod(0o755)
    return {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "FAKE_LOG": str(tmp_path / "calls.log")}


def _train(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["sh", str(TRAIN_POLICY), *args], env=env, capture_output=True, text=True, check=False)


def test_train_policy_runs_sysid_then_policy_and_moves_the_result_in_place(tmp_path: Path,
                                                                           fake_python: dict[str, str]) -> None:
    data = tmp_path / "data" / "building-7.csv"
    data.parent.mkdir()
    data.write_text("time\n")
    out = tmp_path / "models" / "building-7.onnx"
    result = _train(["--data", str(data), "--out", str(out), "--work", str(tmp_path / "work"),
                     "--sysid-args", "--epochs 2 --max-minutes 0.5", "--policy-args", "--updates 10"], fake_python)
    assert result.returncode == 0, result.stderr
    calls = (tmp_path / "calls.log").read_text().splitlines()
    assert calls == [
        f"-m training sysid --data {data} --out {tmp_path / 'work' / 'ssm'} --epochs 2 --max-minutes 0.5",
        f"-m training policy --ssm {tmp_path / 'work' / 'ssm'} --out {tmp_path / 'work' / 'policy.onnx'} --updates 10",
    ]
    assert out.read_text() == "made by fake python\n"
    assert sorted(path.name for path in out.parent.iterdir()) == ["building-7.onnx"]  # no partial file left
    assert f"wrote {out}" in result.stdout


def test_train_policy_emulates_data_only_when_asked(tmp_path: Path, fake_python: dict[str, str]) -> None:
    data = tmp_path / "data" / "sysid.csv"
    out = tmp_path / "models" / "policy.onnx"
    refused = _train(["--data", str(data), "--out", str(out)], fake_python)
    assert refused.returncode == 2
    assert f"--data '{data}' does not exist; give an existing CSV or --generate-days N" in refused.stderr
    made = _train(["--data", str(data), "--out", str(out), "--generate-days", "3", "--seed", "5",
                   "--work", str(tmp_path / "work")], fake_python)
    assert made.returncode == 0, made.stderr
    first = (tmp_path / "calls.log").read_text().splitlines()[0]
    assert first == f"-m emulator generate --days 3 --seed 5 --out {data}"
    assert out.exists()


@pytest.mark.parametrize(("args", "message"), [
    (["--out", "m.onnx"], "--data is required (a dataset CSV), got nothing"),
    (["--data", "d.csv"], "--out is required (the policy .onnx to write), got nothing"),
    (["--data", "d.csv", "--out", "m.pt"], "--out must end in .onnx (the service loads *.onnx), got 'm.pt'"),
    (["--data", "d.csv", "--out", "m.onnx", "--epochs", "3"], "unknown argument '--epochs'"),
    (["--data"], "--data needs a FILE"),
], ids=["no-data", "no-out", "out-not-onnx", "unknown-option", "missing-value"])
def test_train_policy_rejects_bad_arguments(args: list[str], message: str, fake_python: dict[str, str]) -> None:
    result = _train(args, fake_python)
    assert result.returncode == 2
    assert message in result.stderr
    assert not Path(fake_python["FAKE_LOG"]).exists()  # nothing ran


def test_train_policy_help_lists_every_option(fake_python: dict[str, str]) -> None:
    result = _train(["--help"], fake_python)
    assert result.returncode == 0
    for option in ("--data FILE", "--out FILE", "--work DIR", "--generate-days N", "--seed S", "--sysid-args",
                   "--policy-args"):
        assert option in result.stdout


# ---- deploy/smoke_check.py ----

def _load_smoke_check() -> ModuleType:
    return load_script(SMOKE_CHECK)


@pytest.mark.parametrize(("ny", "nu", "nd", "past", "horizon"), [(6, 7, 2, 32, 32), (1, 1, 1, 4, 8), (3, 2, 5, 1, 16)],
                         ids=["house", "single-zone", "short-past"])
def test_smoke_request_fits_the_model_and_stays_inside_its_limits(ny: int, nu: int, nd: int, past: int,
                                                                 horizon: int) -> None:
    smoke_check = _load_smoke_check()
    info = {"name": "b", "ny": ny, "nu": nu, "nd": nd, "past_window": past, "horizon": horizon,
            "input_min": [float(-j) for j in range(nu)], "input_max": [float(10 + j) for j in range(nu)]}
    body = smoke_check.control_request(info)
    shapes = {key: (len(value), len(value[0])) for key, value in body.items() if isinstance(value, list)}
    assert shapes == {"past_outputs": (past, ny), "output_lower": (horizon, ny), "output_upper": (horizon, ny),
                      "input_lower": (horizon, nu), "input_upper": (horizon, nu), "disturbance_forecast": (horizon, nd)}
    for j in range(nu):
        lo, hi = info["input_min"][j], info["input_max"][j]
        assert lo < body["input_lower"][0][j] < body["input_upper"][0][j] < hi
    assert body["model"] == "b"


def test_smoke_check_fails_when_the_service_does_not_start() -> None:
    command = json.dumps([sys.executable, "-c", "raise SystemExit(3)"])
    result = subprocess.run([sys.executable, str(SMOKE_CHECK), "--command", command, "--healthcheck", '["CMD", "true"]',
                             "--timeout", "20", "--allow-root"], capture_output=True, text=True, check=False)
    assert result.returncode == 1
    assert "smoke check FAILED: the service exited with code 3 before /readyz answered 200" in result.stderr


# ---- scripts/build-image (arguments only) ----

@pytest.mark.parametrize(("args", "message"), [
    (["--target", "gpu"], "--target must be one of [service, trainer], got 'gpu'"),
    (["--model", "/nonexistent/policy.onnx"], "--model must be an existing .onnx file, got '/nonexistent/policy.onnx'"),
    (["--pip-cert", "/nonexistent/ca.pem"], "--pip-cert must be an existing CA bundle file, got '/nonexistent/ca.pem'"),
    (["--frobnicate"], "unknown argument '--frobnicate'"),
], ids=["target", "model", "pip-cert", "unknown"])
def test_build_image_rejects_bad_arguments_before_building(args: list[str], message: str) -> None:
    result = subprocess.run(["bash", str(BUILD_IMAGE), *args], capture_output=True, text=True, check=False, timeout=30)
    assert result.returncode == 2
    assert message in result.stderr


def test_build_image_help_names_every_option() -> None:
    result = subprocess.run(["bash", str(BUILD_IMAGE), "--help"], capture_output=True, text=True, check=True)
    for option in ("--target", "--tag", "--model", "--no-verify", "--layers", "--rebuild-base", "--root", "--mirror",
                   "--build-arg", "--pip-cert", "--pip-find-links"):
        assert option in result.stdout


WITH_SERVICE = ROOT / "scripts" / "with_service.py"


def test_with_service_runs_the_command_against_the_started_service(tmp_path: Path) -> None:
    from tests.fixtures.onnx_models import write_policy_onnx

    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    probe = ("import sys, urllib.request; "
             "print(urllib.request.urlopen(sys.argv[1] + '/v1/models/policy').status)")
    done = subprocess.run([sys.executable, str(WITH_SERVICE), "--model-dir", str(tmp_path), "--log",
                           str(tmp_path / "service.log"), "--", sys.executable, "-c", probe, "{url}"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0 and done.stdout.strip() == "200", done.stderr
    assert '"msg":"service stopping"' in (tmp_path / "service.log").read_text()


def test_with_service_says_why_the_service_is_not_ready_at_once(tmp_path: Path) -> None:
    """An empty model directory: /readyz answers 503 once the service is up; that is final, so the script says
    why (the answer) and where the log is, instead of waiting out --ready-timeout."""
    done = subprocess.run([sys.executable, str(WITH_SERVICE), "--model-dir", str(tmp_path), "--ready-timeout", "50",
                           "--log", str(tmp_path / "service.log"), "--", "true"],
                          capture_output=True, text=True, timeout=40, cwd=ROOT)
    assert done.returncode == 1
    assert "readyz answered 503: " in done.stderr and f"no model loaded from {tmp_path}" in done.stderr
    assert f"the service's log: {tmp_path / 'service.log'}" in done.stderr


def test_with_service_names_a_command_it_cannot_run(tmp_path: Path) -> None:
    from tests.fixtures.onnx_models import write_policy_onnx

    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    done = subprocess.run([sys.executable, str(WITH_SERVICE), "--model-dir", str(tmp_path), "--log",
                           str(tmp_path / "service.log"), "--", "no-such-command-here", "{url}"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 127
    assert "error: cannot run 'no-such-command-here': No such file or directory" in done.stderr


def _default_signals() -> None:
    """In the child before exec: SIGINT, SIGTERM and SIGHUP at their default actions, whatever the test run inherited
    (a CI job in the background of a shell starts with SIGINT, a nohup'ed one with SIGHUP, ignored)."""
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_DFL)


@contextmanager
def _with_service_running(tmp_path: Path, script: str, *,
                          launcher: tuple[str, ...] = ()) -> Iterator[subprocess.Popen[str]]:
    """with_service.py (behind ``launcher``, e.g. nohup) running ``python -c script`` in a process group of its
    own (as a shell job), once the command has printed its first line; the group is killed if still there."""
    from tests.fixtures.onnx_models import write_policy_onnx

    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    process = subprocess.Popen([*launcher, sys.executable, str(WITH_SERVICE), "--model-dir", str(tmp_path), "--log",
                                str(tmp_path / "service.log"), "--", sys.executable, "-c", script],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                               start_new_session=True, preexec_fn=_default_signals)
    try:
        assert process.stdout is not None and process.stdout.readline().strip() == "command running"
        yield process
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        for pipe in (process.stdout, process.stderr):
            if pipe is not None:
                pipe.close()


def _assert_service_stopped(tmp_path: Path, stderr: str) -> None:
    service_pid = int(stderr.split("(pid ", 1)[1].split(")", 1)[0])
    with pytest.raises(ProcessLookupError):
        os.kill(service_pid, 0)
    assert '"msg":"service stopping"' in (tmp_path / "service.log").read_text()


@pytest.mark.parametrize(("signum", "to_group"), [(signal.SIGINT, True), (signal.SIGTERM, False),
                                                  (signal.SIGHUP, False)],
                         ids=["ctrl-c-to-the-group", "sigterm-to-the-script", "sighup-to-the-script"])
def test_with_service_lets_the_command_handle_a_signal_then_stops_the_service(
        tmp_path: Path, signum: signal.Signals, to_group: bool) -> None:
    """The command handles the signal slowly (0.5 s) and exits 3: the script waits for that, exits 3, and stops
    the service. A Ctrl-C reaches the whole group; a SIGTERM or SIGHUP sent to the script alone is passed on."""
    handled = tmp_path / "handled"
    slow = ("import signal, sys, time, pathlib\n"
            "def stop(signum, frame):\n"
            "    time.sleep(0.5)\n"
            f"    pathlib.Path({str(handled)!r}).write_text(signal.Signals(signum).name)\n"
            "    sys.exit(3)\n"
            "for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):\n"
            "    signal.signal(s, stop)\n"
            "print('command running', flush=True)\n"
            "time.sleep(60)\n")
    with _with_service_running(tmp_path, slow) as process:
        if to_group:
            os.killpg(process.pid, signum)
        else:
            process.send_signal(signum)
        _, stderr = process.communicate(timeout=30)
    assert process.returncode == 3, stderr
    assert handled.read_text() == signum.name  # reached the command once, and was waited for
    _assert_service_stopped(tmp_path, stderr)


def test_with_service_kills_a_command_that_outlives_a_second_signal(tmp_path: Path) -> None:
    stubborn = ("import signal, time\n"
                "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                "print('command running', flush=True)\n"
                "time.sleep(60)\n")
    with _with_service_running(tmp_path, stubborn) as process:
        process.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=30)
    assert process.returncode == 128 + signal.SIGKILL and "SIGTERM again: killing the command" in stderr
    _assert_service_stopped(tmp_path, stderr)


def test_with_service_reports_a_command_ended_by_a_signal_as_the_shell_does(tmp_path: Path) -> None:
    from tests.fixtures.onnx_models import write_policy_onnx

    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=1, nd=1)
    done = subprocess.run([sys.executable, str(WITH_SERVICE), "--model-dir", str(tmp_path), "--log",
                           str(tmp_path / "service.log"), "--", "sh", "-c", "kill -TERM $$"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 128 + signal.SIGTERM


@pytest.mark.parametrize(("option", "message"), [
    (["--host", "::1"], "--host: expected an IPv4 loopback address such as 127.0.0.1, got '::1'"),
    (["--host", "0.0.0.0"], "--host: expected an IPv4 loopback address such as 127.0.0.1 (the service runs open"),
    (["--host", "example.org"], "--host: expected an IPv4 loopback address such as 127.0.0.1, got 'example.org'"),
], ids=["ipv6", "all-interfaces", "name"])
def test_with_service_refuses_a_host_that_is_not_ipv4_loopback(tmp_path: Path, option: list[str],
                                                                message: str) -> None:
    done = subprocess.run([sys.executable, str(WITH_SERVICE), "--model-dir", str(tmp_path), *option, "--", "true"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr


def test_with_service_refuses_a_log_that_is_a_directory(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, str(WITH_SERVICE), "--model-dir", str(tmp_path), "--log", str(tmp_path),
                           "--", "true"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and f"--log: expected a file for the service's log, got the directory {tmp_path}" \
        in done.stderr


_HANDLES_SIGTERM = ("import signal, sys, time\n"
                    "signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(3))\n"
                    "print('command running', flush=True)\n"
                    "time.sleep(60)\n")


def test_with_service_takes_a_sigint_for_a_ctrl_c_and_still_passes_a_later_sigterm_on(tmp_path: Path) -> None:
    """A SIGINT to the script alone is not passed on (it is taken for a Ctrl-C, which the command got too), and it
    does not make the first SIGTERM a second signal: that one is passed on, and the command exits as it chooses."""
    with _with_service_running(tmp_path, _HANDLES_SIGTERM) as process:
        process.send_signal(signal.SIGINT)
        time.sleep(0.5)
        assert process.poll() is None  # the command did not get it: still running
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=30)
    assert process.returncode == 3 and "killing the command" not in stderr, stderr
    _assert_service_stopped(tmp_path, stderr)


def test_with_service_under_nohup_lets_a_hang_up_pass(tmp_path: Path) -> None:
    finished = tmp_path / "finished"
    script = ("import signal, time, pathlib\n"
              "print('command running', flush=True)\n"
              "time.sleep(1.5)\n"
              f"pathlib.Path({str(finished)!r}).write_text(str(signal.getsignal(signal.SIGHUP)))\n")
    with _with_service_running(tmp_path, script, launcher=("nohup",)) as process:
        os.killpg(process.pid, signal.SIGHUP)  # the terminal hangs up: the whole job gets it
        _, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stderr
    assert finished.read_text() == str(signal.SIG_IGN)  # ignored for the command too, as nohup meant
    _assert_service_stopped(tmp_path, stderr)
