#!/usr/bin/env python3
"""The explicit policy's ceiling: an online MPC through the same learned SSM, in the plant's closed loop.

    python benchmarks/bench_ssm_mpc.py --ssm artifacts/ssm --out reports/ssm_mpc
    python benchmarks/bench_ssm_mpc.py --ssm artifacts/ssm --margin 0.3 --out reports/ssm_mpc_m03
    python benchmarks/bench_ssm_mpc.py --ssm artifacts/ssm --days 1 --out /tmp/ssm_mpc    # a quick look
    python benchmarks/bench_ssm_mpc.py --ssm artifacts/ssm --policy DIR/policy.onnx --iterations 60 \
        --learning-rate 0.3 --out /tmp/policy_plus_60                                     # policy + 60 steps
    python benchmarks/bench_ssm_mpc.py --ssm DIR --envelope house.npz --disturbances weather.csv --start 2027-01-20 \
        --out /tmp/ssm_mpc_own                                                          # another building

A DPC policy is trained to minimise the DPC loss through the frozen SSM on average over sampled situations. This
controller minimises the very same loss (``training.losses.dpc_loss``: heat, input rate, squared violations of
the band tightened by ``--margin``) through the very same SSM for the one situation at hand, at every step:
``--iterations`` Adam steps on the N x nu input trajectory (inputs kept inside the actuator box by a sigmoid),
warm-started from the previous step's solution shifted by one step (300 steps at the first one), from the state
the SSM's observer makes of the past window (outputs, applied inputs, measured disturbances). Its first input
is applied to the built-in house, exactly as the DPC loop applies the policy's (``emulator.loop.harness.run_loop``, the
same RBC warm-up, weather, comfort schedule, sensor noise and seed as ``python -m emulator loop``).

With ``--policy ONNX`` every step starts instead from that exported law's answer to the same request, with no
warm start from the previous step: the policy plus ``--iterations`` Adam steps, as the served law's refinement
(``training.refinement``) computes them in its graph, with autograd here.

What it tells: if this controller does much better on the plant than the policy, the policy is far from optimal
on its own model and better policy training pays; if not, the gap to the oracle MPC is the model's (plant-model
mismatch), and only a better model closes it. (Its ``--feedback`` option, the loop client's former band shift
around it, went with that band shift; git history keeps both.) Writes ``trajectory.csv``, ``kpis.json`` and
``plot.png`` to ``--out`` (the loop's formats, so ``python -m emulator compare`` reads them). About 0.2-0.3 s
per step on one core: a fortnight takes 5-6 minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from emulator.cli.loop import weather_timezone  # noqa: E402
from emulator.control.observation import Observation  # noqa: E402
from emulator.loop.comfort import ComfortConfig  # noqa: E402
from emulator.loop.run import LoopPlant, run_and_report, steps_in  # noqa: E402
from emulator.plant.disturbances import builtin_disturbances, load_disturbances, utc_timestamp  # noqa: E402
from emulator.plant.envelope import load_envelope  # noqa: E402
from emulator.plant.hydronics import Hydronics  # noqa: E402
from emulator.plant.six_zone_house import builtin_house  # noqa: E402
from service.model_contract import INPUT_TENSORS  # noqa: E402
from service.policy import OnnxPolicy  # noqa: E402
from training.artifact import load_ssm  # noqa: E402
from training.config import PolicyConfig  # noqa: E402
from training.losses import dpc_loss  # noqa: E402
from training.policy import PolicyInputs  # noqa: E402
from training.rollout import Rollout  # noqa: E402

FIRST_ITERATIONS = 300
"""Adam steps at the first control step (no warm start yet)."""


class SsmMpc:
    """Receding-horizon minimisation of the DPC loss through a frozen SSM; the loop's ``Controller`` protocol."""

    name = "ssm_mpc"

    def __init__(self, ssm_dir: Path, *, horizon: int, margin: float, iterations: int, learning_rate: float,
                 policy: Path | None = None) -> None:
        artifact = load_ssm(ssm_dir)
        self.session = None if policy is None else OnnxPolicy.load(policy)
        self.previous: np.ndarray | None = None
        """The served law's last answer (1, N, nu), sent back with the next request as a plain client does."""
        self.model, self.dataset = artifact.model, artifact.dataset
        self.model.eval()
        self.model.requires_grad_(False)
        with torch.no_grad():
            self.kernels = self.model.observer_kernels()  # the model is frozen: its observer's kernels are constant
        self.horizon, self.past_window = horizon, int(self.model.past_window)
        self.margin, self.iterations, self.learning_rate = margin, iterations, learning_rate
        n = self.horizon
        self.u_lower = torch.as_tensor(np.tile(self.dataset.input_min, (1, n, 1)), dtype=torch.float32)
        self.u_upper = torch.as_tensor(np.tile(self.dataset.input_max, (1, n, 1)), dtype=torch.float32)
        self.logits: torch.Tensor | None = None  # (1, N, nu) the last solution, before the sigmoid
        self.last_fallback = False

    def step(self, obs: Observation) -> np.ndarray:
        """The optimised input trajectory (N, nu) for this observation; row 0 applies now."""
        n, p = self.horizon, self.past_window
        lower = np.asarray(obs.lower, float)[1:n + 1]
        upper = np.asarray(obs.upper, float)[1:n + 1]

        def batch(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a)[None], dtype=torch.float32)

        def past(history: np.ndarray) -> torch.Tensor:  # the last P rows, the oldest repeated at a run's start
            rows = np.asarray(history, float)[-p:]
            return batch(np.vstack([np.repeat(rows[:1], p - len(rows), axis=0), rows]))

        with torch.no_grad():  # the state now, as the served law's observer computes it
            state = self.model.observe(past(obs.history), past(obs.input_history), past(obs.disturbance_history),
                                       kernels=self.kernels)
        inputs = PolicyInputs(state, batch(lower), batch(upper), self.u_lower, self.u_upper,
                              batch(np.asarray(obs.forecast, float)[:n]))
        now = self.model.output(state)
        if self.session is not None:  # the served law's answer to the same request, refined
            feed = dict(zip(INPUT_TENSORS, (past(obs.history), past(obs.input_history), past(obs.disturbance_history),
                                            batch(lower), batch(upper), self.u_lower, self.u_upper,
                                            batch(np.asarray(obs.forecast, float)[:n])), strict=False))
            self.previous = self.session.predict({**{k: v.numpy() for k, v in feed.items()},
                                                  "previous_controls": self.previous}).controls
            answer = torch.as_tensor(self.previous)
            share = ((answer - self.u_lower) / (self.u_upper - self.u_lower).clamp(min=1e-6)).clamp(1e-3, 1 - 1e-3)
            start, iterations = torch.logit(share), self.iterations
        elif self.logits is None:
            start, iterations = torch.zeros_like(self.u_lower), FIRST_ITERATIONS
        else:
            start, iterations = torch.cat([self.logits[:, 1:], self.logits[:, -1:]], dim=1), self.iterations
        logits = start.clone().requires_grad_(True)
        optimizer = torch.optim.Adam([logits], lr=self.learning_rate)
        for _ in range(iterations):
            controls = self._controls(logits)
            simulation = self.model.simulate(state, controls, inputs.disturbance_forecast)
            loss = dpc_loss(Rollout(controls=controls, outputs=simulation.y, now=now, states=simulation.x), inputs,
                            input_min=self.dataset.input_min, input_max=self.dataset.input_max,
                            comfort_margin=self.margin).total
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        self.logits = logits.detach()
        return self._controls(self.logits)[0].detach().numpy().astype(float)

    def _controls(self, logits: torch.Tensor) -> torch.Tensor:
        return self.u_lower + torch.sigmoid(logits) * (self.u_upper - self.u_lower)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--ssm", type=Path, default=Path("artifacts/ssm"), help="SSM artifact directory")
    parser.add_argument("--out", type=Path, required=True, help="output directory of the loop's report")
    parser.add_argument("--start", default="2026-02-01", help="first logged step, UTC (default: the validation "
                        "fortnight of docs/benchmarks.md, 2026-02-01)")
    parser.add_argument("--days", type=float, default=14.0, help="days to run (default 14)")
    parser.add_argument("--warmup-days", type=float, default=2.0, help="RBC warm-up before the run, days (default 2, "
                        "as python -m emulator loop: a 2-day past window is then all measured)")
    parser.add_argument("--seed", type=int, default=0, help="seed of sensor noise and internal gains (default 0)")
    parser.add_argument("--envelope", type=Path, default=None, help="own envelope .npz (default: the built-in house)")
    parser.add_argument("--disturbances", type=Path, default=None,
                        help="disturbance .npz/.csv for --envelope (a CSV is read from --start minus the warm-up)")
    parser.add_argument("--horizon", type=int, default=32, help="MPC horizon N, steps (default 32, the policy's)")
    parser.add_argument("--margin", type=float, default=PolicyConfig().comfort_margin,
                        help=f"comfort back-off of the loss, K (default {PolicyConfig().comfort_margin}, the policy's "
                             f"comfort_margin)")
    parser.add_argument("--iterations", type=int, default=60, help="Adam steps per control step (default 60)")
    parser.add_argument("--learning-rate", type=float, default=0.1, help="Adam step size on the logits (default 0.1)")
    parser.add_argument("--policy", type=Path, default=None,
                        help="start every step from this exported law's answer (no warm start): policy + K steps")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.days <= 0 or args.warmup_days < 0 or args.iterations < 1 or args.margin < 0 \
            or args.horizon < 1:
        parser.error("--days must be > 0, --warmup-days >= 0, --iterations and --horizon >= 1, --margin >= 0")
    torch.set_num_threads(args.threads)
    controller = SsmMpc(args.ssm, horizon=args.horizon, margin=args.margin, iterations=args.iterations,
                        learning_rate=args.learning_rate, policy=args.policy)
    if (args.envelope is None) != (args.disturbances is None):
        parser.error("--envelope and --disturbances go together")
    envelope = builtin_house() if args.envelope is None else load_envelope(args.envelope)
    try:
        start = utc_timestamp(args.start)
    except ValueError as error:
        parser.error(f"--start: {error}")
    warmup, steps = steps_in(args.warmup_days, envelope.ts), steps_in(args.days, envelope.ts)
    first, rows = start - pd.Timedelta(seconds=warmup * envelope.ts), warmup + steps
    weather = (builtin_disturbances(envelope, start=first, steps=rows, horizon=controller.horizon, seed=args.seed)
               if args.disturbances is None else
               load_disturbances(args.disturbances, envelope, steps=rows, horizon=controller.horizon, start=first))
    plant = LoopPlant(envelope=envelope, hydronics=Hydronics.for_envelope(envelope), disturbances=weather,
                      comfort=ComfortConfig(timezone=weather_timezone(dict(weather.source))), start=start,
                      days=args.days, warmup_days=args.warmup_days, seed=args.seed)
    report = run_and_report(controller, plant, args.out, horizon=controller.horizon, title="MPC through the SSM",
                            progress=not args.no_progress, controller="ssm_mpc", ssm=str(args.ssm),
                            margin_k=args.margin, iterations=args.iterations)
    payload = report.payload
    print(json.dumps({key: payload[key] for key in ("energy_kwh", "discomfort_kh_per_zone", "max_violation_k",
                                                    "compute_ms_p50")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
