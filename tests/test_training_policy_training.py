"""DPC training on the toy SSM: the loss decreases, only the policy learns, runs are seeded, the policy reads the
observer's states, evaluation and plot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from training.config import PolicyConfig
from training.data import window_starts
from training.dpc import build_policy, evaluate_policy, plot_evaluation, train_policy
from training.observer import StateObserver
from training.sampling import ControlSampler
from training.ssm import NeuralSSM

SMALL = PolicyConfig(horizon=8, hidden=(32, 32), updates=120, batch_size=64, eval_every=20, dev_size=128,
                     test_size=128, threads=1)


@pytest.fixture(scope="module")
def trained(toy_dataset, toy_ssm):
    model = toy_ssm(ny=2, past_window=4)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    result = train_policy(model, toy_dataset(ny=2), config=SMALL, progress=False)
    return model, before, result


def _initial_policy(data, observer: StateObserver, config: PolicyConfig):
    torch.manual_seed(config.seed)
    sampler = ControlSampler(data, observer=observer, horizon=config.horizon, config=config)
    return build_policy(data, sampler=sampler, config=config)


def test_training_decreases_the_dev_loss_and_keeps_the_best_weights(trained) -> None:
    _, _, result = trained
    dev = [entry["dev_total"] for entry in result.history]
    assert [entry["update"] for entry in result.history] == list(range(0, 121, 20))
    assert min(dev) < 0.5 * dev[0]
    assert result.best_update == result.history[int(np.argmin(dev))]["update"]
    assert result.evaluation["training"]["best_update"] == result.best_update


def test_trained_policy_beats_the_initial_one_on_the_test_set(trained, toy_dataset) -> None:
    model, _, result = trained
    data = toy_dataset(ny=2)
    initial = _initial_policy(data, result.observer, SMALL)
    before = evaluate_policy(initial, model, result.test_inputs, dataset=data, config=SMALL)
    after = result.evaluation
    assert after["loss"]["total"] < 0.5 * before["loss"]["total"]
    assert after["output_violation_k"]["mean"] < before["output_violation_k"]["mean"]
    assert after["samples"] == SMALL.test_size
    assert 0 <= after["output_violation_k"]["mean"] <= after["output_violation_k"]["max"]
    assert len(after["output_violation_k"]["per_zone_mean"]) == 2
    assert after["input_violation"]["max"] == 0.0  # sigmoid scaling keeps the inputs inside their bounds
    assert after["heat_w"]["mean"] > 0


def test_only_the_policy_learns(trained, toy_dataset) -> None:
    model, before, result = trained
    for name, value in model.state_dict().items():
        assert torch.equal(value, before[name]), name
    assert not any(p.requires_grad for p in model.parameters())
    assert not any(p.requires_grad for p in result.observer.parameters())
    initial = _initial_policy(toy_dataset(ny=2), result.observer, SMALL)
    assert not torch.equal(initial.network[0].weight, result.policy.network[0].weight)


def test_the_policy_reads_states_with_the_models_output_map_and_the_observed_statistics(trained,
                                                                                        toy_dataset) -> None:
    """build_policy: the zone temperatures a state stands for are the model's outputs of it, and the state is
    standardised with the mean and spread of the observer's states of the train split's windows."""
    model, _, result = trained
    data = toy_dataset(ny=2)
    policy, observer = result.policy, result.observer
    states = result.test_inputs.state
    with torch.no_grad():
        torch.testing.assert_close(policy.outputs_of(states), model.output(states), atol=1e-5, rtol=0)
        rows = window_starts(data, "train", past_window=4, horizon=SMALL.horizon)
        window = tuple(torch.as_tensor(a, dtype=torch.float32) for a in (
            data.y[rows[:, None] + np.arange(-3, 1)], data.u[rows[:, None] + np.arange(-4, 0)],
            data.d[rows[:, None] + np.arange(-4, 0)]))
        observed = observer(*window)
    # the statistics include the past_noise (0.1 K) of the sampled windows: close to the clean ones, not equal
    torch.testing.assert_close(policy.state_center, observed.mean(0), atol=0.02, rtol=0)
    torch.testing.assert_close(policy.state_scale, observed.std(0), atol=0.0, rtol=0.1)
    assert policy.state_size == model.nx and result.observer.past_window == 4


def test_training_is_seeded(toy_dataset, toy_ssm) -> None:
    config = dataclasses.replace(SMALL, updates=10, eval_every=5)
    runs = [train_policy(toy_ssm(ny=2), toy_dataset(ny=2), config=config, progress=False) for _ in range(2)]
    assert runs[0].history == runs[1].history
    for name, value in runs[0].policy.state_dict().items():
        assert torch.equal(value, runs[1].policy.state_dict()[name]), name
    other = train_policy(toy_ssm(ny=2), toy_dataset(ny=2), config=dataclasses.replace(config, seed=1),
                         progress=False)
    assert other.history != runs[0].history


def test_heat_energy_needs_supply_temperature_and_one_flow_per_zone(toy_dataset, toy_ssm) -> None:
    data = toy_dataset(ny=2)
    data = dataclasses.replace(data, u=data.u[:, :2], input_names=data.input_names[:2],
                               input_units=data.input_units[:2], input_min=data.input_min[:2],
                               input_max=data.input_max[:2])
    with pytest.raises(ValueError, match=r"PolicyConfig.energy='heat' needs .* nu = ny \+ 1 = 3 inputs expected, got "
                                         r"nu = 2"):
        train_policy(toy_ssm(ny=2), data, config=SMALL, progress=False)


def test_heat_energy_needs_the_hydronic_units(toy_dataset, toy_ssm) -> None:
    """Three inputs for two zones, but a heater in W first: the heat term would be meaningless."""
    data = dataclasses.replace(toy_dataset(ny=2), input_units=("W", "kg/s", "kg/s"))
    with pytest.raises(ValueError, match=r"PolicyConfig.energy='heat' needs .*input units \['degC', 'kg/s', 'kg/s'\] "
                                         r"expected, got \['W', 'kg/s', 'kg/s'\].*; use energy='input'"):
        train_policy(toy_ssm(ny=2), data, config=SMALL, progress=False)


def test_evaluation_plot_is_a_png(trained, toy_dataset, tmp_path) -> None:
    model, _, result = trained
    path = tmp_path / "evaluation.png"
    plot_evaluation(result.policy, model, result.test_inputs, path, dataset=toy_dataset(ny=2), samples=2)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_input_energy_variant_trains_too(toy_dataset, toy_ssm) -> None:
    data = toy_dataset(ny=2)
    config = dataclasses.replace(SMALL, energy="input", updates=60, eval_every=30)
    result = train_policy(toy_ssm(ny=2), data, config=config, progress=False)
    assert result.history[-1]["dev_total"] < result.history[0]["dev_total"]
    assert result.test_inputs.batch_size == config.test_size


class _DivergingSSM(NeuralSSM):
    """An SSM whose predictions blow up (its observer is the plain, finite one)."""

    def simulate(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor):
        result = super().simulate(x, u, d)
        return result._replace(y=result.y * 1e30, x=result.x * 1e30)


def test_a_diverging_model_stops_training_with_a_clear_error(toy_dataset, toy_ssm) -> None:
    diverging = toy_ssm(ny=2, model_class=_DivergingSSM)
    with pytest.raises(FloatingPointError, match=r"DPC loss is not finite at update 1 .* predictions diverge"):
        train_policy(diverging, toy_dataset(ny=2), config=SMALL, progress=False)
