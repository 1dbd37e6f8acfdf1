"""Occupancy-based comfort bounds per zone: a tighter band when a zone is occupied, a wide one when it is not.

Each zone gets a profile from its name: names containing a bedroom keyword (``bed``, ``sleep``, ``guest``,
``child``, ``kids``, ``nursery``) are occupied at night; every other name (``living``, ``kitchen``, ``office``,
``bath`` or anything unknown) gets the day profile, occupied on weekday mornings and evenings and all day at
weekends. Hours are local time in ``ComfortConfig.timezone``; the loop's timestamps are UTC.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

__all__ = ["PROFILES", "ComfortConfig", "ComfortError", "comfort_bounds", "occupancy", "zone_profile"]


class ComfortError(ValueError):
    """A comfort setting or a timestamp index is invalid; the message names the field."""


# profile -> (weekday occupied hours, weekend occupied hours); each a tuple of [start, end) local hours,
# an interval with start > end wraps past midnight.
PROFILES: dict[str, tuple[tuple[tuple[float, float], ...], tuple[tuple[float, float], ...]]] = {
    "day": (((6.0, 8.5), (17.0, 22.5)), ((8.0, 23.0),)),
    "night": (((21.5, 7.0),), ((22.0, 8.5),)),
    "always": (((0.0, 24.0),), ((0.0, 24.0),)),
    "never": ((), ()),
}

_NIGHT_KEYWORDS = ("bed", "sleep", "guest", "child", "kids", "nursery")


@dataclass(frozen=True)
class ComfortConfig:
    """Comfort band while occupied and unoccupied, degC, and how zones map to occupancy profiles."""

    occupied_lower: float = 21.0
    """Lower bound while occupied, degC."""
    occupied_upper: float = 24.0
    """Upper bound while occupied, degC."""
    unoccupied_lower: float = 17.0
    """Lower bound while unoccupied (setback), degC."""
    unoccupied_upper: float = 26.0
    """Upper bound while unoccupied, degC."""
    timezone: str = "UTC"
    """IANA time zone in which the schedule's hours are read, e.g. ``"Europe/Berlin"``."""
    default_profile: str = "day"
    """Profile of zones whose name matches no bedroom keyword; one of ``PROFILES``."""
    overrides: tuple[tuple[str, str], ...] = ()
    """``(zone_name, profile)`` pairs that replace the name-based guess for those zones."""

    def __post_init__(self) -> None:
        for field, lo, hi in (("occupied", self.occupied_lower, self.occupied_upper),
                              ("unoccupied", self.unoccupied_lower, self.unoccupied_upper)):
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ComfortError(f"{field}_lower must be finite and < {field}_upper, got {lo} and {hi}")
        if self.unoccupied_lower > self.occupied_lower or self.unoccupied_upper < self.occupied_upper:
            raise ComfortError(
                f"the unoccupied band [{self.unoccupied_lower}, {self.unoccupied_upper}] must contain the occupied "
                f"band [{self.occupied_lower}, {self.occupied_upper}]"
            )
        for _, profile in ((None, self.default_profile), *self.overrides):
            if profile not in PROFILES:
                raise ComfortError(f"profile {profile!r} is unknown; expected one of {sorted(PROFILES)}")
        try:
            pd.Timestamp("2026-01-01", tz="UTC").tz_convert(self.timezone)
        except Exception as exc:  # pytz/zoneinfo raise different types
            raise ComfortError(f"timezone {self.timezone!r} is not a valid IANA time zone: {exc}") from None


def zone_profile(zone_name: str, *, config: ComfortConfig) -> str:
    """The occupancy profile of a zone: an override, else ``"night"`` for bedroom-like names, else the default."""
    for name, profile in config.overrides:
        if name == zone_name:
            return profile
    lowered = zone_name.lower()
    if any(word in lowered for word in _NIGHT_KEYWORDS):
        return "night"
    return config.default_profile


def _in_intervals(hours: np.ndarray, intervals: tuple[tuple[float, float], ...]) -> np.ndarray:
    inside = np.zeros(hours.shape, dtype=bool)
    for start, end in intervals:
        inside |= (hours >= start) & (hours < end) if start <= end else (hours >= start) | (hours < end)
    return inside


def occupancy(zone_names: tuple[str, ...], times: pd.DatetimeIndex, *, config: ComfortConfig) -> np.ndarray:
    """Occupancy (T, nz) as booleans, for time stamps ``times`` (T,) that carry a time zone."""
    if not isinstance(times, pd.DatetimeIndex) or times.tz is None:
        raise ComfortError("times must be a tz-aware pandas.DatetimeIndex (the loop uses UTC)")
    local = times.tz_convert(config.timezone)
    hours = np.asarray(local.hour + local.minute / 60.0 + local.second / 3600.0, dtype=float)
    weekend = np.asarray(local.day_of_week >= 5)
    columns = []
    for zone in zone_names:
        weekday_hours, weekend_hours = PROFILES[zone_profile(zone, config=config)]
        columns.append(np.where(weekend, _in_intervals(hours, weekend_hours), _in_intervals(hours, weekday_hours)))
    return np.stack(columns, axis=1) if columns else np.zeros((len(times), 0), dtype=bool)


def comfort_bounds(
    zone_names: tuple[str, ...], times: pd.DatetimeIndex, *, config: ComfortConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper comfort bounds, each (T, nz) degC, for the time stamps ``times`` (T,)."""
    occupied = occupancy(zone_names, times, config=config)
    lower = np.where(occupied, config.occupied_lower, config.unoccupied_lower)
    upper = np.where(occupied, config.occupied_upper, config.unoccupied_upper)
    return lower.astype(float), upper.astype(float)
