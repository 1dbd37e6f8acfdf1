"""D_ctrl sampling: windows stay in their split, bounds are ordered and inside their ranges, seeded."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests.test_training_policy import toy_dataset
from training.config import ConfigError, PolicyConfig
from training.sampling import SCHEDULES, ControlSampler, occupied_mask

QUIET = PolicyConfig(horizon=8, past_noise=0.0, past_offset=0.0, zone_offset=0.0, anchored_share=0.0)


def _indexed_dataset():
    """The toy dataset with y[t] = t and d[t] = -t, so a sample tells which rows it came from."""
    data = toy_dataset(ny=2, steps=600)
    rows = np.arange(len(data), dtype=float)
    return dataclasses.replace(data, y=np.column_stack([rows, rows]), d=-rows[:, None])


@pytest.mark.parametrize("split", ["train", "dev", "test"])
def test_windows_lie_inside_their_split_and_forecasts_follow_the_past(split: str) -> None:
    data = _indexed_dataset()
    sampler = ControlSampler(data, past_window=4, horizon=8, config=QUIET)
    batch = sampler.sample(split, 200, rng=np.random.default_rng(0))
    start, stop = data.split[split]
    past = batch.past_outputs[..., 0].numpy()
    now = past[:, -1]
    assert past.min() >= start and now.max() + 8 <= stop
    np.testing.assert_array_equal(past, now[:, None] + np.arange(-3, 1)[None, :])
    np.testing.assert_array_equal(batch.disturbance_forecast[..., 0].numpy(), -(now[:, None] + np.arange(8)))


def test_past_windows_are_perturbed_by_offsets_and_noise() -> None:
    data = toy_dataset(ny=2)
    data = dataclasses.replace(data, y=np.full_like(data.y, 20.0))
    config = dataclasses.replace(QUIET, past_offset=1.0, zone_offset=0.5, past_noise=0.1)
    batch = ControlSampler(data, past_window=4, horizon=8, config=config).sample("train", 4000,
                                                                                rng=np.random.default_rng(1))
    deviation = batch.past_outputs.numpy() - 20.0
    offset = deviation.mean(axis=1)  # (B, ny): common + zone offset of each window, noise averaged over P = 4
    assert np.abs(offset).max() <= 1.0 + 0.5 + 4 * 0.1
    assert offset.std() == pytest.approx(np.sqrt(1 / 3 + 0.25 / 3 + 0.01 / 4), rel=0.05)
    common = offset.mean(axis=1)  # the zone offsets average out partly over 2 zones
    assert common.std() == pytest.approx(np.sqrt(1 / 3 + 0.25 / 3 / 2 + 0.01 / 8), rel=0.05)
    residual = deviation - offset[:, None, :]
    assert residual.std() == pytest.approx(0.1 * np.sqrt(3 / 4), rel=0.05)


def test_anchored_windows_end_near_the_first_lower_bound_and_keep_their_shape() -> None:
    data = _indexed_dataset()
    config = dataclasses.replace(QUIET, anchored_share=1.0, anchor_range=(-0.5, 2.0))
    batch = ControlSampler(data, past_window=4, horizon=8, config=config).sample("train", 500,
                                                                                rng=np.random.default_rng(4))
    past, lower = batch.past_outputs.numpy(), batch.output_lower.numpy()
    above = past[:, -1] - lower[:, 0]  # (B, ny)
    assert above.min() >= -0.5 - 1e-4 and above.max() <= 2.0 + 1e-4 and above.std() > 0.5
    np.testing.assert_allclose(np.diff(past, axis=1), 1.0, atol=1e-4)  # y[t] = t: the window's trend is kept
    assert np.abs(above[:, 0] - above[:, 1]).mean() > 0.3  # zones are anchored independently


def test_the_anchored_share_is_respected() -> None:
    data = _indexed_dataset()  # raw windows end at row numbers >= 3 K above any comfort bound's range
    config = dataclasses.replace(QUIET, anchored_share=0.3, anchor_range=(0.0, 1.0))
    batch = ControlSampler(data, past_window=4, horizon=8, config=config).sample("train", 4000,
                                                                                rng=np.random.default_rng(5))
    above = batch.past_outputs.numpy()[:, -1, 0] - batch.output_lower.numpy()[:, 0, 0]
    assert np.mean((above >= 0) & (above <= 1)) == pytest.approx(0.3, abs=0.03)


def test_comfort_bounds_are_ordered_and_in_the_configured_ranges() -> None:
    data = toy_dataset(ny=3, steps=900)
    batch = ControlSampler(data, past_window=4, horizon=8, config=QUIET).sample("train", 1000,
                                                                               rng=np.random.default_rng(2))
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


def test_input_bounds_stay_inside_the_actuator_limits_and_some_are_the_full_range() -> None:
    data = toy_dataset(ny=2)
    batch = ControlSampler(data, past_window=4, horizon=8, config=QUIET).sample("dev", 1000,
                                                                               rng=np.random.default_rng(3))
    lo, hi = batch.input_lower.numpy(), batch.input_upper.numpy()
    span = data.input_max - data.input_min
    assert np.all(lo >= data.input_min - 1e-6) and np.all(hi <= data.input_max + 1e-6) and np.all(lo < hi)
    full = np.all(np.isclose(lo, data.input_min, atol=1e-6) & np.isclose(hi, data.input_max, atol=1e-6), axis=(1, 2))
    assert full.mean() == pytest.approx(QUIET.full_input_range_share, abs=0.05)
    assert np.all(lo - data.input_min <= QUIET.input_narrowing * span + 1e-5)


def test_sampling_is_seeded() -> None:
    sampler = ControlSampler(toy_dataset(), past_window=4, horizon=8, config=PolicyConfig(horizon=8))
    a = sampler.sample("train", 50, rng=np.random.default_rng(7))
    b = sampler.sample("train", 50, rng=np.random.default_rng(7))
    c = sampler.sample("train", 50, rng=np.random.default_rng(8))
    assert all(torch.equal(x, y) for x, y in zip(a.as_tuple(), b.as_tuple(), strict=True))
    assert not torch.equal(a.past_outputs, c.past_outputs)
    assert all(t.dtype == torch.float32 for t in a.as_tuple())


@pytest.mark.parametrize(("intervals", "hours", "expected"), [
    (SCHEDULES["night"], [21.0, 21.5, 23.9, 0.0, 6.9, 7.0, 12.0], [0, 1, 1, 1, 1, 0, 0]),
    (SCHEDULES["home_day"], [5.9, 6.0, 8.4, 8.5, 17.0, 22.4, 22.5], [0, 1, 1, 0, 1, 1, 0]),
    (SCHEDULES["always"], [0.0, 12.0, 23.99], [1, 1, 1]),
    (SCHEDULES["never"], [0.0, 12.0], [0, 0]),
], ids=["night-wraps-midnight", "home-day", "always", "never"])
def test_occupied_mask(intervals: tuple[tuple[float, float], ...], hours: list[float], expected: list[int]) -> None:
    np.testing.assert_array_equal(occupied_mask(np.array(hours), intervals), np.array(expected, dtype=bool))


def test_bad_split_and_size_are_refused() -> None:
    sampler = ControlSampler(toy_dataset(), past_window=4, horizon=8, config=QUIET)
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
    ("anchored_share", 1.5, r"PolicyConfig.anchored_share must be in \[0, 1\], got 1.5"),
    ("anchor_range", (1.0, -1.0), r"PolicyConfig.anchor_range must be a \(low, high\) pair"),
    ("anchor_range", (0, None),
     r"PolicyConfig.anchor_range must be a pair of finite numbers \(\[low, high\] in JSON\), got \(0, None\)"),
    ("hidden", (True, True), r"PolicyConfig.hidden must be a tuple of integers \(a list in JSON\), got \(True, True\)"),
    ("past_noise", True, r"PolicyConfig.past_noise must be a finite number, got True"),
    ("energy_weight", float("inf"), r"PolicyConfig.energy_weight must be a finite number, got inf"),
    ("comfort_margin", "0.6", r"PolicyConfig.comfort_margin must be a finite number, got '0.6'"),
    ("activation", None, r"PolicyConfig.activation must be a string, got None"),
], ids=["reversed-range", "zero-width", "no-updates", "negative-margin", "narrowing-too-large", "share-above-one",
        "reversed-anchor", "anchor-null", "hidden-bools", "noise-bool", "weight-inf", "margin-text", "activation-null"])
def test_policy_config_names_the_bad_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        PolicyConfig(**{field: value})


@pytest.mark.parametrize("reference", ["occupied_lower", "horizon_lower"])
def test_anchor_references_reach_from_the_low_to_the_high_reference(reference: str) -> None:
    """'occupied_lower': from first lower + low to max(first lower, occupied lower) + high, so set-back samples
    start up to the occupied level; 'horizon_lower': from the highest lower bound of the horizon + low."""
    data = _indexed_dataset()
    config = dataclasses.replace(QUIET, horizon=32, anchored_share=1.0, anchor_range=(-0.5, 1.0),
                                 anchor_reference=reference)
    batch = ControlSampler(data, past_window=4, horizon=32, config=config).sample("train", 3000,
                                                                                 rng=np.random.default_rng(6))
    now, lower = batch.past_outputs.numpy()[:, -1], batch.output_lower.numpy()
    low = (lower.max(axis=1) if reference == "horizon_lower" else lower[:, 0]) - 0.5
    assert np.all(now >= low - 1e-4)
    occupied_ceiling = config.occupied_lower[1] + 1.0
    assert np.all(now <= np.maximum(lower.max(axis=1), occupied_ceiling) + 1e-4)
    # a set-back sample (first bound below every occupied bound) may start above first lower + 1 K
    setback = lower[:, 0] < config.occupied_lower[0] - 0.1
    assert setback.sum() > 100 and (now[setback] - lower[:, 0][setback] > 1.0 + 1e-3).mean() > 0.3


def test_unknown_anchor_reference_lists_the_choices() -> None:
    with pytest.raises(ConfigError, match=r"anchor_reference must be one of \['first_lower', 'occupied_lower', "
                                          r"'horizon_lower'\], got 'last'"):
        PolicyConfig(anchor_reference="last")


@pytest.mark.parametrize("offset", [0.0, -5.0, 9.5])
def test_schedules_are_read_in_the_occupants_local_time(offset: float) -> None:
    """The loop builds its schedules in the occupants' time zone (the weather station's, UTC-5 for the built-in
    house); training read them in UTC, 5 h off the loop's pairing of occupancy and weather."""
    data = dataclasses.replace(toy_dataset(ny=2, steps=900), utc_offset_h=offset)
    sampler = ControlSampler(data, past_window=4, horizon=8, config=QUIET)
    utc = (data.times.astype("datetime64[s]").astype(np.int64) % 86_400) / 3600.0
    np.testing.assert_allclose(sampler.hours_of(np.arange(len(data))), (utc + offset) % 24.0)
