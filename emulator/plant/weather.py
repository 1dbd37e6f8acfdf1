"""Real typical-year weather (TMY3 shipped with pvlib, or a user's EPW/TMY3 file) mapped onto any calendar period.

Nothing is downloaded: the default file is pvlib's ``723170TYA.CSV`` (Greensboro NC, 36.1 N, 79.95 W). Hourly
values (TMY3 and EPW label the end of the averaging hour, so they are placed at mid-hour) are mapped by time of
year in the station's local standard time onto the requested UTC times (Feb 29 repeats Feb 28), interpolated
linearly (periodically, December wraps into January), and turned into irradiance on tilted planes with pvlib's solar
position and the isotropic-sky transposition.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib

__all__ = [
    "DEFAULT_WEATHER",
    "Weather",
    "WeatherError",
    "plane_irradiance",
    "read_weather",
    "solar_position",
    "weather_on_calendar",
]

DEFAULT_WEATHER = Path(pvlib.__file__).parent / "data" / "723170TYA.CSV"
_COLUMNS = ("temp_air", "ghi", "dni", "dhi")
_RANGES: dict[str, tuple[float, float]] = {"temp_air": (-90.0, 60.0), "ghi": (0.0, 1500.0), "dni": (0.0, 1500.0),
                                          "dhi": (0.0, 1500.0)}
"""Physical range of each column (degC, W/m2: beyond records and the solar constant); EPW's missing-value codes
(99.9, 9999) lie outside."""
_YEAR_S = 365 * 86400


class WeatherError(ValueError):
    """A weather file cannot be read or lacks a needed column; the message names the file and the column."""


@dataclass(frozen=True)
class Weather:
    """One typical year of hourly weather."""

    path: Path
    """The file it was read from."""
    latitude: float
    """Station latitude, degrees north."""
    longitude: float
    """Station longitude, degrees east."""
    altitude: float
    """Station altitude, m."""
    utc_offset_h: float
    """Local standard time minus UTC, hours."""
    hourly: pd.DataFrame
    """Hourly rows labelled by the end of their hour, original (per-month source year) local timestamps; columns
    temp_air degC, ghi/dni/dhi W/m2."""


def read_weather(path: Path | None = None) -> Weather:
    """Read a TMY3 (``.csv``) or EPW (``.epw``) file with ``pvlib.iotools``; default: pvlib's Greensboro TMY3."""
    path = DEFAULT_WEATHER if path is None else Path(path)
    if not path.is_file():
        raise WeatherError(f"weather file {str(path)!r} does not exist; expected a TMY3 .csv or an EPW .epw file")
    try:
        if path.suffix.lower() == ".epw":
            data, meta = pvlib.iotools.read_epw(path)
            data.index = data.index + pd.Timedelta(hours=1)  # pvlib: EPW rows by hour start, TMY3 by end
            offset = float(meta["TZ"])
        else:
            data, meta = pvlib.iotools.read_tmy3(path, map_variables=True)
            offset = float(meta["TZ"])
    except (OSError, ValueError, KeyError, IndexError) as exc:
        raise WeatherError(f"weather file {str(path)!r} is not a readable TMY3/EPW file ({exc})") from None
    missing = [c for c in _COLUMNS if c not in data.columns]
    if missing:
        raise WeatherError(f"weather file {path.name!r} lacks columns {missing}; expected {list(_COLUMNS)}")
    hourly = data.loc[:, list(_COLUMNS)].astype(float)
    for column in _COLUMNS:
        values = hourly[column].to_numpy()
        if not np.all(np.isfinite(values)):
            raise WeatherError(f"weather file {path.name!r}: column {column!r} has NaN or inf values")
        low, high = _RANGES[column]
        outside = (values < low) | (values > high)
        if outside.any():
            row = int(np.flatnonzero(outside)[0])
            raise WeatherError(f"weather file {path.name!r}: column {column!r} is {values[row]:g} at "
                               f"{hourly.index[row]} ({int(outside.sum())} hours outside {low:g} to {high:g}); EPW "
                               f"marks missing values so (99.9 degC, 9999 W/m2): fill them in before use")
    if len(hourly) < 24 * 364:
        raise WeatherError(f"weather file {path.name!r} must hold a full year of hourly rows, got {len(hourly)}")
    return Weather(path=path, latitude=float(meta["latitude"]), longitude=float(meta["longitude"]),
                   altitude=float(meta.get("altitude", 0.0)), utc_offset_h=offset, hourly=hourly)


def _time_of_year_s(local_naive: pd.DatetimeIndex) -> np.ndarray:
    """Seconds since Jan 1 00:00 of a 365-day year (Feb 29 repeats Feb 28)."""
    day = local_naive.day_of_year.to_numpy() - 1
    day = day - ((local_naive.is_leap_year) & (day >= 59)).astype(int)
    seconds = (local_naive.hour.to_numpy() * 3600 + local_naive.minute.to_numpy() * 60
               + local_naive.second.to_numpy())
    return (day * 86400 + seconds).astype(float)


def _local(times: pd.DatetimeIndex, utc_offset_h: float) -> pd.DatetimeIndex:
    return (times.tz_convert("UTC") + pd.Timedelta(hours=utc_offset_h)).tz_localize(None)


def weather_on_calendar(weather: Weather, times: pd.DatetimeIndex) -> tuple[pd.DataFrame, pd.DatetimeIndex]:
    """Weather at the UTC ``times`` (T,): a frame (T, 4) of temp_air/ghi/dni/dhi and the source timestamps (T,).

    The source timestamps are the labels (end of hour, original year) of the typical-year rows whose hour contains
    each time, so a dataset can record which weather it used.
    """
    if times.tz is None:
        raise WeatherError("times must be timezone-aware (UTC), got naive timestamps")
    source_local = weather.hourly.index.tz_localize(None) if weather.hourly.index.tz is not None \
        else weather.hourly.index
    centre = _time_of_year_s(source_local - pd.Timedelta(minutes=30))
    order = np.argsort(centre, kind="stable")
    toy = centre[order]
    target = _time_of_year_s(_local(times, weather.utc_offset_h))
    grid = np.concatenate([[toy[-1] - _YEAR_S], toy, [toy[0] + _YEAR_S]])
    out = {}
    for column in _COLUMNS:
        values = weather.hourly[column].to_numpy()[order]
        out[column] = np.interp(target, grid, np.concatenate([[values[-1]], values, [values[0]]]))
    containing = np.clip(np.searchsorted(toy + 1800.0, target, side="right"), 0, len(toy) - 1)
    return pd.DataFrame(out, index=times), weather.hourly.index[order[containing]]


def solar_position(weather: Weather, times: pd.DatetimeIndex) -> pd.DataFrame:
    """(T,) pvlib solar position at the station for UTC ``times``: columns apparent_zenith, azimuth (degrees)."""
    return pvlib.solarposition.get_solarposition(times, weather.latitude, weather.longitude,
                                                 altitude=weather.altitude)


def plane_irradiance(frame: pd.DataFrame, solar: pd.DataFrame, *, tilt_deg: float, azimuth_deg: float,
                     albedo: float = 0.2) -> np.ndarray:
    """(T,) total irradiance on a plane, W/m2 (isotropic sky + ground reflection); azimuth 0 = north, 90 = east.

    Zero while the sun is below the horizon.

    ``frame`` is the output of :func:`weather_on_calendar` (ghi/dni/dhi columns), ``solar`` of :func:`solar_position`.
    """
    poa = pvlib.irradiance.get_total_irradiance(
        surface_tilt=tilt_deg, surface_azimuth=azimuth_deg, solar_zenith=solar["apparent_zenith"],
        solar_azimuth=solar["azimuth"], dni=frame["dni"], ghi=frame["ghi"], dhi=frame["dhi"], albedo=albedo,
        model="isotropic",
    )
    total = np.nan_to_num(poa["poa_global"].to_numpy(dtype=float), nan=0.0).clip(min=0.0)
    return np.where(solar["apparent_zenith"].to_numpy() < 90.0, total, 0.0)  # hourly means smear past sunset
