#!/usr/bin/env python3
"""The served law with and without the request's past inputs and disturbances: the ablation of its observer.

    python benchmarks/bench_past_fields.py --model artifacts/policy.onnx --out /tmp/with-past
    python benchmarks/bench_past_fields.py --model artifacts/policy.onnx --out /tmp/without-past --no-past

A closed loop on the built-in house (or ``--envelope`` with its ``--disturbances``) that calls the served law
in-process (``service.policy.OnnxPolicy.predict``: the service's own pre- and post-processing around the graph) as a
plain client of the contract would (the last P outputs, inputs applied and disturbances measured of the
observation, the oldest repeated while the run holds fewer, as ``emulator.control.client.ControlClient`` sends them;
the comfort band, the forecast, the previous answer; row 0 applied), after the loop's two-day rule-based warm-up.
With ``--no-past`` the request leaves the past inputs and disturbances out, so that the service's defaults stand in
(``past_input_default`` on every row, the forecast's row 0 on every row), as docs/service.md states: what a caller
that sends only the outputs gets. With ``--no-previous`` it leaves ``previous_controls`` out: every call is a cold
start. Prints the energy, discomfort and largest violation, and
writes the loop's report directory.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from emulator.cli.loop import weather_timezone
from emulator.control.observation import Observation, bounds_ahead
from emulator.loop.comfort import ComfortConfig
from emulator.loop.run import LoopPlant, run_and_report, steps_in
from emulator.plant.disturbances import builtin_disturbances, load_disturbances, utc_timestamp
from emulator.plant.envelope import load_envelope
from emulator.plant.hydronics import Hydronics
from emulator.plant.six_zone_house import builtin_house
from service.errors import ModelLoadError
from service.policy import OnnxPolicy

WARMUP_DAYS = 2.0
"""The loop's rule-based warm-up (``python -m emulator loop``'s default): a 2-day past window is all measured."""


def _last_rows(history: np.ndarray, rows: int) -> np.ndarray:
    """The last ``rows`` rows of a (H, dim) history, oldest first, the oldest repeated when H < ``rows``."""
    past = np.asarray(history, dtype=np.float32)[-rows:]
    return np.vstack([np.repeat(past[:1], rows - len(past), axis=0), past])


class DirectLaw:
    """The served law called in-process on each observation; the loop's ``Controller`` protocol."""

    name = "dpc"
    last_fallback = False

    def __init__(self, policy: OnnxPolicy, *, measured_names: tuple[str, ...], u_min: np.ndarray, u_max: np.ndarray,
                 past: bool, previous: bool) -> None:
        self.policy = policy
        self.p, self.n = policy.past_window, policy.horizon
        names = policy.info.disturbance_names
        missing = sorted(set(names) - set(measured_names))
        if missing:
            raise ValueError(f"the policy needs disturbances {missing} the plant does not measure "
                             f"({list(measured_names)})")
        self.columns = [list(measured_names).index(name) for name in names]
        self.past, self.send_previous = past, previous
        self.input_lower, self.input_upper = (np.tile(np.asarray(u, np.float64), (self.n, 1)) for u in (u_min, u_max))
        self.previous: np.ndarray | None = None
        """The last answer (1, N, nu), sent as ``previous_controls``."""

    def step(self, obs: Observation) -> np.ndarray:
        """The served law's trajectory (N, nu); row 0 applies now."""
        forecast = np.asarray(obs.forecast[:self.n], np.float64)[:, self.columns]
        arrays = {
            "past_outputs": _last_rows(obs.history, self.p),
            "past_inputs": _last_rows(obs.input_history, self.p) if self.past else None,
            "past_disturbances": _last_rows(obs.disturbance_history, self.p)[:, self.columns] if self.past else None,
            "output_lower": bounds_ahead(obs.lower, self.n),
            "output_upper": bounds_ahead(obs.upper, self.n),
            "input_lower": self.input_lower,  # the actuator limits, as the client sends them
            "input_upper": self.input_upper,
            "disturbance_forecast": forecast,
        }
        inputs = {name: None if value is None else np.asarray(value, np.float64)[None]
                  for name, value in arrays.items()}
        inputs["previous_controls"] = self.previous if self.send_previous else None
        out = self.policy.predict(inputs)
        self.previous = out.controls
        return out.controls[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--model", type=Path, required=True, help="the policy .onnx")
    parser.add_argument("--out", type=Path, required=True, help="report directory")
    parser.add_argument("--start", default="2026-01-10", help="first logged step, UTC (default 2026-01-10)")
    parser.add_argument("--days", type=float, default=14.0, help="days to run (default 14)")
    parser.add_argument("--envelope", type=Path, default=None, help="own envelope .npz (default: the built-in house)")
    parser.add_argument("--disturbances", type=Path, default=None,
                        help="disturbance .npz/.csv for --envelope (a CSV is read from --start minus the warm-up)")
    parser.add_argument("--no-past", action="store_true", help="leave the past inputs and disturbances out")
    parser.add_argument("--no-previous", action="store_true", help="leave the previous answer out (cold starts)")
    parser.add_argument("--seed", type=int, default=0, help="seed of sensor noise and internal gains (default 0)")
    args = parser.parse_args(argv)
    if args.days <= 0:
        parser.error(f"--days must be > 0, got {args.days}")
    if (args.envelope is None) != (args.disturbances is None):
        parser.error("--envelope and --disturbances go together")
    envelope = builtin_house() if args.envelope is None else load_envelope(args.envelope)
    hydronics = Hydronics.for_envelope(envelope)
    try:
        start = utc_timestamp(args.start)
    except ValueError as error:
        parser.error(f"--start: {error}")
    try:
        policy = OnnxPolicy.load(args.model)
    except ModelLoadError as error:
        parser.error(f"--model: {error}")
    horizon = policy.horizon
    warmup, steps = steps_in(WARMUP_DAYS, envelope.ts), steps_in(args.days, envelope.ts)
    first, rows = start - pd.Timedelta(seconds=warmup * envelope.ts), warmup + steps
    weather = (builtin_disturbances(envelope, start=first, steps=rows, horizon=horizon, seed=args.seed)
               if args.disturbances is None else
               load_disturbances(args.disturbances, envelope, steps=rows, horizon=horizon, start=first))
    try:
        law = DirectLaw(policy, measured_names=tuple(weather.measured_names), u_min=hydronics.u_min,
                        u_max=hydronics.u_max, past=not args.no_past, previous=not args.no_previous)
    except ValueError as error:
        parser.error(f"--model {args.model}: {error}")
    plant = LoopPlant(envelope=envelope, hydronics=hydronics, disturbances=weather,
                      comfort=ComfortConfig(timezone=weather_timezone(dict(weather.source))), start=start,
                      days=args.days, warmup_days=WARMUP_DAYS, seed=args.seed)
    title = "dpc-direct" + ", no past" * args.no_past + ", no previous" * args.no_previous
    report = run_and_report(law, plant, args.out, horizon=horizon, title=title,
                            progress=False, controller="dpc_direct", past_fields=not args.no_past)
    payload = report.payload
    print(json.dumps({"past_fields": not args.no_past, "previous_controls": not args.no_previous,
                      **{key: payload[key] for key in ("energy_kwh", "discomfort_kh_per_zone", "max_violation_k")}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
