#!/usr/bin/env python3
"""The served law with and without the request's past inputs and disturbances: the ablation of its observer.

    python benchmarks/bench_past_fields.py --model artifacts/policy.onnx --out /tmp/with-past
    python benchmarks/bench_past_fields.py --model artifacts/policy.onnx --out /tmp/without-past --no-past

A closed loop on the built-in house (or ``--envelope`` with its ``--disturbances``) that calls the ONNX graph
in-process as a plain client of the contract would (the last P outputs, inputs applied and disturbances measured,
the comfort band, the forecast; row 0 applied after clipping into the actuator limits), with the loop's two-day
rule-based warm-up. With ``--no-past`` the past inputs and disturbances are the service's defaults for a request
without them (``past_input_default`` on every row, the forecast's row 0 on every row), as docs/service.md states:
what a caller that sends only the outputs gets. Prints the energy, discomfort and largest violation, and writes the
loop's report directory.
"""
import argparse
import json

import numpy as np
import onnxruntime as ort
import pandas as pd

from emulator import cli_loop
from emulator.envelope import load_envelope
from emulator.house import builtin_house
from emulator.hydronics import Hydronics
from emulator.loop import bounds_ahead
from emulator.run_report import LoopPlant, run_and_report, steps_in
from service.model_contract import decode_metadata

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--model", required=True, help="the policy .onnx")
p.add_argument("--out", required=True, help="report directory")
p.add_argument("--start", default="2026-01-10")
p.add_argument("--days", type=float, default=14)
p.add_argument("--envelope")
p.add_argument("--disturbances")
p.add_argument("--no-past", action="store_true", help="send the defaults for the past inputs and disturbances")
p.add_argument("--seed", type=int, default=0)
a = p.parse_args()

parser = argparse.ArgumentParser()
cli_loop.add_arguments(parser)
argv = ["--controller", "rbc", "--start", a.start, "--days", str(a.days), "--warmup-days", "2", "--out", a.out,
        "--seed", str(a.seed), "--no-progress"]
if a.envelope:
    argv += ["--envelope", a.envelope, "--disturbances", a.disturbances]
args = parser.parse_args(argv)
envelope = load_envelope(args.envelope) if args.envelope else builtin_house()
hydronics = Hydronics.for_envelope(envelope)
start = pd.Timestamp(a.start, tz="UTC")
session = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
meta = decode_metadata(session.get_modelmeta().custom_metadata_map)
P, N = meta["past_window"], meta["horizon"]
warm = steps_in(args.warmup_days, envelope.ts)
first = start - pd.Timedelta(seconds=warm * envelope.ts)
dist = cli_loop._disturbances(args, envelope, first, warm + steps_in(args.days, envelope.ts), horizon=N)
plant = LoopPlant(envelope=envelope, hydronics=hydronics, disturbances=dist,
                  comfort=cli_loop.comfort_from_args(args, timezone=cli_loop.weather_timezone(dict(dist.source))),
                  start=start, days=args.days, warmup_days=args.warmup_days, noise_sigma_k=args.noise_sigma_k,
                  seed=args.seed)
rbc = plant.rule_based()
cols = [list(dist.measured_names).index(n) for n in meta["disturbance_names"]]
u_min, u_max = hydronics.u_min, hydronics.u_max
default_u = np.asarray(meta["past_input_default"], np.float32)


class Direct:
    name = "dpc"
    last_fallback = False

    def __init__(self):
        self.u_hist, self.d_hist = [], []

    def step(self, obs):
        if obs.k < 0:
            u = np.asarray(rbc.step(obs), float)
        else:
            hist = np.asarray(obs.history, float)[-P:]
            if len(hist) < P:
                hist = np.vstack([np.repeat(hist[:1], P - len(hist), 0), hist])
            up = np.asarray(self.u_hist[-P:], np.float32)
            dp = np.asarray(self.d_hist[-P:], np.float32)
            if a.no_past:
                up = np.tile(default_u, (P, 1))
                dp = np.tile(np.asarray(obs.forecast[0], np.float32)[cols], (P, 1))
            feed = {"past_outputs": hist[None].astype(np.float32), "past_inputs": up[None],
                    "past_disturbances": dp[None],
                    "output_lower": bounds_ahead(obs.lower, N)[None].astype(np.float32),
                    "output_upper": bounds_ahead(obs.upper, N)[None].astype(np.float32),
                    "input_lower": np.tile(u_min, (1, N, 1)).astype(np.float32),
                    "input_upper": np.tile(u_max, (1, N, 1)).astype(np.float32),
                    "disturbance_forecast": np.asarray(obs.forecast[:N], np.float32)[:, cols][None]}
            u = np.clip(session.run(["controls"], feed)[0][0], u_min, u_max)
        self.u_hist.append(np.clip(u[0], u_min, u_max))
        self.d_hist.append(np.asarray(obs.forecast[0], float)[cols])
        return u


c = Direct()
report = run_and_report(c, plant, __import__("pathlib").Path(a.out), horizon=N, title="dpc-direct", warmup=c,
                        progress=False)
pl = report.payload
print(json.dumps({k: pl[k] for k in ("energy_kwh", "discomfort_kh_per_zone", "max_violation_k")}))
