#!/usr/bin/env python3
"""Where the service saturates on this machine: sweep the load-test fleet size with 1 and 2 uvicorn workers.

    .venv/bin/python benchmarks/bench_loadtest.py                       # synthetic paper-size policy, ~6 min
    .venv/bin/python benchmarks/bench_loadtest.py --model-dir artifacts # the exported policy.onnx
    .venv/bin/python benchmarks/bench_loadtest.py --buildings 8 64 --workers 1 --modes single --duration 5

For every worker count it starts ``python -m service`` on a free loopback port (access log on, as deployed), and
for every mode (``single``: POST /v1/control; ``batch``: POST /v1/control/batch, up to 64 per call) and fleet size
it runs ``python -m emulator loadtest --as-fast-as-possible`` (closed-loop concurrency = number of buildings) on
the built-in house for ``--duration`` seconds. Per row it prints throughput, latency p50/p99, errors, and, over
the load phase only, the CPU used by the server (its process and every worker, sampled from /proc), by the
load-test client (its own process time), in cores, and the share of all cores busy with anything ("busy").
The saturating resource is named by this rule: the machine's CPU when server + client use >= 85 % of all cores,
or when the machine is >= 85 % busy (shared: other work takes the rest), else the client when it uses >= 85 %
of its single core, else the server's workers when they use >= 85 % of a core each, else none (latency-bound).
Results also go to ``--out`` as JSON.

The client and the server share the machine's cores, so on a 2-core machine the client's own CPU is part of the
picture: that is what the columns are for. The load average at the start of each row tells how busy the machine
was with other work.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from scripts.with_service import ServiceStartError, free_port, wait_ready  # noqa: E402

SATURATED = 0.85
"""Share of a resource's cores in use from which it counts as saturated."""


def tree_cpu_s(pid: int) -> float:
    """CPU time (user + system) of ``pid`` and all its living descendants, s (from /proc)."""
    ticks = os.sysconf("SC_CLK_TCK")
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(entry.name)] = int(fields[1])
        times[int(entry.name)] = (int(fields[11]) + int(fields[12])) / ticks
    family, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [child for child, ppid in parents.items() if ppid == parent and child not in family]
        family.update(children)
        frontier.extend(children)
    return sum(times.get(p, 0.0) for p in family)


def write_synthetic_policy(model_dir: Path) -> Path:
    """A paper-size MLP policy (tests/fixtures/onnx_models.py ``mlp`` kind, 4 x 100) with the built-in house's
    interface."""
    from emulator.plant.hydronics import Hydronics
    from emulator.plant.six_zone_house import builtin_house
    from tests.fixtures.onnx_models import write_policy_onnx

    env = builtin_house()
    hyd = Hydronics.for_envelope(env)
    measured = ("ambient_temperature", "global_horizontal_irradiance")
    names = {"output_names": json.dumps(list(env.zone_names)), "input_names": json.dumps(list(hyd.input_names)),
             "input_units": json.dumps(list(hyd.input_units)), "disturbance_names": json.dumps(list(measured)),
             "disturbance_units": json.dumps(["degC", "W/m2"])}
    return write_policy_onnx(model_dir / "policy.onnx", ny=env.nz, nu=hyd.nu, nd=len(measured), past_window=32,
                             horizon=32, kind="mlp", hidden=(100, 100, 100, 100), seed=0,
                             input_min=hyd.u_min.tolist(), input_max=hyd.u_max.tolist(), metadata_overrides=names)


class Sampler(threading.Thread):
    """Samples (unix time, machine busy jiffies, machine total jiffies, server CPU s) every ``period_s``."""

    def __init__(self, server_pid: int, *, period_s: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.pid, self.period = server_pid, period_s
        self.samples: list[tuple[float, float, float, float]] = []
        self.stop = threading.Event()

    def sample(self) -> None:
        busy, total = machine_busy()
        self.samples.append((time.time(), busy, total, tree_cpu_s(self.pid)))

    def run(self) -> None:
        while not self.stop.is_set():
            self.sample()
            self.stop.wait(self.period)

    def window(self, start: float, end: float) -> tuple[float, float, float]:
        """(machine busy share of all cores, server CPU s, seconds covered) between the samples nearest to
        ``start`` and ``end`` (unix s)."""
        first = min(self.samples, key=lambda s: abs(s[0] - start))
        last = min(self.samples, key=lambda s: abs(s[0] - end))
        share = (last[1] - first[1]) / max(last[2] - first[2], 1.0)
        return share, last[3] - first[3], max(last[0] - first[0], 1e-9)


class Service:
    """``python -m service`` on a free loopback port, as a context manager."""

    def __init__(self, model_dir: Path, *, workers: int, log: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log.open("ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service", "--model-dir", str(model_dir), "--host", "127.0.0.1",
             "--port", str(self.port), "--workers", str(workers)], stdout=self.log, stderr=self.log, cwd=REPO)

    def __enter__(self) -> Service:
        try:
            wait_ready(f"{self.url}/readyz", self.process, timeout_s=120.0)
        except ServiceStartError as error:
            raise RuntimeError(f"{error}; see {self.log.name}") from None
        return self

    def __exit__(self, *exc: object) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.log.close()


def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU jiffies of the whole machine so far, all cores (from /proc/stat)."""
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + values[4]  # idle + iowait
    total = sum(values[:8])  # user nice system idle iowait irq softirq steal
    return float(total - idle), float(total)


def saturating(server_cores: float, client_cores: float, *, workers: int, busy_share: float) -> str:
    """Which resource limits the throughput, by the rule in the module docstring; ``busy_share`` is the share of
    all cores busy during the row (anything, also other users' work)."""
    cores = os.cpu_count() or 1
    if server_cores + client_cores >= SATURATED * cores:
        return "machine CPU"
    if busy_share >= SATURATED:
        return f"machine CPU (shared: {busy_share:.0%} busy, {server_cores + client_cores:.2f} cores ours)"
    if client_cores >= SATURATED:
        return "client core"
    if server_cores >= SATURATED * workers:
        return "server workers"
    return "none (latency-bound)"


def run_row(service: Service, *, workers: int, mode: str, buildings: int, duration: float, out: Path,
            connections: int, extra: list[str]) -> dict[str, Any]:
    """One load-test run against ``service``; returns the row of the table."""
    report_dir = out / f"w{workers}-{mode}-b{buildings}"
    # enough weather that no building runs out before the duration at up to 2,000 req/s (a year at most)
    days = min(365, max(14, math.ceil(duration * 2000.0 / buildings / 96.0)))
    command = [sys.executable, "-m", "emulator", "loadtest", "--url", service.url, "--buildings", str(buildings),
               "--duration", str(duration), "--days", str(days), "--as-fast-as-possible", "--out", str(report_dir),
               "--no-progress", "--max-error-share", "1",  # timeouts at saturation are figures here
               "--max-connections", str(min(buildings, connections)), *extra]
    if mode == "batch":
        command += ["--batch", "--batch-size", "64"]
    load_avg = os.getloadavg()[0]
    sampler = Sampler(service.process.pid)
    sampler.start()
    try:
        done = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
    finally:
        sampler.stop.set()
        sampler.join()
        sampler.sample()
    if done.returncode != 0:
        raise RuntimeError(f"loadtest failed ({done.returncode}): {done.stderr[-2000:]}")
    report = json.loads((report_dir / "report.json").read_text())
    start, elapsed = report["started_unix_s"], report["elapsed_s"]
    busy_share, server_cpu, covered = sampler.window(start, start + elapsed)
    server_cores, client_cores = server_cpu / covered, report["client_cpu_share"]
    return {
        "workers": workers, "mode": mode, "buildings": buildings, "load_avg_1min": round(load_avg, 2),
        "requests": report["requests"]["sent"], "ok": report["requests"]["ok"],
        "errors": sum(report["requests"]["errors_by_type"].values()), "http_calls": report["requests"]["http_calls"],
        "throughput_rps": report["throughput_rps"], "p50_ms": report["latency_ms"]["p50"],
        "p99_ms": report["latency_ms"]["p99"], "max_ms": report["latency_ms"]["max"],
        "outside_bounds": report["outside_bounds"], "server_cores": server_cores, "client_cores": client_cores,
        "machine_busy": busy_share,
        "saturates": saturating(server_cores, client_cores, workers=workers, busy_share=busy_share),
        "report": str(report_dir),
    }


def format_rows(rows: list[dict[str, Any]]) -> str:
    """The table of all rows."""
    head = (f"{'workers':>7} {'mode':>6} {'bldgs':>5} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'errors':>6} "
            f"{'server':>7} {'client':>7} {'busy':>5} {'load':>5}  saturates")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['workers']:>7} {r['mode']:>6} {r['buildings']:>5} {r['throughput_rps']:>8.0f} "
                     f"{r['p50_ms']:>8.1f} {r['p99_ms']:>8.1f} {r['errors']:>6} {r['server_cores']:>7.2f} "
                     f"{r['client_cores']:>7.2f} {r['machine_busy']:>5.0%} {r['load_avg_1min']:>5.1f}  "
                     f"{r['saturates']}")
    return "\n".join(lines)


def knees(rows: list[dict[str, Any]]) -> list[str]:
    """Per (workers, mode): the highest throughput and the smallest fleet within 10 % of it (the knee)."""
    lines = []
    for key in sorted({(r["workers"], r["mode"]) for r in rows}):
        group = sorted((r for r in rows if (r["workers"], r["mode"]) == key), key=lambda r: r["buildings"])
        best = max(group, key=lambda r: r["throughput_rps"])
        knee = next(r for r in group if r["throughput_rps"] >= 0.9 * best["throughput_rps"])
        lines.append(f"{key[0]} worker(s), {key[1]}: saturates at ~{best['throughput_rps']:.0f} req/s, reached from "
                     f"{knee['buildings']} buildings (p99 {knee['p99_ms']:.1f} ms there, {best['p99_ms']:.1f} ms at "
                     f"{best['buildings']}); limited by: {best['saturates']}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model-dir", type=Path, default=None,
                        help="directory with the policy to serve (default: a synthetic paper-size policy)")
    parser.add_argument("--buildings", type=int, nargs="+", default=[1, 8, 64, 256], help="fleet sizes to sweep")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="uvicorn worker counts")
    parser.add_argument("--modes", nargs="+", choices=("single", "batch"), default=["single", "batch"],
                        help="routes to load")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of load per row (default 10)")
    parser.add_argument("--connections", type=int, default=8,
                        help="client connections (= HTTP calls in flight) per row, at most one per building "
                        "(default 8)")
    parser.add_argument("--out", type=Path, default=Path("reports/bench_loadtest"), help="reports and JSON here")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the service on the way out, as on Ctrl-C
    if min(args.buildings) < 1 or min(args.workers) < 1 or args.connections < 1 or args.duration <= 0:
        parser.error(f"--buildings, --workers and --connections must be >= 1 and --duration > 0, got "
                     f"{args.buildings}, {args.workers}, {args.connections}, {args.duration}")
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = args.model_dir
        source = str(model_dir)
        if model_dir is None:
            model_dir = Path(tmp) / "models"
            write_synthetic_policy(model_dir)
            source = "synthetic mlp 4 x 100 (tests/fixtures/onnx_models.py), built-in house interface"
        elif not list(model_dir.glob("*.onnx")):
            parser.error(f"--model-dir {model_dir} holds no *.onnx; run `make policy` or leave --model-dir out")
        print(f"# machine: {os.cpu_count()} cores, {platform.machine()}, Python {platform.python_version()}, "
              f"load average {os.getloadavg()[0]:.1f} at start; policy: {source}", flush=True)
        rows = []
        for workers in args.workers:
            with Service(model_dir, workers=workers, log=args.out / f"service-w{workers}.log") as service:
                for mode in args.modes:
                    for buildings in args.buildings:
                        row = run_row(service, workers=workers, mode=mode, buildings=buildings,
                                      duration=args.duration, out=args.out, connections=args.connections,
                                      extra=[])
                        rows.append(row)
                        print(format_rows([row]).splitlines()[-1], flush=True)
    print()
    print(format_rows(rows))
    print()
    for line in knees(rows):
        print(line)
    payload = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpu_count": os.cpu_count(),
               "python": platform.python_version(), "policy": source, "duration_s": args.duration,
               "connections": args.connections, "rows": rows,
               "knees": knees(rows)}
    (args.out / "bench_loadtest.json").write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
