"""``python -m training sysid``: identify the neural SSM, evaluate it against the baselines, write the artifact."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from training.artifact import ArtifactError, check_target, save_ssm
from training.baselines import fit_arx
from training.config import ConfigError, SysidConfig, load_config_json
from training.data import DatasetError, load_dataset
from training.evaluation import evaluate, format_report, plot_predictions
from training.sysid import train_ssm

__all__ = ["HELP", "add_arguments", "build_config", "run"]

HELP = "Identify the neural state-space model from a dataset; write weights, config, metrics and a plot."

# command-line option -> SysidConfig field; each overrides the --config file
_OVERRIDES: dict[str, str] = {
    "latent_size": "latent_size", "horizon": "horizon", "window": "past_window", "epochs": "epochs",
    "seed": "seed", "batch_size": "batch_size", "learning_rate": "learning_rate", "threads": "threads",
    "max_minutes": "max_minutes",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the sysid command."""
    defaults = SysidConfig()
    parser.add_argument("--data", type=Path, required=True, help="dataset CSV (docs/contracts.md section 1)")
    parser.add_argument("--out", type=Path, required=True, help="artifact directory to write (created)")
    parser.add_argument("--config", type=Path, help="JSON object of SysidConfig fields (options below override it)")
    parser.add_argument("--latent-size", type=int, help=f"latent state size nx (default {defaults.latent_size})")
    parser.add_argument("--horizon", type=int, help=f"prediction horizon N, steps (default {defaults.horizon})")
    parser.add_argument("--window", type=int, help=f"observer window P, steps (default {defaults.past_window})")
    parser.add_argument("--epochs", type=int, help=f"maximum epochs (default {defaults.epochs})")
    parser.add_argument("--seed", type=int, help=f"random seed (default {defaults.seed})")
    parser.add_argument("--batch-size", type=int, help=f"windows per step (default {defaults.batch_size})")
    parser.add_argument("--learning-rate", type=float, help=f"Adam learning rate (default {defaults.learning_rate})")
    parser.add_argument("--threads", type=int, help=f"torch threads (default {defaults.threads})")
    parser.add_argument("--max-minutes", type=float, help=f"training time budget (default {defaults.max_minutes})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_config(args: argparse.Namespace) -> SysidConfig:
    """SysidConfig from ``--config`` (or the defaults) with the command-line overrides applied."""
    config = load_config_json(SysidConfig, args.config) if args.config else SysidConfig()
    overrides = {field: getattr(args, option) for option, field in _OVERRIDES.items()
                 if getattr(args, option, None) is not None}
    return dataclasses.replace(config, **overrides)


def run(args: argparse.Namespace) -> int:
    """Train, evaluate, save; prints the metrics table. Returns 0, or 2 with a message for bad data or settings."""
    try:
        config = build_config(args)
        dataset = load_dataset(args.data)
        check_target(args.out)  # before the training, not after it
        result = train_ssm(dataset, config, progress=not args.no_progress)  # checks the data before any work
    except (DatasetError, ConfigError, ArtifactError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    arx = fit_arx(dataset, lags=min(config.arx_lags, config.past_window), ridge=config.arx_ridge)
    metrics = evaluate(result.model, dataset, arx=arx)
    metrics["training"] = {"seconds": result.seconds, "epochs": len(result.history), "best_epoch": result.best_epoch,
                           "stop_reason": result.stop_reason, "threads": config.threads,
                           "history": result.history}
    digest = save_ssm(args.out, model=result.model, config=config, dataset=dataset, metrics=metrics,
                      plot=lambda path: plot_predictions(path, result.model, dataset, arx=arx))
    sys.stdout.write(format_report(metrics) + "\n")
    sys.stdout.write(json.dumps({"artifact": str(args.out), "weights_sha256": digest,
                                 "parameters": metrics["parameter_count"],
                                 "training_seconds": round(result.seconds, 1), "epochs": len(result.history),
                                 "best_epoch": result.best_epoch, "stop_reason": result.stop_reason}) + "\n")
    return 0
