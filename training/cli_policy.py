"""``python -m training policy``: learn the DPC policy through the frozen SSM, evaluate it, export it to ONNX."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from service.model_contract import MetadataError
from training.artifact import ArtifactError, load_ssm
from training.config import ConfigError, PolicyConfig, load_config_json
from training.data import DatasetError, check_windows
from training.dpc import evaluate_policy, plot_evaluation, train_ensemble, write_evaluation
from training.export import ExportError, export_checked, policy_metadata
from training.losses import ENERGY_TERMS
from training.refinement import RefinedPolicy, RefinementError, TrajectoryRefinement

__all__ = ["HELP", "add_arguments", "build_config", "report_paths", "run"]

HELP = "Learn the DPC policy through the frozen SSM artifact; write policy.onnx, its evaluation JSON and a plot."

# command-line option -> PolicyConfig field; each overrides the --config file
_OVERRIDES: dict[str, str] = {
    "updates": "updates", "batch_size": "batch_size", "seed": "seed", "learning_rate": "learning_rate",
    "energy": "energy", "comfort_margin": "comfort_margin", "threads": "threads", "horizon": "horizon",
    "ensemble": "ensemble", "refine_iterations": "refine_iterations", "refine_step": "refine_step",
    "refine_warm_step": "refine_warm_step", "refine_cold_passes": "refine_cold_passes",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the policy command."""
    defaults = PolicyConfig()
    parser.add_argument("--ssm", type=Path, required=True, help="SSM artifact directory (python -m training sysid)")
    parser.add_argument("--out", type=Path, required=True, help="ONNX file to write, e.g. artifacts/policy.onnx")
    parser.add_argument("--config", type=Path, help="JSON object of PolicyConfig fields (options below override it)")
    parser.add_argument("--updates", type=int, help=f"Adam updates (default {defaults.updates})")
    parser.add_argument("--batch-size", type=int, help=f"samples per update (default {defaults.batch_size})")
    parser.add_argument("--seed", type=int, help=f"random seed (default {defaults.seed})")
    parser.add_argument("--ensemble", type=int, help=f"policies trained with seeds seed, seed + 1, ..., served as the "
                        f"mean of their trajectories (default {defaults.ensemble})")
    parser.add_argument("--learning-rate", type=float, help=f"Adam learning rate (default {defaults.learning_rate})")
    parser.add_argument("--energy", choices=sorted(ENERGY_TERMS), help=f"energy term (default {defaults.energy})")
    parser.add_argument("--comfort-margin", type=float,
                        help=f"constraint back-off, K (default {defaults.comfort_margin})")
    parser.add_argument("--horizon", type=int, help=f"control horizon N, steps (default {defaults.horizon})")
    parser.add_argument("--refine-iterations", type=int,
                        help=f"Adam steps per call of the served law's trajectory refinement through the SSM, 0 = "
                             f"the policy's own answer (default {defaults.refine_iterations})")
    parser.add_argument("--refine-step", type=float,
                        help=f"first Adam step of the refinement on the inputs' logits, from the policy's trajectory "
                             f"(default {defaults.refine_step})")
    parser.add_argument("--refine-warm-step", type=float,
                        help=f"first Adam step from the caller's previous answer (default "
                             f"{defaults.refine_warm_step})")
    parser.add_argument("--refine-cold-passes", type=int,
                        help=f"calls of the refinement for a request without a previous answer (default "
                             f"{defaults.refine_cold_passes})")
    parser.add_argument("--threads", type=int, help=f"torch threads (default {defaults.threads})")
    parser.add_argument("--parity-samples", type=int, default=1000,
                        help="random feature sets of the onnxruntime-vs-torch parity check (default 1000)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_config(args: argparse.Namespace) -> PolicyConfig:
    """PolicyConfig from ``--config`` (or the defaults) with the command-line overrides applied."""
    config = load_config_json(PolicyConfig, args.config) if args.config else PolicyConfig()
    overrides = {field: getattr(args, option) for option, field in _OVERRIDES.items()
                 if getattr(args, option, None) is not None}
    return dataclasses.replace(config, **overrides)


def report_paths(out: Path) -> tuple[Path, Path]:
    """Evaluation JSON and PNG beside the ONNX file: ``<stem>.evaluation.json`` and ``<stem>.evaluation.png``."""
    return out.with_name(out.stem + ".evaluation.json"), out.with_name(out.stem + ".evaluation.png")


def run(args: argparse.Namespace) -> int:
    """Train, export, check parity, report. Returns 0, or 2 with a message for a bad artifact or settings."""
    try:
        config = build_config(args)
        artifact = load_ssm(args.ssm)
        check_windows(artifact.dataset, past_window=artifact.model.past_window, horizon=config.horizon)
        if args.parity_samples < 1:
            raise ConfigError(f"--parity-samples must be >= 1, got {args.parity_samples}")
        refinement = None if config.refine_iterations == 0 else TrajectoryRefinement(
            artifact.model, config=config, input_min=artifact.dataset.input_min,
            input_max=artifact.dataset.input_max, iterations=config.refine_iterations, step=config.refine_step,
            warm_step=config.refine_warm_step, cold_passes=config.refine_cold_passes)
    except (ArtifactError, DatasetError, ConfigError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except RefinementError as exc:  # a model the refinement cannot run through
        sys.stderr.write(f"error: {exc}; identify it with those settings, or pass --refine-iterations 0 to serve "
                         f"the policy's own trajectory\n")
        return 2
    except ValueError as exc:  # settings the refinement cannot price (the heat energy on other actuators)
        sys.stderr.write(f"error: {exc}\n")
        return 2
    result = train_ensemble(artifact.model, artifact.dataset, config=config, progress=not args.no_progress)
    settings = {**config.to_dict(), "training_seconds": round(result.seconds, 2), "best_update": result.best_update,
                "parameter_count": result.policy.parameter_count()}
    metadata = policy_metadata(result.policy, observer=result.observer, dataset=artifact.dataset,
                               ssm_sha256=artifact.sha256, training_settings=settings, refinement=refinement)
    try:
        precision, parity = export_checked(result.policy, args.out, observer=result.observer, metadata=metadata,
                                           samples=args.parity_samples, seed=config.seed, refinement=refinement)
    except (MetadataError, ValueError, ExportError) as exc:
        sys.stderr.write(f"error: {exc} ({args.out} left as it was)\n")
        return 2
    if refinement is not None:  # the nominal evaluation of what the graph serves, on the same test set
        result.evaluation["refined"] = evaluate_policy(RefinedPolicy(result.policy, refinement), artifact.model,
                                                       result.test_inputs, dataset=artifact.dataset, config=config)
    result.evaluation["export"] = {"path": str(args.out), "model_version": metadata["model_version"],
                                   "graph_precision": precision, "parity_max_diff_of_range": parity,
                                   "parity_samples": args.parity_samples}
    json_path, png_path = report_paths(args.out)
    write_evaluation(result, json_path)
    plot_evaluation(result.policy, artifact.model, result.test_inputs, png_path, dataset=artifact.dataset)
    ev = result.evaluation
    sys.stdout.write(json.dumps({
        "policy": str(args.out), "model_version": metadata["model_version"],
        "parameters": result.policy.parameter_count(), "training_seconds": round(result.seconds, 1),
        "best_update": result.best_update, "test_output_violation_mean_k": round(ev["output_violation_k"]["mean"], 4),
        "test_output_violation_max_k": round(ev["output_violation_k"]["max"], 4),
        "test_energy": round(ev["loss"]["energy"], 5),
        **({"refined_test_loss": round(ev["refined"]["loss"]["total"], 5),
            "refined_test_energy": round(ev["refined"]["loss"]["energy"], 5),
            "refined_test_output_violation_mean_k": round(ev["refined"]["output_violation_k"]["mean"], 4)}
           if "refined" in ev else {}),
        "test_loss": round(ev["loss"]["total"], 5), "graph_precision": precision, "parity_max_diff_of_range": parity,
        "evaluation": str(json_path), "plot": str(png_path),
    }) + "\n")
    return 0
