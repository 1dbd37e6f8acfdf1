"""On-policy D_ctrl states (training/closed_loop.py): receding-horizon rollouts of the policy on the model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import Tensor

from training.closed_loop import closed_loop_states
from training.config import ConfigError, PolicyConfig
from training.dpc import train_policy
from training.observer import StateObserver
from training.policy import PolicyInputs
from training.sampling import ControlSampler

P, N = 4, 6
CONFIG = PolicyConfig(horizon=N, past_noise=0.0, input_narrowing=0.0)


class UpperPolicy:
    """Always the upper input bound; records the inputs it was asked about."""

    def __init__(self) -> None:
        self.seen: list[PolicyInputs] = []

    def act(self, inputs: PolicyInputs) -> Tensor:
        self.seen.append(inputs)
        return inputs.input_upper.clone()


@pytest.fixture
def loop(toy_dataset, toy_ssm):
    """The toy SSM (the model the loop runs on) and a sampler whose states are its observer's."""
    model = toy_ssm(ny=2, past_window=P).requires_grad_(False)
    return model, ControlSampler(toy_dataset(ny=2, steps=900), observer=StateObserver(model), horizon=N,
                                 config=CONFIG)


def test_states_follow_the_model_under_the_policy_and_have_the_policy_shapes(loop) -> None:
    model, sampler = loop
    policy = UpperPolicy()
    states = closed_loop_states(policy, model, sampler, "train", 64, steps=1, rng=np.random.default_rng(0))
    assert tuple(states.state.shape) == (64, 4)  # [x, w] of the two-zone toy
    assert tuple(states.output_lower.shape) == tuple(states.output_upper.shape) == (64, N, 2)
    assert tuple(states.input_upper.shape) == (64, N, 3) and tuple(states.disturbance_forecast.shape) == (64, N, 1)
    start = policy.seen[0]  # steps=1: every state is the one after the first applied control
    with torch.no_grad():
        expected = model.step(start.state, start.input_upper[:, 0], start.disturbance_forecast[:, 0])
    torch.testing.assert_close(states.state, expected)
    # the start is a sampler's state: its zones anchored from the first lower bound (anchor_range (0, 3))
    above = sampler.observer.output(start.state) - start.output_lower[:, 0]
    assert float(above.min()) >= -1e-3 and float(above.max()) <= 3.0 + 1e-3
    # full heating for one step warms every zone of the toy by 1 K more than no heating would (s_0 s_j = 1)
    with torch.no_grad():
        unheated = model.step(start.state, start.input_lower[:, 0], start.disturbance_forecast[:, 0])
    torch.testing.assert_close(model.output(states.state) - model.output(unheated), torch.ones(64, 2))
    # one step later, the bounds (for y at t+1..t+N) and the forecast (of t..t+N-1) have moved on by one row
    for field in ("output_lower", "output_upper", "disturbance_forecast"):
        torch.testing.assert_close(getattr(states, field)[:, :-1], getattr(start, field)[:, 1:])
    assert torch.all(states.output_lower <= states.output_upper)


def test_each_rollout_gives_one_state_from_its_own_run(loop) -> None:
    model, sampler = loop
    policy = UpperPolicy()
    states = closed_loop_states(policy, model, sampler, "train", 200, steps=5, rng=np.random.default_rng(1))
    assert len(policy.seen) == 5  # steps 0..4 asked the policy; a state of step 5 is only recorded
    with torch.no_grad():  # every state the policy met is the model's step from the one before, under its control
        for before, after in zip(policy.seen, policy.seen[1:], strict=False):
            torch.testing.assert_close(after.state, model.step(before.state, before.input_upper[:, 0],
                                                               before.disturbance_forecast[:, 0]))
    matched_steps = []
    for state in range(200):
        matches = [(i, k) for i in range(200) for k in range(1, 5)
                   if torch.equal(policy.seen[k].state[i], states.state[state])]
        if not matches:
            continue  # a state of step 5, after the last applied control
        i, k = matches[0]
        for field in ("output_lower", "output_upper", "disturbance_forecast"):
            assert torch.equal(getattr(policy.seen[k], field)[i], getattr(states, field)[state])
        matched_steps.append(k)
    assert 0.6 <= len(matched_steps) / 200 <= 0.95  # steps 1..4 of the uniform 1..5, the rest step 5
    assert set(matched_steps) == {1, 2, 3, 4}  # the pool covers the run, not one step


def test_too_short_a_split_names_the_sizes(loop) -> None:
    model, sampler = loop
    with pytest.raises(ValueError, match=r"closed-loop rollouts of 400 steps \(PolicyConfig.closed_loop_steps; set "
                                         r"closed_loop_share 0 to train without them\): dataset split 'train' has 300 "
                                         r"samples, too few for the horizon: expected at least past_window \+ "
                                         r"horizon \+ 1 = 4 \+ 406 \+ 1 = 411"):
        closed_loop_states(UpperPolicy(), model, sampler, "train", 4, steps=400, rng=np.random.default_rng(0))


@pytest.mark.parametrize(("field", "value", "message"), [
    ("closed_loop_share", 1.5, r"closed_loop_share must be in \[0, 1\], got 1.5"),
    ("closed_loop_start", -1, "closed_loop_start must be an integer >= 0, got -1"),
    ("closed_loop_pool", 0, "closed_loop_pool must be an integer >= 1, got 0"),
], ids=["share", "start", "pool"])
def test_config_errors(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        PolicyConfig(**{field: value})


def test_training_with_on_policy_states_refreshes_the_pool_and_stays_finite(monkeypatch, toy_dataset) -> None:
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
                                                            input_hidden=(8,)))
    config = dataclasses.replace(CONFIG, hidden=(16,), updates=12, batch_size=16, eval_every=4, dev_size=16,
                                 test_size=16, closed_loop_share=0.5, closed_loop_steps=8, closed_loop_pool=32,
                                 closed_loop_refresh=4, closed_loop_start=4)
    result = train_policy(model, data, config=config, progress=False)
    assert all(np.isfinite(row["dev_total"]) for row in result.history)
    assert len(result.history) == 1 + 3
    assert calls == [32, 32]  # updates 4 and 8; update 12 is the last
    assert set(batches) >= {16}
