"""DPC loss terms and the explicit rollout: hand-computed values, gradients, frozen model, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.losses import SPECIFIC_HEAT_WATER, dpc_loss, energy_term, heat_delivered, tightened_bounds
from training.policy import PolicyInputs
from training.rollout import Rollout, rollout


def _inputs(*, lower: float, upper: float, n: int = 2, ny: int = 1, nu: int = 2) -> PolicyInputs:
    return PolicyInputs(state=torch.zeros(1, ny), output_lower=torch.full((1, n, ny), lower),
                        output_upper=torch.full((1, n, ny), upper), input_lower=torch.zeros(1, n, nu),
                        input_upper=torch.ones(1, n, nu), disturbance_forecast=torch.zeros(1, n, 1))


def _result(controls: torch.Tensor, outputs: torch.Tensor, now: float) -> Rollout:
    """A rollout of one zone from a state whose zone temperature is ``now`` degC (the energy's first step)."""
    batch, n = outputs.shape[:2]
    return Rollout(controls=controls, outputs=outputs, now=torch.full((batch, 1), now),
                   states=torch.zeros(batch, n + 1, 1))


def test_heat_proxy_is_flow_times_cp_times_positive_temperature_lift() -> None:
    controls = torch.tensor([[[50.0, 0.1, 0.2], [19.0, 0.1, 0.0]]])  # (1, 2, 3): step 1 supply below zone 0
    zones = torch.tensor([[[20.0, 30.0], [20.0, 18.0]]])
    heat = heat_delivered(controls, zones)
    expected = torch.tensor([[[0.1 * SPECIFIC_HEAT_WATER * 30.0, 0.2 * SPECIFIC_HEAT_WATER * 20.0],
                              [0.0, 0.0]]])
    torch.testing.assert_close(heat, expected)


def test_heat_proxy_needs_one_flow_per_zone() -> None:
    with pytest.raises(ValueError, match=r"expected nu = ny \+ 1 = 3, got nu = 2; use energy='input'"):
        heat_delivered(torch.ones(1, 2, 2), torch.ones(1, 2, 2))


def test_tightened_bounds_back_off_by_the_margin_but_at_most_a_third_of_the_band() -> None:
    lower = torch.tensor([20.0, 20.0])
    upper = torch.tensor([24.0, 20.6])
    lo, hi = tightened_bounds(lower, upper, 0.5)
    torch.testing.assert_close(lo, torch.tensor([20.5, 20.2]))
    torch.testing.assert_close(hi, torch.tensor([23.5, 20.4]))


def test_loss_terms_match_hand_computation() -> None:
    # one zone, u = [T_supply, m], actuator range [20, 70] degC and [0, 0.2] kg/s, N = 2
    inputs = _inputs(lower=21.0, upper=23.0)
    inputs = PolicyInputs(inputs.state, inputs.output_lower, inputs.output_upper,
                          input_lower=torch.tensor([[[20.0, 0.0], [20.0, 0.0]]]),
                          input_upper=torch.tensor([[[60.0, 0.2], [60.0, 0.1]]]),
                          disturbance_forecast=inputs.disturbance_forecast)
    controls = torch.tensor([[[45.0, 0.1], [70.0, 0.2]]])  # step 1 breaks both upper input bounds
    outputs = torch.tensor([[[20.5], [23.5]]])  # below the tightened lower bound, then above the upper bound
    result = _result(controls, outputs, now=20.0)  # the state's zones: 20 degC, the heat's first step
    u_min, u_max = np.array([20.0, 0.0]), np.array([70.0, 0.2])
    terms = dpc_loss(result, inputs, input_min=u_min, input_max=u_max, energy="heat", energy_weight=2.0,
                     rate_weight=3.0, output_weight=5.0, input_weight=7.0, comfort_margin=0.3)
    reference = SPECIFIC_HEAT_WATER * 0.2 * 50.0
    heat = [0.1 * SPECIFIC_HEAT_WATER * (45.0 - 20.0), 0.2 * SPECIFIC_HEAT_WATER * (70.0 - 20.5)]
    energy = np.mean(heat) / reference
    rate = ((70.0 - 45.0) / 50.0) ** 2 + ((0.2 - 0.1) / 0.2) ** 2
    output = np.mean([(21.3 - 20.5) ** 2, (23.5 - 22.7) ** 2])
    input_violation = np.mean([0.0, ((70.0 - 60.0) / 50.0) ** 2 + ((0.2 - 0.1) / 0.2) ** 2])
    values = terms.as_floats()
    assert values["energy"] == pytest.approx(energy, rel=1e-5)
    assert values["input_rate"] == pytest.approx(rate, rel=1e-5)
    assert values["output_violation"] == pytest.approx(output, rel=1e-4)
    assert values["input_violation"] == pytest.approx(input_violation, rel=1e-5)
    assert values["total"] == pytest.approx(2 * energy + 3 * rate + 5 * output + 7 * input_violation, rel=1e-4)


def test_input_energy_is_the_papers_squared_scaled_inputs() -> None:
    inputs = _inputs(lower=20.0, upper=24.0)
    result = _result(torch.tensor([[[45.0, 0.1], [45.0, 0.1]]]), torch.full((1, 2, 1), 22.0), now=21.0)
    terms = dpc_loss(result, inputs, input_min=np.array([20.0, 0.0]), input_max=np.array([70.0, 0.2]),
                     energy="input")
    assert terms.as_floats()["energy"] == pytest.approx(0.5 ** 2 + 0.5 ** 2)
    assert terms.as_floats()["input_rate"] == 0.0
    assert terms.as_floats()["output_violation"] == 0.0


def test_unknown_energy_term_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError,
                       match=r"energy term 'gas' is unknown; expected one of \['heat', 'input'\]"):
        energy_term("gas")


def _toy_policy(make_policy, random_inputs, batch: int) -> tuple:
    """A policy for the toy SSM's state [x, w] (nx = 4) and actuators ([20, 70] degC, [0, 0.2] kg/s per zone) and
    ``batch`` inputs with the whole actuator range as input bounds."""
    policy = make_policy(state_size=4, horizon=6, ny=2, nu=3, nd=1)
    policy.input_min.copy_(torch.tensor([20.0, 0.0, 0.0]))
    policy.input_span.copy_(torch.tensor([50.0, 0.2, 0.2]))
    inputs = random_inputs(policy, batch)
    inputs = PolicyInputs(inputs.state, inputs.output_lower, inputs.output_upper,
                          input_lower=policy.input_min.expand(batch, 6, 3),
                          input_upper=torch.tensor([70.0, 0.2, 0.2]).expand(batch, 6, 3),
                          disturbance_forecast=inputs.disturbance_forecast)
    return policy, inputs


def test_rollout_matches_a_hand_written_simulation_of_the_toy_ssm(toy_ssm, make_policy, random_inputs) -> None:
    """The toy SSM in zone temperatures: y+ = y + 0.05 (15 - y) + s_0 s_j + 0.01 (T_amb - 2) + w, from the zone
    temperatures and the integrating disturbance w (held constant) of the sample's state [x, w], under the
    policy's own trajectory."""
    model = toy_ssm(ny=2)
    policy, inputs = _toy_policy(make_policy, random_inputs, 5)
    with torch.no_grad():
        result = rollout(policy, model, inputs)
        u = policy.act(inputs)
        y = inputs.state[:, :2] + 15.0  # the toy's output map: y = x + 15 degC
        w = inputs.state[:, 2:]  # an unmodelled heat of w K a step per zone
        torch.testing.assert_close(result.now, y)
        heat = (u[..., :1] - 20.0) / 50.0 * u[..., 1:] / 0.2
        for k in range(6):
            y = y + 0.05 * (15.0 - y) + heat[:, k] + 0.01 * (inputs.disturbance_forecast[:, k] - 2.0) + w
            torch.testing.assert_close(result.outputs[:, k], y)
            torch.testing.assert_close(result.states[:, k + 1, 2:], w)  # w is held constant in a prediction
    assert result.states.shape == (5, 7, 4) and result.controls.shape == (5, 6, 3)
    torch.testing.assert_close(result.states[:, 0], inputs.state)
    torch.testing.assert_close(result.controls, u)


def test_rollout_of_a_neural_ssm_follows_its_step_and_output(make_policy, random_inputs) -> None:
    """The rollout simulates the whole trajectory at once (the drive of every step first); stepping the model one
    step at a time from the sample's state gives the same states and outputs."""
    from training.config import SysidConfig
    from training.ssm import NeuralSSM

    torch.manual_seed(0)
    config = SysidConfig(latent_size=6, past_window=4, horizon=6, input_hidden=(8,), disturbance_hidden=(8,))
    model = NeuralSSM(ny=2, nu=3, nd=1, config=config).eval().requires_grad_(False)
    policy = make_policy(state_size=8, horizon=6, ny=2, nu=3, nd=1)  # [x, w]: 6 latent states + 2
    inputs = random_inputs(policy, 7)
    with torch.no_grad():
        result = rollout(policy, model, inputs)
        x = inputs.state
        for k in range(6):
            x = model.step(x, result.controls[:, k], inputs.disturbance_forecast[:, k])
            torch.testing.assert_close(result.states[:, k + 1], x, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(result.outputs[:, k], model.output(x), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(result.now, model.output(inputs.state))


def test_gradient_reaches_the_policy_only_when_the_model_is_frozen(toy_ssm, make_policy, random_inputs) -> None:
    model = toy_ssm(ny=2).requires_grad_(False)
    policy, inputs = _toy_policy(make_policy, random_inputs, 8)
    result = rollout(policy, model, inputs)
    terms = dpc_loss(result, inputs, input_min=policy.input_min, input_max=policy.input_min + policy.input_span,
                     comfort_margin=0.2)
    terms.total.backward()
    assert all(p.grad is None for p in model.parameters())
    grads = [p.grad for p in policy.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_rollout_gradient_with_respect_to_the_state_is_correct_in_float64(toy_ssm, make_policy,
                                                                           random_inputs) -> None:
    """The loss through the policy (which reads the state) and the model (which starts from it). The input energy:
    the heat energy detaches the zone temperatures it prices (by design), so its gradient is not the derivative."""
    model = toy_ssm(ny=1).double().requires_grad_(False)
    policy = make_policy(state_size=2, horizon=3, ny=1, nu=2, nd=1, hidden=(4,)).double()  # [x, w]
    policy.input_min.copy_(torch.tensor([20.0, 0.0]))
    policy.input_span.copy_(torch.tensor([50.0, 0.2]))
    base = random_inputs(policy, 2).to(torch.float64)
    base = PolicyInputs(base.state, base.output_lower, base.output_upper,
                        input_lower=policy.input_min.expand(2, 3, 2),
                        input_upper=torch.tensor([70.0, 0.2], dtype=torch.float64).expand(2, 3, 2),
                        disturbance_forecast=base.disturbance_forecast)

    def loss_of_state(state: torch.Tensor) -> torch.Tensor:
        inputs = PolicyInputs(state, *base.as_tuple()[1:])
        result = rollout(policy, model, inputs)
        return dpc_loss(result, inputs, input_min=np.array([20.0, 0.0]), input_max=np.array([70.0, 0.2]),
                        energy="input", comfort_margin=0.2).total

    state = base.state.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(loss_of_state, (state,), eps=1e-6, atol=1e-5)


def test_rollout_refuses_a_model_of_other_dimensions(toy_ssm, random_ssm, toy_dataset, make_policy,
                                                     random_inputs) -> None:
    policy = make_policy(state_size=4, horizon=6, ny=2, nu=3, nd=1)  # the state [x, w] of the two-zone toy
    with pytest.raises(ValueError, match=r"policy dimensions \(ny, nu, nd, nx\) = \(2, 3, 1, 4\) do not match the "
                                         r"model's \(3, 4, 1, 6\)"):
        rollout(policy, toy_ssm(ny=3), random_inputs(policy, 2))
    with pytest.raises(ValueError, match=r"policy dimensions \(ny, nu, nd, nx\) = \(2, 3, 1, 4\) do not match the "
                                         r"model's \(2, 3, 1, 7\)"):  # 5 latent states + 2
        rollout(policy, random_ssm(toy_dataset(ny=2), latent_size=5), random_inputs(policy, 2))


def test_per_sample_losses_are_each_samples_own_loss_and_average_to_the_total() -> None:
    g = torch.Generator().manual_seed(5)
    inputs = PolicyInputs(state=torch.rand(4, 1, generator=g), output_lower=torch.full((4, 3, 1), 21.0),
                          output_upper=torch.full((4, 3, 1), 23.0), input_lower=torch.zeros(4, 3, 2),
                          input_upper=torch.ones(4, 3, 2), disturbance_forecast=torch.zeros(4, 3, 1))
    result = Rollout(controls=torch.rand(4, 3, 2, generator=g), outputs=19 + 5 * torch.rand(4, 3, 1, generator=g),
                     now=20 + torch.rand(4, 1, generator=g), states=torch.zeros(4, 4, 1))
    options = {"input_min": np.zeros(2), "input_max": np.ones(2), "comfort_margin": 0.3}
    terms = dpc_loss(result, inputs, **options)
    assert terms.per_sample.shape == (4,)
    torch.testing.assert_close(terms.per_sample.mean(), terms.total)
    for i in range(4):
        alone = dpc_loss(Rollout(controls=result.controls[i:i + 1], outputs=result.outputs[i:i + 1],
                                 now=result.now[i:i + 1], states=result.states[i:i + 1]),
                         inputs.select(slice(i, i + 1)), **options)
        torch.testing.assert_close(terms.per_sample[i], alone.total)


