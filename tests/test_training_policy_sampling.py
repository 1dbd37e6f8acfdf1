"""D_ctrl sampling and the state observer it draws its states from: windows stay in their split, states are the
observer's of the dataset's windows moved into the anchor range, bounds are ordered and inside their ranges, seeded;
the observer's shift and noise maps are exact, and its gain corrects an unmodelled heat input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from training.config import ConfigError, PolicyConfig, SysidConfig, config_from_mapping
from training.data import window_starts
from training.observer import StateObserver
from training.sampling import SCHEDULES, ControlSampler, occupied_mask
from training.ssm import NeuralSSM

P = 4
QUIET = PolicyConfig(horizon=8, past_noise=0.0)


@pytest.fixture
def indexed_dataset(toy_dataset):
    """The toy dataset with y[t] = t and d[t] = -t, so a sample tells which rows it came from."""
    data = toy_dataset(ny=2, steps=600)
    rows = np.arange(len(data), dtype=float)
    return dataclasses.replace(data, y=np.column_stack([rows, rows]), d=-rows[:, None])


def _window(data, t: np.ndarray) -> tuple[torch.Tensor, ...]:
    """The contract's past window now at rows ``t``: outputs of rows t-P+1..t, inputs and disturbances of the
    steps before them (rows t-P..t-1)."""
    rows = t[:, None] + np.arange(-P + 1, 1)[None, :]
    return tuple(torch.as_tensor(a, dtype=torch.float32) for a in (data.y[rows], data.u[rows - 1], data.d[rows - 1]))


@pytest.mark.parametrize("split", ["train", "dev", "test"])
def test_states_are_the_observers_of_windows_inside_their_split(indexed_dataset, random_ssm, split: str) -> None:
    """A sample's forecast names its row t (d = -t); its state [x, w] is the observer's state of the dataset's
    window at t, its latent part x moved along the model's steady state (5 latent states > ny = 2: another row's
    state is not such a move) and its integrating disturbance w randomised by white noise of w's spread over the
    train split."""
    data = indexed_dataset
    observer = StateObserver(random_ssm(data, past_window=P))
    sampler = ControlSampler(data, observer=observer, horizon=8, config=QUIET)
    batch = sampler.sample(split, 200, rng=np.random.default_rng(0))
    start, stop = data.split[split]
    t = np.rint(-batch.disturbance_forecast[:, 0, 0].numpy()).astype(np.int64)
    assert t.min() - P >= start and t.max() + 8 < stop  # row t-P holds the first past input; y at t+8 is in
    np.testing.assert_array_equal(batch.disturbance_forecast[..., 0].numpy(), -(t[:, None] + np.arange(8)))
    with torch.no_grad():
        clean = observer(*_window(data, t))
        torch.testing.assert_close(sampler.observed(t, np.random.default_rng(0)), clean)  # past_noise 0
        moved = observer.shift_outputs(clean, observer.output(batch.state) - observer.output(clean))
        latent = observer.model.latent_size
        torch.testing.assert_close(batch.state[:, :latent], moved[:, :latent], atol=2e-3, rtol=1e-5)
        torch.testing.assert_close(moved[:, latent:], clean[:, latent:])  # the shift leaves w as it was
        elsewhere = observer(*_window(data, t + 1))
        moved_elsewhere = observer.shift_outputs(elsewhere, observer.output(batch.state) - observer.output(elsewhere))
        train_t = window_starts(data, "train", past_window=P, horizon=8)
        spread = observer(*_window(data, train_t))[:, latent:].std(dim=0)
    assert (batch.state[:, :latent] - moved_elsewhere[:, :latent]).abs().max() > 0.1
    extra = (batch.state[:, latent:] - clean[:, latent:]).numpy()  # (200, ny), zero mean, w's train spread
    assert float(spread.min()) > 0.1
    np.testing.assert_allclose(extra.std(axis=0), spread.numpy(), rtol=0.2)  # 200 draws: ~5 % error of a std


def test_past_output_noise_enters_the_state_as_observed_noisy_outputs(toy_dataset, random_ssm) -> None:
    """White noise of ``past_noise`` K on each past output: the state's zone temperatures spread as the
    observer's response to such noise, computed here from the observer on perturbed windows."""
    data = toy_dataset(ny=2)
    observer = StateObserver(random_ssm(data, past_window=P))
    sampler = ControlSampler(data, observer=observer, horizon=8, config=dataclasses.replace(QUIET, past_noise=0.1))
    t = np.full(4000, 50)
    with torch.no_grad():
        y, u, d = _window(data, t[:1])
        clean = observer(y, u, d)
        # the observer's response to 1 K on each past output in turn: (P * ny, ny) of zone temperature
        unit = torch.eye(P * 2).reshape(P * 2, P, 2)
        response = observer.output(observer(y + unit, u.expand(P * 2, P, 3), d.expand(P * 2, P, 1))) \
            - observer.output(clean)
        deviation = (observer.output(sampler.observed(t, np.random.default_rng(1))) - observer.output(clean)).numpy()
    expected = 0.1 * np.sqrt((response.numpy() ** 2).sum(axis=0))  # (ny,) K
    assert expected.min() > 1e-3  # the outputs do reach the state
    np.testing.assert_allclose(deviation.std(axis=0), expected, rtol=0.05)
    np.testing.assert_allclose(deviation.mean(axis=0), 0.0, atol=4 * expected.max() / np.sqrt(4000))


def test_anchored_states_lie_near_the_first_lower_bound(indexed_dataset, random_ssm) -> None:
    data = indexed_dataset  # the raw windows are hundreds of K above any comfort bound
    observer = StateObserver(random_ssm(data, past_window=P))
    config = dataclasses.replace(QUIET, anchor_range=(-0.5, 2.0))
    batch = ControlSampler(data, observer=observer, horizon=8, config=config).sample("train", 500,
                                                                                    rng=np.random.default_rng(4))
    with torch.no_grad():
        zones = observer.output(batch.state).numpy()
    above = zones - batch.output_lower.numpy()[:, 0]  # (B, ny)
    assert above.min() >= -0.5 - 1e-3 and above.max() <= 2.0 + 1e-3 and above.std() > 0.5
    assert np.abs(above[:, 0] - above[:, 1]).mean() > 0.3  # zones are anchored independently


def test_comfort_bounds_are_ordered_and_in_the_configured_ranges(toy_dataset, toy_ssm) -> None:
    data = toy_dataset(ny=3, steps=900)
    sampler = ControlSampler(data, observer=StateObserver(toy_ssm(ny=3)), horizon=8, config=QUIET)
    batch = sampler.sample("train", 1000, rng=np.random.default_rng(2))
    lower, upper = batch.output_lower.numpy(), batch.output_upper.numpy()
    c = QUIET
    assert np.all(upper - lower >= c.occupied_width[0] - 1e-5)
    assert lower.min() >= c.unoccupied_lower[0] - 1e-5 and lower.max() <= c.occupied_lower[1] + 1e-5
    assert upper.max() <= max(c.occupied_lower[1] + c.occupied_width[1], c.unoccupied_lower[1]
                              + c.unoccupied_width[1]) + 1e-5
    # schedules switch within a horizon for some samples, and differ between zones
    switches = np.any(np.diff(lower, axis=1) != 0, axis=1)
    assert 0.05 < switches.mean() < 0.95
    assert np.mean(lower[:, 0, 0] != lower[:, 0, 1]) > 0.9


def test_input_bounds_stay_inside_the_actuator_limits_and_some_are_the_full_range(toy_dataset, toy_ssm) -> None:
    data = toy_dataset(ny=2)
    sampler = ControlSampler(data, observer=StateObserver(toy_ssm(ny=2)), horizon=8, config=QUIET)
    batch = sampler.sample("dev", 1000, rng=np.random.default_rng(3))
    lo, hi = batch.input_lower.numpy(), batch.input_upper.numpy()
    span = data.input_max - data.input_min
    assert np.all(lo >= data.input_min - 1e-6) and np.all(hi <= data.input_max + 1e-6) and np.all(lo < hi)
    full = np.all(np.isclose(lo, data.input_min, atol=1e-6) & np.isclose(hi, data.input_max, atol=1e-6), axis=(1, 2))
    assert full.mean() == pytest.approx(QUIET.full_input_range_share, abs=0.05)
    assert np.all(lo - data.input_min <= QUIET.input_narrowing * span + 1e-5)


def test_sampling_is_seeded(toy_dataset, toy_ssm) -> None:
    sampler = ControlSampler(toy_dataset(), observer=StateObserver(toy_ssm(ny=2)), horizon=8,
                             config=PolicyConfig(horizon=8))
    a = sampler.sample("train", 50, rng=np.random.default_rng(7))
    b = sampler.sample("train", 50, rng=np.random.default_rng(7))
    c = sampler.sample("train", 50, rng=np.random.default_rng(8))
    assert all(torch.equal(x, y) for x, y in zip(a.as_tuple(), b.as_tuple(), strict=True))
    assert not torch.equal(a.state, c.state)
    assert all(t.dtype == torch.float32 for t in a.as_tuple())
    assert tuple(a.state.shape) == (50, 4)  # [x, w]: 2 latent states and 2 integrating disturbances


@pytest.mark.parametrize(("intervals", "hours", "expected"), [
    (SCHEDULES["night"], [21.0, 21.5, 23.9, 0.0, 6.9, 7.0, 12.0], [0, 1, 1, 1, 1, 0, 0]),
    (SCHEDULES["home_day"], [5.9, 6.0, 8.4, 8.5, 17.0, 22.4, 22.5], [0, 1, 1, 0, 1, 1, 0]),
    (SCHEDULES["always"], [0.0, 12.0, 23.99], [1, 1, 1]),
    (SCHEDULES["never"], [0.0, 12.0], [0, 0]),
], ids=["night-wraps-midnight", "home-day", "always", "never"])
def test_occupied_mask(intervals: tuple[tuple[float, float], ...], hours: list[float], expected: list[int]) -> None:
    np.testing.assert_array_equal(occupied_mask(np.array(hours), intervals), np.array(expected, dtype=bool))


def test_bad_split_and_size_are_refused(toy_dataset, toy_ssm) -> None:
    sampler = ControlSampler(toy_dataset(), observer=StateObserver(toy_ssm(ny=2)), horizon=8, config=QUIET)
    with pytest.raises(ValueError, match=r"split 'validation' is unknown; expected one of \['dev', 'test', 'train'\]"):
        sampler.sample("validation", 4, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"sample size must be an integer >= 1, got 0"):
        sampler.sample("train", 0, rng=np.random.default_rng(0))


@pytest.mark.parametrize(("field", "value", "message"), [
    ("occupied_lower", (22.0, 21.0), r"PolicyConfig.occupied_lower must be a \(low, high\) pair with low <= high"),
    ("occupied_width", (0.0, 1.0), r"PolicyConfig.occupied_width must be positive"),
    ("updates", 0, r"PolicyConfig.updates must be an integer >= 1, got 0"),
    ("comfort_margin", -0.1, r"PolicyConfig.comfort_margin must be >= 0, got -0.1"),
    ("input_narrowing", 0.5, r"PolicyConfig.input_narrowing must be in \[0, 0.5\), got 0.5"),
    ("anchor_range", (1.0, -1.0), r"PolicyConfig.anchor_range must be a \(low, high\) pair"),
    ("anchor_range", (0, None),
     r"PolicyConfig.anchor_range must be a pair of finite numbers \(\[low, high\] in JSON\), got \(0, None\)"),
    ("hidden", (True, True), r"PolicyConfig.hidden must be a tuple of integers \(a list in JSON\), got \(True, True\)"),
    ("past_noise", True, r"PolicyConfig.past_noise must be a finite number, got True"),
    ("energy_weight", float("inf"), r"PolicyConfig.energy_weight must be a finite number, got inf"),
    ("comfort_margin", "0.6", r"PolicyConfig.comfort_margin must be a finite number, got '0.6'"),
    ("activation", None, r"PolicyConfig.activation must be a string, got None"),
    ("activation", "swish", r"PolicyConfig.activation must be one of \['gelu', 'relu', 'tanh', 'elu'\], got 'swish'"),
    ("energy", "radiator", r"PolicyConfig.energy must be one of \['heat', 'input'\], got 'radiator'"),
    ("ensemble", 0, r"PolicyConfig.ensemble must be an integer >= 1, got 0"),
], ids=["reversed-range", "zero-width", "no-updates", "negative-margin", "narrowing-too-large", "reversed-anchor",
        "anchor-null", "hidden-bools", "noise-bool", "weight-inf", "margin-text", "activation-null",
        "activation-unknown", "energy-unknown", "no-ensemble"])
def test_policy_config_names_the_bad_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        PolicyConfig(**{field: value})


@pytest.mark.parametrize("field", ["reachable_bounds", "input_gain_spread", "anchored_share", "past_offset",
                                   "zone_offset"])
def test_a_config_file_with_a_removed_option_is_refused_naming_it(field: str) -> None:
    """Options tried and turned off are gone (docs/experiments.md): an old config file fails, naming the field."""
    with pytest.raises(ConfigError, match=rf"PolicyConfig has no fields \['{field}'\]; expected a subset of"):
        config_from_mapping(PolicyConfig, {"updates": 5, field: 0.0})


REMOVED = [(SysidConfig, "a_parametrization", "spectral", "perron_frobenius"),
           (SysidConfig, "monotone_inputs", False, True),
           (SysidConfig, "radiator_products", True, False),
           (SysidConfig, "input_linear_terms", False, True),
           (PolicyConfig, "output_stretch", 0.0, 0.1),
           (PolicyConfig, "final_learning_rate_share", 1.0, 0.1),
           (PolicyConfig, "sample_balance", "mean", "log"),
           (PolicyConfig, "log_floor", 0.01, 1.0),
           (PolicyConfig, "anchor_reference", "first_lower", "occupied_lower")]


@pytest.mark.parametrize(("cls", "field", "former_default", "alternative"), REMOVED,
                         ids=[row[1] for row in REMOVED])
def test_a_removed_option_is_accepted_at_its_former_default_only(cls: type, field: str, former_default: object,
                                                                 alternative: object) -> None:
    """Every SSM artifact and config written before these options were removed (docs/experiments.md) holds them at
    their default, which is what the code now always does: accepted and dropped. The alternative is refused by name."""
    assert config_from_mapping(cls, {"seed": 3, field: former_default}) == cls(seed=3)
    assert not hasattr(cls(), field)
    with pytest.raises(ConfigError, match=rf"{cls.__name__}.{field} was removed \(tried and off, "
                                          rf"docs/experiments.md\): only its former default"):
        config_from_mapping(cls, {field: alternative})
    if isinstance(former_default, bool):  # JSON's 0 is not false
        with pytest.raises(ConfigError, match=rf"{field} was removed"):
            config_from_mapping(cls, {field: int(former_default)})


@pytest.mark.parametrize("offset", [0.0, -5.0, 9.5])
def test_schedules_are_read_in_the_occupants_local_time(toy_dataset, toy_ssm, offset: float) -> None:
    """The loop builds its schedules in the occupants' time zone (the weather station's, UTC-5 for the built-in
    house); training read them in UTC, 5 h off the loop's pairing of occupancy and weather."""
    data = dataclasses.replace(toy_dataset(ny=2, steps=900), utc_offset_h=offset)
    sampler = ControlSampler(data, observer=StateObserver(toy_ssm(ny=2)), horizon=8, config=QUIET)
    utc = (data.times.astype("datetime64[s]").astype(np.int64) % 86_400) / 3600.0
    np.testing.assert_allclose(sampler.hours_of(np.arange(len(data))), (utc + offset) % 24.0)


# the state observer (training/observer.py)

def test_observer_is_a_frozen_copy_of_the_models_filter(toy_dataset, random_ssm) -> None:
    data = toy_dataset(ny=2)
    model = random_ssm(data, past_window=P)
    observer = StateObserver(model)
    window = _window(data, np.arange(50, 70))
    with torch.no_grad():
        expected = model.observe(*window)
        torch.testing.assert_close(observer(*window), expected, atol=1e-4, rtol=1e-5)
        model.observer_gain.mul_(2.0)  # training the model further does not move the served observer
        torch.testing.assert_close(observer(*window), expected, atol=1e-4, rtol=1e-5)
    assert not any(p.requires_grad for p in observer.parameters())
    assert (observer.past_window, observer.nx, observer.ny, observer.nu, observer.nd) == (P, 7, 2, 3, 1)  # 5 + 2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shift_outputs_moves_the_outputs_by_exactly_delta_along_the_steady_state(toy_dataset, random_ssm,
                                                                                 seed: int) -> None:
    """output(shift_outputs(x, dy)) = output(x) + dy, and the move is a steady-state response: (I - A) dx lies in
    the span of C^T (a constant drive change seen by the outputs, the walls moving with the air)."""
    model = random_ssm(toy_dataset(ny=2), past_window=P, latent_size=6, seed=seed, lambda_max=0.9995)
    observer = StateObserver(model).double()
    g = torch.Generator().manual_seed(seed)
    state = 10 * torch.randn(64, 8, generator=g, dtype=torch.float64)  # [x, w]: 6 latent states + 2
    delta = 5 * torch.randn(64, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        moved = observer.shift_outputs(state, delta)
        torch.testing.assert_close(observer.output(moved) - observer.output(state), delta, rtol=0, atol=1e-6)
        a = observer.model.transition_matrix().double()
        c = observer.model.output_map.weight.double()
        torch.testing.assert_close(moved[:, 6:], state[:, 6:], rtol=0, atol=0)  # w stays as it was
        drive = (moved - state)[:, :6] @ (torch.eye(6, dtype=torch.float64) - a).T  # (B, latent_size)
        along = torch.linalg.lstsq(c.T, drive.T).solution  # drive = C^T w
    # float32 rounding of the stored shift; a move off the steady state would leave O(1) of the drive out
    torch.testing.assert_close(c.T @ along, drive.T, rtol=0, atol=1e-4 * float(drive.abs().max()))
    assert float((moved - state).abs().max()) > 1.0


def test_output_noise_is_observing_noisy_outputs_minus_observing_clean_ones(toy_dataset, random_ssm) -> None:
    data = toy_dataset(ny=2)
    observer = StateObserver(random_ssm(data, past_window=P)).double()
    y, u, d = (t.double() for t in _window(data, np.arange(40, 56)))
    noise = 0.3 * torch.randn(16, P * 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    with torch.no_grad():
        difference = observer(y + noise.reshape(16, P, 2), u, d) - observer(y, u, d)
        torch.testing.assert_close(observer.output_noise(noise), difference, rtol=0, atol=1e-10)
    assert float(difference.abs().max()) > 1e-3


def test_observer_gain_corrects_an_unmodelled_heat_input() -> None:
    """A toy linear plant: the model plus a constant unmeasured heat input on its latent states, run for P steps
    at a constant input from the model's steady state (w = 0). The open-loop simulation (gain 0) stays at the
    model's steady state; the observer with L = [C^+ / 2; 0] (no integrating-disturbance estimate) follows the
    plant's measured output to a small offset."""
    window = 64
    config = SysidConfig(latent_size=4, past_window=window, horizon=4, input_hidden=(), disturbance_hidden=(),
                         input_products=False, lambda_min=0.5, lambda_max=0.98)
    torch.manual_seed(0)
    model = NeuralSSM(ny=2, nu=2, nd=1, config=config).double().requires_grad_(False)
    f64 = torch.float64
    u, d = torch.tensor([[0.7, 0.3]], dtype=f64), torch.tensor([[0.5]], dtype=f64)
    a = model.transition_matrix()
    steady = torch.linalg.solve(torch.eye(4, dtype=f64) - a, (model.input_contribution(u)
                                                              + model.disturbance_contribution(d)).T).T
    heat = torch.cat([torch.full((1, 4), 0.05, dtype=f64), torch.zeros(1, 2, dtype=f64)], dim=1)  # on x, not w
    x, outputs = torch.cat([steady, torch.zeros(1, 2, dtype=f64)], dim=1), []
    for _ in range(window):
        x = model.step(x, u, d) + heat
        outputs.append(model.output(x))
    past = (torch.stack(outputs, dim=1).float(), u.expand(1, window, 2).float(), d.expand(1, window, 1).float())
    measured = outputs[-1].float()
    errors = {}
    for name, gain in (("open loop", torch.zeros(6, 2, dtype=f64)),
                       ("observer", torch.cat([0.5 * torch.linalg.pinv(model.output_map.weight),
                                               torch.zeros(2, 2, dtype=f64)]))):
        model.observer_gain.copy_(gain)
        observer = StateObserver(model)
        with torch.no_grad():
            errors[name] = float((observer.output(observer(*past)) - measured).abs().max())
            if name == "open loop":  # no correction: the model's own steady state at that input
                torch.testing.assert_close(observer.output(observer(*past)), model.output(steady).float(),
                                           atol=1e-4, rtol=0)
    assert errors["open loop"] > 0.3  # the unmeasured heat moved the plant well away from the model
    assert errors["observer"] < 0.1 * errors["open loop"]
