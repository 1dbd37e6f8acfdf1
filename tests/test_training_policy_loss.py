"""DPC loss terms and the explicit rollout: hand-computed values, gradients, frozen model, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.test_training_policy import ToyPlant, make_policy, random_inputs
from training.losses import (
    SPECIFIC_HEAT_WATER,
    dpc_loss,
    energy_term,
    heat_delivered,
    reachable_bounds,
    tightened_bounds,
)
from training.policy import PolicyInputs
from training.rollout import Rollout, reachable_outputs, rollout


def _inputs(*, y_now: float, lower: float, upper: float, n: int = 2, ny: int = 1, nu: int = 2) -> PolicyInputs:
    return PolicyInputs(past_outputs=torch.full((1, 3, ny), y_now), output_lower=torch.full((1, n, ny), lower),
                        output_upper=torch.full((1, n, ny), upper), input_lower=torch.zeros(1, n, nu),
                        input_upper=torch.ones(1, n, nu), disturbance_forecast=torch.zeros(1, n, 1))


def test_heat_proxy_is_flow_times_cp_times_positive_temperature_lift() -> None:
    controls = torch.tensor([[[50.0, 0.1, 0.2], [19.0, 0.1, 0.0]]])  # (1, 2, 3): step 1 supply below zone 0
    zones = torch.tensor([[[20.0, 30.0], [20.0, 18.0]]])
    heat = heat_delivered(controls, zones)
    expected = torch.tensor([[[0.1 * SPECIFIC_HEAT_WATER * 30.0, 0.2 * SPECIFIC_HEAT_WATER * 20.0],
                              [0.0, 0.0]]])
    torch.testing.assert_close(heat, expected)


def test_radiator_heat_is_the_proxy_times_the_effectiveness_ntu_law() -> None:
    # zone 0: k = 0.5 at full flow (m = m_max = 0.2 kg/s), effectiveness 1 - exp(-0.5); zone 1: a quarter of its
    # maximum flow, NTU = 2 * 0.1 / 0.025 = 8, effectiveness ~1; a closed valve carries no heat
    controls = torch.tensor([[[50.0, 0.2, 0.025], [50.0, 0.0, 0.1]]])
    zones = torch.tensor([[[20.0, 30.0], [20.0, 30.0]]])
    k, flow_max = torch.tensor([0.5, 2.0]), torch.tensor([0.2, 0.1])
    heat = heat_delivered(controls, zones, radiators=(k, flow_max))
    expected = torch.tensor([[[0.2 * SPECIFIC_HEAT_WATER * 30.0 * (1 - np.exp(-0.5)),
                               0.025 * SPECIFIC_HEAT_WATER * 20.0 * (1 - np.exp(-8.0))],
                              [0.0, 0.1 * SPECIFIC_HEAT_WATER * 20.0 * (1 - np.exp(-2.0))]]], dtype=torch.float32)
    torch.testing.assert_close(heat, expected)
    # never more than the proxy, and the gap grows with the flow: large flows return warm water
    proxy = heat_delivered(controls, zones)
    assert torch.all(heat <= proxy)
    flows = torch.linspace(0.01, 0.2, 20)
    share = [float(heat_delivered(torch.tensor([[[50.0, m]]]), torch.tensor([[[20.0]]]),
                                  radiators=(k[:1], flow_max[:1])) / (m * SPECIFIC_HEAT_WATER * 30.0)) for m in flows]
    assert all(a > b for a, b in zip(share, share[1:], strict=False))


def test_radiator_energy_prices_the_radiators_heat_and_needs_their_constants() -> None:
    inputs = _inputs(y_now=20.0, lower=15.0, upper=30.0)
    controls = torch.tensor([[[45.0, 0.1], [70.0, 0.2]]])
    result = Rollout(controls=controls, outputs=torch.tensor([[[20.5], [21.0]]]), states=torch.zeros(1, 3, 1))
    u_min, u_max = np.array([20.0, 0.0]), np.array([70.0, 0.2])
    terms = dpc_loss(result, inputs, input_min=u_min, input_max=u_max, energy="radiator",
                     radiator_k=torch.tensor([0.5]))
    reference = SPECIFIC_HEAT_WATER * 0.2 * 50.0
    heat = [0.1 * SPECIFIC_HEAT_WATER * 25.0 * (1 - np.exp(-1.0)),  # half the flow: NTU = 0.5 * 0.2 / 0.1
            0.2 * SPECIFIC_HEAT_WATER * 49.5 * (1 - np.exp(-0.5))]
    assert terms.as_floats()["energy"] == pytest.approx(np.mean(heat) / reference, rel=1e-5)
    with pytest.raises(ValueError, match=r"energy='radiator' needs the radiator constants k of the SSM"):
        dpc_loss(result, inputs, input_min=u_min, input_max=u_max, energy="radiator")
    with pytest.raises(ValueError, match=r"one radiator constant per flow input: expected shape \(1,\), got \(2,\)"):
        dpc_loss(result, inputs, input_min=u_min, input_max=u_max, energy="radiator",
                 radiator_k=torch.tensor([0.5, 0.5]))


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
    inputs = _inputs(y_now=20.0, lower=21.0, upper=23.0)
    inputs = PolicyInputs(inputs.past_outputs, inputs.output_lower, inputs.output_upper,
                          input_lower=torch.tensor([[[20.0, 0.0], [20.0, 0.0]]]),
                          input_upper=torch.tensor([[[60.0, 0.2], [60.0, 0.1]]]),
                          disturbance_forecast=inputs.disturbance_forecast)
    controls = torch.tensor([[[45.0, 0.1], [70.0, 0.2]]])  # step 1 breaks both upper input bounds
    outputs = torch.tensor([[[20.5], [23.5]]])  # below the tightened lower bound, then above the upper bound
    result = Rollout(controls=controls, outputs=outputs, states=torch.zeros(1, 3, 1))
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


def test_reachable_bounds_widen_the_band_only_where_it_cannot_be_met() -> None:
    lower, upper = torch.tensor([21.0, 21.0, 21.0]), torch.tensor([24.0, 24.0, 24.0])
    warmest = torch.tensor([20.2, 22.0, 26.0])  # zone 0 cannot reach 21 even with full heating
    coolest = torch.tensor([19.0, 24.5, 20.0])  # zone 1 stays above 24 with the heating off
    lo, hi = reachable_bounds(lower, upper, warmest=warmest, coolest=coolest)
    torch.testing.assert_close(lo, torch.tensor([20.2, 21.0, 21.0]))
    torch.testing.assert_close(hi, torch.tensor([24.0, 24.5, 24.0]))


def test_loss_with_reachable_bounds_penalises_only_the_avoidable_part_of_a_violation() -> None:
    inputs = _inputs(y_now=18.0, lower=21.0, upper=23.0)
    result = Rollout(controls=torch.zeros(1, 2, 2), outputs=torch.tensor([[[19.0], [19.5]]]), states=None)
    warmest = torch.tensor([[[19.5], [20.5]]])  # full heating: 19.5, then 20.5 degC, below the band at both steps
    limits = {"input_min": np.zeros(2), "input_max": np.ones(2), "energy": "input", "comfort_margin": 0.0}
    plain = dpc_loss(result, inputs, **limits).as_floats()["output_violation"]
    reachable = dpc_loss(result, inputs, reachable=(warmest, torch.full((1, 2, 1), 15.0)), **limits)
    assert plain == pytest.approx(np.mean([2.0 ** 2, 1.5 ** 2]))
    assert reachable.as_floats()["output_violation"] == pytest.approx(np.mean([0.5 ** 2, 1.0 ** 2]))


def test_reachable_outputs_bracket_every_trajectory_inside_the_input_bounds() -> None:
    plant, policy = ToyPlant(ny=2, past_window=4), make_policy(horizon=6)
    g = torch.Generator().manual_seed(3)
    lower = torch.cat([20 + 10 * torch.rand(16, 6, 1, generator=g), 0.05 * torch.rand(16, 6, 2, generator=g)], -1)
    upper = lower + torch.cat([20 + 20 * torch.rand(16, 6, 1, generator=g), 0.1 * torch.rand(16, 6, 2, generator=g)],
                              -1)
    inputs = PolicyInputs(past_outputs=19 + 3 * torch.rand(16, 4, 2, generator=g), output_lower=torch.zeros(16, 6, 2),
                          output_upper=torch.zeros(16, 6, 2), input_lower=lower, input_upper=upper,
                          disturbance_forecast=5 * torch.randn(16, 6, 1, generator=g))
    warmest, coolest = reachable_outputs(policy, plant, inputs)
    assert not warmest.requires_grad
    assert torch.all(warmest > coolest + 1e-3)
    for seed in range(4):  # random trajectories inside the bounds stay between the extremes
        share = torch.rand(lower.shape, generator=torch.Generator().manual_seed(seed))
        y = plant(inputs.past_outputs, lower + share * (upper - lower), inputs.disturbance_forecast).detach()
        assert torch.all(y <= warmest + 1e-5) and torch.all(y >= coolest - 1e-5)


def test_input_energy_is_the_papers_squared_scaled_inputs() -> None:
    inputs = _inputs(y_now=21.0, lower=20.0, upper=24.0)
    result = Rollout(controls=torch.tensor([[[45.0, 0.1], [45.0, 0.1]]]), outputs=torch.full((1, 2, 1), 22.0),
                     states=torch.zeros(1, 3, 1))
    terms = dpc_loss(result, inputs, input_min=np.array([20.0, 0.0]), input_max=np.array([70.0, 0.2]),
                     energy="input")
    assert terms.as_floats()["energy"] == pytest.approx(0.5 ** 2 + 0.5 ** 2)
    assert terms.as_floats()["input_rate"] == 0.0
    assert terms.as_floats()["output_violation"] == 0.0


def test_unknown_energy_term_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError,
                       match=r"energy term 'gas' is unknown; expected one of \['heat', 'input', 'radiator'\]"):
        energy_term("gas")


def test_rollout_matches_a_hand_written_simulation_of_the_toy_plant() -> None:
    plant = ToyPlant(ny=2, past_window=4)
    policy = make_policy(past_window=4, horizon=6, ny=2, nu=3, nd=1)
    policy.input_min.copy_(torch.tensor([20.0, 0.0, 0.0]))
    policy.input_span.copy_(torch.tensor([50.0, 0.2, 0.2]))
    inputs = random_inputs(policy, 5)
    inputs = PolicyInputs(inputs.past_outputs, inputs.output_lower, inputs.output_upper,
                          input_lower=policy.input_min.expand(5, 6, 3), input_upper=torch.tensor([70.0, 0.2, 0.2])
                          .expand(5, 6, 3), disturbance_forecast=inputs.disturbance_forecast)
    with torch.no_grad():
        result = rollout(policy, plant, inputs, stepwise=True)
        u = policy.act(inputs)
        x = inputs.past_outputs[:, -1]
        for k in range(6):
            x = x + 0.02 * (inputs.disturbance_forecast[:, k] - x) + 0.1 * u[:, k, 1:] * torch.relu(u[:, k, :1] - x)
            torch.testing.assert_close(result.outputs[:, k], x)
    assert result.states.shape == (5, 7, 2) and result.controls.shape == (5, 6, 3)
    torch.testing.assert_close(result.states[:, 0], inputs.past_outputs[:, -1])


def test_gradient_reaches_the_policy_only_when_the_model_is_frozen() -> None:
    plant = ToyPlant(ny=2, past_window=4).requires_grad_(False)
    policy = make_policy(past_window=4, horizon=6, ny=2, nu=3, nd=1)
    inputs = random_inputs(policy, 8)
    result = rollout(policy, plant, inputs)
    terms = dpc_loss(result, inputs, input_min=policy.input_min, input_max=policy.input_min + policy.input_span,
                     comfort_margin=0.2)
    terms.total.backward()
    assert all(p.grad is None for p in plant.parameters())
    grads = [p.grad for p in policy.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_rollout_gradient_is_correct_in_float64() -> None:
    plant = ToyPlant(ny=1, past_window=2).double().requires_grad_(False)
    policy = make_policy(past_window=2, horizon=3, ny=1, nu=2, nd=1, hidden=(4,)).double()
    base = random_inputs(policy, 2).to(torch.float64)

    def loss_of_past(past: torch.Tensor) -> torch.Tensor:
        inputs = PolicyInputs(past, *base.as_tuple()[1:])
        result = rollout(policy, plant, inputs)
        return dpc_loss(result, inputs, input_min=np.zeros(2), input_max=np.array([1.0, 1.5]),
                        energy="input").total

    past = base.past_outputs.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(loss_of_past, (past,), eps=1e-6, atol=1e-5)


def test_rollout_refuses_a_model_of_other_dimensions() -> None:
    policy = make_policy(past_window=4, horizon=6, ny=2, nu=3, nd=1)
    with pytest.raises(ValueError, match=r"policy dimensions \(ny, nu, nd\) = \(2, 3, 1\) do not match the model's "
                                         r"\(3, 4, 1\)"):
        rollout(policy, ToyPlant(ny=3, past_window=4), random_inputs(policy, 2))
    with pytest.raises(ValueError, match=r"policy past_window=4 does not match the model's 5"):
        rollout(policy, ToyPlant(ny=2, past_window=5), random_inputs(policy, 2))


def test_input_gain_scales_what_the_model_receives_not_the_controls() -> None:
    plant = ToyPlant(ny=2, past_window=4).requires_grad_(False)
    policy = make_policy(past_window=4, horizon=6, ny=2, nu=3, nd=1)
    policy.input_min.copy_(torch.tensor([20.0, 0.0, 0.0]))
    policy.input_span.copy_(torch.tensor([50.0, 0.2, 0.2]))
    inputs = random_inputs(policy, 4)
    inputs = PolicyInputs(inputs.past_outputs, inputs.output_lower, inputs.output_upper,
                          input_lower=policy.input_min.expand(4, 6, 3),
                          input_upper=torch.tensor([70.0, 0.2, 0.2]).expand(4, 6, 3),
                          disturbance_forecast=inputs.disturbance_forecast)
    gain = torch.tensor([[1.0, 1.0, 1.0], [1.0, 2.0, 2.0], [1.0, 0.0, 0.0], [0.5, 1.0, 1.0]])
    with torch.no_grad():
        nominal = rollout(policy, plant, inputs)
        perturbed = rollout(policy, plant, inputs, input_gain=gain)
        u = nominal.controls
        applied = policy.input_min + gain[:, None, :] * (u - policy.input_min)
        x = inputs.past_outputs[:, -1]
        for k in range(6):
            x = plant.step(x, applied[:, k], inputs.disturbance_forecast[:, k])
    torch.testing.assert_close(perturbed.controls, nominal.controls)
    torch.testing.assert_close(perturbed.outputs[:, -1], x)
    torch.testing.assert_close(perturbed.outputs[0], nominal.outputs[0])
    assert not torch.allclose(perturbed.outputs[1], nominal.outputs[1])
    with pytest.raises(ValueError, match=r"input_gain has shape \(4, 2\), expected \(batch, nu\) = \(4, 3\)"):
        rollout(policy, plant, inputs, input_gain=torch.ones(4, 2))


def test_batched_and_stepwise_rollouts_of_the_neural_ssm_agree() -> None:
    from training.config import SysidConfig
    from training.ssm import NeuralSSM

    torch.manual_seed(0)
    config = SysidConfig(latent_size=6, past_window=4, horizon=6, observer_hidden=(8,), input_hidden=(8,),
                         disturbance_hidden=(8,))
    model = NeuralSSM(ny=2, nu=3, nd=1, config=config).eval().requires_grad_(False)
    policy = make_policy(past_window=4, horizon=6, ny=2, nu=3, nd=1)
    inputs = random_inputs(policy, 7)
    gain = torch.full((7, 3), 1.3)
    with torch.no_grad():
        batched = rollout(policy, model, inputs, input_gain=gain)
        stepwise = rollout(policy, model, inputs, input_gain=gain, stepwise=True)
    assert batched.states is None and stepwise.states.shape == (7, 7, 6)
    torch.testing.assert_close(batched.outputs, stepwise.outputs, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(batched.controls, stepwise.controls)


def test_reachable_bounds_setting_must_be_a_boolean() -> None:
    from training.config import ConfigError, PolicyConfig

    with pytest.raises(ConfigError, match="PolicyConfig.reachable_bounds must be true or false, got 'yes'"):
        PolicyConfig(reachable_bounds="yes")  # type: ignore[arg-type]


def test_per_sample_losses_are_each_samples_own_loss_and_average_to_the_total() -> None:
    g = torch.Generator().manual_seed(5)
    inputs = PolicyInputs(past_outputs=20 + torch.rand(4, 3, 1, generator=g), output_lower=torch.full((4, 3, 1), 21.0),
                          output_upper=torch.full((4, 3, 1), 23.0), input_lower=torch.zeros(4, 3, 2),
                          input_upper=torch.ones(4, 3, 2), disturbance_forecast=torch.zeros(4, 3, 1))
    result = Rollout(controls=torch.rand(4, 3, 2, generator=g), outputs=19 + 5 * torch.rand(4, 3, 1, generator=g),
                     states=None)
    options = {"input_min": np.zeros(2), "input_max": np.ones(2), "comfort_margin": 0.3}
    terms = dpc_loss(result, inputs, **options)
    assert terms.per_sample.shape == (4,)
    torch.testing.assert_close(terms.per_sample.mean(), terms.total)
    for i in range(4):
        alone = dpc_loss(Rollout(controls=result.controls[i:i + 1], outputs=result.outputs[i:i + 1], states=None),
                         inputs.select(slice(i, i + 1)), **options)
        torch.testing.assert_close(terms.per_sample[i], alone.total)


def test_log_balance_trains_on_the_mean_log_of_the_per_sample_losses() -> None:
    from training.config import PolicyConfig
    from training.dpc import _training_objective
    from training.losses import LossTerms

    per_sample = torch.tensor([0.09, 99.0])
    zero = torch.tensor(0.0)
    terms = LossTerms(total=per_sample.mean(), energy=zero, input_rate=zero, output_violation=zero,
                      input_violation=zero, per_sample=per_sample)
    assert float(_training_objective(terms, PolicyConfig())) == pytest.approx(49.545)
    balanced = _training_objective(terms, PolicyConfig(sample_balance="log", log_floor=1.0))
    assert float(balanced) == pytest.approx((np.log(1.09) + np.log(100.0)) / 2)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("sample_balance", "median", r"PolicyConfig.sample_balance must be one of \['mean', 'log'\], got 'median'"),
    ("log_floor", 0.0, "PolicyConfig.log_floor must be > 0, got 0.0"),
], ids=["unknown-balance", "zero-floor"])
def test_sample_balance_settings_are_checked(field: str, value: object, message: str) -> None:
    from training.config import ConfigError, PolicyConfig

    with pytest.raises(ConfigError, match=message):
        PolicyConfig(**{field: value})  # type: ignore[arg-type]
