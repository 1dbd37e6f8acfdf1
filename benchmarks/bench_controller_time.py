#!/usr/bin/env python3
"""Controller time per step, DPC vs the oracle MPC, on the same problem in the same run: the headline ratio.

    python benchmarks/bench_controller_time.py --model artifacts/policy.onnx --steps 96
    python scripts/with_service.py --model-dir artifacts -- \\
        python benchmarks/bench_controller_time.py --model artifacts/policy.onnx --url {url}

The built-in house runs in closed loop under the oracle MPC for ``--steps`` steps (after a one-day RBC warm-up).
At every step, on the very same observation, it times: the MPC step (QP solve + mapping to actuators), the served
law in-process (``OnnxPolicy.predict``, the request arrays built as the client builds them: ``dpc_onnxruntime``
with its previous answer, ``dpc_cold_start`` without one, so with the ``cold_start_passes`` runs), and, with
``--url``, the DPC over HTTP (``ControlClient.step``: build, POST, parse; what ``loop`` logs as compute time).
The DPC answers are computed but not applied, so all three see the same states. Prints medians, p99 and the
ratios MPC / DPC.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from emulator.control.observation import bounds_ahead


def _percentiles(values: list[float]) -> dict[str, float]:
    return {"p50_ms": float(np.percentile(values, 50)), "p99_ms": float(np.percentile(values, 99)),
            "mean_ms": float(np.mean(values)), "n": len(values)}


class InProcessDpc:
    """The served law in-process (``service.policy.OnnxPolicy.predict``: the service's pre- and post-processing
    around onnxruntime), fed like the client feeds the service (batch of one), with its last answer as
    ``previous_controls`` when ``warm``, else none (a cold start on every call)."""

    def __init__(self, path: Path, measured_names: tuple[str, ...], u_min: np.ndarray, u_max: np.ndarray, *,
                 warm: bool) -> None:
        from service.policy import OnnxPolicy

        self.policy = OnnxPolicy.load(path, intra_op_threads=1)
        self.p, self.n = self.policy.past_window, self.policy.horizon
        names = self.policy.info.disturbance_names
        missing = sorted(set(names) - set(measured_names))
        if missing:
            raise ValueError(f"policy needs disturbances {missing} the built-in house does not measure")
        self.columns = [measured_names.index(name) for name in names]
        self.input_lower = np.tile(np.asarray(u_min, np.float64), (1, self.n, 1))
        self.input_upper = np.tile(np.asarray(u_max, np.float64), (1, self.n, 1))
        self.warm = warm
        self.previous: np.ndarray | None = None

    def step(self, obs) -> np.ndarray:  # noqa: ANN001 - an emulator.control.observation.Observation
        def last(history: np.ndarray) -> np.ndarray:  # the last P rows, the oldest repeated, as the client does
            past = np.asarray(history, dtype=np.float64)[-self.p:]
            return np.vstack([np.repeat(past[:1], self.p - len(past), axis=0), past])[None]

        inputs = {
            "past_outputs": last(obs.history),
            "past_inputs": last(obs.input_history),
            "past_disturbances": last(obs.disturbance_history)[:, :, self.columns],
            "output_lower": bounds_ahead(obs.lower, self.n)[None],
            "output_upper": bounds_ahead(obs.upper, self.n)[None],
            "input_lower": self.input_lower,
            "input_upper": self.input_upper,
            "disturbance_forecast": np.asarray(obs.forecast[:self.n], dtype=np.float64)[:, self.columns][None],
            "previous_controls": self.previous if self.warm else None,
        }
        controls = self.policy.predict(inputs).controls
        self.previous = controls
        return controls[0]


class Timed:
    """Wraps the MPC (the controller in the loop) and times the DPC variants on each of its observations."""

    def __init__(self, mpc, others: dict[str, object]) -> None:  # noqa: ANN001
        self.mpc, self.others = mpc, others
        self.name, self.last_fallback = "mpc", False
        self.times: dict[str, list[float]] = {"mpc": [], **{name: [] for name in others}}

    def step(self, obs) -> np.ndarray:  # noqa: ANN001
        for name, controller in self.others.items():
            started = time.perf_counter()
            controller.step(obs)
            self.times[name].append((time.perf_counter() - started) * 1000.0)
        started = time.perf_counter()
        u = self.mpc.step(obs)
        self.times["mpc"].append((time.perf_counter() - started) * 1000.0)
        self.last_fallback = self.mpc.last_fallback
        return u


class _NullWriter:
    def write(self, time, values) -> None:  # noqa: ANN001
        pass


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True, help="policy.onnx to time in-process")
    parser.add_argument("--url", default=None, help="service base URL to time the DPC over HTTP too")
    parser.add_argument("--model-name", default=None, help="served model name (default: the --model file stem)")
    parser.add_argument("--steps", type=int, default=96, help="closed-loop steps timed (default 96 = 1 day)")
    parser.add_argument("--start", default="2026-01-10", help="start, UTC (default 2026-01-10)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)

    import httpx

    from emulator.cli.loop import weather_timezone
    from emulator.control.client import ControlClient
    from emulator.control.mpc import MpcConfig, OracleMpc
    from emulator.control.rbc import RuleBasedController
    from emulator.loop.comfort import ComfortConfig, comfort_bounds
    from emulator.loop.harness import run_loop
    from emulator.plant.disturbances import builtin_disturbances
    from emulator.plant.hydronics import Hydronics
    from emulator.plant.simulator import Building
    from emulator.plant.six_zone_house import builtin_house

    env = builtin_house()
    hyd = Hydronics.for_envelope(env)
    warmup = 96
    start = pd.Timestamp(args.start, tz="UTC") - pd.Timedelta(days=1)
    dist = builtin_disturbances(env, start=start, steps=warmup + args.steps + 64)
    comfort = ComfortConfig(timezone=weather_timezone(dict(dist.source)))
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=comfort)
    rbc = RuleBasedController(hyd, ts=env.ts)
    dpc = InProcessDpc(args.model, dist.measured_names, hyd.u_min, hyd.u_max, warm=True)
    cold = InProcessDpc(args.model, dist.measured_names, hyd.u_min, hyd.u_max, warm=False)
    mpc = OracleMpc(env, hyd, fallback=RuleBasedController(hyd, ts=env.ts), config=MpcConfig(horizon=dpc.n))
    others: dict[str, object] = {"dpc_onnxruntime": dpc, "dpc_cold_start": cold}
    http = None
    if args.url:
        http = httpx.Client(base_url=args.url, timeout=5.0)
        others["dpc_http"] = ControlClient.connect(
            http, model=args.model_name or args.model.stem, fallback=RuleBasedController(hyd, ts=env.ts),
            zone_names=env.zone_names, measured_names=dist.measured_names, u_min=hyd.u_min, u_max=hyd.u_max,
            ts=env.ts)
    timed = Timed(mpc, others)
    try:
        run_loop(Building(env, hyd, seed=0), dist, timed, _NullWriter(), lower=lower, upper=upper,
                 steps=args.steps, horizon=dpc.n, u_min=hyd.u_min, u_max=hyd.u_max, warmup=rbc,
                 warmup_steps=warmup, progress=True)
    finally:
        if http is not None:
            http.close()
    if args.url and others["dpc_http"].fallback_steps:
        print(f"warning: {others['dpc_http'].fallback_steps} HTTP steps fell back: "
              f"{dict(others['dpc_http'].fallback_reasons)}", file=sys.stderr)
    figures = {name: _percentiles(values) for name, values in timed.times.items()}
    figures["mpc_solve"] = _percentiles(mpc.solve_ms)
    print(f"controller time per step, built-in house ({env.nx} states, {env.nz} zones), N={dpc.n}, "
          f"{args.steps} steps")
    print(f"{'controller':<18}{'p50 ms':>10}{'p99 ms':>10}{'MPC p50 / p50':>16}")
    mpc_p50 = figures["mpc"]["p50_ms"]
    for name, fig in figures.items():
        print(f"{name:<18}{fig['p50_ms']:>10.3f}{fig['p99_ms']:>10.3f}{mpc_p50 / fig['p50_ms']:>16.1f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
