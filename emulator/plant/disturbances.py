"""Disturbance trajectories: what the envelope's E multiplies, and what a controller can measure and get forecast.

Built-in source (:func:`builtin_disturbances`): real typical-year weather (:mod:`emulator.plant.weather`) plus
occupancy-based internal gains, for any envelope whose disturbance names come from this vocabulary:
``ambient_temperature``, ``ground_temperature`` (degC; the weather file's annual mean air temperature),
``solar_north|east|south|west`` (W/m2 on the vertical facade), ``solar_roof`` (W/m2, mean of the two roof pitches
facing south and north), ``internal_gains_<zone>`` (W; schedule by room kind, randomised per day with ``seed``).

File source (:func:`load_disturbances`): an ``.npz`` with key ``D`` (T, nd) at the emulator's step, or a CSV with a
``time`` column and one column per disturbance name. A CSV's rows are taken from the one at ``start`` (from its
first row if no start is given); an ``.npz`` has no times, its row 0 is placed at ``start``. The series must hold
``steps + horizon`` rows from there. Temperature-valued columns are converted K -> degC if the envelope came in K.

Errors: :class:`DisturbanceError` (a ``ValueError``) naming the file, key or column and what was expected.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from emulator.plant.envelope import KELVIN_OFFSET, Envelope
from emulator.plant.weather import plane_irradiance, read_weather, solar_position, weather_on_calendar

__all__ = [
    "DEFAULT_START",
    "GAIN_PROFILES",
    "ROOF_PITCH_DEG",
    "DisturbanceError",
    "Disturbances",
    "builtin_disturbances",
    "load_disturbances",
    "utc_timestamp",
]

DEFAULT_START = pd.Timestamp("2026-01-01T00:00:00Z")
ROOF_PITCH_DEG = 35.0
FACADE_AZIMUTH_DEG = {"north": 0.0, "east": 90.0, "south": 180.0, "west": 270.0}

# Sensible internal gains by room kind, W, per local hour 0..23 (occupants ~80 W each, appliances, cooking).
GAIN_PROFILES: dict[str, tuple[float, ...]] = {
    "living": (40,) * 6 + (80, 150, 100) + (60,) * 8 + (250, 300, 350, 350, 300, 200, 80),
    "kitchen": (30,) * 6 + (150, 500, 200) + (30,) * 3 + (400, 150) + (30,) * 4 + (300, 700, 300, 80, 50, 30),
    "bathroom": (10,) * 6 + (150, 250, 80) + (10,) * 11 + (120, 120, 40, 10),
    "bedroom": (80,) * 6 + (120, 60) + (10,) * 13 + (40, 90, 80),
    "room": (20,) * 8 + (60,) * 10 + (40,) * 6,
}


class DisturbanceError(ValueError):
    """A disturbance file or request is malformed or too short; the message names it and what was expected."""


@dataclass(frozen=True)
class Disturbances:
    """A disturbance trajectory, one row per step."""

    times: pd.DatetimeIndex
    """(T,) UTC, step ts."""
    values: np.ndarray
    """(T, nd) what the envelope's E multiplies (degC, W/m2, W)."""
    measured_names: tuple[str, ...]
    """(nm,) what a controller measures and gets forecast, ambient temperature first."""
    measured_units: tuple[str, ...]
    """(nm,) units of ``measured``."""
    measured: np.ndarray
    """(T, nm) the measured disturbances."""
    source: Mapping[str, Any] = field(default_factory=dict)
    """Provenance for the dataset sidecar (weather file, typical-year dates used, seed)."""

    @property
    def steps(self) -> int:
        """Number of rows T."""
        return int(self.values.shape[0])


def _gain_kind(zone: str) -> str:
    for kind in GAIN_PROFILES:
        if zone.lower().startswith(kind):
            return kind
    return "room"


def _internal_gains(zone: str, local: pd.DatetimeIndex, *, seed: int, column: int) -> np.ndarray:
    """(T,) W: the room kind's profile, shifted by up to +-1 h and scaled by a random factor per day.

    Day d's shift and scale depend only on (``seed``, ``column``, d), not on how many rows are built: runs with
    other forecast horizons (more rows past the end) see the same gains on their common rows."""
    profile = np.asarray(GAIN_PROFILES[_gain_kind(zone)], dtype=float)
    days = (local.normalize() - local.normalize()[0]).days.to_numpy()
    n_days = int(days.max()) + 1
    # one stream per quantity: a longer draw extends it and leaves its first days as they were
    shift_h = np.random.default_rng([seed, column, 0]).uniform(-1.0, 1.0, n_days)[days]
    scale = np.random.default_rng([seed, column, 1]).lognormal(0.0, 0.2, n_days)[days]
    hour = (local.hour.to_numpy() + local.minute.to_numpy() / 60.0 + shift_h) % 24.0
    base = np.interp(hour, np.arange(25), np.concatenate([profile, profile[:1]]))
    weekend = (local.day_of_week.to_numpy() >= 5) & (local.hour.to_numpy() >= 9) & (local.hour.to_numpy() < 17)
    base = np.where(weekend, np.maximum(base, profile.mean()), base)
    return base * scale


def utc_timestamp(stamp: pd.Timestamp | str) -> pd.Timestamp:
    """``stamp`` (a timestamp or ISO 8601 text) as a UTC timestamp; a naive one is taken as UTC.

    Raises ``ValueError`` for text that is not a time, empty text included (pandas would give NaT)."""
    parsed = pd.Timestamp(stamp)
    if parsed is pd.NaT:
        raise ValueError(f"expected an ISO 8601 time such as 2026-01-10T00:00:00+00:00, got {stamp!r}")
    return parsed.tz_localize("UTC") if parsed.tzinfo is None else parsed.tz_convert("UTC")


def builtin_disturbances(envelope: Envelope, *, start: pd.Timestamp, steps: int, weather: Path | None = None,
                         seed: int = 0, horizon: int = 0) -> Disturbances:
    """Weather + internal gains for ``steps + horizon`` rows from ``start`` (UTC) at the envelope's step.

    ``weather``: a TMY3 ``.csv`` or EPW ``.epw`` file (default: pvlib's Greensboro TMY3). Measured:
    ``ambient_temperature`` degC and ``global_horizontal_irradiance`` W/m2.
    """
    if steps < 1 or horizon < 0:
        raise DisturbanceError(f"steps must be >= 1 and horizon >= 0, got steps={steps}, horizon={horizon}")
    times = pd.date_range(utc_timestamp(start), periods=steps + horizon, freq=pd.Timedelta(seconds=envelope.ts))
    wx = read_weather(weather)
    frame, source_times = weather_on_calendar(wx, times)
    solar = solar_position(wx, times)
    local = (times + pd.Timedelta(hours=wx.utc_offset_h)).tz_localize(None)
    columns: dict[str, np.ndarray] = {}
    for column, name in enumerate(envelope.disturbance_names):
        if name == "ambient_temperature":
            columns[name] = frame["temp_air"].to_numpy()
        elif name == "ground_temperature":
            columns[name] = np.full(len(times), float(wx.hourly["temp_air"].mean()))
        elif name.startswith("solar_") and name.removeprefix("solar_") in FACADE_AZIMUTH_DEG:
            azimuth = FACADE_AZIMUTH_DEG[name.removeprefix("solar_")]
            columns[name] = plane_irradiance(frame, solar, tilt_deg=90.0, azimuth_deg=azimuth)
        elif name == "solar_roof":
            columns[name] = 0.5 * (plane_irradiance(frame, solar, tilt_deg=ROOF_PITCH_DEG, azimuth_deg=180.0)
                                   + plane_irradiance(frame, solar, tilt_deg=ROOF_PITCH_DEG, azimuth_deg=0.0))
        elif name.startswith("internal_gains_"):
            columns[name] = _internal_gains(name.removeprefix("internal_gains_"), local, seed=seed, column=column)
        else:
            raise DisturbanceError(
                f"built-in disturbances cannot produce column {name!r}; known: ambient_temperature, "
                "ground_temperature, solar_north|east|south|west, solar_roof, internal_gains_<zone>; "
                "give a disturbance file instead"
            )
    values = np.column_stack([columns[name] for name in envelope.disturbance_names])
    ghi = np.where(solar["apparent_zenith"].to_numpy() < 90.0, frame["ghi"].to_numpy(), 0.0)  # as recorded
    measured = np.column_stack([frame["temp_air"].to_numpy(), ghi])
    source = {
        "weather_file": wx.path.name,
        "weather_station": {"latitude": wx.latitude, "longitude": wx.longitude, "utc_offset_h": wx.utc_offset_h},
        "weather_first_source_time": source_times[0].isoformat(),
        "weather_last_source_time": source_times[-1].isoformat(),
        "calendar_first": times[0].isoformat(),
        "calendar_last": times[-1].isoformat(),
        "internal_gains_seed": seed,
    }
    return Disturbances(times=times, values=values, measured_names=("ambient_temperature",
                        "global_horizontal_irradiance"), measured_units=("degC", "W/m2"), measured=measured,
                        source=source)


def _read_table(path: Path, envelope: Envelope) -> tuple[np.ndarray, pd.DatetimeIndex | None]:
    """(T, nd) raw values in the file's units, and the CSV's times (None for .npz)."""
    if not path.is_file():
        raise DisturbanceError(f"disturbance file {str(path)!r} does not exist; expected an .npz (key D) or a CSV")
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                if "D" not in data.files:
                    raise DisturbanceError(f"disturbance file {path.name!r} is missing key 'D' (T, nd={envelope.nd})"
                                           f"; found keys {sorted(data.files)}")
                raw = np.asarray(data["D"])
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            if isinstance(exc, DisturbanceError):
                raise
            raise DisturbanceError(f"disturbance file {str(path)!r} is not a readable .npz ({exc})") from None
        if raw.dtype.kind not in "biuf":
            raise DisturbanceError(f"disturbance key 'D' must be numeric, got dtype {raw.dtype}")
        if raw.ndim != 2 or raw.shape[1] != envelope.nd:
            raise DisturbanceError(f"disturbance key 'D' must have shape (T, nd={envelope.nd}), got {raw.shape}")
        return raw.astype(float), None
    try:
        table = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise DisturbanceError(f"disturbance file {str(path)!r} is not a readable CSV ({exc})") from None
    if "time" not in table.columns:
        raise DisturbanceError(f"disturbance CSV {path.name!r} must have a 'time' column; found {list(table.columns)}")
    missing = [n for n in envelope.disturbance_names if n not in table.columns]
    if missing:
        raise DisturbanceError(f"disturbance CSV {path.name!r} lacks columns {missing}; expected one per disturbance "
                               f"name {list(envelope.disturbance_names)}")
    try:
        times = pd.DatetimeIndex(pd.to_datetime(table["time"], utc=True))
    except (ValueError, TypeError) as exc:
        raise DisturbanceError(f"disturbance CSV {path.name!r}: column 'time' is not ISO 8601 timestamps ({exc})") \
            from None
    if times.hasnans:
        row = int(np.flatnonzero(times.isna())[0])
        raise DisturbanceError(f"disturbance CSV {path.name!r}: column 'time' is empty at row {row}; expected an ISO "
                               f"8601 timestamp in every row")
    step = (times[1:] - times[:-1]).total_seconds().to_numpy()
    if len(step) and not np.allclose(step, envelope.ts):
        raise DisturbanceError(f"disturbance CSV {path.name!r}: column 'time' must step by {envelope.ts} s, got steps "
                               f"from {step.min()} to {step.max()} s")
    try:
        values = table.loc[:, list(envelope.disturbance_names)].to_numpy(dtype=float)
    except ValueError as exc:
        raise DisturbanceError(f"disturbance CSV {path.name!r} has non-numeric values ({exc})") from None
    return values, times


OUTDOOR_RANGE_C: tuple[float, float] = (-90.0, 60.0)
"""Temperatures the outdoor air may take, degC: beyond the records on Earth; a value outside is a unit mix-up (a
file in K for an envelope in degC) or a missing-value code. Other temperature-valued columns (a hot-water tank, a
supply-air temperature) are not bounded."""


def _check_temperatures(values: np.ndarray, envelope: Envelope, path: Path, *, first: int,
                        times: pd.DatetimeIndex | None) -> None:
    """Raise :class:`DisturbanceError` naming the first outdoor temperature outside :data:`OUTDOOR_RANGE_C`."""
    low, high = OUTDOOR_RANGE_C
    column = envelope.ambient_index
    outside = (values[:, column] < low) | (values[:, column] > high)
    if outside.any():
        row = int(np.flatnonzero(outside)[0])
        at = f" ({times[first + row].isoformat()})" if times is not None else ""
        unit = "K" if envelope.source_temperature_unit == "K" else "degC"
        raise DisturbanceError(
            f"disturbance file {path.name!r}: column {envelope.disturbance_names[column]!r} is "
            f"{values[row, column]:g} degC at row {first + row}{at} of the file ({int(outside.sum())} rows "
            f"outside {low:g} to {high:g} degC); expected temperatures in {unit}, the envelope's unit")


def load_disturbances(path: Path, envelope: Envelope, *, steps: int, horizon: int = 0,
                      start: pd.Timestamp | str | None = None) -> Disturbances:
    """Read ``steps + horizon`` rows of disturbances for ``envelope`` from an ``.npz`` (key ``D``) or a CSV.

    CSV rows carry their own ``time``: the rows from the one at ``start`` (UTC) are read, from the first row if
    ``start`` is None. ``.npz`` rows are placed from ``start`` (default ``DEFAULT_START``) at the envelope's step.
    Measured: the ambient temperature column only, degC. Raises :class:`DisturbanceError` for a missing key or
    column, a wrong shape, NaN, a ``start`` that is not a row of the CSV (the message gives the rows' span), or
    too few rows (the message says how many are needed).
    """
    path = Path(path)
    needed = steps + horizon
    raw, times = _read_table(path, envelope)
    first = 0
    if times is not None and start is not None and len(times):
        stamp = utc_timestamp(start)
        rows = np.flatnonzero(times == stamp)
        if not len(rows):
            raise DisturbanceError(f"disturbance CSV {path.name!r} has no row at {stamp.isoformat()}; its rows run "
                                   f"from {times[0].isoformat()} to {times[-1].isoformat()} every {envelope.ts:g} s"
                                   f" (choose a start inside them)")
        first = int(rows[0])
    if raw.shape[0] - first < needed:
        since = f" from {times[first].isoformat()}" if times is not None and first else ""
        raise DisturbanceError(f"disturbance file {path.name!r} has {raw.shape[0] - first} rows{since}, needs at "
                               f"least {needed} ({steps} simulated steps + {horizon} forecast steps of "
                               f"{envelope.ts:g} s)")
    values = raw[first:first + needed].copy()
    bad = ~np.isfinite(values)
    if bad.any():
        row, column = np.argwhere(bad)[0]
        at = f" ({times[first + row].isoformat()})" if times is not None else ""
        raise DisturbanceError(f"disturbance file {path.name!r}: column {envelope.disturbance_names[column]!r} has "
                               f"NaN/inf at row {first + row}{at} of the file; expected finite values")
    if envelope.source_temperature_unit == "K":
        values[:, list(envelope.temperature_disturbances)] -= KELVIN_OFFSET
    _check_temperatures(values, envelope, path, first=first, times=times)
    if times is None:
        times = pd.date_range(utc_timestamp(DEFAULT_START if start is None else start), periods=needed,
                              freq=pd.Timedelta(seconds=envelope.ts))
    else:
        times = times[first:first + needed]
    measured = values[:, [envelope.ambient_index]]
    return Disturbances(times=times, values=values, measured_names=("ambient_temperature",),
                        measured_units=("degC",), measured=measured,
                        source={"disturbance_file": path.name, "calendar_first": times[0].isoformat(),
                                "calendar_last": times[-1].isoformat()})
