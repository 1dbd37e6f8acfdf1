"""``python -m emulator loop``: run one controller in closed loop on the emulator and write its report."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from emulator.cli.option_types import finite_float, nonnegative_float, nonnegative_int, positive_float, positive_int
from emulator.loop.comfort import PROFILES, ComfortConfig

if TYPE_CHECKING:
    from emulator.plant.disturbances import Disturbances
    from emulator.plant.envelope import Envelope

__all__ = ["CONTROLLERS", "HELP", "add_arguments", "comfort_from_args", "run", "weather_timezone"]

HELP = "Run the DPC service (over HTTP), the rule-based or the oracle MPC controller in closed loop; write a report."
CONTROLLERS: tuple[str, ...] = ("dpc", "rbc", "mpc")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``loop``."""
    parser.add_argument("--controller", choices=CONTROLLERS, default="dpc", help="which controller (default: dpc)")
    parser.add_argument("--url", default="http://127.0.0.1:8000",
                        help="service base URL (dpc; default http://127.0.0.1:8000)")
    parser.add_argument("--model", default=None, help="served model name (dpc; default: the only one loaded)")
    parser.add_argument("--api-key", default=os.environ.get("DPC_API_KEY"),
                        help="X-API-Key for the service (dpc; default: $DPC_API_KEY)")
    parser.add_argument("--timeout-s", type=positive_float, default=2.0, help="per-attempt HTTP timeout, s (default 2)")
    parser.add_argument("--retries", type=nonnegative_int, default=1,
                        help="retries per step before the RBC fallback (default 1)")
    parser.add_argument("--days", type=positive_float, default=14.0, help="simulated days (default 14)")
    parser.add_argument("--start", default="2026-01-10",
                        help="start of the logged run, UTC (default 2026-01-10); a --disturbances CSV is read from "
                        "its row at --start minus --warmup-days")
    parser.add_argument("--warmup-days", type=nonnegative_float, default=2.0,
                        help="days before --start run with the rule-based controller and not logged, so that every "
                        "controller starts from the same settled state and history (default 2: the served policy's "
                        "past window, 2 days for the built-in house, is then all measured)")
    parser.add_argument("--envelope", type=Path, default=None, help="envelope .npz (default: the built-in house)")
    parser.add_argument("--disturbances", type=Path, default=None,
                        help="disturbance file .npz/.csv for --envelope (default: built-in weather)")
    parser.add_argument("--weather", type=Path, default=None,
                        help="EPW/TMY3 file for the built-in disturbances (default: pvlib's Greensboro TMY3)")
    parser.add_argument("--seed", type=nonnegative_int, default=0,
                        help="seed of sensor noise, gains and forecast error (default 0)")
    parser.add_argument("--noise-sigma-k", type=nonnegative_float, default=0.05,
                        help="sensor noise std, K (default 0.05)")
    parser.add_argument("--forecast-noise-k", type=nonnegative_float, default=0.0,
                        help="ambient forecast error std at the end of the horizon, K (random walk; default 0)")
    parser.add_argument("--horizon", type=positive_int, default=32,
                        help="MPC horizon, steps (dpc: the model's; default 32)")
    parser.add_argument("--occupied", type=finite_float, nargs=2, default=(21.0, 24.0), metavar=("LO", "HI"),
                        help="comfort band while occupied, degC (default 21 24)")
    parser.add_argument("--unoccupied", type=finite_float, nargs=2, default=(17.0, 26.0), metavar=("LO", "HI"),
                        help="comfort band while unoccupied, degC (default 17 26)")
    parser.add_argument("--timezone", default="weather",
                        help="time zone of the occupancy schedule, e.g. Europe/Berlin or UTC-05:00 (default: the "
                        "weather station's UTC offset, else UTC)")
    parser.add_argument("--profile", action="append", default=[], metavar="ZONE=PROFILE",
                        help=f"occupancy profile of a zone, one of {sorted(PROFILES)} (repeatable)")
    parser.add_argument("--out", type=Path, required=True, help="output directory of the report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def weather_timezone(source: dict) -> str:
    """The fixed-offset time zone (``UTC-05:00``) of the weather station in a disturbance ``source``, else UTC."""
    offset = source.get("weather_station", {}).get("utc_offset_h")
    if offset is None:
        return "UTC"
    minutes = int(round(float(offset) * 60.0))
    sign = "-" if minutes < 0 else "+"
    return f"UTC{sign}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d}"


def comfort_from_args(args: argparse.Namespace, *, timezone: str = "UTC") -> ComfortConfig:
    """The comfort settings from ``--occupied``, ``--unoccupied``, ``--timezone`` and ``--profile``; ``timezone``
    replaces ``--timezone weather``."""
    overrides = []
    for item in args.profile:
        zone, sep, profile = item.partition("=")
        if not sep:
            raise ValueError(f"--profile must be ZONE=PROFILE, got {item!r}")
        overrides.append((zone, profile))
    return ComfortConfig(occupied_lower=args.occupied[0], occupied_upper=args.occupied[1],
                         unoccupied_lower=args.unoccupied[0], unoccupied_upper=args.unoccupied[1],
                         timezone=timezone if args.timezone == "weather" else args.timezone,
                         overrides=tuple(overrides))


def run(args: argparse.Namespace) -> int:
    """Run the loop; returns 0, 2 if the service's model does not fit the plant or cannot be reached, or 130 if
    interrupted (the report of the steps so far is still written)."""
    import httpx

    from emulator.control.client import ClientError, ControlClient
    from emulator.control.mpc import MpcConfig, OracleMpc
    from emulator.loop.run import LoopPlant, run_and_report, steps_in
    from emulator.plant.disturbances import utc_timestamp
    from emulator.plant.envelope import load_envelope
    from emulator.plant.hydronics import Hydronics
    from emulator.plant.six_zone_house import builtin_house

    if args.disturbances is not None and args.envelope is None:
        raise ValueError("--disturbances needs --envelope (the built-in house has its own weather)")
    if args.disturbances is not None and args.weather is not None:
        raise ValueError("--weather feeds the built-in disturbances; --disturbances brings its own: give one of them")
    overrides = comfort_from_args(args).overrides  # fail early on bad comfort options
    envelope = load_envelope(args.envelope) if args.envelope is not None else builtin_house()
    if steps_in(args.days, envelope.ts) < 1:
        raise ValueError(f"--days {args.days:g} is less than one step of {envelope.ts:g} s; expected at least one")
    unknown = sorted({zone for zone, _ in overrides} - set(envelope.zone_names))
    if unknown:
        raise ValueError(f"--profile names zones {unknown} that the envelope does not have; its zones are "
                         f"{list(envelope.zone_names)}")
    hydronics = Hydronics.for_envelope(envelope)
    try:
        start = utc_timestamp(args.start)
    except ValueError as error:
        raise ValueError(f"--start: {error}") from None

    def plant_for(horizon: int) -> LoopPlant:
        """The plant with disturbances from the warm-up's start to ``horizon`` rows past the last step."""
        warmup_steps = steps_in(args.warmup_days, envelope.ts)
        first = start - pd.Timedelta(seconds=warmup_steps * envelope.ts)
        disturbances = _disturbances(args, envelope, first, warmup_steps + steps_in(args.days, envelope.ts),
                                     horizon=horizon)
        return LoopPlant(envelope=envelope, hydronics=hydronics, disturbances=disturbances,
                         comfort=comfort_from_args(args, timezone=weather_timezone(dict(disturbances.source))),
                         start=start, days=args.days, warmup_days=args.warmup_days,
                         noise_sigma_k=args.noise_sigma_k, seed=args.seed)

    # dpc: the forecast rows follow the served model's horizon, known once connected (--horizon is the MPC's)
    horizon = 0 if args.controller == "dpc" else args.horizon
    plant = plant_for(horizon)
    rbc = plant.rule_based()
    http = httpx.Client(base_url=args.url, timeout=args.timeout_s) if args.controller == "dpc" else None
    extra: dict[str, object] = {"controller": args.controller}
    try:
        if args.controller == "dpc":
            try:
                controller = ControlClient.connect(
                    http, model=args.model, fallback=rbc, zone_names=envelope.zone_names,
                    measured_names=plant.disturbances.measured_names, u_min=hydronics.u_min, u_max=hydronics.u_max,
                    ts=envelope.ts, timeout_s=args.timeout_s, retries=args.retries, api_key=args.api_key)
            except ClientError as error:
                print(f"error: the service at {args.url} cannot control this plant: {error}", file=sys.stderr)
                return 2
            horizon = controller.info.horizon
            plant = plant_for(horizon)
            extra["model"] = {"name": controller.info.name, "version": controller.info.version,
                              "sha256": controller.info.sha256}
        elif args.controller == "mpc":
            controller = OracleMpc(envelope, hydronics, fallback=rbc, config=MpcConfig(horizon=horizon))
        else:
            controller = rbc
        previous = signal.signal(signal.SIGTERM, _interrupt)  # a stopped run writes its report, as on Ctrl-C
        try:
            report = run_and_report(controller, plant, args.out, horizon=horizon, title=args.controller,
                                    warmup=rbc, forecast_noise_k=args.forecast_noise_k,
                                    progress=not args.no_progress,
                                    details=lambda: _controller_details(controller), **extra)
        finally:
            signal.signal(signal.SIGTERM, previous)
    finally:
        if http is not None:
            http.close()
    payload = report.payload
    print(json.dumps({k: payload[k] for k in ("controller", "energy_kwh", "discomfort_kh_per_zone",
                                              "max_violation_k", "fallback_steps", "compute_ms_p50", "complete")}))
    return 0 if report.complete else 130


def _interrupt(signum: int, frame: object) -> None:
    """SIGTERM as KeyboardInterrupt: the loop ends early and the report of the steps so far is written."""
    raise KeyboardInterrupt


def _controller_details(controller: object) -> dict[str, object]:
    """What ``kpis.json`` records of the controller after its run: the DPC client's fallback reasons, clipped
    entries and the models that answered, the MPC's solve times."""
    from emulator.control.client import ControlClient
    from emulator.control.mpc import OracleMpc

    if isinstance(controller, ControlClient):
        return {"fallback_reasons": dict(controller.fallback_reasons), "service_clipped": controller.service_clipped,
                "answered_by": dict(controller.answered_by)}
    if isinstance(controller, OracleMpc) and controller.solve_ms:
        return {"solve_ms_p50": float(np.percentile(controller.solve_ms, 50)),
                "solve_ms_p99": float(np.percentile(controller.solve_ms, 99))}
    return {}


def _disturbances(args: argparse.Namespace, envelope: Envelope, start: pd.Timestamp, steps: int, *,
                  horizon: int) -> Disturbances:
    """``steps`` simulated (warm-up included) plus ``horizon`` forecast rows of disturbances from ``--disturbances``
    or the built-in weather (``--weather``)."""
    from emulator.plant.disturbances import DisturbanceError, builtin_disturbances, load_disturbances

    if args.disturbances is not None:
        try:
            return load_disturbances(args.disturbances, envelope, steps=steps, horizon=horizon, start=start)
        except DisturbanceError as error:
            raise DisturbanceError(f"{error}; the loop reads its disturbances from --start minus --warmup-days "
                                   f"({start.isoformat()}) on") from None
    return builtin_disturbances(envelope, start=start, steps=steps, horizon=horizon, weather=args.weather,
                                seed=args.seed)
