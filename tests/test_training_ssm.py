"""The neural SSM (training/ssm.py): stability by construction, rollout semantics, linear oracle, gradients."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from training import ssm as ssm_module
from training.config import ConfigError, SysidConfig
from training.ssm import NeuralSSM

SMALL = SysidConfig(latent_size=6, past_window=4, horizon=5, input_hidden=(8,),
                    disturbance_hidden=(8,))


def test_public_surface() -> None:
    assert sorted(ssm_module.__all__) == ["InputMap", "NeuralSSM", "ObserverKernels", "Rollout", "mlp", "window_sum"]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("seed", range(5))
def test_eigenvalues_stay_in_band_for_random_parameters(seed: int, dtype) -> None:
    config = SysidConfig(latent_size=12, lambda_min=0.3, lambda_max=0.97)
    torch.manual_seed(seed)
    model = NeuralSSM(ny=3, nu=2, nd=1, config=config).to(dtype)
    with torch.no_grad():
        for p in model.transition.parameters():
            p.copy_(torch.randn_like(p) * 10.0)  # far from the initialisation
    tol = 1e-12 if dtype == torch.float64 else 3e-5  # float32 rounding of the orthogonal factor
    radius = model.spectral_radius()
    eig = model.eigenvalues()
    assert 0.3 - tol <= radius <= 0.97 + tol
    np.testing.assert_allclose(eig.imag, 0.0, atol=tol)  # every eigenvalue is real and inside the band
    assert eig.real.min() >= 0.3 - tol and eig.real.max() <= 0.97 + tol


def test_forward_is_observe_then_steps_then_output() -> None:
    torch.manual_seed(0)
    model = NeuralSSM(ny=2, nu=3, nd=2, config=SMALL).double()
    model.set_normalization(y_mean=np.array([20.0, 21.0]), y_scale=np.array([2.0, 2.0]),
                            u_mean=np.array([40.0, 0.05, 0.05]), u_scale=np.array([10.0, 0.03, 0.03]),
                            d_mean=np.array([3.0, 100.0]), d_scale=np.array([5.0, 200.0]))
    f64 = torch.float64
    past = (20 + torch.randn(3, 4, 2, dtype=f64), 40 + torch.randn(3, 4, 3, dtype=f64), torch.randn(3, 4, 2, dtype=f64))
    u, d = 40 + torch.randn(3, 5, 3, dtype=f64), torch.randn(3, 5, 2, dtype=f64)
    y = model(*past, u, d)
    x = model.observe(*past)
    manual = []
    for k in range(5):
        x = model.step(x, u[:, k], d[:, k])
        manual.append(model.output(x))
    torch.testing.assert_close(y, torch.stack(manual, dim=1))
    rollout = model.rollout(*past, u, d)
    torch.testing.assert_close(rollout.y_now, model.output(model.observe(*past)))
    assert rollout.x.shape == (3, 6, 8)  # [x, w]: 6 latent states and 2 integrating disturbances


def _filtered(model: NeuralSSM, y_past, u_past, d_past):
    """The observer written out step by step: from the steady state of the window's mean drive, predict with the
    model, correct with the gain L by each measured output."""
    a = model.transition_matrix()
    drive = model.input_contribution(u_past) + model.disturbance_contribution(d_past)
    x = torch.linalg.solve(torch.eye(model.latent_size, dtype=a.dtype) - a, drive.mean(1).T).T
    state = torch.cat([x, torch.zeros(len(x), model.ny, dtype=x.dtype)], dim=1)  # no integrating disturbance yet
    for j in range(y_past.shape[1]):
        prior = model.step(state, u_past[:, j], d_past[:, j])
        state = prior + ((y_past[:, j] - model.output(prior)) / model.y_scale) @ model.observer_gain.T
    return state


def test_observer_kernels_are_the_filter_written_out() -> None:
    torch.manual_seed(3)
    model = NeuralSSM(ny=2, nu=3, nd=2, config=SMALL).double()
    with torch.no_grad():
        model.observer_gain.copy_(0.3 * torch.randn(8, 2))
    f64 = torch.float64
    past = (20 + torch.randn(5, 4, 2, dtype=f64), torch.rand(5, 4, 3, dtype=f64), torch.randn(5, 4, 2, dtype=f64))
    torch.testing.assert_close(model.observe(*past), _filtered(model, *past), rtol=1e-10, atol=1e-10)


def test_observer_with_past_inputs_gives_the_exact_state_of_a_noiseless_plant() -> None:
    """The plant is the model itself, started anywhere, driven by random inputs and disturbances: the outputs
    alone cannot tell its state, the window of inputs and disturbances through the model's dynamics does (the
    start error decays as F^P, here below 0.8^200)."""
    config = SysidConfig(latent_size=4, past_window=200, horizon=4, input_hidden=(), lambda_min=0.3,
                         lambda_max=0.8, input_products=False)
    torch.manual_seed(4)
    model = NeuralSSM(ny=2, nu=2, nd=1, config=config).double()
    f64 = torch.float64
    u_past, d_past = torch.rand(3, 200, 2, dtype=f64), torch.randn(3, 200, 1, dtype=f64)
    x = torch.cat([5.0 * torch.randn(3, 4, dtype=f64), torch.zeros(3, 2, dtype=f64)], dim=1)
    outputs = []
    with torch.no_grad():
        for j in range(200):
            x = model.step(x, u_past[:, j], d_past[:, j])
            outputs.append(model.output(x))
        y_past = torch.stack(outputs, dim=1)
        torch.testing.assert_close(model.observe(y_past, u_past, d_past), x, rtol=0, atol=1e-9)
        with torch.no_grad():
            model.observer_gain.fill_(0.0)  # gain or no gain: the model's own outputs need no correction
        torch.testing.assert_close(model.observe(y_past, u_past, d_past), x, rtol=0, atol=1e-9)


def test_linear_model_matches_exact_linear_system() -> None:
    """With linear maps the model is x+ = A x + B_w w + B u + E d (centred), w+ = w, y = C x + c: compare to the
    closed form."""
    config = SysidConfig(latent_size=3, past_window=2, horizon=6, input_hidden=(),
                         disturbance_hidden=(), lambda_min=0.1, lambda_max=0.95, input_products=False)
    torch.manual_seed(1)
    model = NeuralSSM(ny=2, nu=1, nd=1, config=config).double()
    with torch.no_grad():
        model.disturbance_map[0].bias.fill_(0.7)  # a constant drive cancels: contributions are centred
        model.observer_gain.normal_()  # so that the window gives the integrating disturbance a value
    a = model.transition_matrix().detach().numpy()
    b, e = model.input_map.linear.weight.detach().numpy(), model.disturbance_map[0].weight.detach().numpy()
    c, c0 = model.output_map.weight.detach().numpy(), model.output_map.bias.detach().numpy()
    b_w = model.disturbance_gain.detach().numpy()
    past = (torch.randn(1, 2, 2, dtype=torch.float64), torch.randn(1, 2, 1, dtype=torch.float64),
            torch.randn(1, 2, 1, dtype=torch.float64))
    u, d = torch.randn(1, 6, 1, dtype=torch.float64), torch.randn(1, 6, 1, dtype=torch.float64)
    state = model.observe(*past).detach().numpy()[0]
    x0, w = state[:3], state[3:]
    assert np.abs(w).max() > 0
    expected = []
    for k in range(6):  # x_{k+1} = A^{k+1} x0 + sum_j A^{k-j} (B_w w + B u_j + E d_j)
        x = np.linalg.matrix_power(a, k + 1) @ x0
        for j in range(k + 1):
            x = x + np.linalg.matrix_power(a, k - j) @ (b_w @ w + b @ u[0, j].numpy() + e @ d[0, j].numpy())
        expected.append(c @ x + c0)
    np.testing.assert_allclose(model(*past, u, d).detach().numpy()[0], np.array(expected), rtol=1e-10)


def test_gradcheck_of_float64_rollout() -> None:
    torch.manual_seed(2)
    model = NeuralSSM(ny=2, nu=2, nd=1, config=SMALL).double()
    y_past = torch.randn(2, 4, 2, dtype=torch.float64)
    d_past = torch.randn(2, 4, 1, dtype=torch.float64)
    d = torch.randn(2, 5, 1, dtype=torch.float64)
    u_past = torch.rand(2, 4, 2, dtype=torch.float64, requires_grad=True)
    u = torch.randn(2, 5, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda up, uu: model(y_past, up, d_past, uu, d), (u_past, u))


def test_rollout_length_follows_inputs_not_config() -> None:
    model = NeuralSSM(ny=2, nu=2, nd=1, config=SMALL)
    past = (torch.zeros(1, 4, 2), torch.zeros(1, 4, 2), torch.zeros(1, 4, 1))
    assert model(*past, torch.zeros(1, 9, 2), torch.zeros(1, 9, 1)).shape == (1, 9, 2)


_PAST = (torch.zeros(1, 4, 2), torch.zeros(1, 4, 2), torch.zeros(1, 4, 1))


@pytest.mark.parametrize(("args", "message"), [
    ((torch.zeros(1, 3, 2), *_PAST[1:], torch.zeros(1, 5, 2), torch.zeros(1, 5, 1)),
     r"y_past must have shape \(B, 4, 2\)"),
    ((_PAST[0], torch.zeros(1, 4, 3), _PAST[2], torch.zeros(1, 5, 2), torch.zeros(1, 5, 1)),
     r"u_past must have shape \(B, 4, 2\)"),
    ((*_PAST[:2], torch.zeros(1, 5, 1), torch.zeros(1, 5, 2), torch.zeros(1, 5, 1)),
     r"d_past must have shape \(B, 4, 1\)"),
    ((*_PAST, torch.zeros(1, 5, 3), torch.zeros(1, 5, 1)), r"u must have shape \(B, 5, 2\)"),
    ((*_PAST, torch.zeros(1, 5, 2), torch.zeros(1, 4, 1)), r"d must have shape \(B, 5, 1\)"),
], ids=["window", "past-inputs", "past-disturbances", "inputs", "disturbance-length"])
def test_shape_errors_name_the_tensor(args, message: str) -> None:
    model = NeuralSSM(ny=2, nu=2, nd=1, config=SMALL)
    with pytest.raises(ValueError, match=message):
        model(*args)


def test_normalisation_is_validated() -> None:
    model = NeuralSSM(ny=2, nu=2, nd=1, config=SMALL)
    good = {"y_mean": np.zeros(2), "y_scale": np.ones(2), "u_mean": np.zeros(2), "u_scale": np.ones(2),
            "d_mean": np.zeros(1), "d_scale": np.ones(1)}
    with pytest.raises(ValueError, match=r"normalisation u_scale must be > 0, got \[1.0, 0.0\]"):
        model.set_normalization(**good | {"u_scale": np.array([1.0, 0.0])})
    with pytest.raises(ValueError, match=r"normalisation d_mean must have shape \(1,\), got \(2,\)"):
        model.set_normalization(**good | {"d_mean": np.zeros(2)})


def test_default_observer_is_a_gain_not_a_network() -> None:
    """The observer's only parameters are its gain L (nx, ny): the paper's MLP observer (about 20k of its 25k
    parameters) is replaced by the model's own dynamics over the window, and f_u and f_d are linear by default."""
    model = NeuralSSM(ny=6, nu=7, nd=4, config=SysidConfig())
    assert tuple(model.observer_gain.shape) == (30, 6) and tuple(model.disturbance_gain.shape) == (24, 6)
    assert model.past_window == 192 and model.horizon == 192
    assert SysidConfig().input_hidden == () and SysidConfig().disturbance_hidden == ()
    assert 1_000 <= model.parameter_count() <= 2_000


@pytest.mark.parametrize(("field", "value", "message"), [
    ("lambda_max", 1.0, "0 <= lambda_min < lambda_max < 1"),
    ("horizon", 0, "SysidConfig.horizon must be an integer >= 1, got 0"),
    ("input_hidden", [8], "SysidConfig.input_hidden must be a tuple of integers (a list in JSON), got [8]"),
    ("learning_rate", "0.01", "SysidConfig.learning_rate must be a finite number, got '0.01'"),
    ("contribution_bound", True, "SysidConfig.contribution_bound must be a finite number, got True"),
    ("lambda_max", float("inf"), "SysidConfig.lambda_max must be a finite number, got inf"),
], ids=["unstable-band", "horizon", "hidden-list", "rate-text", "bound-bool", "lambda-inf"])
def test_config_errors(field: str, value, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        SysidConfig(**{field: value})
    assert message in str(info.value)


def test_radiator_products_follow_the_effectiveness_flow_law() -> None:
    """s_0 * e(s_j), e(s) = s (1 - exp(-k / s)) / (1 - exp(-k)): zero without flow or supply, one at the maximum,
    concave and increasing in the flow; f_u sees only the nu - 1 products."""
    model = NeuralSSM(ny=2, nu=3, nd=1, config=SMALL).double()  # k starts at 0.5
    flows = torch.tensor([0.0, 0.1, 0.25, 0.5, 0.75, 1.0], dtype=torch.float64)
    u = torch.stack([torch.ones_like(flows), flows, flows], dim=-1)  # scale 1, mean 0: s = u
    features = model.input_features(u).detach()
    assert features.shape == (6, 2)
    # e(s) = s (1 - exp(-k / s)) / (1 - exp(-k)), worked out by hand for k = 0.5
    expected = torch.tensor([0.0, 0.25244, 0.54939, 0.80327, 0.92749, 1.0], dtype=torch.float64)
    torch.testing.assert_close(features[:, 0], expected, atol=5e-5, rtol=0)
    assert features[0, 0] == 0.0 and features[-1, 0] == pytest.approx(1.0)
    assert torch.all(features[1:, 0] > flows[1:] - 1e-12) and torch.all(torch.diff(features[:, 0]) > 0)
    no_supply = model.input_features(torch.stack([torch.zeros_like(flows), flows, flows], dim=-1)).detach()
    assert torch.all(no_supply == 0)
    assert model.log_radiator_k.requires_grad and model.log_radiator_k.shape == (2,)
    at_rest = torch.tensor([[1.0, 0.0, 1e-7]], dtype=torch.float64, requires_grad=True)  # no flow, a trickle
    model.input_features(at_rest).sum().backward()
    assert torch.isfinite(at_rest.grad).all() and torch.isfinite(model.log_radiator_k.grad).all()
    plain = NeuralSSM(ny=2, nu=3, nd=1, config=dataclasses.replace(SMALL, input_products=False))
    assert plain.log_radiator_k is None and plain.input_features(u.float()).shape == (6, 3)
    assert plain.radiator_constants() is None
    torch.testing.assert_close(model.radiator_constants(), torch.full((2,), 0.5, dtype=torch.float64))



def test_config_takes_numpy_scalars_and_stores_plain_numbers() -> None:
    """numpy scalars (from an array of settings, a sweep script) are numbers; the config keeps them as int and
    float, so that it stays JSON-ready."""
    import json

    config = SysidConfig(epochs=np.int64(5), learning_rate=np.float32(1e-3),
                         input_hidden=tuple(np.array([64, 64])))
    assert (type(config.epochs), type(config.learning_rate), config.input_hidden) == (int, float, (64, 64))
    assert json.loads(json.dumps(config.to_dict()))["epochs"] == 5


def test_a_number_beyond_float_range_is_refused_by_name() -> None:
    from training.config import config_from_mapping

    with pytest.raises(ConfigError, match=r"SysidConfig.learning_rate must be a finite number, got 1000"):
        config_from_mapping(SysidConfig, {"learning_rate": 10**400})
