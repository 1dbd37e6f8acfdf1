#!/usr/bin/env python3
"""Model fidelity where the policy needs it: the SSM's 8-hour responses to input steps against the plant's.

    python benchmarks/bench_ssm_responses.py --ssm artifacts/ssm                  # 8 hours and 1 week
    python benchmarks/bench_ssm_responses.py --ssm artifacts/ssm --start 2026-01-15 --supply 45 --flow-share 0.3
    python benchmarks/bench_ssm_responses.py --ssm ssm --envelope house.npz --disturbances weather.csv \
        --start 2027-01-20

The built-in house (or ``--envelope`` with its ``--disturbances``; noise-free) is heated for ``--warmup-days``
with a constant input (supply ``--supply`` degC, every flow at ``--flow-share`` of its maximum) under the built-in
weather from ``--start``. From that winter state both the plant and the SSM (observer fed with the plant's last P
outputs, inputs and measured disturbances) are stepped ``--steps`` steps (default 32 and 672: 8 hours, and a week,
about the steady state) with: the same input (reference), the supply
temperature at ``--step-supply``, each zone's flow at its maximum, and every flow off. Printed: the change of each
zone's temperature after those steps against the reference, plant / SSM, and their ratio (1 = the model gets the
effect right). An SSM that puts the heat in the wrong inputs fits the data and still misleads the policy; this
shows it. Beyond the training horizon it shows whether heat stored in the thermal mass comes back, which decides
the closed loop that runs for days.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from emulator.plant.disturbances import builtin_disturbances, load_disturbances  # noqa: E402
from emulator.plant.envelope import Envelope, load_envelope  # noqa: E402
from emulator.plant.hydronics import Hydronics  # noqa: E402
from emulator.plant.simulator import Building  # noqa: E402
from emulator.plant.six_zone_house import builtin_house  # noqa: E402
from training.artifact import load_ssm  # noqa: E402


def responses(ssm_dir: Path, *, start: str, warmup_days: float, supply: float, flow_share: float,
              step_supply: float, steps: int, envelope: Envelope | None = None,
              disturbances: Path | None = None) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], int]:
    """{case: (plant change (ny,), SSM change (ny,))} after ``steps`` steps, K, and the number of steps."""
    envelope = envelope or builtin_house()
    hydronics = Hydronics.for_envelope(envelope)
    model = load_ssm(ssm_dir).model
    n, p = steps, model.past_window
    warm = max(int(round(warmup_days * 86_400 / envelope.ts)), p)
    first = pd.Timestamp(start)
    weather = (load_disturbances(disturbances, envelope, steps=warm + n, horizon=0, start=first)
               if disturbances is not None else builtin_disturbances(envelope, start=first, steps=warm + n))
    base = np.r_[supply, flow_share * hydronics.m_max]

    def plant(tail: np.ndarray) -> np.ndarray:
        building = Building(envelope, hydronics, noise_sigma_k=0.0)
        outputs = [building.step(base, weather.values[k]) for k in range(warm)]
        outputs += [building.step(tail[k], weather.values[warm + k]) for k in range(n)]
        return np.asarray(outputs)

    reference = np.tile(base, (n, 1))
    plant_reference = plant(reference)
    f32 = torch.float32
    past = (torch.as_tensor(plant_reference[warm - p:warm][None], dtype=f32),
            torch.as_tensor(np.tile(base, (1, p, 1)), dtype=f32),
            torch.as_tensor(weather.measured[warm - p:warm][None], dtype=f32))
    forecast = torch.as_tensor(weather.measured[warm:warm + n][None], dtype=torch.float32)

    def ssm(tail: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return model(*past, torch.as_tensor(tail[None], dtype=torch.float32), forecast).numpy()[0, -1]

    ssm_reference = ssm(reference)
    cases = {f"supply {supply:g} -> {step_supply:g} degC": (0, step_supply)}
    cases.update({f"flow {zone} -> max": (j + 1, hydronics.m_max[j]) for j, zone in enumerate(envelope.zone_names)})
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, (column, value) in cases.items():
        tail = reference.copy()
        tail[:, column] = value
        out[name] = (plant(tail)[-1] - plant_reference[-1], ssm(tail) - ssm_reference)
    off = reference.copy()
    off[:, 1:] = 0.0
    out["every flow off"] = (plant(off)[-1] - plant_reference[-1], ssm(off) - ssm_reference)
    return out, n


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ssm", type=Path, required=True, help="SSM artifact directory of the building")
    parser.add_argument("--envelope", type=Path, help="envelope .npz of the building (default: the built-in house)")
    parser.add_argument("--disturbances", type=Path, help="its disturbance CSV (needed with --envelope)")
    parser.add_argument("--start", default="2026-02-01", help="weather start, UTC (default 2026-02-01)")
    parser.add_argument("--warmup-days", type=float, default=3.0, help="days at the constant input (default 3)")
    parser.add_argument("--supply", type=float, default=50.0, help="reference supply temperature, degC (default 50)")
    parser.add_argument("--flow-share", type=float, default=0.4, help="reference flows, share of max (default 0.4)")
    parser.add_argument("--step-supply", type=float, default=70.0, help="stepped supply temperature (default 70)")
    parser.add_argument("--steps", type=int, nargs="+", metavar="STEPS", default=[32, 672],
                        help="response lengths, steps (default 32 672: 8 hours and a week)")
    args = parser.parse_args(argv)
    if (args.envelope is None) != (args.disturbances is None):
        parser.error("--envelope and --disturbances go together")
    envelope = load_envelope(args.envelope) if args.envelope is not None else builtin_house()
    for steps in args.steps:
        if steps < 1:
            parser.error(f"--steps must be >= 1, got {steps}")
        figures, n = responses(args.ssm, start=args.start, warmup_days=args.warmup_days, supply=args.supply,
                               flow_share=args.flow_share, step_supply=args.step_supply, steps=steps,
                               envelope=envelope, disturbances=args.disturbances)
        report(figures, ssm=args.ssm, hours=n * envelope.ts / 3600.0)
    return 0


def report(figures: dict[str, tuple[np.ndarray, np.ndarray]], *, ssm: Path, hours: float) -> None:
    """Print the responses of :func:`responses` after ``hours``."""
    print(f"{hours:g}-hour responses, K, plant / SSM ({ssm}); own zone for a flow step, every zone otherwise")
    for name, (plant, model) in figures.items():
        if name.startswith("flow "):
            j = list(figures).index(name) - 1
            cross = np.abs(np.delete(model, j)).max()
            print(f"  {name:28s} own zone {plant[j]:6.3f} / {model[j]:6.3f} (ratio {model[j] / plant[j]:4.2f}), "
                  f"largest SSM cross-effect {cross:5.3f} (plant {np.abs(np.delete(plant, j)).max():5.3f})")
        else:
            ratio = model / plant
            print(f"  {name:28s} plant {np.round(plant, 2)}  SSM {np.round(model, 2)}  ratio "
                  f"{ratio.min():4.2f}-{ratio.max():4.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
