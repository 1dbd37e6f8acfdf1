#!/usr/bin/env python3
"""The served law with and without the request's past inputs and disturbances: the ablation of its observer.

    python benchmarks/bench_past_fields.py --model artifacts/policy.onnx --out /tmp/with-past
    python benchmarks/bench_past_fields.py --model artifacts/policy.onnx --out /tmp/without-past --no-past

A closed loop on the built-in house (or ``--envelope`` with its ``--disturbances``) that calls the ONNX graph
in-process as a plain client of the contract would (the last P outputs, inputs applied and disturbances measured
of the observation, the oldest repeated while the run holds fewer, as ``emulator.control.client.ControlClient`` sends
them; the comfort band, the forecast; row 0 applied after clipping into the actuator limits), after the loop's
two-day rule-based warm-up. With ``--no-past`` the past inputs and disturbances are the service's defaults for a
request without them (``past_input_default`` on every row, the forecast's row 0 on every row), as docs/service.md
states: what a caller that sends only the outputs gets. Prints the energy, discomfort and largest violation, and
writes the loop's report directory.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pandas as pd

from emulator.cli.loop import weather_timezone
from emulator.control.observation import Observation, bounds_ahead
from emulator.loop.comfort import ComfortConfig
from emulator.loop.run import LoopPlant, run_and_report, steps_in
from emulator.plant.disturbances import builtin_disturbances, load_disturbances, utc_timestamp
from emulator.plant.envelope import load_envelope
from emulator.plant.hydronics import Hydronics
from emulator.plant.six_zone_house import builtin_house
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR, decode_metadata

WARMUP_DAYS = 2.0
"""The loop's rule-based warm-up (``python -m emulator loop``'s default): a 2-day past window is all measured."""


def _last_rows(history: np.ndarray, rows: int) -> np.ndarray:
    """The last ``rows`` rows of a (H, dim) history, oldest first, the oldest repeated when H < ``rows``."""
    past = np.asarray(history, dtype=np.float32)[-rows:]
    return np.vstack([np.repeat(past[:1], rows - len(past), axis=0), past])


class DirectLaw:
    """The exported graph called in-process on each observation; the loop's ``Controller`` protocol."""

    name = "dpc"
    last_fallback = False

    def __init__(self, session: ort.InferenceSession, *, measured_names: tuple[str, ...], u_min: np.ndarray,
                 u_max: np.ndarray, past: bool) -> None:
        self.session = session
        meta = decode_metadata(session.get_modelmeta().custom_metadata_map)
        self.p, self.n = int(meta["past_window"]), int(meta["horizon"])
        missing = sorted(set(meta["disturbance_names"]) - set(measured_names))
        if missing:
            raise ValueError(f"the policy needs disturbances {missing} the plant does not measure "
                             f"({list(measured_names)})")
        self.columns = [list(measured_names).index(name) for name in meta["disturbance_names"]]
        self.u_min, self.u_max, self.past = u_min, u_max, past
        self.default_u = np.tile(np.asarray(meta["past_input_default"], np.float32), (self.p, 1))
        self.input_lower = np.tile(u_min, (1, self.n, 1)).astype(np.float32)
        self.input_upper = np.tile(u_max, (1, self.n, 1)).astype(np.float32)

    def step(self, obs: Observation) -> np.ndarray:
        """The graph's trajectory (N, nu) clipped into the actuator limits; row 0 applies now."""
        forecast = np.asarray(obs.forecast[:self.n], np.float32)[:, self.columns]
        if self.past:
            past_u = _last_rows(obs.input_history, self.p)
            past_d = _last_rows(obs.disturbance_history, self.p)[:, self.columns]
        else:  # the service's defaults for a request without the past fields
            past_u, past_d = self.default_u, np.tile(forecast[0], (self.p, 1))
        tensors = (_last_rows(obs.history, self.p), past_u, past_d, bounds_ahead(obs.lower, self.n).astype(np.float32),
                   bounds_ahead(obs.upper, self.n).astype(np.float32), self.input_lower[0], self.input_upper[0],
                   forecast)
        feed = {name: np.ascontiguousarray(t, dtype=np.float32)[None] for name, t in zip(INPUT_TENSORS, tensors,
                                                                                          strict=True)}
        return np.clip(self.session.run([OUTPUT_TENSOR], feed)[0][0], self.u_min, self.u_max)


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
    parser.add_argument("--no-past", action="store_true", help="send the defaults for the past inputs and disturbances")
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
    session = ort.InferenceSession(str(args.model), providers=["CPUExecutionProvider"])
    horizon = int(decode_metadata(session.get_modelmeta().custom_metadata_map)["horizon"])
    warmup, steps = steps_in(WARMUP_DAYS, envelope.ts), steps_in(args.days, envelope.ts)
    first, rows = start - pd.Timedelta(seconds=warmup * envelope.ts), warmup + steps
    weather = (builtin_disturbances(envelope, start=first, steps=rows, horizon=horizon, seed=args.seed)
               if args.disturbances is None else
               load_disturbances(args.disturbances, envelope, steps=rows, horizon=horizon, start=first))
    try:
        law = DirectLaw(session, measured_names=tuple(weather.measured_names), u_min=hydronics.u_min,
                        u_max=hydronics.u_max, past=not args.no_past)
    except ValueError as error:
        parser.error(f"--model {args.model}: {error}")
    plant = LoopPlant(envelope=envelope, hydronics=hydronics, disturbances=weather,
                      comfort=ComfortConfig(timezone=weather_timezone(dict(weather.source))), start=start,
                      days=args.days, warmup_days=WARMUP_DAYS, seed=args.seed)
    report = run_and_report(law, plant, args.out, horizon=horizon, title="dpc-direct" + (", no past" * args.no_past),
                            progress=False, controller="dpc_direct", past_fields=not args.no_past)
    payload = report.payload
    print(json.dumps({"past_fields": not args.no_past,
                      **{key: payload[key] for key in ("energy_kwh", "discomfort_kh_per_zone", "max_violation_k")}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
