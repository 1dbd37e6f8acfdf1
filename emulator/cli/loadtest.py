"""``python -m emulator loadtest``: many virtual buildings against one service; writes a report (JSON + PNG)."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

from emulator.cli.option_types import nonnegative_float, nonnegative_int, positive_float, positive_int

__all__ = ["HELP", "add_arguments", "run", "verdict"]

HELP = ("Load-test the service: N virtual buildings, each closing its own loop over HTTP at once (loopback "
        "targets only unless --allow-remote); prints a table and writes report.json and latency.png.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``loadtest``."""
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="service base URL (default: %(default)s)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a --url that is not a loopback address (refused otherwise)")
    parser.add_argument("--model", default=None, help="served model name (default: the only one loaded)")
    parser.add_argument("--api-key", default=os.environ.get("DPC_API_KEY"),
                        help="X-API-Key for the service (default: $DPC_API_KEY)")
    parser.add_argument("--buildings", type=positive_int, default=10, help="virtual buildings (default 10)")
    parser.add_argument("--duration", type=positive_float, default=60.0, help="wall-clock budget, s (default 60)")
    parser.add_argument("--max-requests", type=positive_int, default=1_000_000,
                        help="budget of requests over the fleet (default 1000000)")
    parser.add_argument("--step-interval", type=positive_float, default=1.0,
                        help="wall-clock seconds per simulated step of each building (fixed rate; default 1)")
    parser.add_argument("--as-fast-as-possible", action="store_true",
                        help="each building sends its next request as soon as its answer arrived")
    parser.add_argument("--batch", action="store_true", help="send the requests through POST /v1/control/batch")
    parser.add_argument("--batch-size", type=positive_int, default=64, help="most requests per batch call (default 64)")
    parser.add_argument("--batch-wait-ms", type=nonnegative_float, default=2.0,
                        help="longest wait for a batch to fill after its first request, ms (default 2)")
    parser.add_argument("--timeout-s", type=positive_float, default=5.0, help="timeout of one HTTP call, s (default 5)")
    parser.add_argument("--max-connections", type=positive_int, default=8,
                        help="connections to the service, and HTTP calls in flight at once; more buildings wait "
                        "in the client (default 8: on 2 cores, more only queues inside the server)")
    parser.add_argument("--days", type=positive_float, default=14.0,
                        help="simulated days of weather per building; a building stops when they run out "
                        "(default 14)")
    parser.add_argument("--start", default="2026-01-10",
                        help="start of the load phase, UTC (default 2026-01-10); a --disturbances CSV is read from its "
                        "row at --start minus the warm-up")
    parser.add_argument("--warmup-h", type=nonnegative_float, default=24.0,
                        help="simulated hours on the rule-based controller before the load (default 24)")
    parser.add_argument("--schedule-shift-h", type=nonnegative_float, default=2.0,
                        help="each building's occupancy is shifted by a seeded draw in [-x, x] h (default 2)")
    parser.add_argument("--envelope", type=Path, default=None, help="envelope .npz (default: the built-in house)")
    parser.add_argument("--disturbances", type=Path, default=None,
                        help="disturbance file .npz/.csv for --envelope (default: built-in weather)")
    parser.add_argument("--weather", type=Path, default=None, help="EPW/TMY3 file for the built-in disturbances")
    parser.add_argument("--seed", type=nonnegative_int, default=0,
                        help="seed of noise, schedule shifts and start offsets")
    parser.add_argument("--noise-sigma-k", type=nonnegative_float, default=0.05,
                        help="sensor noise std, K (default 0.05)")
    parser.add_argument("--max-error-share", type=nonnegative_float, default=0.0,
                        help="exit 1 if more than this share of the requests failed (errors, timeouts; default 0: "
                        "any failure fails the run)")
    parser.add_argument("--out", type=Path, required=True, help="output directory of the report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the load test; returns 0 when every answer was inside its bounds and at most ``--max-error-share`` of
    the requests failed, 1 otherwise, 130 when stopped by Ctrl-C or SIGTERM (the report of the requests answered
    so far is written)."""
    import httpx
    import pandas as pd

    from emulator.cli.loop import weather_timezone
    from emulator.control.client import ControlClient
    from emulator.control.rbc import RuleBasedController
    from emulator.loadtest.engine import (
        FleetConfig,
        LoadConfig,
        LoadResult,
        check_loopback,
        make_fleet,
        open_client,
        run_fleet,
    )
    from emulator.loadtest.report import format_table, write_report
    from emulator.loop.comfort import ComfortConfig
    from emulator.plant.disturbances import Disturbances, builtin_disturbances, load_disturbances, utc_timestamp
    from emulator.plant.envelope import load_envelope
    from emulator.plant.hydronics import Hydronics
    from emulator.plant.six_zone_house import builtin_house

    check_loopback(args.url, allow_remote=args.allow_remote)  # before anything touches the network
    fleet_config = FleetConfig(buildings=args.buildings, seed=args.seed, schedule_shift_h=args.schedule_shift_h,
                               noise_sigma_k=args.noise_sigma_k, warmup_h=args.warmup_h)
    load_config = LoadConfig(duration_s=args.duration, max_requests=args.max_requests,
                             step_interval_s=args.step_interval, as_fast_as_possible=args.as_fast_as_possible,
                             batch=args.batch, batch_size=args.batch_size, batch_wait_ms=args.batch_wait_ms,
                             timeout_s=args.timeout_s, max_in_flight=args.max_connections, api_key=args.api_key)
    if args.disturbances is not None and args.envelope is None:
        raise ValueError("--disturbances needs --envelope (the built-in house has its own weather)")
    if args.disturbances is not None and args.weather is not None:
        raise ValueError("--weather feeds the built-in disturbances; --disturbances brings its own: give one of them")
    _check_writable(args.out)  # before the run, not after it
    envelope = load_envelope(args.envelope) if args.envelope is not None else builtin_house()
    hydronics = Hydronics.for_envelope(envelope)
    try:
        start = utc_timestamp(args.start)
    except ValueError as error:
        raise ValueError(f"--start: {error}") from None
    warmup_steps = int(round(args.warmup_h * 3600.0 / envelope.ts))
    first = start - pd.Timedelta(seconds=warmup_steps * envelope.ts)
    steps = warmup_steps + int(round(args.days * 86400.0 / envelope.ts))

    def weather(horizon: int) -> Disturbances:
        if args.disturbances is not None:
            return load_disturbances(args.disturbances, envelope, steps=steps, horizon=horizon, start=first)
        return builtin_disturbances(envelope, start=first, steps=steps, horizon=horizon, weather=args.weather,
                                    seed=args.seed)

    try:
        disturbances = weather(0)
    except ValueError as error:
        raise ValueError(f"--days / --warmup-h / --start: {error}") from None
    with httpx.Client(base_url=args.url, timeout=args.timeout_s) as http:
        template = ControlClient.connect(
            http, model=args.model, fallback=RuleBasedController(hydronics, ts=envelope.ts),
            zone_names=envelope.zone_names, measured_names=disturbances.measured_names, u_min=hydronics.u_min,
            u_max=hydronics.u_max, ts=envelope.ts, timeout_s=args.timeout_s, api_key=args.api_key)
    disturbances = weather(template.info.horizon)  # the forecast of the last step reaches N steps further
    comfort = ComfortConfig(timezone=weather_timezone(dict(disturbances.source)))
    fleet = make_fleet(template, envelope, hydronics, disturbances, comfort=comfort, config=fleet_config,
                       progress=not args.no_progress)

    async def load() -> LoadResult:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):  # a stopped run writes its report, as the loop's does
            loop.add_signal_handler(signum, stop.set)
        try:
            async with open_client(args.url, allow_remote=args.allow_remote, max_connections=args.max_connections,
                                   timeout_s=args.timeout_s) as client:
                return await run_fleet(fleet, client, config=load_config, progress=not args.no_progress, stop=stop)
        finally:
            for signum in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(signum)

    result = asyncio.run(load())
    summary = write_report(args.out, result, ts=envelope.ts, url=args.url, model=template.info.name,
                           model_version=template.info.version, buildings=args.buildings, duration_s=args.duration,
                           max_requests=args.max_requests, step_interval_s=args.step_interval,
                           as_fast_as_possible=args.as_fast_as_possible, batch=args.batch,
                           batch_size=args.batch_size, batch_wait_ms=args.batch_wait_ms, timeout_s=args.timeout_s,
                           max_connections=args.max_connections, seed=args.seed, start=start.isoformat(),
                           zones=list(envelope.zone_names))
    print(format_table(summary))
    print(json.dumps({"report": str(args.out / "report.json"), "plot": str(args.out / "latency.png")}))
    if not result.complete:
        print("loadtest: stopped; the report holds the requests answered so far", file=sys.stderr)
        return 130
    failures = verdict(summary, max_error_share=args.max_error_share)
    for failure in failures:
        print(f"loadtest: FAILED: {failure}", file=sys.stderr)
    return 1 if failures else 0


def verdict(summary: dict[str, Any], *, max_error_share: float) -> list[str]:
    """Why a finished run fails (empty: it passes): answers outside their bounds, or more than
    ``max_error_share`` of the requests failed."""
    failures = []
    if summary["outside_bounds"]:
        failures.append(f"{summary['outside_bounds']} answers outside their input bounds")
    if summary["error_share"] > max_error_share:
        failures.append(f"{summary['error_share']:.1%} of the requests failed (errors by type: "
                        f"{summary['requests']['errors_by_type']}), more than --max-error-share {max_error_share:.1%}")
    return failures


def _check_writable(out: Path) -> None:
    """Create ``out`` and write a file into it, so that a run's results are never lost to a bad --out."""
    import tempfile

    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as error:
        raise ValueError(f"--out {out}: cannot write there ({error.strerror})") from None
