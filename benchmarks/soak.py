#!/usr/bin/env python3
"""Soak test: the load-test fleet at a steady rate against one service for 10 minutes, on loopback. Not in CI.

    .venv/bin/python benchmarks/soak.py --out reports/soak                     # synthetic paper-size policy, 10 min
    .venv/bin/python benchmarks/soak.py --model-dir artifacts --out reports/soak
    .venv/bin/python benchmarks/soak.py --duration 60 --out /tmp/soak                  # a quick look

It starts ``python -m service`` (1 uvicorn worker, access log on, as deployed) on a free loopback port, waits for
``/readyz``, then runs the virtual buildings of :mod:`emulator.loadtest.engine` on the built-in house, each sending
one request per ``--step-interval`` seconds (fixed rate: ``buildings / step_interval`` requests per second). The
server's resident memory (VmRSS from /proc) and CPU are sampled every ``--sample-s`` seconds.

It prints, per minute of the run: requests, errors, latency p50/p99/max (as each building sees it), the server's
own p99 (the upper bound of its ``/metrics`` histogram bucket), server RSS;
and the verdict on three criteria: zero errors (every answer 200, in bounds; none of the server's own counters in
5xx), p99 stable (no minute's p99 above ``--p99-ratio`` x the median minute's p99), memory flat (RSS at the end
within ``--rss-growth`` of the RSS after the first minute). Writes ``soak.json`` and ``soak.png`` to ``--out``;
exits 0 when all three hold, else 1. The machine is shared: note its load average, printed at start and end.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def page_rss_mb(pid: int) -> float:
    """Resident memory of ``pid``, MB (VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"/proc/{pid}/status has no VmRSS line")


def cpu_s(pid: int) -> float:
    """User + system CPU time of ``pid``, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def metrics_text(url: str) -> str:
    """The server's /metrics."""
    with urllib.request.urlopen(f"{url}/metrics", timeout=5.0) as response:
        return response.read().decode()


def control_buckets(text: str) -> dict[float, float]:
    """Cumulative counts of the server's own latency histogram for POST /v1/control, by upper bound ``le`` (s)."""
    buckets: dict[float, float] = {}
    for line in text.splitlines():
        if line.startswith("dpc_http_request_duration_seconds_bucket{") and 'route="/v1/control"' in line:
            le = line.split('le="', 1)[1].split('"', 1)[0]
            bound = float("inf") if le == "+Inf" else float(le)
            buckets[bound] = buckets.get(bound, 0.0) + float(line.rsplit(" ", 1)[1])
    return buckets


def bucket_quantile(before: dict[float, float], after: dict[float, float], q: float) -> float:
    """The upper bound (s) of the histogram bucket holding quantile ``q`` of the observations between two scrapes."""
    bounds = sorted(after)
    delta = [after[b] - before.get(b, 0.0) for b in bounds]
    if not delta or delta[-1] <= 0:
        return float("nan")
    return next(b for b, count in zip(bounds, delta, strict=True) if count >= q * delta[-1])


class Sampler(threading.Thread):
    """(unix time s, RSS MB, CPU s, /v1/control latency buckets, machine load average over 1 min) every
    ``period_s``."""

    def __init__(self, pid: int, url: str, *, period_s: float) -> None:
        super().__init__(daemon=True)
        self.pid, self.url, self.period = pid, url, period_s
        self.samples: list[tuple[float, float, float, dict[float, float], float]] = []
        self.halt = threading.Event()

    def sample(self) -> None:
        buckets = control_buckets(metrics_text(self.url))
        self.samples.append((time.time(), page_rss_mb(self.pid), cpu_s(self.pid), buckets, os.getloadavg()[0]))

    def run(self) -> None:
        while not self.halt.is_set():
            self.sample()
            self.halt.wait(self.period)


def start_service(model_dir: Path, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    """``python -m service`` on a free loopback port; returns (process, base URL) once ``/readyz`` answers 200."""
    from scripts.with_service import ServiceStartError, free_port, wait_ready

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("DPC_")}
    process = subprocess.Popen([sys.executable, "-m", "service", "--model-dir", str(model_dir), "--host",
                                "127.0.0.1", "--port", str(port), "--workers", "1"],
                               cwd=REPO, env=env, stdout=log.open("ab"), stderr=subprocess.STDOUT)
    try:
        wait_ready(f"{url}/readyz", process, timeout_s=120.0)
    except ServiceStartError as error:
        process.kill()
        raise RuntimeError(f"{error}; see {log}") from None
    return process, url


def server_statuses(url: str) -> dict[str, float]:
    """``dpc_http_requests_total`` summed by status, from the server's /metrics."""
    text = metrics_text(url)
    totals: dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith("dpc_http_requests_total{"):
            status = line.split('status="', 1)[1].split('"', 1)[0]
            totals[status] = totals.get(status, 0.0) + float(line.rsplit(" ", 1)[1])
    return totals


def run_load(url: str, args: argparse.Namespace) -> Any:
    """The fleet of the built-in house against ``url`` at the fixed rate; returns the LoadResult."""
    import httpx
    import pandas as pd

    from emulator.cli.loop import weather_timezone
    from emulator.control.client import ControlClient
    from emulator.control.rbc import RuleBasedController
    from emulator.loadtest.engine import FleetConfig, LoadConfig, make_fleet, open_client, run_fleet
    from emulator.loop.comfort import ComfortConfig
    from emulator.plant.disturbances import builtin_disturbances
    from emulator.plant.hydronics import Hydronics
    from emulator.plant.six_zone_house import builtin_house

    envelope = builtin_house()
    hydronics = Hydronics.for_envelope(envelope)
    warmup_h = 24.0
    steps = int(round(warmup_h * 3600 / envelope.ts)) + int(np.ceil(args.duration / args.step_interval)) + 8
    first = pd.Timestamp("2026-01-10", tz="UTC") - pd.Timedelta(hours=warmup_h)
    with httpx.Client(base_url=url, timeout=10.0) as http:
        probe = builtin_disturbances(envelope, start=first, steps=1, horizon=0)
        template = ControlClient.connect(http, model=None, fallback=RuleBasedController(hydronics, ts=envelope.ts),
                                         zone_names=envelope.zone_names, measured_names=probe.measured_names,
                                         u_min=hydronics.u_min, u_max=hydronics.u_max, ts=envelope.ts)
    disturbances = builtin_disturbances(envelope, start=first, steps=steps, horizon=template.info.horizon)
    comfort = ComfortConfig(timezone=weather_timezone(dict(disturbances.source)))
    fleet = make_fleet(template, envelope, hydronics, disturbances, comfort=comfort,
                       config=FleetConfig(buildings=args.buildings, seed=args.seed, warmup_h=warmup_h), progress=True)
    config = LoadConfig(duration_s=args.duration, step_interval_s=args.step_interval, timeout_s=args.timeout_s,
                        max_in_flight=args.max_connections)

    async def load() -> Any:
        async with open_client(url, max_connections=args.max_connections, timeout_s=args.timeout_s) as client:
            return await run_fleet(fleet, client, config=config, progress=True)

    return asyncio.run(load())


def per_minute(result: Any, samples: list[tuple[float, float, float, dict[float, float], float]],
               started_unix: float) -> list[dict[str, Any]]:
    """One row per minute of the run: requests, errors, latency p50/p99/max ms as the buildings see it, the server's
    own p99 (upper bound of its histogram bucket, ms), the server's CPU per control request (ms: what the service
    costs, whatever else runs on the machine), server RSS MB and the machine's load average at the minute's end."""
    minute = (result.sent_at_s // 60.0).astype(int)
    ok = np.asarray([o == "ok" for o in result.outcome])
    rows = []
    for m in range(int(minute.max()) + 1 if minute.size else 0):
        sel = minute == m
        ms = result.latency_s[sel] * 1000.0
        first = min(samples, key=lambda s: abs(s[0] - (started_unix + 60.0 * m)))
        last = min(samples, key=lambda s: abs(s[0] - (started_unix + 60.0 * (m + 1))))
        served = last[3].get(float("inf"), 0.0) - first[3].get(float("inf"), 0.0)
        rows.append({"minute": m + 1, "requests": int(sel.sum()), "errors": int((~ok[sel]).sum()),
                     "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                     "max_ms": float(ms.max()), "server_p99_le_ms": 1000.0 * bucket_quantile(first[3], last[3], 0.99),
                     "server_cpu_ms_per_request": 1000.0 * (last[2] - first[2]) / max(served, 1.0),
                     "rss_mb": float(last[1]), "loadavg_1m": float(last[4])})
    return rows


def plot(path: Path, rows: list[dict[str, Any]],
         samples: list[tuple[float, float, float, dict[float, float], float]], t0: float) -> None:
    """Per-minute latency percentiles and the server's RSS over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    minutes = [r["minute"] for r in rows]
    for key in ("p50_ms", "p99_ms", "max_ms"):
        top.plot(minutes, [r[key] for r in rows], marker="o", label=key.replace("_ms", ""))
    top.plot(minutes, [r["server_p99_le_ms"] for r in rows], marker="s", ls="--", label="server p99 (bucket)")
    top.set_ylabel("latency per minute, ms")
    top.set_yscale("log")
    top.legend()
    top.grid(alpha=0.3)
    bottom.plot([(s[0] - t0) / 60.0 for s in samples], [s[1] for s in samples], color="k")
    bottom.set_ylabel("server RSS, MB")
    bottom.set_xlabel("minute of the run")
    bottom.grid(alpha=0.3)
    fig.suptitle("soak: steady rate on loopback, 1 worker")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model-dir", type=Path, default=None,
                        help="directory with the policy to serve (default: a synthetic paper-size policy)")
    parser.add_argument("--out", type=Path, required=True, help="output directory (soak.json, soak.png, service.log)")
    parser.add_argument("--duration", type=float, default=600.0, help="load phase, s (default 600)")
    parser.add_argument("--buildings", type=int, default=20, help="virtual buildings (default 20)")
    parser.add_argument("--step-interval", type=float, default=0.5,
                        help="s between two requests of a building (default 0.5: 40 requests/s with 20 buildings)")
    parser.add_argument("--max-connections", type=int, default=16, help="client connections (default 16)")
    parser.add_argument("--timeout-s", type=float, default=5.0, help="timeout of one call, s (default 5)")
    parser.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period, s (default 5)")
    parser.add_argument("--p99-ratio", type=float, default=2.0,
                        help="p99 stable: no minute's p99 above this x the median minute p99 (default 2)")
    parser.add_argument("--rss-growth", type=float, default=0.10,
                        help="memory flat: end RSS within this share of the RSS after minute 1 (default 0.10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fleet (default 0)")
    args = parser.parse_args(argv)
    if args.duration < 60:
        parser.error(f"--duration must be >= 60 s (per-minute figures), got {args.duration}")
    args.out.mkdir(parents=True, exist_ok=True)
    model_dir = args.model_dir
    if model_dir is None:
        from benchmarks.bench_loadtest import write_synthetic_policy

        model_dir = args.out / "models"
        model_dir.mkdir(exist_ok=True)
        write_synthetic_policy(model_dir)
    load_start = os.getloadavg()
    process, url = start_service(model_dir, args.out / "service.log")
    sampler = Sampler(process.pid, url, period_s=args.sample_s)
    try:
        sampler.start()
        t0 = time.time()
        result = run_load(url, args)
        sampler.halt.set()
        sampler.join()
        sampler.sample()
        statuses = server_statuses(url)
    finally:
        process.terminate()
        process.wait(30)
    rows = per_minute(result, sampler.samples, result.started_unix_s)
    p99s = np.asarray([r["p99_ms"] for r in rows])
    errors = sum(r["errors"] for r in rows)
    server_5xx = sum(v for k, v in statuses.items() if k.startswith("5"))
    rss_start, rss_after_1min, rss_end = sampler.samples[0][1], rows[0]["rss_mb"], sampler.samples[-1][1]
    later = len(rows) >= 2  # the two trend checks compare minutes: with one, each would compare it with itself
    checks: dict[str, bool | None] = {
        "zero_errors": errors == 0 and result.outside_bounds == 0 and server_5xx == 0
        and set(result.status_counts) == {"200"},
        "p99_stable": bool(p99s.max() <= args.p99_ratio * np.median(p99s)) if later else None,
        "memory_flat": bool(rss_end <= rss_after_1min * (1.0 + args.rss_growth)) if later else None,
    }
    busy_s = sampler.samples[-1][2] - sampler.samples[0][2]
    summary = {
        "url": url, "duration_s": args.duration, "buildings": args.buildings, "step_interval_s": args.step_interval,
        "rate_per_s": args.buildings / args.step_interval, "requests": result.requests,
        "elapsed_s": result.elapsed_s, "status_counts": result.status_counts, "error_counts": result.error_counts,
        "outside_bounds": result.outside_bounds, "late_steps": result.late_steps, "server_statuses": statuses,
        "rss_mb": {"start": rss_start, "after_minute_1": rss_after_1min, "end": rss_end,
                   "max": max(s[1] for s in sampler.samples)},
        "server_cpu_cores": busy_s / max(sampler.samples[-1][0] - sampler.samples[0][0], 1e-9),
        "p99_ms": {"median_minute": float(np.median(p99s)), "max_minute": float(p99s.max()),
                   "min_minute": float(p99s.min())},
        "p50_ms_overall": float(np.percentile(result.latency_s * 1000, 50)),
        "p99_ms_overall": float(np.percentile(result.latency_s * 1000, 99)),
        "client_saturated": result.late_steps > 0.01 * result.requests,
        "per_minute": rows, "checks": checks, "loadavg_start": load_start, "loadavg_end": os.getloadavg(),
        "rss_samples": [(s[0] - t0, s[1]) for s in sampler.samples],
    }
    (args.out / "soak.json").write_text(json.dumps(summary, indent=2))
    plot(args.out / "soak.png", rows, sampler.samples, t0)
    print(f"{'min':>3} {'requests':>8} {'errors':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
          f"{'server p99 <= ms':>16} {'server CPU ms/req':>17} {'RSS MB':>7} {'load':>5}")
    for r in rows:
        print(f"{r['minute']:>3} {r['requests']:>8} {r['errors']:>6} {r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} "
              f"{r['max_ms']:>7.1f} {r['server_p99_le_ms']:>16g} {r['server_cpu_ms_per_request']:>17.2f} "
              f"{r['rss_mb']:>7.1f} {r['loadavg_1m']:>5.1f}")
    if summary["client_saturated"]:
        print(f"warning: {result.late_steps} of {result.requests} steps were late: the client could not keep the "
              "rate, and its latencies include its own queueing (lower --buildings or raise --step-interval)")
    print(f"requests {result.requests} at {summary['rate_per_s']:.0f}/s, statuses {result.status_counts}, "
          f"errors {result.error_counts or 0}, outside bounds {result.outside_bounds}, server {statuses}")
    print(f"RSS start {rss_start:.1f} MB, after minute 1 {rss_after_1min:.1f} MB, end {rss_end:.1f} MB; "
          f"server CPU {summary['server_cpu_cores']:.2f} cores; load average {load_start} -> {os.getloadavg()}")
    verdicts = {True: "PASS", False: "FAIL", None: "n/a (needs 2 minutes or more)"}
    print("checks: " + ", ".join(f"{name} {verdicts[ok]}" for name, ok in checks.items()))
    print(json.dumps({"report": str(args.out / "soak.json"), "plot": str(args.out / "soak.png")}))
    return 0 if all(ok is not False for ok in checks.values()) else 1


def _interrupt(signum: int, frame: object) -> None:
    """SIGTERM as Ctrl-C, so that the service is stopped on the way out."""
    raise KeyboardInterrupt


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("soak: interrupted; the service was stopped, no report written", file=sys.stderr)
        sys.exit(130)
