"""Weather reading (TMY3 and EPW), calendar mapping, facade irradiance, and the built-in disturbances."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from emulator.plant.disturbances import DisturbanceError, builtin_disturbances
from emulator.plant.envelope import Envelope
from emulator.plant.six_zone_house import builtin_house
from emulator.plant.weather import (
    Weather,
    WeatherError,
    plane_irradiance,
    read_weather,
    solar_position,
    weather_on_calendar,
)


@pytest.fixture(scope="module")
def tmy() -> Weather:
    return read_weather()


@pytest.fixture(scope="module")
def house() -> Envelope:
    return builtin_house(exterior_layers=1, interior_layers=1)


def _write_epw(weather: Weather, path: Path) -> Path:
    """The TMY3 rows as an EPW file (35 columns, hours 1..24, 8 header lines)."""
    lines = [f"LOCATION,Test,NC,USA,TMY3,723170,{weather.latitude},{weather.longitude},{weather.utc_offset_h},"
             f"{weather.altitude}"]
    lines += ["DESIGN CONDITIONS,0", "TYPICAL/EXTREME PERIODS,0", "GROUND TEMPERATURES,0",
              "HOLIDAYS/DAYLIGHT SAVINGS,No,0,0,0", "COMMENTS 1,test", "COMMENTS 2,test",
              "DATA PERIODS,1,1,Data,Sunday, 1/ 1,12/31"]
    for stamp, row in weather.hourly.iterrows():
        start = stamp - pd.Timedelta(hours=1)  # EPW hour h covers [h-1, h) of the row's day
        fields = [start.year, start.month, start.day, start.hour + 1, 60, "?", row.temp_air, 0, 50, 101325, 0, 0, 0,
                  row.ghi, row.dni, row.dhi] + [0] * 19
        lines.append(",".join(str(f) for f in fields))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_default_tmy3_is_greensboro(tmy: Weather) -> None:
    assert tmy.path.name == "723170TYA.CSV"
    assert (tmy.latitude, tmy.longitude, tmy.utc_offset_h) == (36.1, -79.95, -5.0)
    assert len(tmy.hourly) == 8760


def test_mid_hour_maps_exactly_onto_the_typical_year_row(tmy: Weather) -> None:
    times = pd.DatetimeIndex([pd.Timestamp("2026-01-15T19:30:00Z"), pd.Timestamp("2030-07-04T16:30:00Z")])
    frame, source = weather_on_calendar(tmy, times)
    local_rows = tmy.hourly.index.tz_localize(None)
    for k, (month, day, hour) in enumerate([(1, 15, 15), (7, 4, 12)]):
        row = tmy.hourly[(local_rows.month == month) & (local_rows.day == day) & (local_rows.hour == hour)].iloc[0]
        assert frame["temp_air"].iloc[k] == pytest.approx(row.temp_air)
        assert frame["ghi"].iloc[k] == pytest.approx(row.ghi)
        assert (source[k].month, source[k].day, source[k].hour) == (month, day, hour)


def test_year_end_wraps_smoothly_and_feb_29_repeats_feb_28(tmy: Weather) -> None:
    times = pd.date_range("2026-12-31T23:00:00-05:00", periods=12, freq="15min").tz_convert("UTC")
    temps = weather_on_calendar(tmy, times)[0]["temp_air"].to_numpy()
    assert np.max(np.abs(np.diff(temps))) < 2.0
    leap = weather_on_calendar(tmy, pd.DatetimeIndex([pd.Timestamp("2028-02-29T17:00Z")]))[0]
    usual = weather_on_calendar(tmy, pd.DatetimeIndex([pd.Timestamp("2027-02-28T17:00Z")]))[0]
    assert leap["temp_air"].iloc[0] == usual["temp_air"].iloc[0]


def test_facade_irradiance_follows_the_sun(tmy: Weather) -> None:
    times = pd.date_range("2026-01-01T00:00Z", periods=96 * 31, freq="15min")
    frame, _ = weather_on_calendar(tmy, times)
    solar = solar_position(tmy, times)
    south = plane_irradiance(frame, solar, tilt_deg=90.0, azimuth_deg=180.0)
    north = plane_irradiance(frame, solar, tilt_deg=90.0, azimuth_deg=0.0)
    flat = plane_irradiance(frame, solar, tilt_deg=0.0, azimuth_deg=180.0)
    night = solar["apparent_zenith"].to_numpy() >= 90.0
    assert np.all(south[night] == 0.0) and np.all(north[night] == 0.0)
    assert south.sum() > 2.0 * north.sum()  # January at 36 N: the south facade gets far more
    day = solar["apparent_zenith"].to_numpy() < 90.0
    # a horizontal plane gets DNI cos(zenith) + DHI: the recorded GHI up to the file's own inconsistency
    assert flat[day].sum() == pytest.approx(frame["ghi"].to_numpy()[day].sum(), rel=0.05)


def test_epw_gives_the_same_weather_as_the_tmy3(tmp_path: Path, tmy: Weather) -> None:
    epw = read_weather(_write_epw(tmy, tmp_path / "station.epw"))
    assert (epw.latitude, epw.utc_offset_h) == (36.1, -5.0)
    times = pd.date_range("2026-03-01T00:00Z", periods=200, freq="15min")
    np.testing.assert_allclose(weather_on_calendar(epw, times)[0].to_numpy(),
                               weather_on_calendar(tmy, times)[0].to_numpy(), atol=1e-9)


def test_bad_weather_files(tmp_path: Path) -> None:
    with pytest.raises(WeatherError, match="does not exist; expected a TMY3 .csv or an EPW .epw file"):
        read_weather(tmp_path / "absent.epw")
    (tmp_path / "junk.csv").write_text("a,b\n1,2\n")
    with pytest.raises(WeatherError, match="is not a readable TMY3/EPW file"):
        read_weather(tmp_path / "junk.csv")


def test_builtin_disturbances_columns_and_gains(house: Envelope, tmy: Weather) -> None:
    start = pd.Timestamp("2026-01-05T05:00Z")  # Monday 00:00 local
    dist = builtin_disturbances(house, start=start, steps=96 * 7, horizon=32, seed=1)
    assert dist.steps == 96 * 7 + 32 and dist.times[0] == start
    assert dist.measured_names == ("ambient_temperature", "global_horizontal_irradiance")
    np.testing.assert_array_equal(dist.measured[:, 0], dist.values[:, house.ambient_index])
    names = house.disturbance_names
    assert np.all(dist.values[:, names.index("ground_temperature")] == pytest.approx(tmy.hourly.temp_air.mean()))
    gains = dist.values[:, [i for i, n in enumerate(names) if n.startswith("internal_gains_")]]
    assert np.all(gains >= 0.0)
    local_hour = (dist.times.hour - 5) % 24
    bedroom = dist.values[:, names.index("internal_gains_bedroom_1")]
    assert bedroom[(local_hour >= 1) & (local_hour < 5)].mean() > 3 * bedroom[(local_hour >= 11) & (local_hour < 15)
                                                                            & (dist.times.day_of_week < 5)].mean()
    again = builtin_disturbances(house, start=start, steps=96 * 7, horizon=32, seed=1)
    other = builtin_disturbances(house, start=start, steps=96 * 7, horizon=32, seed=2)
    np.testing.assert_array_equal(again.values, dist.values)
    assert not np.allclose(other.values, dist.values)
    assert dist.source["weather_first_source_time"] == "1988-01-05T01:00:00-05:00"  # the hour 00:00-01:00


@pytest.mark.parametrize("horizon", [0, 16, 48, 96], ids=lambda h: f"horizon-{h}")
def test_builtin_gains_do_not_depend_on_the_rows_built_past_the_end(house: Envelope, horizon: int) -> None:
    """A run with another forecast horizon builds more rows past its end; its common rows, gains included, must
    be the same weather (they used to be drawn anew whenever the extra rows crossed a local midnight)."""
    start = pd.Timestamp("2026-01-09T00:00Z")
    base = builtin_disturbances(house, start=start, steps=96 * 15, horizon=32, seed=0)
    other = builtin_disturbances(house, start=start, steps=96 * 15, horizon=horizon, seed=0)
    common = min(base.steps, other.steps)
    np.testing.assert_array_equal(other.values[:common], base.values[:common])


def test_builtin_disturbances_refuse_unknown_columns(house: Envelope) -> None:
    envelope = Envelope(A=house.A, B=house.B, E=house.E, C=house.C, ts=house.ts, zone_names=house.zone_names,
                        disturbance_names=("ambient_temperature", "wind_speed", *house.disturbance_names[2:]),
                        ambient_index=0, q_max=house.q_max, x0=house.x0,
                        temperature_disturbances=house.temperature_disturbances)
    with pytest.raises(DisturbanceError, match="cannot produce column 'wind_speed'"):
        builtin_disturbances(envelope, start=pd.Timestamp("2026-01-01T00:00Z"), steps=4)


@pytest.mark.parametrize(("column", "code"), [("temp_air", 99.9), ("dni", 9999.0)], ids=["temperature", "dni"])
def test_epw_missing_value_codes_are_refused(tmp_path: Path, tmy: Weather, column: str, code: float) -> None:
    """EPW writes 99.9 degC and 9999 W/m2 for missing values; read as data they made a 99.9 degC dataset."""
    hourly = tmy.hourly.copy()
    hourly.iloc[100, hourly.columns.get_loc(column)] = code
    path = _write_epw(dataclasses.replace(tmy, hourly=hourly), tmp_path / "gaps.epw")
    with pytest.raises(WeatherError, match=rf"column '{column}' is {code:g} at .* \(1 hours outside .*\); EPW marks "
                                           r"missing values so \(99.9 degC, 9999 W/m2\): fill them in before use"):
        read_weather(path)
