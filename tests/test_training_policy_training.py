"""DPC training on the toy plant: the loss decreases, only the policy learns, runs are seeded, evaluation and plot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests.test_training_policy import ToyPlant, toy_dataset
from training.config import PolicyConfig
from training.dpc import build_policy, evaluate_policy, plot_evaluation, train_policy
from training.sampling import ControlSampler

SMALL = PolicyConfig(horizon=8, hidden=(32, 32), updates=120, batch_size=64, eval_every=20, dev_size=128,
                     test_size=128, threads=1)


@pytest.fixture(scope="module")
def trained():
    plant = ToyPlant(ny=2, past_window=4)
    before = {k: v.clone() for k, v in plant.state_dict().items()}
    result = train_policy(plant, toy_dataset(ny=2), config=SMALL, progress=False)
    return plant, before, result


def test_training_decreases_the_dev_loss_and_keeps_the_best_weights(trained) -> None:
    _, _, result = trained
    dev = [entry["dev_total"] for entry in result.history]
    assert [entry["update"] for entry in result.history] == list(range(0, 121, 20))
    assert min(dev) < 0.5 * dev[0]
    assert result.best_update == result.history[int(np.argmin(dev))]["update"]
    assert result.evaluation["training"]["best_update"] == result.best_update


def test_trained_policy_beats_the_initial_one_on_the_test_set(trained) -> None:
    plant, _, result = trained
    data = toy_dataset(ny=2)
    initial = build_policy(data, past_window=4, config=SMALL)
    before = evaluate_policy(initial, plant, result.test_inputs, dataset=data, config=SMALL)
    after = result.evaluation
    assert after["loss"]["total"] < 0.5 * before["loss"]["total"]
    assert after["output_violation_k"]["mean"] < before["output_violation_k"]["mean"]
    assert after["samples"] == SMALL.test_size
    assert 0 <= after["output_violation_k"]["mean"] <= after["output_violation_k"]["max"]
    assert len(after["output_violation_k"]["per_zone_mean"]) == 2
    assert after["input_violation"]["max"] == 0.0  # sigmoid scaling keeps the inputs inside their bounds
    assert after["heat_w"]["mean"] > 0


def test_only_the_policy_learns(trained) -> None:
    plant, before, result = trained
    for name, value in plant.state_dict().items():
        assert torch.equal(value, before[name]), name
    assert not any(p.requires_grad for p in plant.parameters())
    initial = build_policy(toy_dataset(ny=2), past_window=4, config=SMALL)
    assert not torch.equal(initial.network[0].weight, result.policy.network[0].weight)


def test_training_is_seeded() -> None:
    config = dataclasses.replace(SMALL, updates=10, eval_every=5)
    runs = [train_policy(ToyPlant(ny=2, past_window=4), toy_dataset(ny=2), config=config, progress=False)
            for _ in range(2)]
    assert runs[0].history == runs[1].history
    for name, value in runs[0].policy.state_dict().items():
        assert torch.equal(value, runs[1].policy.state_dict()[name]), name
    other = train_policy(ToyPlant(ny=2, past_window=4), toy_dataset(ny=2),
                         config=dataclasses.replace(config, seed=1), progress=False)
    assert other.history != runs[0].history


def test_heat_energy_needs_supply_temperature_and_one_flow_per_zone() -> None:
    data = toy_dataset(ny=2)
    data = dataclasses.replace(data, u=data.u[:, :2], input_names=data.input_names[:2],
                               input_units=data.input_units[:2], input_min=data.input_min[:2],
                               input_max=data.input_max[:2])
    with pytest.raises(ValueError, match=r"PolicyConfig.energy='heat' needs .* nu = ny \+ 1 = 3 inputs expected, got "
                                         r"nu = 2"):
        train_policy(ToyPlant(ny=2, past_window=4), data, config=SMALL, progress=False)


def test_heat_energy_needs_the_hydronic_units() -> None:
    """Three inputs for two zones, but a heater in W first: the heat term would be meaningless."""
    data = dataclasses.replace(toy_dataset(ny=2), input_units=("W", "kg/s", "kg/s"))
    with pytest.raises(ValueError, match=r"PolicyConfig.energy='heat' needs .*input units \['degC', 'kg/s', 'kg/s'\] "
                                         r"expected, got \['W', 'kg/s', 'kg/s'\].*; use energy='input'"):
        train_policy(ToyPlant(ny=2, past_window=4), data, config=SMALL, progress=False)


def test_unknown_energy_term_fails_before_training() -> None:
    with pytest.raises(ValueError, match=r"energy term 'cost' is unknown"):
        train_policy(ToyPlant(ny=2, past_window=4), toy_dataset(ny=2),
                     config=dataclasses.replace(SMALL, energy="cost"), progress=False)


def test_evaluation_plot_is_a_png(trained, tmp_path) -> None:
    plant, _, result = trained
    path = tmp_path / "evaluation.png"
    plot_evaluation(result.policy, plant, result.test_inputs, path, dataset=toy_dataset(ny=2), samples=2)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


class _RadiatorPlant(ToyPlant):
    """The toy plant with radiator constants, as ``NeuralSSM.radiator_constants`` gives them."""

    def radiator_constants(self) -> torch.Tensor:
        return torch.full((self.ny,), 0.5)


def test_radiator_energy_trains_through_a_model_with_radiator_constants_only() -> None:
    data = toy_dataset(ny=2)
    config = dataclasses.replace(SMALL, energy="radiator", updates=60, eval_every=30)
    result = train_policy(_RadiatorPlant(ny=2, past_window=4), data, config=config, progress=False)
    assert result.history[-1]["dev_total"] < result.history[0]["dev_total"]
    with pytest.raises(ValueError, match=r"energy='radiator' needs an SSM with radiator constants .* has none"):
        train_policy(ToyPlant(ny=2, past_window=4), data, config=config, progress=False)


def test_input_energy_variant_trains_too() -> None:
    data = toy_dataset(ny=2)
    config = dataclasses.replace(SMALL, energy="input", updates=60, eval_every=30)
    result = train_policy(ToyPlant(ny=2, past_window=4), data, config=config, progress=False)
    assert result.history[-1]["dev_total"] < result.history[0]["dev_total"]
    sampler = ControlSampler(data, past_window=4, horizon=8, config=config)
    assert sampler.sample("test", 3, rng=np.random.default_rng(0)).batch_size == 3


def test_log_balance_trains_on_its_objective_and_selects_by_it() -> None:
    config = dataclasses.replace(SMALL, sample_balance="log", log_floor=0.1, updates=60, eval_every=20)
    result = train_policy(ToyPlant(ny=2, past_window=4), toy_dataset(ny=2), config=config, progress=False)
    objective = [entry["dev_objective"] for entry in result.history]
    assert objective[-1] < objective[0]
    assert result.best_update == result.history[int(np.argmin(objective))]["update"]
    for entry in result.history:  # the log-balance objective is below the log of the mean loss (Jensen)
        assert entry["dev_objective"] <= np.log(entry["dev_total"] + 0.1) + 1e-6


class _DivergingPlant(ToyPlant):
    def step(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return x * 1e30


def test_a_diverging_model_stops_training_with_a_clear_error() -> None:
    with pytest.raises(FloatingPointError, match=r"DPC loss is not finite at update 1 .* predictions diverge"):
        train_policy(_DivergingPlant(ny=2, past_window=4), toy_dataset(ny=2), config=SMALL, progress=False)
