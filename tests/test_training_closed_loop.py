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
    """x+ = 0.9 x + 10 flow + 0.01 d per zone; the observer reads the last output; y = x. (StateSpaceModel)"""

    past_window, ny, nu, nd = P, 2, 3, 1

    def observe(self, y_past: Tensor) -> Tensor:
        return y_past[:, -1]

    def step(self, x: Tensor, u: Tensor, d: Tensor) -> Tensor:
        return 0.9 * x + 10.0 * u[:, 1:] + 0.01 * d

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
    expected = (0.9 * start.past_outputs[:, -1] + 10.0 * start.input_upper[:, 0, 1:]
                + 0.01 * start.disturbance_forecast[:, 0])
    torch.testing.assert_close(states.past_outputs[:, -1], expected)
    torch.testing.assert_close(states.past_outputs[:, :-1], start.past_outputs[:, 1:])
    # one step later, the bounds (for y at t+1..t+N) and the forecast (of t..t+N-1) have moved on by one row
    for field in ("output_lower", "output_upper", "disturbance_forecast"):
        torch.testing.assert_close(getattr(states, field)[:, :-1], getattr(start, field)[:, 1:])
    assert torch.all(states.output_lower <= states.output_upper)


def test_each_rollout_gives_one_state_from_its_own_run() -> None:
    policy = UpperPolicy()
    states = closed_loop_states(policy, DecayModel(), _sampler(), "train", 200, steps=5,
                                rng=np.random.default_rng(1), noise_k=0.0)
    assert len(policy.seen) == 5  # steps 0..4 asked the policy; a state of step 5 is only recorded
    matched_steps = []
    for state in range(200):
        matches = [(i, k) for i in range(200) for k in range(1, 5)
                   if torch.equal(policy.seen[k].past_outputs[i], states.past_outputs[state])]
        if not matches:
            continue  # a state of step 5, after the last applied control
        i, k = matches[0]
        for field in ("output_lower", "output_upper", "disturbance_forecast"):
            assert torch.equal(getattr(policy.seen[k], field)[i], getattr(states, field)[state])
        matched_steps.append(k)
    assert 0.6 <= len(matched_steps) / 200 <= 0.95  # steps 1..4 of the uniform 1..5, the rest step 5
    assert set(matched_steps) == {1, 2, 3, 4}  # the pool covers the run, not one step


def test_too_short_a_split_names_the_sizes() -> None:
    with pytest.raises(ValueError, match=r"closed-loop rollouts of 400 steps \(PolicyConfig.closed_loop_steps; set "
                                         r"closed_loop_share 0 to train without them\): dataset split 'train' has 300 "
                                         r"samples, too few for the horizon: expected at least past_window \+ "
                                         r"horizon = 4 \+ 406"):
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


def test_training_with_on_policy_states_refreshes_the_pool_and_stays_finite(monkeypatch) -> None:
    """A tiny end-to-end run through the real SSM class: the pool is regenerated from ``closed_loop_start`` every
    ``closed_loop_refresh`` updates (not at the last one) and half of each batch comes from it."""
    import training.dpc

    calls: list[int] = []
    batches: list[int] = []
    real_states, real_loss = training.dpc.closed_loop_states, training.dpc.policy_loss

    def counting_states(*args, **kwargs):
        calls.append(args[4])
        return real_states(*args, **kwargs)

    def recording_loss(policy, model, inputs, **kwargs):
        batches.append(inputs.batch_size)
        return real_loss(policy, model, inputs, **kwargs)

    monkeypatch.setattr(training.dpc, "closed_loop_states", counting_states)
    monkeypatch.setattr(training.dpc, "policy_loss", recording_loss)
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
    assert calls == [32, 32]  # updates 4 and 8; update 12 is the last
    assert set(batches) >= {16}
