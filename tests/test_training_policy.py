"""DPC policy network: shapes, bounds by construction, normalisation of the state and the features, clear errors.
The toy dataset, toy SSM and policy factories the policy tests share are fixtures of tests/conftest.py."""

from __future__ import annotations

import dataclasses
import importlib
import re

import numpy as np
import pytest
import torch

from service.model_contract import INPUT_TENSORS
from training.policy import POLICY_TENSORS, DPCPolicy, FeatureScaling, PolicyInputs

PUBLIC = {
    "training.policy": ["ACTIVATIONS", "POLICY_TENSORS", "DPCPolicy", "FeatureScaling", "PolicyInputs"],
    "training.observer": ["StateObserver"],
    "training.rollout": ["Rollout", "StateSpaceModel", "rollout"],
    "training.losses": ["ENERGY_TERMS", "SPECIFIC_HEAT_WATER", "LossTerms", "dpc_loss", "energy_term",
                        "heat_delivered", "tightened_bounds"],
    "training.sampling": ["SCHEDULES", "ControlSampler", "occupied_mask"],
    "training.dpc": ["PolicyTrainingResult", "build_policy", "evaluate_policy", "plot_evaluation", "policy_loss",
                     "train_ensemble", "train_policy", "write_evaluation"],
    "training.ensemble": ["PolicyEnsemble", "members_of"],
    "training.export": ["OPSET", "PARITY_TOLERANCE", "PRECISIONS", "REFINED_PARITY_MAX", "REFINED_PARITY_SHARE",
                        "ExportError", "ServedLaw", "check_parity", "export_checked", "export_policy",
                        "policy_metadata", "random_contract_inputs"],
    "training.refinement": ["RefinedPolicy", "RefinementError", "TrajectoryRefinement", "affine_prediction"],
    "training.closed_loop": ["closed_loop_states", "rollout_starts"],
    "training.cli_policy": ["HELP", "add_arguments", "build_config", "report_paths", "run"],
}


def _scaling(*, nx: int = 2, ny: int = 2, nu: int = 2, nd: int = 1, **changes: np.ndarray) -> FeatureScaling:
    values = {"state_center": np.zeros(nx), "state_scale": np.ones(nx), "output_map": np.eye(ny, nx),
              "output_bias": np.zeros(ny), "output_center": np.zeros(ny), "output_scale": np.ones(ny),
              "disturbance_center": np.zeros(nd), "disturbance_scale": np.ones(nd), "input_min": np.zeros(nu),
              "input_max": np.ones(nu)}
    return FeatureScaling(**(values | changes))


@pytest.mark.parametrize("module_name", sorted(PUBLIC))
def test_public_surface(module_name: str) -> None:
    module = importlib.import_module(module_name)
    assert sorted(module.__all__) == sorted(PUBLIC[module_name])
    assert all(hasattr(module, name) for name in module.__all__)


def test_policy_inputs_are_the_state_then_the_contracts_bounds_and_forecast() -> None:
    """The contract's past window (outputs, inputs, disturbances) is what the observer turns into the state; the
    policy takes the state and the contract tensors up to the previous answer (the refinement's start), by the same
    names and in the same order."""
    assert tuple(f.name for f in dataclasses.fields(PolicyInputs)) == POLICY_TENSORS
    assert ("state", *INPUT_TENSORS[3:-1]) == POLICY_TENSORS and INPUT_TENSORS[-1] == "previous_controls"
    assert INPUT_TENSORS[:3] == ("past_outputs", "past_inputs", "past_disturbances")


@pytest.mark.parametrize(("ny", "nu", "nd", "horizon", "nx"), [(2, 3, 1, 6, 2), (6, 7, 2, 32, 24), (1, 1, 3, 1, 3)],
                         ids=["2zones", "paper-dims", "one-zone-one-step"])
@pytest.mark.parametrize("seed", [0, 1])
def test_controls_have_the_trajectory_shape_and_respect_the_requested_bounds(make_policy, random_inputs, ny: int,
                                                                             nu: int, nd: int, horizon: int, nx: int,
                                                                             seed: int) -> None:
    policy = make_policy(state_size=nx, ny=ny, nu=nu, nd=nd, horizon=horizon, seed=seed)
    with torch.no_grad():  # large last-layer weights: many outputs saturate
        policy.network[-1].weight.mul_(500.0)
    inputs = random_inputs(policy, 64, seed=seed)
    with torch.no_grad():
        u = policy.act(inputs)
    assert u.shape == (64, horizon, nu)
    assert torch.all(u >= inputs.input_lower) and torch.all(u <= inputs.input_upper)


@pytest.mark.parametrize(("bias", "bound"), [(40.0, "input_upper"), (-40.0, "input_lower")])
def test_saturated_network_outputs_land_on_the_requested_bound(make_policy, random_inputs, bias: float,
                                                               bound: str) -> None:
    policy = make_policy()
    with torch.no_grad():
        policy.network[-1].bias.fill_(bias)
    inputs = random_inputs(policy, 16)
    with torch.no_grad():
        u = policy.act(inputs)
    torch.testing.assert_close(u, getattr(inputs, bound), atol=1e-5, rtol=0)


def test_fresh_policy_starts_near_the_middle_of_the_bounds(make_policy, random_inputs) -> None:
    policy = make_policy()
    inputs = random_inputs(policy, 32)
    with torch.no_grad():
        u = policy.act(inputs)
    fraction = (u - inputs.input_lower) / (inputs.input_upper - inputs.input_lower)
    assert float(fraction.min()) > 0.3 and float(fraction.max()) < 0.7


def test_features_are_normalised_inside_the_module(make_policy) -> None:
    """xi = [standardised state (nx), zone level (ny), lower and upper bounds relative to the zones (N ny each),
    input bounds around the middle of the actuator range (N nu each), standardised disturbances (N nd)]."""
    policy = make_policy(state_size=3, ny=2, nu=3, nd=1, horizon=6)
    n = policy.horizon
    u_mid = (policy.input_min + 0.5 * policy.input_span).expand(1, n, 3)
    state = torch.tensor([[2.0, -2.0, 4.0]])  # centre 0, scale 2; zones at 20 + state[:2] = 22 and 18 degC
    inputs = PolicyInputs(state=state, output_lower=torch.tensor([22.0, 18.0]).expand(1, n, 2),
                          output_upper=torch.tensor([24.0, 18.0]).expand(1, n, 2), input_lower=u_mid,
                          input_upper=u_mid, disturbance_forecast=torch.full((1, n, 1), 5.0))
    with torch.no_grad():
        xi = policy.features(inputs)[0]
        torch.testing.assert_close(policy.outputs_of(state), torch.tensor([[22.0, 18.0]]))
    assert xi.shape == (policy.n_features,) and policy.n_features == 3 + 2 + 2 * n * 2 + 2 * n * 3 + n * 1
    torch.testing.assert_close(xi[:3], torch.tensor([1.0, -1.0, 2.0]))  # (state - 0) / 2
    torch.testing.assert_close(xi[3:5], torch.tensor([1.0, -1.0]))  # (22 - 20) / 2, (18 - 20) / 2
    lower, upper = xi[5:5 + 2 * n], xi[5 + 2 * n:5 + 4 * n]
    torch.testing.assert_close(lower, torch.zeros(2 * n))  # each zone sits on its lower bound
    torch.testing.assert_close(upper, torch.tensor([1.0, 0.0]).repeat(n))  # (24 - 22) / 2, (18 - 18) / 2
    torch.testing.assert_close(xi[5 + 4 * n:5 + 4 * n + 6 * n], torch.zeros(6 * n), atol=1e-6, rtol=0)
    torch.testing.assert_close(xi[-n:], torch.ones(n))  # 5 / scale 5


def test_parameter_count_at_the_paper_size_follows_the_layer_sizes(make_policy) -> None:
    policy = make_policy(state_size=24, horizon=32, ny=6, nu=7, nd=2, hidden=(100, 100, 100, 100))
    features = 24 + 6 + 2 * 32 * 6 + 2 * 32 * 7 + 32 * 2
    expected = (features * 100 + 100) + 3 * (100 * 100 + 100) + (100 * 32 * 7 + 32 * 7)
    assert policy.n_features == features == 926
    assert policy.parameter_count() == expected == 145_624


_EXPECTED_SHAPES = {"state": (3, 2), "output_lower": (3, 6, 2), "output_upper": (3, 6, 2), "input_lower": (3, 6, 3),
                    "input_upper": (3, 6, 3), "disturbance_forecast": (3, 6, 1)}


@pytest.mark.parametrize("name", POLICY_TENSORS)
def test_wrong_shape_input_names_the_tensor(make_policy, random_inputs, name: str) -> None:
    policy = make_policy()
    inputs = random_inputs(policy, 3)
    tensor = getattr(inputs, name)
    bad = dataclasses.replace(inputs, **{name: tensor[..., :-1] if tensor.shape[-1] > 1 else tensor[:, :-1]})
    actual = tuple(getattr(bad, name).shape)
    assert actual != _EXPECTED_SHAPES[name]
    with pytest.raises(ValueError, match=re.escape(f"policy input '{name}' has shape {actual}, expected "
                                                   f"{_EXPECTED_SHAPES[name]}")):
        policy.act(bad)


def test_unknown_activation_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match=r"activation 'swish' is unknown; expected one of \['elu', 'gelu'"):
        DPCPolicy(state_size=2, horizon=2, ny=2, nu=2, nd=1, activation="swish", scaling=_scaling())


@pytest.mark.parametrize(("changes", "message"), [
    ({"output_center": np.zeros(3), "output_scale": np.ones(3)},
     r"FeatureScaling.output_center has shape \(3,\), expected \(2,\)"),
    ({"state_center": np.zeros(3), "state_scale": np.ones(3)},
     r"FeatureScaling.state_center has shape \(3,\), expected \(2,\)"),
    ({"output_map": np.eye(2, 3)}, r"FeatureScaling.output_map has shape \(2, 3\), expected \(2, 2\)"),
], ids=["outputs", "state", "output-map"])
def test_scaling_with_wrong_dimension_is_refused(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DPCPolicy(state_size=2, horizon=2, ny=2, nu=2, nd=1, scaling=_scaling(**changes))


@pytest.mark.parametrize(("field", "value"), [("output_scale", np.zeros(2)), ("disturbance_scale", np.array([-1.0])),
                                              ("state_scale", np.array([1.0, np.inf]))])
def test_scaling_refuses_non_positive_or_infinite_scales(field: str, value: np.ndarray) -> None:
    with pytest.raises(ValueError, match=re.escape(f"FeatureScaling.{field} must be finite and > 0, got "
                                                   f"{value.tolist()}")):
        _scaling(**{field: value})


def test_scaling_from_data_floors_constant_columns_and_keeps_the_output_map() -> None:
    y = np.column_stack([np.linspace(18, 22, 50), np.full(50, 21.0)])
    states = np.column_stack([np.linspace(-1, 3, 50), np.full(50, 0.5), np.linspace(0, 10, 50)])
    output_map = np.array([[1.0, 0.0, 0.5], [0.0, 2.0, 0.0]])
    scaling = FeatureScaling.from_data(y, np.ones((50, 1)), states, output_map=output_map,
                                       output_bias=np.array([20.0, 19.0]), input_min=np.zeros(1),
                                       input_max=np.ones(1))
    np.testing.assert_allclose(scaling.output_center, [20.0, 21.0])
    np.testing.assert_allclose(scaling.output_scale, [y[:, 0].std(), 1e-3])
    np.testing.assert_allclose(scaling.disturbance_scale, [1e-3])
    np.testing.assert_allclose(scaling.state_center, [1.0, 0.5, 5.0])
    np.testing.assert_allclose(scaling.state_scale, [states[:, 0].std(), 1e-3, states[:, 2].std()])
    np.testing.assert_array_equal(scaling.output_map, output_map)
    np.testing.assert_array_equal(scaling.output_bias, [20.0, 19.0])


def test_bounds_are_read_relative_to_the_zone_temperatures_of_the_state(make_policy, random_inputs) -> None:
    """Warming every zone of the state by 1.5 K together with its comfort bounds changes only the standardised
    state and the zone level: the bounds relative to the zones are the same features."""
    policy = make_policy(state_size=3, ny=2, nu=3, nd=1, horizon=6)
    inputs = random_inputs(policy, 3)
    warmer = torch.tensor([1.5, 1.5, 0.0])  # output map I on the first two latent states
    shifted = dataclasses.replace(inputs, state=inputs.state + warmer, output_lower=inputs.output_lower + 1.5,
                                  output_upper=inputs.output_upper + 1.5)
    with torch.no_grad():
        torch.testing.assert_close(policy.outputs_of(shifted.state) - policy.outputs_of(inputs.state),
                                   torch.full((3, 2), 1.5))
        a, b = policy.features(inputs), policy.features(shifted)
    state, level = slice(0, 3), slice(3, 5)
    torch.testing.assert_close(b[:, state] - a[:, state], (warmer / 2.0).expand(3, 3))  # state scale 2
    torch.testing.assert_close(b[:, level] - a[:, level], torch.full((3, 2), 1.5 / 2.0))  # output scale 2
    torch.testing.assert_close(a[:, 5:], b[:, 5:], atol=1e-5, rtol=0)
