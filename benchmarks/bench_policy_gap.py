#!/usr/bin/env python3
"""Is the policy the gap on its own model? Its DPC loss on a closed loop's states against the per-sample optimum.

    python benchmarks/bench_policy_gap.py --ssm artifacts/ssm --policy artifacts/policy.onnx --run reports/dpc

From the states of a logged closed-loop run (``--run``: the ``trajectory.csv`` of ``python -m emulator loop``),
every ``--every-hours`` hours: the past P measured outputs, the inputs applied and the disturbances measured over
the P steps before, the comfort band of the next N steps and the disturbances logged over them (what the loop's
forecast was, without its error) are the situation. For each, the
policy's N x nu trajectory (onnxruntime, the exported graph) and the trajectory that minimises the very same loss
(``training.losses.dpc_loss`` through the frozen SSM, back-off ``--margin``; ``--iterations`` Adam steps on the
inputs kept in the actuator box by a sigmoid, started from the policy's) are scored through the SSM.

Printed: both losses term by term, their ratio, the delivered heat (the ``heat`` proxy, kW), how much the policy's
answer changes when the band of every situation is replaced by the run's occupied band or its set-back band, and
for the states at a set-back's start (every zone's lower bound at least 1 K below the highest one ahead for the
first two hours) how far above the lower bound each keeps the zones along the horizon. A ratio near 1 says the
policy is as good as its model allows and only a better model helps; a ratio well below 1 says better policy
training would pay on this building. No plant is simulated: the SSM's belief is what is compared.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from emulator.report import read_trajectory  # noqa: E402
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR, decode_metadata  # noqa: E402
from training.artifact import load_ssm  # noqa: E402
from training.losses import LossTerms, dpc_loss, heat_delivered  # noqa: E402
from training.policy import FEATURE_TENSORS, PolicyInputs  # noqa: E402
from training.rollout import Rollout  # noqa: E402

STEPS_SHOWN = (1, 4, 8, 16, 32)
"""Horizon steps at which the set-back states' distance above the lower bound is printed."""


def situations(frame: pd.DataFrame, *, zones: list[str], inputs: list[str], disturbances: list[str],
               input_min: np.ndarray, input_max: np.ndarray, past: int, horizon: int,
               every: int) -> tuple[PolicyInputs, dict[str, np.ndarray]]:
    """The situations at every ``every``-th row of a loop's trajectory with a full past and horizon: PolicyInputs
    (B, ...) with the physical input limits ``input_min``/``input_max`` (nu,) as input bounds, and the graph's
    ``past_inputs`` (B, P, nu) and ``past_disturbances`` (B, P, nd) float32, the applied inputs and measured
    disturbances (columns ``inputs``, ``disturbances``) over the P steps that led to the current row."""
    u = frame[inputs].to_numpy()
    y = frame[[f"y:{z}[degC]" for z in zones]].to_numpy()
    lower = frame[[f"lower:{z}[degC]" for z in zones]].to_numpy()
    upper = frame[[f"upper:{z}[degC]" for z in zones]].to_numpy()
    d = frame[disturbances].to_numpy()
    rows = np.arange(past, len(frame) - horizon, every)  # row k needs rows k - past .. k + horizon
    if not len(rows):
        raise ValueError(f"the run has {len(frame)} steps, fewer than the {past + horizon} a situation needs "
                         f"({past} past, {horizon} ahead)")

    def f32(blocks: list[np.ndarray]) -> torch.Tensor:
        return torch.as_tensor(np.stack(blocks), dtype=torch.float32)

    features = PolicyInputs(
        past_outputs=f32([y[k - past + 1:k + 1] for k in rows]),
        output_lower=f32([lower[k + 1:k + 1 + horizon] for k in rows]),
        output_upper=f32([upper[k + 1:k + 1 + horizon] for k in rows]),
        input_lower=f32([np.tile(input_min, (horizon, 1))] * len(rows)),
        input_upper=f32([np.tile(input_max, (horizon, 1))] * len(rows)),
        disturbance_forecast=f32([d[k:k + horizon] for k in rows]))
    logged = {"past_inputs": np.stack([u[k - past:k] for k in rows]).astype(np.float32),
              "past_disturbances": np.stack([d[k - past:k] for k in rows]).astype(np.float32)}
    return features, logged


def graph_feed(features: PolicyInputs, logged: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The exported graph's feed: the features and the logged past inputs and disturbances."""
    given = {name: tensor.numpy() for name, tensor in zip(FEATURE_TENSORS, features.as_tuple(), strict=True)}
    return {name: given[name] if name in given else logged[name] for name in INPUT_TENSORS}


def band_sensitivity(session: ort.InferenceSession, inputs: PolicyInputs, logged: dict[str, np.ndarray],
                     input_max: np.ndarray, *, hours: float) -> None:
    """Print how much the policy's answer depends on the comfort band: the same situations with each zone's
    narrowest band of the run (its occupied level) and its widest (the set-back) over the whole horizon of
    ``hours``, mean supply temperature and mean flow share of the maximum over the horizon."""
    lower, upper = inputs.output_lower, inputs.output_upper
    occupied = (lower.amax(dim=(0, 1)).expand_as(lower), upper.amin(dim=(0, 1)).expand_as(upper))
    setback = (lower.amin(dim=(0, 1)).expand_as(lower), upper.amax(dim=(0, 1)).expand_as(upper))
    bands = {"logged band": (lower, upper), f"occupied all {hours:g} h": occupied,
             f"set-back all {hours:g} h": setback}
    for name, (low, high) in bands.items():
        features = PolicyInputs(inputs.past_outputs, low, high, inputs.input_lower, inputs.input_upper,
                                inputs.disturbance_forecast)
        feed = graph_feed(features, logged)
        controls = session.run([OUTPUT_TENSOR], feed)[0]
        share = (controls[..., 1:] / np.maximum(input_max[1:], 1e-12)).mean()
        print(f"  policy with the {name:17s} [{float(low.min()):.1f}, {float(high.max()):.1f}] degC: supply "
              f"{controls[..., 0].mean():.1f} degC, flows {share:.2f} of their maximum")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--ssm", type=Path, default=Path("artifacts/ssm"),
                        help="SSM artifact the policy was trained on")
    parser.add_argument("--policy", type=Path, default=Path("artifacts/policy.onnx"), help="exported policy")
    parser.add_argument("--run", type=Path, default=Path("reports/dpc"), help="loop report directory (trajectory.csv)")
    parser.add_argument("--every-hours", type=float, default=4.0, help="one situation every this many hours (4)")
    parser.add_argument("--margin", type=float, default=0.6, help="comfort back-off of the loss, K (0.6, the default "
                        "PolicyConfig.comfort_margin)")
    parser.add_argument("--iterations", type=int, default=1500, help="Adam steps of the optimum (1500)")
    parser.add_argument("--learning-rate", type=float, default=0.05, help="Adam step on the logits (0.05)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1)")
    args = parser.parse_args(argv)
    if args.every_hours <= 0 or args.iterations < 1 or args.margin < 0:
        parser.error("--every-hours must be > 0, --iterations >= 1, --margin >= 0")
    torch.set_num_threads(args.threads)
    artifact = load_ssm(args.ssm)
    model, dataset = artifact.model, artifact.dataset
    model.eval()
    model.requires_grad_(False)
    session = ort.InferenceSession(str(args.policy), providers=["CPUExecutionProvider"])
    horizon = int(decode_metadata(session.get_modelmeta().custom_metadata_map)["horizon"])
    frame = read_trajectory(args.run / "trajectory.csv")
    zones = list(dataset.output_names)
    columns = {c.split(":", 1)[1].split("[", 1)[0]: c for c in frame.columns if c.startswith("d:")}
    missing = [name for name in dataset.disturbance_names if name not in columns]
    if missing:
        parser.error(f"--run {args.run}: the run logs no disturbances {missing} of the SSM's "
                     f"{list(dataset.disturbance_names)}")
    every = max(1, int(round(args.every_hours * 3600.0 / dataset.sampling_time_s)))
    try:
        applied = [f"u:{name}[{unit}]" for name, unit in zip(dataset.input_names, dataset.input_units, strict=True)]
        inputs, logged = situations(frame, zones=zones, inputs=applied,
                                    disturbances=[columns[n] for n in dataset.disturbance_names],
                                    input_min=dataset.input_min, input_max=dataset.input_max,
                                    past=int(model.past_window), horizon=horizon, every=every)
    except ValueError as error:
        parser.error(f"--run {args.run}: {error}")
    batch, low, high = inputs.batch_size, inputs.input_lower, inputs.input_upper
    plan = torch.as_tensor(session.run([OUTPUT_TENSOR], graph_feed(inputs, logged))[0])

    def score(controls: torch.Tensor) -> tuple[LossTerms, torch.Tensor, torch.Tensor]:
        outputs = model(inputs.past_outputs, controls, inputs.disturbance_forecast)
        terms = dpc_loss(Rollout(controls=controls, outputs=outputs, states=None), inputs,
                         input_min=dataset.input_min, input_max=dataset.input_max, comfort_margin=args.margin)
        start = torch.cat([inputs.past_outputs[:, -1:], outputs[:, :-1]], dim=1)
        return terms, heat_delivered(controls, start).sum(-1).mean(), outputs

    share = ((plan - low) / (high - low).clamp(min=1e-9)).clamp(1e-4, 1 - 1e-4)
    logits = torch.log(share / (1 - share)).requires_grad_(True)
    optimizer = torch.optim.Adam([logits], lr=args.learning_rate)
    for _ in range(args.iterations):
        terms, _, _ = score(low + torch.sigmoid(logits) * (high - low))
        optimizer.zero_grad(set_to_none=True)
        (terms.per_sample.sum()).backward()  # each situation its own problem, its own gradient scale
        optimizer.step()
    best = (low + torch.sigmoid(logits) * (high - low)).detach()
    with torch.no_grad():
        policy_terms, policy_heat, policy_y = score(plan)
        best_terms, best_heat, best_y = score(best)
    occupied = inputs.output_lower.amax(dim=1, keepdim=True)  # (B, 1, ny) the highest lower bound ahead
    first_hours = max(1, int(round(2 * 3600.0 / dataset.sampling_time_s)))  # the set-back's first two hours
    setback = (inputs.output_lower[:, :first_hours] < occupied - 1.0).all(dim=2).all(dim=1)
    print(f"{batch} situations of {args.run / 'trajectory.csv'} (every {args.every_hours:g} h), SSM {args.ssm}, "
          f"policy {args.policy}, back-off {args.margin} K, optimum: {args.iterations} Adam steps")
    for name, terms, heat in (("policy", policy_terms, policy_heat), ("optimum", best_terms, best_heat)):
        values = "  ".join(f"{k} {v:.4f}" for k, v in terms.as_floats().items())
        print(f"  {name:8s} {values}  heat {float(heat) / 1000:.2f} kW")
    print(f"  loss optimum / policy = {float(best_terms.total) / float(policy_terms.total):.3f}, "
          f"heat optimum / policy = {float(best_heat) / max(float(policy_heat), 1e-12):.3f}")
    band_sensitivity(session, inputs, logged, dataset.input_max, hours=horizon * dataset.sampling_time_s / 3600.0)
    if setback.any():
        for name, y in (("policy", policy_y), ("optimum", best_y)):
            above = (y - inputs.output_lower)[setback].mean(dim=(0, 2)).numpy()
            shown = ", ".join(f"{above[k - 1]:.2f}" for k in STEPS_SHOWN if k <= horizon)
            print(f"  {name:8s} at {int(setback.sum())} set-back starts, K above the lower bound after steps "
                  f"{', '.join(str(k) for k in STEPS_SHOWN if k <= horizon)}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
