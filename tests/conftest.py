"""Shared, small and fast pytest fixtures (requested by argument). The helpers that test modules import by name
(toy plant, ONNX policies, the app in-process, ...) are in tests/fixtures/; a fixture used by one module only
lives in that module. No test module imports another."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:  # the training fixtures import torch only when a test asks for them (service tests need none)
    from training.data import Dataset
    from training.policy import DPCPolicy, PolicyInputs
    from training.ssm import NeuralSSM


def _toy_dataset(ny: int = 2, steps: int = 600, seed: int = 0) -> Dataset:
    """A random-excitation dataset of ``steps`` rows at 900 s for ``ny`` zones, split in thirds: zone temperatures
    a random walk around 20 degC, u = [T_supply in [20, 70] degC, one flow in [0, 0.2] kg/s per zone], d = [T_amb]."""
    from training.data import Dataset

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


@pytest.fixture(scope="session")
def toy_dataset() -> Callable[..., Dataset]:
    """``toy_dataset(ny=2, steps=600, seed=0)``: the random-excitation toy dataset (see ``_toy_dataset``)."""
    return _toy_dataset


TOY_POLE = 0.95
"""The toy SSM's A = 0.95 I per step."""


def _toy_ssm(ny: int = 2, *, past_window: int = 4, gain: float = 0.5, disturbance_observer_gain: float = 0.1,
             input_min: np.ndarray | None = None,
             input_max: np.ndarray | None = None, model_class: type[NeuralSSM] | None = None) -> NeuralSSM:
    """A NeuralSSM set by hand to a heated toy building, one latent state per zone (latent_size = ny, so the state
    [x, w] has nx = 2 ny), in degC:

        x+ = 0.95 x + s_0 e(s_j) + 0.01 (T_amb - 2) + w,    w+ = w,    y = x + 15 degC,

    s = (u - input_min) / (input_max - input_min) (supply temperature first, then one flow per zone; ``e(s) = s``,
    the radiator flow law at its largest k = e^3), so heating off at 2 degC outside settles at 15 degC and
    full heating adds up to 1 K a step (20 K in steady state); the integrating disturbance w is an unmodelled heat
    of w K a step per zone (B_w = I). Observer gain L = [``gain`` I; ``disturbance_observer_gain`` I]. Input limits
    default to the toy dataset's; ``model_class`` a subclass of NeuralSSM to build."""
    import torch

    from training.config import SysidConfig
    from training.ssm import NeuralSSM

    lo = np.array([20.0] + [0.0] * ny) if input_min is None else np.asarray(input_min, dtype=float)
    hi = np.array([70.0] + [0.2] * ny) if input_max is None else np.asarray(input_max, dtype=float)
    config = SysidConfig(latent_size=ny, past_window=past_window, horizon=4, input_hidden=(), disturbance_hidden=(),
                         input_products=True)
    model = (model_class or NeuralSSM)(ny=ny, nu=ny + 1, nd=1, config=config)
    model.set_normalization(y_mean=np.full(ny, 20.0), y_scale=np.ones(ny), u_mean=lo, u_scale=hi - lo,
                            d_mean=np.array([2.0]), d_scale=np.array([5.0]))
    share = (TOY_POLE - config.lambda_min) / (config.lambda_max - config.lambda_min)
    with torch.no_grad():
        model.transition.skew.zero_()  # Q = I: A = diag(s)
        model.transition.logit.fill_(float(np.log(share / (1.0 - share))))
        model.log_radiator_k.fill_(3.0)  # e(s) = s (1 - exp(-20 / s)) / (1 - exp(-20)): s in float32 for s <= 1
        model.input_map.linear.weight.copy_(torch.eye(ny))
        model.disturbance_map[0].weight.fill_(0.05)  # per 5 K of ambient temperature
        model.output_map.weight.copy_(torch.eye(ny))
        model.output_map.bias.fill_(-5.0)
        model.disturbance_gain.copy_(torch.eye(ny))
        model.observer_gain.copy_(torch.cat([gain * torch.eye(ny), disturbance_observer_gain * torch.eye(ny)]))
    return model


@pytest.fixture(scope="session")
def toy_ssm() -> Callable[..., NeuralSSM]:
    """``toy_ssm(ny=2, *, past_window=4, gain=0.5, disturbance_observer_gain=0.1, input_min=None,
    input_max=None, model_class=NeuralSSM)``: the hand-set heated toy building as a NeuralSSM
    (see ``_toy_ssm``)."""
    return _toy_ssm


def _make_policy(*, state_size: int | None = None, horizon: int = 6, ny: int = 2, nu: int = 3, nd: int = 1,
                 hidden: tuple[int, ...] = (16, 16), seed: int = 0) -> DPCPolicy:
    """A fresh policy whose state's zone temperatures are ``20 degC + state[:ny]`` (output map I, bias 20), states
    standardised with centre 0 and scale 2, zones with 20 degC and 2 K, inputs on [0, 1..2]."""
    import torch

    from training.policy import DPCPolicy, FeatureScaling

    nx = ny if state_size is None else state_size
    torch.manual_seed(seed)
    scaling = FeatureScaling(state_center=np.zeros(nx), state_scale=np.full(nx, 2.0), output_map=np.eye(ny, nx),
                             output_bias=np.full(ny, 20.0), output_center=np.full(ny, 20.0),
                             output_scale=np.full(ny, 2.0), disturbance_center=np.zeros(nd),
                             disturbance_scale=np.full(nd, 5.0), input_min=np.zeros(nu),
                             input_max=np.linspace(1.0, 2.0, nu))
    return DPCPolicy(state_size=nx, horizon=horizon, ny=ny, nu=nu, nd=nd, scaling=scaling, hidden=hidden)


@pytest.fixture(scope="session")
def make_policy() -> Callable[..., DPCPolicy]:
    """``make_policy(*, state_size=ny, horizon=6, ny=2, nu=3, nd=1, hidden=(16, 16), seed=0)``."""
    return _make_policy


def _random_inputs(policy: DPCPolicy, batch: int, seed: int = 0) -> PolicyInputs:
    """``batch`` random policy inputs: states whose zones are about 20 +- 3 degC (for ``make_policy``), comfort
    bands of 1..4 K from 18..22 degC, input bounds inside [0, 1] with lower < upper."""
    import torch

    from training.policy import PolicyInputs

    g = torch.Generator().manual_seed(seed)
    n, ny, nu, nd = policy.horizon, policy.ny, policy.nu, policy.nd
    lower = 18 + 4 * torch.rand(batch, n, ny, generator=g)
    u_lower = 0.3 * torch.rand(batch, n, nu, generator=g)
    return PolicyInputs(
        state=3 * torch.randn(batch, policy.state_size, generator=g),
        output_lower=lower, output_upper=lower + 1 + 3 * torch.rand(batch, n, ny, generator=g),
        input_lower=u_lower, input_upper=u_lower + 0.1 + 0.6 * torch.rand(batch, n, nu, generator=g),
        disturbance_forecast=5 * torch.randn(batch, n, nd, generator=g),
    )


@pytest.fixture(scope="session")
def random_inputs() -> Callable[..., PolicyInputs]:
    """``random_inputs(policy, batch, seed=0)``: random PolicyInputs of the policy's shapes (see ``_random_inputs``)."""
    return _random_inputs


def _random_ssm(dataset: Dataset, *, past_window: int = 4, latent_size: int = 5, seed: int = 0, gain: float = 0.3,
                input_hidden: tuple[int, ...] = (8,), lambda_max: float = 0.99) -> NeuralSSM:
    """An untrained NeuralSSM for ``dataset`` (more latent states than zones, an MLP and the radiator products in
    f_u, a random observer gain (nx, ny) of about ``gain`` for the state [x, w], nx = latent_size + ny),
    normalised on its train split as identification does."""
    import torch

    from training.config import SysidConfig
    from training.ssm import NeuralSSM
    from training.sysid import fit_normalization

    torch.manual_seed(seed)
    config = SysidConfig(latent_size=latent_size, past_window=past_window, horizon=4, input_hidden=input_hidden,
                         lambda_max=lambda_max)
    model = NeuralSSM(ny=dataset.ny, nu=dataset.nu, nd=dataset.nd, config=config)
    fit_normalization(model, dataset)
    with torch.no_grad():
        model.observer_gain.copy_(gain * torch.randn(model.nx, dataset.ny))
    return model


@pytest.fixture(scope="session")
def random_ssm() -> Callable[..., NeuralSSM]:
    """``random_ssm(dataset, *, past_window=4, latent_size=5, seed=0, gain=0.3, input_hidden=(8,),
    lambda_max=0.99)``: an untrained, normalised NeuralSSM with latent_size > ny (see ``_random_ssm``)."""
    return _random_ssm
