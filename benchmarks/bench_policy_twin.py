"""The served law in closed loop on its own SSM: does the policy reach on its model what it misses on the plant?

    python benchmarks/bench_policy_twin.py --ssm artifacts/ssm --policy artifacts/policy.onnx --run reports/dpc

A twin of a logged closed-loop run (``--run``: the ``trajectory.csv`` of ``python -m emulator loop``): the same
disturbances and comfort bands, but the plant is the identified SSM the policy was trained on. The twin starts
from the observer's state of the run's first P steps; then at every step it sends the exported graph the last P
outputs, applied inputs and disturbances of the twin (as a plain client does), applies row 0 to the SSM and adds
sensor noise of ``--noise`` K to the outputs. Prints, for the twin and for the logged run, the mean heat delivered
(the DPC loss's heat proxy, ``sum_i m_i c_p (T_supply - y_i)^+``), how far the zones sit above their lower bound
while occupied and in set-back, and the discomfort. If the twin heats like the run, the gap is the policy's own on
its model, not the plant-model mismatch.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from emulator.loop.trajectory import read_trajectory  # noqa: E402
from service.policy import OnnxPolicy  # noqa: E402
from training.artifact import load_ssm  # noqa: E402
from training.losses import SPECIFIC_HEAT_WATER  # noqa: E402


def summary(y: np.ndarray, u: np.ndarray, lower: np.ndarray, *, occupied: np.ndarray,
            step_hours: float) -> dict[str, float]:
    """Mean heat kW, mean K above the lower bound (occupied, set-back) and K h per zone below it, for outputs ``y``
    (T, ny) degC at the start of the steps of inputs ``u`` (T, nu) and the lower bounds ``lower`` (T, ny)."""
    heat = (u[:, 1:] * SPECIFIC_HEAT_WATER * np.maximum(u[:, :1] - y, 0.0)).sum(axis=1)
    above = y - lower
    return {"heat_kw": float(heat.mean() / 1000.0), "above_occupied_k": float(above[occupied].mean()),
            "above_setback_k": float(above[~occupied].mean()),
            "discomfort_kh_per_zone": float(np.maximum(-above, 0.0).sum() * step_hours / y.shape[1])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--ssm", type=Path, default=Path("artifacts/ssm"),
                        help="SSM artifact the policy was trained on")
    parser.add_argument("--policy", type=Path, default=Path("artifacts/policy.onnx"), help="exported policy")
    parser.add_argument("--run", type=Path, default=Path("reports/dpc"), help="loop report directory (trajectory.csv)")
    parser.add_argument("--noise", type=float, default=0.05, help="sensor noise of the twin's outputs, K (0.05)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (0)")
    args = parser.parse_args(argv)
    if args.noise < 0:
        parser.error(f"--noise must be >= 0, got {args.noise}")
    model = load_ssm(args.ssm).model.eval()
    policy = OnnxPolicy.load(args.policy)
    meta = policy.metadata
    past, horizon = int(meta["past_window"]), int(meta["horizon"])
    frame = read_trajectory(args.run / "trajectory.csv")
    zones, inputs, disturbances = list(meta["output_names"]), list(meta["input_names"]), list(meta["disturbance_names"])

    def columns(prefix: str, names: list[str]) -> np.ndarray:
        found = {c.split(":", 1)[1].split("[", 1)[0]: c for c in frame.columns if c.startswith(prefix)}
        missing = [n for n in names if n not in found]
        if missing:
            parser.error(f"--run {args.run}: no {prefix} columns for {missing}")
        return frame[[found[n] for n in names]].to_numpy(dtype=float).copy()

    y, u, d = columns("y:", zones), columns("u:", inputs), columns("d:", disturbances)
    lower, upper = columns("lower:", zones), columns("upper:", zones)
    logged_y, logged_u = y.copy(), u.copy()
    steps = len(frame) - past - horizon
    if steps < 1:
        parser.error(f"--run {args.run}: {len(frame)} steps, expected more than P + N = {past + horizon}")
    input_min, input_max = np.asarray(meta["input_min"], float), np.asarray(meta["input_max"], float)
    rng = np.random.default_rng(args.seed)

    def f32(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a[None], dtype=np.float32)

    start = past
    previous = None  # the last answer, sent back as a plain client does
    with torch.no_grad():
        state = model.observe(*(torch.as_tensor(f32(a)) for a in (y[start - past + 1:start + 1],
                                                                 u[start - past:start], d[start - past:start])))
        for t in range(start, start + steps):
            feed = {"past_outputs": y[t - past + 1:t + 1], "past_inputs": u[t - past:t],
                    "past_disturbances": d[t - past:t], "output_lower": lower[t + 1:t + 1 + horizon],
                    "output_upper": upper[t + 1:t + 1 + horizon], "input_lower": np.tile(input_min, (horizon, 1)),
                    "input_upper": np.tile(input_max, (horizon, 1)), "disturbance_forecast": d[t:t + horizon]}
            previous = policy.predict({**{k: f32(v) for k, v in feed.items()}, "previous_controls": previous}).controls
            u[t] = previous[0, 0]
            state = model.step(state, torch.as_tensor(f32(u[t])[0]), torch.as_tensor(f32(d[t])[0]))
            y[t + 1] = model.output(state)[0].numpy() + rng.normal(0.0, args.noise, len(zones))
    span = slice(start, start + steps)
    occupied = lower[span] > lower[span].min(axis=0, keepdims=True) + 0.5  # above the zone's deepest set-back
    step_hours = float(meta["sampling_time_s"]) / 3600.0
    print(f"{steps} steps of {args.run / 'trajectory.csv'}, SSM {args.ssm}, policy {args.policy}")
    for name, outputs, applied in (("twin (SSM)", y, u), ("logged run", logged_y, logged_u)):
        figures = summary(outputs[span], applied[span], lower[span], occupied=occupied, step_hours=step_hours)
        print(f"  {name:11s} heat {figures['heat_kw']:.2f} kW, above the lower bound occupied "
              f"{figures['above_occupied_k']:.2f} K / set-back {figures['above_setback_k']:.2f} K, "
              f"{figures['discomfort_kh_per_zone']:.3f} K h per zone")
    return 0


if __name__ == "__main__":
    sys.exit(main())
