"""Benchmark: one year of 15-minute steps (35,040) of the emulator; target < 3 s for a 286-state envelope.

Prints the median wall time of several runs of the step loop (``Building.step``) and of the vectorised path
(``Building.simulate``), for the 286-state variant of the built-in house and the default 150-state house, measured
side by side in one run. Usage: ``python benchmarks/bench_emulator.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable

import numpy as np
import pandas as pd

from emulator.plant.disturbances import builtin_disturbances
from emulator.plant.hydronics import Hydronics
from emulator.plant.simulator import Building
from emulator.plant.six_zone_house import builtin_house

STEPS_PER_YEAR = 365 * 96
TARGET_S = 3.0


def _median_time(run: Callable[[], None], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _year_by_step(building: Building, u: np.ndarray, d: np.ndarray) -> None:
    building.reset()
    for k in range(u.shape[0]):
        building.step(u[k], d[k])


def _year_by_simulate(building: Building, u: np.ndarray, d: np.ndarray) -> None:
    building.reset()
    building.simulate(u, d)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs per figure; the median is printed (default 5)")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"one year = {STEPS_PER_YEAR} steps of 900 s; median of {args.repeats} runs; target < {TARGET_S} s")
    for exterior, interior in ((12, 2), (5, 3)):
        envelope = builtin_house(exterior_layers=exterior, interior_layers=interior)
        hydronics = Hydronics.for_envelope(envelope)
        start = time.perf_counter()
        disturbances = builtin_disturbances(envelope, start=pd.Timestamp("2026-01-01T00:00Z"), steps=STEPS_PER_YEAR)
        weather_s = time.perf_counter() - start
        u = np.column_stack([rng.uniform(20, 80, STEPS_PER_YEAR),
                             rng.uniform(0, 1, (STEPS_PER_YEAR, envelope.nz)) * hydronics.m_max])
        building = Building(envelope, hydronics)
        step_s = _median_time(functools.partial(_year_by_step, building, u, disturbances.values), args.repeats)
        simulate_s = _median_time(functools.partial(_year_by_simulate, building, u, disturbances.values),
                                  args.repeats)
        verdict = "meets" if min(step_s, simulate_s) < TARGET_S else "MISSES"
        print(f"nx={envelope.nx:4d}: Building.step loop {step_s:6.2f} s ({step_s / STEPS_PER_YEAR * 1e6:5.1f} us/step),"
              f" Building.simulate {simulate_s:6.2f} s, ratio {step_s / simulate_s:4.2f}; one year of weather + gains "
              f"{weather_s:5.2f} s; {verdict} the target")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
