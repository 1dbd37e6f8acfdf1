"""Oracle: DPC trained by ``training.dpc.train_policy`` through a linear plant against the exact optimum.

The plant is a NeuralSSM set by hand to one zone with a heater (no MLPs, no radiator products, so the model is
linear), and the policy is trained on it with the project's code path (D_ctrl samples, rollout, ``dpc_loss``,
Adam, dev selection) with the paper's squared-input energy term. The comfort band of every sample is one set-point
(the band 1 mK wide, no back-off), so the comfort term is a quadratic tracking penalty: with the input rate and the
energy term the loss of each sample is a convex quadratic in its inputs over the box of its input bounds (the
heater cannot cool), a box-constrained finite-horizon LQR problem. Its exact optimum per test sample, computed
here in numpy from the plant's constants and the loss's formula (L-BFGS-B, checked against the KKT conditions and
against ``dpc_loss`` itself), is the oracle: the trained policy's cost and first move must be close to it, and an
untrained policy's are not.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from training.config import PolicyConfig, SysidConfig
from training.data import Dataset
from training.dpc import PolicyTrainingResult, build_policy, policy_loss, train_policy
from training.losses import dpc_loss
from training.policy import PolicyInputs
from training.rollout import Rollout
from training.sampling import ControlSampler
from training.ssm import NeuralSSM

POLE = 0.9
"""x+ = 0.9 x per 15-min step: a time constant of 2.4 h."""
HEAT = 1.0
"""K per step at full heating (10 K in steady state)."""
AMBIENT = 0.05
"""K per step per standard deviation (5 K) of the ambient temperature from its mean (0 degC)."""
HEATING_OFF = 15.0
"""Zone temperature with the heating off at the mean ambient temperature, degC."""
HEATER_KW = 4.0
"""The heater's range, [0, 4] kW."""
P, N = 8, 8
"""The observer's window and the control horizon, steps."""

CONFIG = PolicyConfig(horizon=N, hidden=(64, 64), updates=800, batch_size=256, learning_rate=3e-3, eval_every=100,
                      dev_size=256, test_size=256, energy="input", comfort_margin=0.0, closed_loop_share=0.0,
                      occupied_width=(0.001, 0.001), unoccupied_lower=(30.0, 30.0), unoccupied_width=(0.001, 0.001),
                      anchor_range=(-3.0, 3.0), full_input_range_share=1.0)
"""One set-point per sample and zone (every band [r, r + 1 mK], r in ``occupied_lower``: an unoccupied lower bound
above the occupied one is capped at it), the zone starting within 3 K of it, the heater's whole range allowed."""
COST_GAP = 0.03
"""Largest accepted excess of the policy's mean cost over the optimal mean cost on the test samples, a share."""
FIRST_MOVE = 0.03
"""Largest accepted mean |u_0 - u_0*| of the policy's first move, a share of the heater's range."""


def _linear_plant() -> NeuralSSM:
    """``x+ = POLE x + HEAT s + AMBIENT (T_amb / 5 K) + w``, ``w+ = w``, ``T = x + HEATING_OFF``, with
    ``s = u / HEATER_KW`` the heater's share; observer gain L = [0.5; 0.1]."""
    config = SysidConfig(latent_size=1, past_window=P, horizon=N, input_hidden=(), disturbance_hidden=(),
                         input_products=False)
    model = NeuralSSM(ny=1, nu=1, nd=1, config=config)
    model.set_normalization(y_mean=np.array([20.0]), y_scale=np.ones(1), u_mean=np.zeros(1),
                            u_scale=np.array([HEATER_KW]), d_mean=np.zeros(1), d_scale=np.array([5.0]))
    share = (POLE - config.lambda_min) / (config.lambda_max - config.lambda_min)
    with torch.no_grad():
        model.transition.skew.zero_()
        model.transition.logit.fill_(float(np.log(share / (1.0 - share))))
        model.input_map.linear.weight.fill_(HEAT)
        model.disturbance_map[0].weight.fill_(AMBIENT)
        model.output_map.weight.fill_(1.0)
        model.output_map.bias.fill_(HEATING_OFF - 20.0)
        model.disturbance_gain.fill_(1.0)
        model.observer_gain.copy_(torch.tensor([[0.5], [0.1]]))
    return model


def _plant_dataset(steps: int = 600, seed: int = 0) -> Dataset:
    """The plant's own response to a random heater held for 2 h at a time, with a daily ambient cycle and 0.02 K of
    sensor noise; split in thirds."""
    rng = np.random.default_rng(seed)
    times = (np.datetime64("2026-01-01T00:00:00") + np.arange(steps) * np.timedelta64(900, "s")).astype(
        "datetime64[s]")
    ambient = 2 + 5 * np.sin(2 * np.pi * np.arange(steps) / 96) + rng.normal(0, 0.5, steps)
    heater = np.repeat(rng.uniform(0, HEATER_KW, steps // 8 + 1), 8)[:steps]
    x = np.zeros(steps)
    for t in range(steps - 1):
        x[t + 1] = POLE * x[t] + HEAT * heater[t] / HEATER_KW + AMBIENT * ambient[t] / 5.0
    third = steps // 3
    return Dataset(times=times, y=(x + HEATING_OFF + rng.normal(0, 0.02, steps))[:, None], u=heater[:, None],
                   d=ambient[:, None], output_names=("zone",), output_units=("degC",), input_names=("heater",),
                   input_units=("kW",), disturbance_names=("ambient_temperature",), disturbance_units=("degC",),
                   input_min=np.zeros(1), input_max=np.array([HEATER_KW]), sampling_time_s=900.0,
                   split={"train": (0, third), "dev": (third, 2 * third), "test": (2 * third, steps)})


_AHEAD = np.array([[POLE ** (k - j) if j <= k else 0.0 for j in range(N)] for k in range(N)])
"""(N, N): x_{k+1} = POLE^(k+1) x_0 + sum_{j <= k} _AHEAD[k, j] (drive of step j)."""


class _Problem(NamedTuple):
    """The loss of every test sample as a function of the heater shares s (B, N): zone temperatures
    ``free + s @ (HEAT _AHEAD)^T`` at t+1..t+N against the tightened bounds ``low``, ``high`` (B, N), degC."""

    free: np.ndarray
    low: np.ndarray
    high: np.ndarray
    s_min: np.ndarray
    s_max: np.ndarray


def _problem(inputs: PolicyInputs) -> _Problem:
    x0, w = (inputs.state[:, i:i + 1].double().numpy() for i in (0, 1))
    drive = w + AMBIENT * inputs.disturbance_forecast[..., 0].double().numpy() / 5.0
    free = POLE ** np.arange(1, N + 1) * x0 + drive @ _AHEAD.T + HEATING_OFF
    lower, upper = (t[..., 0].double().numpy() for t in (inputs.output_lower, inputs.output_upper))
    margin = np.clip((upper - lower) / 3.0, 0.0, CONFIG.comfort_margin)
    s_min, s_max = (t[..., 0].double().numpy() / HEATER_KW for t in (inputs.input_lower, inputs.input_upper))
    return _Problem(free, lower + margin, upper - margin, s_min, s_max)


def _loss(s: np.ndarray, problem: _Problem) -> tuple[np.ndarray, np.ndarray]:
    """The DPC loss of each sample (B,) (docs/training.md, the loss table; no input violation inside the box) and
    its gradient (B, N) in s."""
    c = CONFIG
    y = problem.free + s @ (HEAT * _AHEAD).T
    below, above = np.maximum(problem.low - y, 0.0), np.maximum(y - problem.high, 0.0)
    change = np.diff(s, axis=1)
    cost = (c.energy_weight * (s ** 2).mean(axis=1) + c.rate_weight * (change ** 2).sum(axis=1) / (N - 1)
            + c.output_weight * (below ** 2 + above ** 2).mean(axis=1))
    rate = np.zeros_like(s)
    rate[:, 1:] += 2 * change
    rate[:, :-1] -= 2 * change
    gradient = (c.energy_weight * 2 * s / N + c.rate_weight * rate / (N - 1)
                + c.output_weight * 2 * (above - below) @ (HEAT * _AHEAD) / N)
    return cost, gradient


def _optimum(inputs: PolicyInputs) -> tuple[np.ndarray, np.ndarray, float]:
    """The optimal heater trajectories (B, N) kW, their losses (B,) and the largest projected gradient (0 at the
    optimum of a convex problem). The samples are independent, so one L-BFGS-B run minimises their sum."""
    problem = _problem(inputs)
    shape = problem.free.shape

    def total(flat: np.ndarray) -> tuple[float, np.ndarray]:
        cost, gradient = _loss(flat.reshape(shape), problem)
        return float(cost.sum()), gradient.ravel()

    start = np.clip(0.5, problem.s_min, problem.s_max).ravel()
    found = minimize(total, start, jac=True, method="L-BFGS-B",
                     bounds=list(zip(problem.s_min.ravel(), problem.s_max.ravel(), strict=True)),
                     options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 20_000, "maxcor": 30})
    s = found.x.reshape(shape)
    cost, gradient = _loss(s, problem)
    at_lower, at_upper = s <= problem.s_min + 1e-12, s >= problem.s_max - 1e-12
    projected = np.where(at_lower & (gradient > 0) | at_upper & (gradient < 0), 0.0, gradient)
    return s * HEATER_KW, cost, float(np.abs(projected).max())


class Trained(NamedTuple):
    model: NeuralSSM
    data: Dataset
    result: PolicyTrainingResult
    optimal_controls: np.ndarray
    """(B, N) kW."""
    optimal_cost: np.ndarray
    """(B,)."""
    projected_gradient: float


@pytest.fixture(scope="module")
def trained() -> Trained:
    torch.manual_seed(0)
    model, data = _linear_plant(), _plant_dataset()
    result = train_policy(model, data, config=CONFIG, progress=False)
    return Trained(model, data, result, *_optimum(result.test_inputs))


def _cost_and_first_move(policy: torch.nn.Module, trained: Trained) -> tuple[np.ndarray, np.ndarray]:
    """The policy's loss per test sample (``dpc_loss``, as training measures it) and its first moves (B,) kW."""
    with torch.no_grad():
        terms, result = policy_loss(policy, trained.model, trained.result.test_inputs, dataset=trained.data,
                                    config=CONFIG)
    return terms.per_sample.double().numpy(), result.controls[:, 0, 0].double().numpy()


def test_the_oracle_is_the_optimum_of_the_projects_loss(trained: Trained) -> None:
    """The numpy problem is the project's: ``dpc_loss`` of the model's rollout under the optimal inputs gives the
    same costs; the optimum satisfies the KKT conditions, and no policy's cost is below it."""
    inputs = trained.result.test_inputs
    controls = torch.as_tensor(trained.optimal_controls[..., None], dtype=torch.float32)
    with torch.no_grad():
        simulated = trained.model.simulate(inputs.state, controls, inputs.disturbance_forecast)
        terms = dpc_loss(Rollout(controls=controls, outputs=simulated.y, now=simulated.y_now, states=simulated.x),
                         inputs, input_min=trained.data.input_min, input_max=trained.data.input_max,
                         energy=CONFIG.energy, energy_weight=CONFIG.energy_weight, rate_weight=CONFIG.rate_weight,
                         output_weight=CONFIG.output_weight, input_weight=CONFIG.input_weight,
                         comfort_margin=CONFIG.comfort_margin)
    np.testing.assert_allclose(terms.per_sample.double().numpy(), trained.optimal_cost, rtol=1e-4, atol=1e-6)
    assert trained.projected_gradient < 1e-5
    policy_cost, _ = _cost_and_first_move(trained.result.policy, trained)
    assert np.all(policy_cost >= trained.optimal_cost * (1 - 1e-4) - 1e-6)
    at_bounds = (trained.optimal_controls < 1e-6) | (trained.optimal_controls > HEATER_KW - 1e-6)
    assert 0.1 < at_bounds.mean() < 0.9  # the box matters, and it is not the whole answer


def test_dpc_cost_is_within_a_few_percent_of_the_optimum(trained: Trained) -> None:
    cost, _ = _cost_and_first_move(trained.result.policy, trained)
    assert cost.mean() <= (1 + COST_GAP) * trained.optimal_cost.mean()


def test_dpc_first_move_is_close_to_the_optimal_first_move(trained: Trained) -> None:
    _, first = _cost_and_first_move(trained.result.policy, trained)
    assert np.abs(first - trained.optimal_controls[:, 0]).mean() <= FIRST_MOVE * HEATER_KW


def test_an_untrained_policy_misses_both_bounds(trained: Trained) -> None:
    """The bounds are tight enough to tell: the policy train_policy starts from (same seed, same scaling) is far
    from the optimum."""
    torch.manual_seed(CONFIG.seed)
    sampler = ControlSampler(trained.data, observer=trained.result.observer, horizon=N, config=CONFIG)
    untrained = build_policy(trained.data, sampler=sampler, config=CONFIG).eval()
    cost, first = _cost_and_first_move(untrained, trained)
    assert cost.mean() > (1 + 10 * COST_GAP) * trained.optimal_cost.mean()
    assert np.abs(first - trained.optimal_controls[:, 0]).mean() > 5 * FIRST_MOVE * HEATER_KW
