"""Benchmark: default system identification on the 90-day dataset; target < 5 minutes on the 2 shared cores.

Runs the whole ``python -m training sysid`` command (load, train, evaluate, baselines, save, plot) with the default
SysidConfig, then prints the wall-clock and CPU time, the machine load, the parameter count and the metrics table
(neural SSM vs persistence vs ARX). Needs the dataset first::

    .venv/bin/python -m emulator generate --days 90 --seed 0 --out data/sysid.csv
    .venv/bin/python benchmarks/bench_sysid.py --data data/sysid.csv --out artifacts/bench_ssm

``--epochs``, ``--window`` and ``--horizon`` override the defaults for a quick check of the script (the figure is
the default run's).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from training import cli_sysid
from training.evaluation import format_report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/sysid.csv"), help="dataset CSV (90 days)")
    parser.add_argument("--out", type=Path, default=Path("artifacts/bench_ssm"), help="artifact directory to write")
    parser.add_argument("--seed", type=int, default=0, help="SysidConfig.seed")
    parser.add_argument("--epochs", type=int, help="maximum epochs (default: SysidConfig's; a quick check only)")
    parser.add_argument("--window", type=int, help="observer window P, steps (default: SysidConfig's)")
    parser.add_argument("--horizon", type=int, help="prediction horizon N, steps (default: SysidConfig's)")
    args = parser.parse_args(argv)
    if not args.data.is_file():
        sys.stderr.write(f"error: {args.data} not found; run: python -m emulator generate --days 90 --seed 0 "
                         f"--out {args.data}\n")
        return 2
    cli_parser = argparse.ArgumentParser()
    cli_sysid.add_arguments(cli_parser)
    overrides = [item for option in ("epochs", "window", "horizon") if getattr(args, option) is not None
                 for item in (f"--{option}", str(getattr(args, option)))]
    cli_args = cli_parser.parse_args(["--data", str(args.data), "--out", str(args.out), "--seed", str(args.seed),
                                      *overrides])
    load_before = os.getloadavg()
    wall, cpu = time.perf_counter(), time.process_time()
    code = cli_sysid.run(cli_args)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    if code != 0:
        return code
    metrics = json.loads((args.out / "metrics.json").read_text())
    training = metrics["training"]
    models = metrics["models"]
    print("\n== bench_sysid ==")
    print(f"command wall time {wall:.1f} s (target < 300 s), CPU time {cpu:.1f} s, training loop "
          f"{training['seconds']:.1f} s, {training['epochs']} epochs (best {training['best_epoch']}, stopped: "
          f"{training['stop_reason']}), threads {training['threads']}")
    print(f"load average before {load_before[0]:.1f}, after {os.getloadavg()[0]:.1f} (2 shared cores)")
    print(f"parameters {metrics['parameter_count']}")
    print(format_report(metrics))
    print(f"mean {metrics['horizon']}-step MAE: neural SSM {models['neural_ssm']['mae_mean_k']:.3f} K, persistence "
          f"{models['persistence']['mae_mean_k']:.3f} K, ARX {models['arx']['mae_mean_k']:.3f} K; beats both: "
          f"{metrics['beats_baselines']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
