"""An identified SSM scored on another dataset's test split: does a model identified from one kind of operation
predict the building under another?

    .venv/bin/python -m emulator generate --days 90 --seed 0 --excitation none --out /tmp/routine/sysid.csv
    .venv/bin/python -m training sysid --data /tmp/routine/sysid.csv --out /tmp/routine/ssm
    .venv/bin/python -m emulator generate --days 90 --seed 0 --out /tmp/excited/sysid.csv
    .venv/bin/python benchmarks/bench_sysid_transfer.py --ssm /tmp/routine/ssm --data /tmp/excited/sysid.csv

Prints the metrics table of ``python -m training sysid`` (MAE at 1, 32, 96 and the model's horizon, and the free
run, against persistence and an ARX model fitted on ``--data``'s own training split) for the artifact's model on
``--data``'s ``--split``. The dataset must be of the same building: the same zones, inputs, disturbances, units
and sampling time as the artifact's (refused otherwise, naming what differs).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from training.artifact import load_ssm
from training.baselines import fit_arx
from training.config import SysidConfig
from training.data import Dataset, load_dataset
from training.evaluation import evaluate, format_report

SAME_BUILDING = ("output_names", "input_names", "disturbance_names", "sampling_time_s")
"""Dataset attributes that must match the artifact's for its model to read the other dataset."""


def other_building_problem(ours: Dataset, theirs: Dataset) -> str | None:
    """What in ``theirs`` differs from the artifact's dataset ``ours`` (:data:`SAME_BUILDING`), or None."""
    for name in SAME_BUILDING:
        if getattr(ours, name) != getattr(theirs, name):
            return f"{name} is {getattr(theirs, name)!r}, the artifact's is {getattr(ours, name)!r}"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ssm", type=Path, required=True, help="SSM artifact directory (python -m training sysid)")
    parser.add_argument("--data", type=Path, required=True, help="dataset CSV of the same building to score it on")
    parser.add_argument("--split", choices=("train", "dev", "test"), default="test", help="split (default test)")
    parser.add_argument("--json", type=Path, help="also write the metrics as JSON here")
    args = parser.parse_args(argv)
    artifact = load_ssm(args.ssm)
    dataset = load_dataset(args.data)
    problem = other_building_problem(artifact.dataset, dataset)
    if problem is not None:
        sys.stderr.write(f"error: --data {args.data}: {problem}\n")
        return 2
    settings = {**SysidConfig().to_dict(), **artifact.config.get("sysid", {})}
    arx = fit_arx(dataset, lags=min(settings["arx_lags"], artifact.model.past_window), ridge=settings["arx_ridge"])
    metrics = evaluate(artifact.model, dataset, arx=arx, split=args.split)
    print(f"{args.ssm} on {args.data}, {args.split} split")
    print(format_report(metrics))
    if args.json:
        args.json.write_text(json.dumps(metrics, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
