#!/usr/bin/env python3
"""DPC policy training time: 1,000 Adam updates through the SSM at the paper's policy size (target <= 60 s).

    python benchmarks/bench_policy_training.py                      # untrained SSM of the built-in house's size
    python benchmarks/bench_policy_training.py --ssm artifacts/ssm  # a real artifact

Without ``--ssm`` it builds an untrained ``NeuralSSM`` (default ``SysidConfig``) for 6 zones, 7 inputs and 2
disturbances on a synthetic dataset of those dimensions: the time per update does not depend on the weights'
values. For each hidden width it trains a 4-layer policy (100 = the default, 114 = about 190,000 parameters, the
paper's size) with the default batch size and prints the training-loop seconds (dev evaluations included,
start-up and the final test evaluation not), the median time per update and the parameter count, as JSON lines.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from training.config import PolicyConfig, SysidConfig
from training.data import Dataset
from training.dpc import train_policy
from training.ssm import NeuralSSM


def synthetic_dataset(*, ny: int = 6, nd: int = 2, steps: int = 3000, seed: int = 0) -> Dataset:
    """Random-excitation data with the built-in house's dimensions (nu = ny + 1), 900 s steps, split in thirds."""
    rng = np.random.default_rng(seed)
    times = (np.datetime64("2026-01-01T00:00:00") + np.arange(steps) * np.timedelta64(900, "s")).astype(
        "datetime64[s]")
    y = 20 + 0.05 * rng.standard_normal((steps, ny)).cumsum(axis=0)
    u_max = np.array([80.0] + [0.02] * ny)
    u = rng.uniform(0, 1, (steps, ny + 1)) * u_max
    d = np.column_stack([5 * np.sin(np.arange(steps) / 15.0), 300 * rng.random((steps, nd - 1))])
    third = steps // 3
    return Dataset(times=times, y=y, u=u, d=d, output_names=tuple(f"zone_{i}" for i in range(ny)),
                   output_units=("degC",) * ny, input_names=("supply_temperature",) + tuple(
                       f"mass_flow_zone_{i}" for i in range(ny)), input_units=("degC",) + ("kg/s",) * ny,
                   disturbance_names=("ambient_temperature",) + tuple(f"d{i}" for i in range(1, nd)),
                   disturbance_units=("degC",) + ("W/m2",) * (nd - 1), input_min=np.zeros(ny + 1), input_max=u_max,
                   sampling_time_s=900.0, split={"train": (0, third), "dev": (third, 2 * third),
                                                 "test": (2 * third, steps)})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ssm", type=Path, help="SSM artifact directory (default: untrained model, synthetic data)")
    parser.add_argument("--updates", type=int, default=1000, help="Adam updates per run (default 1000)")
    parser.add_argument("--batch-size", type=int, default=PolicyConfig().batch_size,
                        help=f"samples per update (default {PolicyConfig().batch_size})")
    parser.add_argument("--widths", type=int, nargs="+", default=[100, 114],
                        help="hidden widths of the 4-layer policy to time (default 100 114)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    args = parser.parse_args(argv)
    if args.ssm:
        from training.artifact import load_ssm

        artifact = load_ssm(args.ssm)
        model, dataset, source = artifact.model, artifact.dataset, str(args.ssm)
    else:
        dataset = synthetic_dataset()
        torch.manual_seed(0)
        model = NeuralSSM(ny=dataset.ny, nu=dataset.nu, nd=dataset.nd, config=SysidConfig())
        source = "untrained NeuralSSM(SysidConfig()), synthetic 6-zone data"
    print(json.dumps({"machine": platform.machine(), "python": platform.python_version(), "torch": torch.__version__,
                      "threads": args.threads, "ssm": source, "nx": int(model.nx), "updates": args.updates,
                      "batch_size": args.batch_size}))
    for width in args.widths:
        config = dataclasses.replace(PolicyConfig(), hidden=(width,) * 4, updates=args.updates,
                                     batch_size=args.batch_size, threads=args.threads)
        started = time.perf_counter()
        result = train_policy(model, dataset, config=config, progress=False)
        total = time.perf_counter() - started
        print(json.dumps({"hidden": list(config.hidden), "parameters": result.policy.parameter_count(),
                          "loop_seconds": round(result.seconds, 2), "total_seconds": round(total, 2),
                          "ms_per_update": round(1000 * result.seconds / args.updates, 2),
                          "target_seconds": 60, "within_target": result.seconds <= 60}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
