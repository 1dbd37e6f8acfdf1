"""On-policy D_ctrl states (training/closed_loop.py): receding-horizon rollouts of the policy on the model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import Tensor

from tests.test_training_policy import toy_dataset
from training.closed_loop import closed_loop_states
from training.config import ConfigError, PolicyConfig
from training.dpc import train_policy
from training.policy import PolicyInputs
from training.sampling import ControlSampler

P, N = 4, 6
CONFIG = PolicyConfig(horizon=N, past_noise=0.0, input_narrowing=0.0)


class DecayModel:
    """x+ = 0.9 x + heat, heat = 10 * flow per zone; the observer reads the last output; y = x. (StateSpaceModel)"""

    past_window, ny, nu, nd = P, 2, 3, 1

    def observe(self, y_past: Tensor) -> Tensor:
        return y_past[:, -1]

    def step(self, x: Tensor, u: Tensor, d: Tensor) -> Tensor:
        return 0.9 * x + 10.0 * u[:, 1:]

    def output(self, x: Tensor) -> Tensor:
        return x


class UpperPolicy:
    """Always the upper input bound; records the inputs it was asked about."""

    def __init__(self) -> None:
        self.seen: list[PolicyInputs] = []

    def act(self, inputs: PolicyInputs) -> Tensor:
        self.seen.append(inputs)
        return inputs.input_upper.clone()


def _sampler() -> ControlSampler:
    return ControlSampler(toy_dataset(ny=2, steps=900), past_window=P, horizon=N, config=CONFIG)


def test_states_follow_the_model_under_the_policy_and_have_the_contract_shapes() -> None:
    policy = UpperPolicy()
    states = closed_loop_states(policy, DecayModel(), _sampler(), "train", 64, steps=1, rng=np.random.default_rng(0),
                                noise_k=0.0)
    assert tuple(states.past_outputs.shape) == (64, P, 2)
    assert tuple(states.output_lower.shape) == tuple(states.output_upper.shape) == (64, N, 2)
    assert tuple(states.input_upper.shape) == (64, N, 3) and tuple(states.disturbance_forecast.shape) == (64, N, 1)
    start = policy.seen[0]  # steps=1: every state is the one after the first applied control
    expected = 0.9 * start.past_outputs[:, -1] + 10.0 * start.input_upper[:, 0, 1:]
    torch.testing.assert_close(states.past_outputs[:, -1], expected)
    torch.testing.assert_close(states.past_outputs[:, :-1], start.past_outputs[:, 1:])
    assert torch.all(states.output_lower <= states.output_upper)


def test_each_rollout_gives_one_state_from_its_own_run() -> None:
    policy = UpperPolicy()
    states = closed_loop_states(policy, DecayModel(), _sampler(), "train", 40, steps=5, rng=np.random.default_rng(1),
                                noise_k=0.0)
    assert len(policy.seen) == 5  # steps 0..4 asked the policy; the state of step 5 is only recorded
    windows = torch.stack([inputs.past_outputs for inputs in policy.seen] + [states.past_outputs], dim=1)
    # every returned window is the window of its own rollout at some step 1..5, with the bounds of that step
    matches = [(windows[i, 1:] == states.past_outputs[i]).all(dim=(1, 2)) for i in range(40)]
    assert all(bool(m.any()) for m in matches)
    picked_steps = {int(torch.nonzero(m)[0]) + 1 for m in matches}
    assert len(picked_steps) > 2  # the pool covers the run, not one step


def test_too_short_a_split_names_the_sizes() -> None:
    with pytest.raises(ValueError, match=r"split 'train' has 300 rows, too few for closed-loop rollouts of 400 steps"):
        closed_loop_states(UpperPolicy(), DecayModel(), _sampler(), "train", 4, steps=400,
                           rng=np.random.default_rng(0))


@pytest.mark.parametrize(("field", "value", "message"), [
    ("closed_loop_share", 1.5, r"closed_loop_share must be in \[0, 1\], got 1.5"),
    ("closed_loop_start", -1, "closed_loop_start must be an integer >= 0, got -1"),
    ("closed_loop_pool", 0, "closed_loop_pool must be an integer >= 1, got 0"),
    ("final_learning_rate_share", 0.0, r"final_learning_rate_share must be in \(0, 1\], got 0.0"),
], ids=["share", "start", "pool", "final-lr"])
def test_config_errors(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        PolicyConfig(**{field: value})


def test_training_with_on_policy_states_runs_and_stays_finite() -> None:
    """A tiny end-to-end run through the real SSM class mixes on-policy states into the batches."""
    from training.config import SysidConfig
    from training.ssm import NeuralSSM

    data = toy_dataset(ny=2, steps=900)
    model = NeuralSSM(ny=2, nu=3, nd=1, config=SysidConfig(latent_size=4, past_window=P, horizon=N,
                                                            observer_hidden=(8,), input_hidden=(8,)))
    config = dataclasses.replace(CONFIG, hidden=(16,), updates=12, batch_size=16, eval_every=4, dev_size=16,
                                 test_size=16, closed_loop_share=0.5, closed_loop_steps=8, closed_loop_pool=32,
                                 closed_loop_refresh=4, closed_loop_start=4)
    result = train_policy(model, data, config=config, progress=False)
    assert all(np.isfinite(row["dev_total"]) for row in result.history)
    assert len(result.history) == 1 + 3
