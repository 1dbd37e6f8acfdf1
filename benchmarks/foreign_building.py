#!/usr/bin/env python3
"""A building the project was not built on, for the main job's other-building path (docs/benchmarks.md).

    python benchmarks/foreign_building.py --out /tmp/foreign
    make demo ENVELOPE=/tmp/foreign/building.npz DISTURBANCES=/tmp/foreign/weather.csv LOOP_START=2027-01-20

Writes, in the formats of docs/emulator.md:

* ``building.npz``: four zones (hall, study, den, loft) of two nodes each (room air, building mass), coupled to
  each other and to the outside, in continuous time and in kelvin (the loader converts both); each zone's radiator
  is sized for -15 degC outside; south windows let in part of the global irradiance, to air and mass.
* ``weather.csv``: ``t_out`` (K) and ``sun_south`` (W/m2) every 15 minutes from 2026-10-01 to 2027-03-01 UTC, from
  the typical-year file of Sand Point, Alaska (pvlib's ``703165TY.csv``, placed by its local standard time UTC-9),
  a climate the built-in house's Greensboro weather does not resemble. A CSV carries no station offset, so the
  loops' comfort schedules run in UTC on it unless ``--timezone`` says otherwise.

With ``make demo``'s defaults the identification data are the CSV's first 90 days (2026-10-01 to 2026-12-30) and
the loops run from ``LOOP_START`` on weather those days do not contain.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pvlib

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from emulator.plant.weather import read_weather, weather_on_calendar  # noqa: E402

ZONES = ("hall", "study", "den", "loft")
AIR_CAPACITY = np.array([3e6, 1.5e6, 2e6, 2.5e6])
"""J/K per zone."""
MASS_CAPACITY = np.array([4e7, 2e7, 3e7, 5e7])
"""J/K per zone."""
AIR_TO_OUTSIDE = np.array([110.0, 60.0, 80.0, 140.0])
"""W/K: windows, infiltration."""
MASS_TO_OUTSIDE = np.array([25.0, 15.0, 20.0, 40.0])
"""W/K: walls and roof."""
AIR_TO_MASS = np.array([500.0, 300.0, 350.0, 450.0])
"""W/K."""
WINDOW_M2 = np.array([3.0, 2.0, 2.5, 1.0])
"""Effective south window area per zone, m2 (60 % of the sun to the air, 40 % to the mass)."""
ZONE_LINKS = ((0, 1, 60.0), (1, 2, 40.0), (2, 3, 30.0), (0, 3, 20.0))
"""(zone, zone, W/K) through internal walls and doors."""
KELVIN = 273.15


def envelope_matrices() -> dict[str, np.ndarray]:
    """The ``.npz`` keys of the building: A (8, 8) 1/s, B (8, 4) K/J, E (8, 2), C (4, 8), q_max (4,) W, ..."""
    nz = len(ZONES)
    conductance = np.zeros((2 * nz, 2 * nz))
    drive = np.zeros((2 * nz, 2))
    heat = np.zeros((2 * nz, nz))
    output = np.zeros((nz, 2 * nz))
    for i in range(nz):
        air, mass = 2 * i, 2 * i + 1
        conductance[air, mass] = conductance[mass, air] = AIR_TO_MASS[i]
        conductance[air, air] -= AIR_TO_MASS[i] + AIR_TO_OUTSIDE[i]
        conductance[mass, mass] -= AIR_TO_MASS[i] + MASS_TO_OUTSIDE[i]
        drive[air, 0], drive[mass, 0] = AIR_TO_OUTSIDE[i], MASS_TO_OUTSIDE[i]
        drive[air, 1], drive[mass, 1] = 0.6 * WINDOW_M2[i], 0.4 * WINDOW_M2[i]
        heat[air, i] = 1.0
        output[i, air] = 1.0
    for i, j, g in ZONE_LINKS:
        a, b = 2 * i, 2 * j
        conductance[a, b] += g
        conductance[b, a] += g
        conductance[a, a] -= g
        conductance[b, b] -= g
    capacity = np.column_stack([AIR_CAPACITY, MASS_CAPACITY]).ravel()
    q_max = 1.6 * (AIR_TO_OUTSIDE + MASS_TO_OUTSIDE) * (21.0 + 15.0)  # 60 % above the -15 degC design load
    return {"A": conductance / capacity[:, None], "B": heat / capacity[:, None], "E": drive / capacity[:, None],
            "C": output, "continuous": np.array(True), "temperature_unit": np.array("K"),
            "ambient_index": np.array(0), "q_max": q_max, "zone_names": np.array(ZONES),
            "disturbance_names": np.array(["t_out", "sun_south"]), "x0": np.full(2 * nz, 20.0 + KELVIN)}


def weather(start: str = "2026-10-01", stop: str = "2027-03-01") -> pd.DataFrame:
    """``time`` (UTC), ``t_out`` (K), ``sun_south`` (W/m2, half the global irradiance) every 15 min: the typical-year
    rows of Sand Point AK placed on the UTC calendar by their local standard time (UTC-9) and interpolated, as the
    built-in weather is (``emulator.plant.weather.weather_on_calendar``)."""
    source = read_weather(Path(pvlib.__file__).parent / "data" / "703165TY.csv")
    times = pd.date_range(start, stop, freq="15min", tz="UTC")
    frame, _ = weather_on_calendar(source, times)
    return pd.DataFrame({"time": [t.isoformat() for t in times], "t_out": frame["temp_air"].to_numpy() + KELVIN,
                         "sun_south": 0.5 * frame["ghi"].to_numpy()})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="directory to write building.npz and weather.csv to")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    np.savez(args.out / "building.npz", **envelope_matrices())
    table = weather()
    table.to_csv(args.out / "weather.csv", index=False)
    ambient = table["t_out"] - KELVIN
    print(f"wrote {args.out / 'building.npz'} ({len(ZONES)} zones, {2 * len(ZONES)} states) and "
          f"{args.out / 'weather.csv'} ({len(table)} rows, {table['time'].iloc[0]} to {table['time'].iloc[-1]}, "
          f"outside {ambient.min():.1f} to {ambient.max():.1f} degC, mean {ambient.mean():.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
