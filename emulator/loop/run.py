"""One closed-loop run of a controller on a plant, written as a report directory.

``run_and_report`` is what ``python -m emulator loop`` and the benchmarks that bring their own controller share:
the building with its sensor noise, the loop with its rule-based warm-up (``emulator.loop.harness.run_loop``), and the
report: ``trajectory.csv`` (every step, flushed as it goes), ``kpis.json`` and ``plot.png``
(``emulator.loop.trajectory``). An interruption (KeyboardInterrupt; the loop command maps SIGTERM to it) ends the run
early; the report of the steps so far is still written, marked ``"complete": false``. A previous run's ``kpis.json``
and ``plot.png`` in the directory are removed first, so they never stand beside another run's trajectory.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from emulator.control.observation import Controller
from emulator.control.rbc import RuleBasedController
from emulator.loop.comfort import ComfortConfig, comfort_bounds
from emulator.loop.harness import run_loop
from emulator.loop.trajectory import (
    Kpis,
    TrajectoryWriter,
    kpis_from_trajectory,
    plot_trajectory,
    read_trajectory,
    trajectory_columns,
    write_kpis,
)
from emulator.plant.disturbances import Disturbances
from emulator.plant.envelope import Envelope
from emulator.plant.hydronics import Hydronics
from emulator.plant.simulator import Building

__all__ = ["LoopPlant", "RunReport", "run_and_report", "steps_in"]


def steps_in(days: float, ts: float) -> int:
    """Steps of ``ts`` seconds in ``days`` days, rounded."""
    return int(round(days * 86_400.0 / ts))


@dataclass(frozen=True)
class LoopPlant:
    """Everything of a closed-loop run but the controller."""

    envelope: Envelope
    hydronics: Hydronics
    disturbances: Disturbances
    """Rows from the start of the warm-up: at least ``warmup_steps + steps + horizon``."""
    comfort: ComfortConfig
    start: pd.Timestamp
    """First logged step, UTC (the warm-up ends here)."""
    days: float
    """Logged days."""
    warmup_days: float
    """Unlogged days before ``start``, run by the rule-based controller."""
    noise_sigma_k: float = 0.05
    """Sensor noise std, K."""
    seed: int = 0
    """Seed of the sensor noise and the forecast error."""

    def __post_init__(self) -> None:
        times = self.disturbances.times
        if len(times) > self.warmup_steps and times[self.warmup_steps] != self.start:
            raise ValueError(f"LoopPlant: the disturbances' row after the {self.warmup_steps} warm-up steps is at "
                             f"{times[self.warmup_steps].isoformat()}, expected start {self.start.isoformat()} (read "
                             f"them from start minus the warm-up)")

    @property
    def steps(self) -> int:
        """Logged closed-loop steps."""
        return steps_in(self.days, self.envelope.ts)

    @property
    def warmup_steps(self) -> int:
        """Warm-up steps."""
        return steps_in(self.warmup_days, self.envelope.ts)

    def rule_based(self) -> RuleBasedController:
        """The plant's rule-based controller (the warm-up's, and the DPC client's fallback)."""
        return RuleBasedController(self.hydronics, ts=self.envelope.ts, ambient_column=0)


@dataclass(frozen=True)
class RunReport:
    """What :func:`run_and_report` wrote."""

    kpis: Kpis
    payload: dict[str, Any]
    """The contents of ``kpis.json``."""
    complete: bool
    """False when the run was interrupted."""


def run_and_report(controller: Controller, plant: LoopPlant, out: Path, /, *, horizon: int, title: str,
                   warmup: Controller | None = None, forecast_noise_k: float = 0.0, progress: bool = True,
                   details: Callable[[], Mapping[str, Any]] = dict, **extra: Any) -> RunReport:
    """Run ``controller`` in closed loop on ``plant`` and write ``out``/{trajectory.csv, kpis.json, plot.png}.

    ``horizon``: rows of bounds and forecast per observation (the controller's N); ``title`` heads the plot (the
    energy, discomfort and steps are appended); ``warmup`` runs the warm-up (default: a fresh
    :meth:`LoopPlant.rule_based`; pass the controller's own rule-based fallback to let it carry its state over);
    ``extra``, and what ``details()`` returns after the run (the controller's own record: fallback reasons, solve
    times, ...), go into ``kpis.json`` beside the KPIs and the run's settings (start, days, warm-up, seed, horizon,
    forecast noise, zones, comfort time zone).
    """
    settings = {"complete", "start", "days", "warmup_days", "seed", "horizon", "forecast_noise_k", "zones",
                "comfort_timezone"}
    clash = sorted(settings & extra.keys())
    if clash:
        raise ValueError(f"run_and_report: extra {clash} would overwrite the run's own settings in kpis.json; expected "
                         f"other names")
    envelope, hydronics, disturbances = plant.envelope, plant.hydronics, plant.disturbances
    lower, upper = comfort_bounds(envelope.zone_names, disturbances.times, config=plant.comfort)
    building = Building(envelope, hydronics, noise_sigma_k=plant.noise_sigma_k, seed=plant.seed)
    columns = trajectory_columns(envelope.zone_names, hydronics.input_names, hydronics.input_units,
                                 disturbances.measured_names, disturbances.measured_units)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("kpis.json", "plot.png"):  # a previous run's: never beside this run's trajectory
        (out / stale).unlink(missing_ok=True)
    complete = True
    with TrajectoryWriter(out / "trajectory.csv", columns) as writer:
        try:
            run_loop(building, disturbances, controller, writer, lower=lower, upper=upper, steps=plant.steps,
                     horizon=horizon, u_min=hydronics.u_min, u_max=hydronics.u_max,
                     warmup=warmup if warmup is not None else plant.rule_based(),
                     warmup_steps=plant.warmup_steps, forecast_noise_k=forecast_noise_k, seed=plant.seed,
                     progress=progress)
        except KeyboardInterrupt:
            complete = False
    frame = read_trajectory(out / "trajectory.csv")
    kpis = kpis_from_trajectory(frame, ts=envelope.ts)
    record = dict(details())
    clash = sorted((settings | extra.keys()) & record.keys())  # kept out, so that the report is still written
    payload = write_kpis(out / "kpis.json", kpis, complete=complete, start=plant.start.isoformat(), days=plant.days,
                         warmup_days=plant.warmup_days, seed=plant.seed, horizon=horizon,
                         forecast_noise_k=forecast_noise_k, zones=list(envelope.zone_names),
                         comfort_timezone=plant.comfort.timezone, **extra,
                         **{key: value for key, value in record.items() if key not in clash})
    if len(frame):
        plot_trajectory(frame, out / "plot.png", title=f"{title}: {kpis.energy_kwh:.1f} kWh, "
                        f"{kpis.discomfort_kh_per_zone:.2f} K h/zone, {kpis.steps} steps")
    if clash:
        raise ValueError(f"run_and_report: details() returned {clash}, names kpis.json already has; they were left "
                         f"out of {out / 'kpis.json'}")
    return RunReport(kpis=kpis, payload=payload, complete=complete)
