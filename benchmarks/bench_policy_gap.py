#!/usr/bin/env python3
"""Is the policy the gap on its own model? Its DPC loss on a closed loop's states against the per-sample optimum.

    python benchmarks/bench_policy_gap.py --ssm artifacts/ssm --policy artifacts/policy.onnx --run reports/dpc

From the states of a logged closed-loop run (``--run``: the ``trajectory.csv`` of ``python -m emulator loop``),
every ``--every-hours`` hours: the past P measured outputs, the inputs applied and the disturbances measured over
the P steps before, the comfort band of the next N steps and the disturbances logged over them (what the loop's
forecast was, without its error) are the situation; the SSM's observer turns its past into the state both answers
start from (as the exported graph does). For each, the policy's N x nu trajectory (onnxruntime, the exported graph)
and the trajectory that minimises the very same loss (``training.losses.dpc_loss`` through the frozen SSM, back-off
``--margin``; ``--iterations`` Adam steps on the inputs kept in the actuator box by a sigmoid, started from the
policy's) are scored through the SSM.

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
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from emulator.loop.trajectory import read_trajectory  # noqa: E402
from service.model_contract import INPUT_TENSORS  # noqa: E402
from service.policy import OnnxPolicy  # noqa: E402
from training.artifact import load_ssm  # noqa: E402
from training.config import PolicyConfig  # noqa: E402
from training.losses import LossTerms, dpc_loss, heat_delivered  # noqa: E402
from training.observer import StateObserver  # noqa: E402
from training.policy import POLICY_TENSORS, PolicyInputs  # noqa: E402
from training.rollout import Rollout  # noqa: E402

STEPS_SHOWN = (1, 4, 8, 16, 32)
"""Horizon steps at which the set-back states' distance above the lower bound is printed."""


def situations(frame: pd.DataFrame, *, zones: list[str], inputs: list[str], disturbances: list[str],
               input_min: np.ndarray, input_max: np.ndarray, past: int, horizon: int,
               every: int) -> dict[str, torch.Tensor]:
    """The situations at every ``every``-th row of a loop's trajectory with a full past and horizon: the graph's
    tensors but ``previous_controls`` (``INPUT_TENSORS`` order, float32, (B, ...)): the past P measured outputs,
    the applied inputs and measured disturbances (columns ``inputs``, ``disturbances``) over the P steps that led
    to them, the logged comfort band of the next N steps, the physical input limits ``input_min``/``input_max``
    (nu,) as input bounds and the logged disturbances of the next N steps as the forecast."""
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

    tensors = (f32([y[k - past + 1:k + 1] for k in rows]), f32([u[k - past:k] for k in rows]),
               f32([d[k - past:k] for k in rows]), f32([lower[k + 1:k + 1 + horizon] for k in rows]),
               f32([upper[k + 1:k + 1 + horizon] for k in rows]),
               f32([np.tile(input_min, (horizon, 1))] * len(rows)),
               f32([np.tile(input_max, (horizon, 1))] * len(rows)), f32([d[k:k + horizon] for k in rows]))
    return dict(zip(INPUT_TENSORS[:-1], tensors, strict=True))


def policy_inputs(observer: StateObserver, given: dict[str, torch.Tensor]) -> PolicyInputs:
    """What the policy sees of the situations ``given`` (graph tensors by name): the observer's state now, the
    bounds and the forecast."""
    with torch.no_grad():
        state = observer(given["past_outputs"], given["past_inputs"], given["past_disturbances"])
    return PolicyInputs(state, *(given[name] for name in POLICY_TENSORS[1:]))


def run_graph(policy: OnnxPolicy, given: dict[str, torch.Tensor]) -> np.ndarray:
    """The served law's controls (B, N, nu) for the situations ``given``, requests without a previous answer
    (``OnnxPolicy.predict``: the service's processing around the graph, its cold-start runs included)."""
    return policy.predict({**{name: t.numpy() for name, t in given.items()}, "previous_controls": None}).controls


def band_sensitivity(session: OnnxPolicy, given: dict[str, torch.Tensor], input_max: np.ndarray, *,
                     hours: float) -> None:
    """Print how much the policy's answer depends on the comfort band: the same situations with each zone's
    narrowest band of the run (its occupied level) and its widest (the set-back) over the whole horizon of
    ``hours``, mean supply temperature and mean flow share of the maximum over the horizon."""
    lower, upper = given["output_lower"], given["output_upper"]
    occupied = (lower.amax(dim=(0, 1)).expand_as(lower), upper.amin(dim=(0, 1)).expand_as(upper))
    setback = (lower.amin(dim=(0, 1)).expand_as(lower), upper.amax(dim=(0, 1)).expand_as(upper))
    bands = {"logged band": (lower, upper), f"occupied all {hours:g} h": occupied,
             f"set-back all {hours:g} h": setback}
    for name, (low, high) in bands.items():
        controls = run_graph(session, {**given, "output_lower": low, "output_upper": high})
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
    parser.add_argument("--margin", type=float, default=PolicyConfig().comfort_margin,
                        help=f"comfort back-off of the loss, K (default {PolicyConfig().comfort_margin}, the policy's "
                             f"PolicyConfig.comfort_margin)")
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
    session = OnnxPolicy.load(args.policy)
    metadata = session.metadata
    horizon = int(metadata["horizon"])
    if int(metadata["past_window"]) != model.past_window:
        parser.error(f"--policy {args.policy} observes {metadata['past_window']} past steps, the SSM {args.ssm} "
                     f"{model.past_window}; expected the SSM the policy was trained on")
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
        given = situations(frame, zones=zones, inputs=applied,
                                    disturbances=[columns[n] for n in dataset.disturbance_names],
                                    input_min=dataset.input_min, input_max=dataset.input_max,
                                    past=int(model.past_window), horizon=horizon, every=every)
    except ValueError as error:
        parser.error(f"--run {args.run}: {error}")
    inputs = policy_inputs(StateObserver(model), given)
    batch, low, high = inputs.batch_size, inputs.input_lower, inputs.input_upper
    plan = torch.as_tensor(run_graph(session, given))
    now = model.output(inputs.state)  # (B, ny) the zone temperatures of the observed state

    def score(controls: torch.Tensor) -> tuple[LossTerms, torch.Tensor, torch.Tensor]:
        simulation = model.simulate(inputs.state, controls, inputs.disturbance_forecast)
        outputs = simulation.y
        terms = dpc_loss(Rollout(controls=controls, outputs=outputs, now=now, states=simulation.x), inputs,
                         input_min=dataset.input_min, input_max=dataset.input_max, comfort_margin=args.margin)
        start = torch.cat([now[:, None], outputs[:, :-1]], dim=1)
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
    band_sensitivity(session, given, dataset.input_max, hours=horizon * dataset.sampling_time_s / 3600.0)
    if setback.any():
        for name, y in (("policy", policy_y), ("optimum", best_y)):
            above = (y - inputs.output_lower)[setback].mean(dim=(0, 2)).numpy()
            shown = ", ".join(f"{above[k - 1]:.2f}" for k in STEPS_SHOWN if k <= horizon)
            print(f"  {name:8s} at {int(setback.sum())} set-back starts, K above the lower bound after steps "
                  f"{', '.join(str(k) for k in STEPS_SHOWN if k <= horizon)}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
