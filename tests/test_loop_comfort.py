"""Occupancy-based comfort bounds."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from emulator.loop import comfort
from emulator.loop.comfort import ComfortConfig, ComfortError, comfort_bounds, occupancy, zone_profile


def test_public_surface() -> None:
    assert sorted(comfort.__all__) == sorted(
        ["PROFILES", "ComfortConfig", "ComfortError", "comfort_bounds", "occupancy", "zone_profile"])


@pytest.mark.parametrize(
    ("name", "profile"),
    [("living", "day"), ("Kitchen", "day"), ("bedroom_2", "night"), ("master_BED", "night"), ("zone_7", "day")],
)
def test_zone_profile_from_name(name: str, profile: str) -> None:
    assert zone_profile(name, config=ComfortConfig()) == profile


def test_override_replaces_the_guess() -> None:
    cfg = ComfortConfig(overrides=(("bedroom", "always"),))
    assert zone_profile("bedroom", config=cfg) == "always"


def test_bounds_follow_the_schedule() -> None:
    # Monday 2026-01-12: 06:30 (living and bedroom occupied), 12:00 (both empty), 23:00 (bedroom only).
    times = pd.DatetimeIndex(["2026-01-12 06:30", "2026-01-12 12:00", "2026-01-12 23:00", "2026-01-17 12:00"],
                             tz="UTC")
    lower, upper = comfort_bounds(("living", "bedroom"), times, config=ComfortConfig())
    np.testing.assert_array_equal(lower, [[21, 21], [17, 17], [17, 21], [21, 17]])
    np.testing.assert_array_equal(upper, [[24, 24], [26, 26], [26, 24], [24, 26]])


def test_timezone_shifts_the_schedule() -> None:
    times = pd.DatetimeIndex(["2026-01-12 06:30"], tz="UTC")  # 07:30 in Berlin: occupied; 06:30 UTC also
    late = pd.DatetimeIndex(["2026-01-12 08:00"], tz="UTC")   # 09:00 in Berlin: empty; 08:00 UTC: occupied
    berlin = ComfortConfig(timezone="Europe/Berlin")
    assert occupancy(("living",), times, config=berlin)[0, 0]
    assert occupancy(("living",), late, config=ComfortConfig())[0, 0]
    assert not occupancy(("living",), late, config=berlin)[0, 0]


def test_bounds_are_ordered_for_any_zone_names() -> None:
    times = pd.date_range("2026-01-01", periods=7 * 96, freq="15min", tz="UTC")
    lower, upper = comfort_bounds(("a", "b", "bed", "study", "x"), times, config=ComfortConfig())
    assert lower.shape == (7 * 96, 5) and np.all(lower < upper)
    assert 0.2 < np.mean(lower == 21.0) < 0.8  # both bands occur


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"occupied_lower": 25.0}, "occupied_lower must be finite and < occupied_upper, got 25.0 and 24.0"),
        ({"unoccupied_lower": 22.0}, "must contain the occupied band"),
        ({"default_profile": "sometimes"}, "profile 'sometimes' is unknown"),
        ({"timezone": "Mars/Olympus"}, "timezone 'Mars/Olympus' is not a valid IANA time zone"),
    ],
    ids=["order", "nesting", "profile", "timezone"],
)
def test_bad_config_names_the_field(kwargs: dict, message: str) -> None:
    with pytest.raises(ComfortError, match=message):
        ComfortConfig(**kwargs)


def test_naive_times_are_refused() -> None:
    with pytest.raises(ComfortError, match="tz-aware"):
        occupancy(("living",), pd.DatetimeIndex(["2026-01-12 07:00"]), config=ComfortConfig())
