"""DPC policy network: shapes, bounds by construction, normalisation, clear errors. Also holds the toy plant and
dataset that the other policy tests import (small, fast, deterministic)."""

from __future__ import annotations

import dataclasses
import importlib

import numpy as np
import pytest
import torch
from torch import nn

from service.model_contract import INPUT_TENSORS
from training.data import Dataset
from training.policy import FEATURE_TENSORS, DPCPolicy, FeatureScaling, PolicyInputs


class ToyPlant(nn.Module):
    """A NeuralSSM-like first-order plant per zone, physical units: x = zone temperatures (nx = ny),
    ``x+ = x + k_loss (T_amb - x) + k_heat m (T_supply - x)^+``, ``u = [T_supply, m_1..m_ny]``, ``d = [T_amb]``."""

    def __init__(self, ny: int = 2, past_window: int = 4, k_loss: float = 0.02, k_heat: float = 0.1) -> None:
        super().__init__()
        self.ny, self.nu, self.nd, self.nx, self.past_window = ny, ny + 1, 1, ny, past_window
        self.k_loss = nn.Parameter(torch.tensor(k_loss))
        self.k_heat = nn.Parameter(torch.tensor(k_heat))

    def observe(self, y_past: torch.Tensor) -> torch.Tensor:
        return y_past[:, -1]

    def step(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return x + self.k_loss * (d[:, :1] - x) + self.k_heat * u[:, 1:] * torch.relu(u[:, :1] - x)

    def output(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def forward(self, y_past: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        x, outputs = self.observe(y_past), []
        for k in range(u.shape[1]):
            x = self.step(x, u[:, k], d[:, k])
            outputs.append(self.output(x))
        return torch.stack(outputs, dim=1)


def toy_dataset(ny: int = 2, steps: int = 600, seed: int = 0) -> Dataset:
    """A random-excitation dataset of ``steps`` rows at 900 s for ``ny`` zones, split in thirds."""
    rng = np.random.default_rng(seed)
    times = (np.datetime64("2026-01-01T00:00:00") + np.arange(steps) * np.timedelta64(900, "s")).astype(
        "datetime64[s]")
    ambient = 2 + 5 * np.sin(2 * np.pi * np.arange(steps) / 96) + rng.normal(0, 0.5, steps)
    y = 20 + 0.05 * rng.normal(0, 1.0, (steps, ny)).cumsum(axis=0)
    u = np.column_stack([rng.uniform(20, 70, steps), rng.uniform(0, 0.2, (steps, ny))])
    third = steps // 3
    return Dataset(times=times, y=y, u=u, d=ambient[:, None], output_names=tuple(f"zone_{i}" for i in range(ny)),
                   output_units=("degC",) * ny,
                   input_names=("supply_temperature", *(f"mass_flow_zone_{i}" for i in range(ny))),
                   input_units=("degC",) + ("kg/s",) * ny, disturbance_names=("ambient_temperature",),
                   disturbance_units=("degC",), input_min=np.array([20.0] + [0.0] * ny),
                   input_max=np.array([70.0] + [0.2] * ny), sampling_time_s=900.0,
                   split={"train": (0, third), "dev": (third, 2 * third), "test": (2 * third, steps)})


def make_policy(*, past_window: int = 4, horizon: int = 6, ny: int = 2, nu: int = 3, nd: int = 1,
                hidden: tuple[int, ...] = (16, 16), seed: int = 0, output_stretch: float = 0.0) -> DPCPolicy:
    torch.manual_seed(seed)
    scaling = FeatureScaling(output_center=np.full(ny, 20.0), output_scale=np.full(ny, 2.0),
                             disturbance_center=np.zeros(nd), disturbance_scale=np.full(nd, 5.0),
                             input_min=np.zeros(nu), input_max=np.linspace(1.0, 2.0, nu))
    return DPCPolicy(past_window=past_window, horizon=horizon, ny=ny, nu=nu, nd=nd, scaling=scaling, hidden=hidden,
                     output_stretch=output_stretch)


def random_inputs(policy: DPCPolicy, batch: int, seed: int = 0) -> PolicyInputs:
    g = torch.Generator().manual_seed(seed)
    p, n, ny, nu, nd = policy.past_window, policy.horizon, policy.ny, policy.nu, policy.nd
    lower = 18 + 4 * torch.rand(batch, n, ny, generator=g)
    u_lower = 0.3 * torch.rand(batch, n, nu, generator=g)
    return PolicyInputs(
        past_outputs=20 + 3 * torch.randn(batch, p, ny, generator=g),
        output_lower=lower, output_upper=lower + 1 + 3 * torch.rand(batch, n, ny, generator=g),
        input_lower=u_lower, input_upper=u_lower + 0.1 + 0.6 * torch.rand(batch, n, nu, generator=g),
        disturbance_forecast=5 * torch.randn(batch, n, nd, generator=g),
    )


PUBLIC = {
    "training.policy": ["ACTIVATIONS", "FEATURE_TENSORS", "DPCPolicy", "FeatureScaling", "PolicyInputs"],
    "training.rollout": ["Rollout", "StateSpaceModel", "reachable_outputs", "rollout"],
    "training.losses": ["ENERGY_TERMS", "SPECIFIC_HEAT_WATER", "LossTerms", "dpc_loss", "energy_term",
                        "heat_delivered", "reachable_bounds", "tightened_bounds"],
    "training.sampling": ["SCHEDULES", "ControlSampler", "occupied_mask"],
    "training.dpc": ["PolicyTrainingResult", "build_policy", "evaluate_policy", "plot_evaluation", "policy_loss",
                     "train_ensemble", "train_policy", "write_evaluation"],
    "training.ensemble": ["PolicyEnsemble", "members_of"],
    "training.export": ["OPSET", "PARITY_TOLERANCE", "PRECISIONS", "ExportError", "check_parity", "export_checked",
                        "export_policy", "graph_feed", "policy_metadata", "random_policy_inputs"],
    "training.closed_loop": ["closed_loop_states", "rollout_starts"],
    "training.cli_policy": ["HELP", "add_arguments", "build_config", "report_paths", "run"],
}


@pytest.mark.parametrize("module_name", sorted(PUBLIC))
def test_public_surface(module_name: str) -> None:
    module = importlib.import_module(module_name)
    assert sorted(module.__all__) == sorted(PUBLIC[module_name])
    assert all(hasattr(module, name) for name in module.__all__)


def test_policy_inputs_follow_the_onnx_contract_order() -> None:
    names = tuple(f.name for f in dataclasses.fields(PolicyInputs))
    assert names == FEATURE_TENSORS == tuple(n for n in INPUT_TENSORS if n not in ("past_inputs", "past_disturbances"))


@pytest.mark.parametrize(("ny", "nu", "nd", "horizon"), [(2, 3, 1, 6), (6, 7, 2, 32), (1, 1, 3, 1)],
                         ids=["2zones", "paper-dims", "one-zone-one-step"])
@pytest.mark.parametrize("seed", [0, 1])
def test_controls_have_the_trajectory_shape_and_respect_the_requested_bounds(ny: int, nu: int, nd: int,
                                                                             horizon: int, seed: int) -> None:
    policy = make_policy(ny=ny, nu=nu, nd=nd, horizon=horizon, seed=seed)
    with torch.no_grad():  # large last-layer weights: many outputs saturate
        policy.network[-1].weight.mul_(500.0)
    inputs = random_inputs(policy, 64, seed=seed)
    with torch.no_grad():
        u = policy.act(inputs)
    assert u.shape == (64, horizon, nu)
    assert torch.all(u >= inputs.input_lower) and torch.all(u <= inputs.input_upper)


@pytest.mark.parametrize(("bias", "bound"), [(40.0, "input_upper"), (-40.0, "input_lower")])
def test_saturated_network_outputs_land_on_the_requested_bound(bias: float, bound: str) -> None:
    policy = make_policy()
    with torch.no_grad():
        policy.network[-1].bias.fill_(bias)
    inputs = random_inputs(policy, 16)
    with torch.no_grad():
        u = policy.act(inputs)
    torch.testing.assert_close(u, getattr(inputs, bound), atol=1e-5, rtol=0)


@pytest.mark.parametrize("stretch", [0.05, 0.2])
def test_stretched_output_map_reaches_the_bounds_exactly_at_a_finite_output(stretch: float) -> None:
    policy = make_policy(output_stretch=stretch)
    inputs = random_inputs(policy, 16)
    lower, upper = inputs.input_lower.flatten(1), inputs.input_upper.flatten(1)
    edge = float(np.log((1 + stretch) / stretch))  # sigmoid(edge) = (1 + e) / (1 + 2 e): the share is exactly 1
    for z, bound in ((edge + 0.01, upper), (-edge - 0.01, lower)):
        u = policy.controls(torch.full_like(lower, z), inputs.input_lower, inputs.input_upper).flatten(1)
        torch.testing.assert_close(u, bound, atol=1e-6, rtol=0)  # share exactly 0 or 1; float32 rounding of the sum
    inside = policy.controls(torch.full_like(lower, edge - 0.5), inputs.input_lower, inputs.input_upper).flatten(1)
    assert torch.all(inside < upper) and torch.all(inside > lower)
    plain = make_policy().controls(torch.full_like(lower, edge + 0.01), inputs.input_lower, inputs.input_upper)
    assert torch.all(plain.flatten(1) < upper)  # the plain sigmoid stays short of the bound


def test_output_stretch_outside_its_range_is_refused() -> None:
    with pytest.raises(ValueError, match=r"output_stretch must be in \[0, 0.5\], got 0.6"):
        make_policy(output_stretch=0.6)


def test_fresh_policy_starts_near_the_middle_of_the_bounds() -> None:
    policy = make_policy()
    inputs = random_inputs(policy, 32)
    with torch.no_grad():
        u = policy.act(inputs)
    fraction = (u - inputs.input_lower) / (inputs.input_upper - inputs.input_lower)
    assert float(fraction.min()) > 0.3 and float(fraction.max()) < 0.7


def test_features_are_normalised_inside_the_module() -> None:
    policy = make_policy(ny=2, nu=3, nd=1, horizon=6, past_window=4)
    n = policy.horizon
    u_mid = (policy.input_min + 0.5 * policy.input_span).expand(1, n, 3)
    centered = PolicyInputs(past_outputs=torch.full((1, 4, 2), 20.0), output_lower=torch.full((1, n, 2), 20.0),
                            output_upper=torch.full((1, n, 2), 22.0), input_lower=u_mid, input_upper=u_mid,
                            disturbance_forecast=torch.zeros(1, n, 1))
    with torch.no_grad():
        xi = policy.features(centered)
    assert xi.shape == (1, policy.n_features) == (1, 4 * 2 + 2 * n * 2 + 2 * n * 3 + n * 1)
    past, lower, upper = xi[0, :8], xi[0, 8:8 + 2 * n], xi[0, 8 + 2 * n:8 + 4 * n]
    assert torch.allclose(past, torch.zeros(8)) and torch.allclose(lower, torch.zeros(2 * n))
    assert torch.allclose(upper, torch.ones(2 * n))  # (22 - 20) / scale 2
    assert torch.allclose(xi[0, 8 + 4 * n:], torch.zeros(6 * n + n), atol=1e-6)


def test_parameter_count_at_the_paper_size_follows_the_layer_sizes() -> None:
    policy = make_policy(past_window=32, horizon=32, ny=6, nu=7, nd=2, hidden=(100, 100, 100, 100))
    features = 32 * 6 + 2 * 32 * 6 + 2 * 32 * 7 + 32 * 2
    expected = (features * 100 + 100) + 3 * (100 * 100 + 100) + (100 * 32 * 7 + 32 * 7)
    assert policy.n_features == features == 1088
    assert policy.parameter_count() == expected == 161_824


@pytest.mark.parametrize("name", FEATURE_TENSORS)
def test_wrong_shape_input_names_the_tensor(name: str) -> None:
    policy = make_policy()
    inputs = random_inputs(policy, 3)
    bad = dataclasses.replace(inputs, **{name: getattr(inputs, name)[:, :, :-1] if getattr(inputs, name).shape[-1]
                                         > 1 else getattr(inputs, name)[:, :-1]})
    with pytest.raises(ValueError, match=rf"policy input '{name}' has shape .* expected \(batch, time, dim\)"):
        policy.act(bad)


def test_unknown_activation_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match=r"activation 'swish' is unknown; expected one of \['elu', 'gelu'"):
        DPCPolicy(past_window=2, horizon=2, ny=1, nu=1, nd=1, activation="swish",
                  scaling=FeatureScaling(np.zeros(1), np.ones(1), np.zeros(1), np.ones(1), np.zeros(1), np.ones(1)))


def test_scaling_with_wrong_dimension_is_refused() -> None:
    scaling = FeatureScaling(np.zeros(3), np.ones(3), np.zeros(1), np.ones(1), np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match=r"FeatureScaling.output_center has shape \(3,\), expected \(2,\)"):
        DPCPolicy(past_window=2, horizon=2, ny=2, nu=2, nd=1, scaling=scaling)


@pytest.mark.parametrize(("field", "value"), [("output_scale", np.zeros(2)), ("disturbance_scale", np.array([-1.0]))])
def test_scaling_refuses_non_positive_scales(field: str, value: np.ndarray) -> None:
    values = {"output_center": np.zeros(2), "output_scale": np.ones(2), "disturbance_center": np.zeros(1),
              "disturbance_scale": np.ones(1), "input_min": np.zeros(2), "input_max": np.ones(2), field: value}
    with pytest.raises(ValueError, match=rf"FeatureScaling.{field} must be finite and > 0"):
        FeatureScaling(**values)


def test_scaling_from_data_floors_constant_columns() -> None:
    y = np.column_stack([np.linspace(18, 22, 50), np.full(50, 21.0)])
    scaling = FeatureScaling.from_data(y, np.ones((50, 1)), input_min=np.zeros(1), input_max=np.ones(1))
    np.testing.assert_allclose(scaling.output_center, [20.0, 21.0])
    np.testing.assert_allclose(scaling.output_scale, [y[:, 0].std(), 1e-3])
    np.testing.assert_allclose(scaling.disturbance_scale, [1e-3])


def test_temperature_features_are_relative_to_the_current_measurement() -> None:
    policy = make_policy(ny=2, nu=3, nd=1, horizon=6, past_window=4)
    inputs = random_inputs(policy, 3)
    shifted = dataclasses.replace(inputs, past_outputs=inputs.past_outputs + 1.5,
                                  output_lower=inputs.output_lower + 1.5, output_upper=inputs.output_upper + 1.5)
    with torch.no_grad():
        a, b = policy.features(inputs), policy.features(shifted)
    level = slice(3 * 2, 4 * 2)  # y_t, after the P - 1 = 3 relative past rows of ny = 2
    torch.testing.assert_close(b[:, level] - a[:, level], torch.full((3, 2), 1.5 / 2.0))
    others = torch.ones(a.shape[1], dtype=torch.bool)
    others[level] = False
    torch.testing.assert_close(a[:, others], b[:, others], atol=1e-5, rtol=0)
