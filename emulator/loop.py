"""The closed-loop harness, one for every controller (dpc over HTTP, rbc, oracle mpc).

Every step k: measure the zone temperatures (with sensor noise), build an :class:`Observation` (comfort bounds and
measured-disturbance forecast for the next N steps; the true state and disturbances for the oracle only), time
``controller.step(obs) -> u_traj``, apply row 0 (receding horizon; the actuators clip and count), advance the
plant by one step, and log the row (see :mod:`emulator.report`).
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pandas as pd
from tqdm import tqdm

if TYPE_CHECKING:
    from emulator.building import Building
    from emulator.disturbances import Disturbances
    from emulator.report import TrajectoryWriter

__all__ = ["Controller", "LoopError", "Observation", "forecast_with_error", "run_loop"]


class LoopError(ValueError):
    """Inputs of the loop disagree (lengths, shapes, names) or a controller answered a bad shape."""


@dataclass(frozen=True)
class Observation:
    """What a controller gets at step k. Shapes (time, dim); row 0 is now."""

    k: int
    """Step index from the start of the run."""
    time: pd.Timestamp
    """UTC time at the start of the step."""
    y: np.ndarray
    """Measured zone temperatures (nz,), degC, with sensor noise."""
    lower: np.ndarray
    """Lower comfort bounds (N, nz), degC."""
    upper: np.ndarray
    """Upper comfort bounds (N, nz), degC."""
    forecast: np.ndarray
    """Forecast of the measured disturbances (N, nm) in ``Disturbances.measured_names`` order (with error if set)."""
    state: np.ndarray
    """True plant state (nx,); only the oracle MPC may use it."""
    disturbances: np.ndarray
    """True disturbance rows (N, nd) the envelope's E multiplies; only the oracle MPC may use them."""


class Controller(Protocol):
    """Anything with ``step(obs) -> u_traj`` (n, nu), row 0 applied now, and ``last_fallback`` (this step fell
    back to the rule-based controller)."""

    name: str
    last_fallback: bool

    def step(self, obs: Observation) -> np.ndarray: ...


def forecast_with_error(measured: np.ndarray, *, sigma_k: float, column: int, rng: np.random.Generator) -> np.ndarray:
    """Add a random-walk error to one column of a forecast (N, nm): zero now, std ``sigma_k`` K at the last row."""
    if sigma_k <= 0:
        return measured
    n = measured.shape[0]
    steps = rng.normal(0.0, sigma_k / np.sqrt(max(n - 1, 1)), size=n)
    steps[0] = 0.0
    noisy = measured.copy()
    noisy[:, column] += np.cumsum(steps)
    return noisy


def run_loop(
    building: Building,
    disturbances: Disturbances,
    controller: Controller,
    writer: TrajectoryWriter,
    *,
    lower: np.ndarray,
    upper: np.ndarray,
    steps: int,
    horizon: int,
    u_min: np.ndarray,
    u_max: np.ndarray,
    forecast_noise_k: float = 0.0,
    seed: int = 0,
    progress: bool = True,
) -> int:
    """Run ``steps`` closed-loop steps, writing one row per step to ``writer`` (a
    :class:`emulator.report.TrajectoryWriter`); returns the number of steps run.

    ``building`` is an :class:`emulator.building.Building` (reset here), ``disturbances`` an
    :class:`emulator.disturbances.Disturbances` with at least ``steps + horizon`` rows, ``lower``/``upper`` (T, nz)
    the comfort bounds on the same time grid, ``u_min``/``u_max`` (nu,) the actuator limits. Rows are flushed as
    they are written, so an interruption (KeyboardInterrupt) loses nothing that was logged.
    """
    times, values, measured = disturbances.times, disturbances.values, disturbances.measured
    need = steps + horizon
    for name, array in (("disturbances", values), ("lower", lower), ("upper", upper)):
        if len(array) < need:
            raise LoopError(f"{name} must have at least steps + horizon = {need} rows, got {len(array)}")
    rng = np.random.default_rng(seed)
    tol = 1e-6 * np.maximum(1.0, np.abs(u_max))
    y = np.asarray(building.reset(), dtype=float)
    clipped_before = int(building.clipped_entries)
    bar = tqdm(range(steps), desc=f"loop {controller.name}", unit="step", disable=not progress, mininterval=2.0)
    for k in bar:
        window = slice(k, k + horizon)
        y_true = np.asarray(building.true_outputs, dtype=float)
        obs = Observation(
            k=k, time=times[k], y=y.copy(), lower=lower[window], upper=upper[window],
            forecast=forecast_with_error(measured[window], sigma_k=forecast_noise_k, column=0, rng=rng),
            state=np.array(building.state, dtype=float), disturbances=values[window],
        )
        started = _time.perf_counter()
        u_traj = np.asarray(controller.step(obs), dtype=float)
        compute_ms = (_time.perf_counter() - started) * 1000.0
        if u_traj.ndim != 2 or u_traj.shape[1] != len(u_min) or u_traj.shape[0] < 1:
            raise LoopError(f"controller {controller.name!r} returned u_traj of shape {u_traj.shape}, "
                            f"expected (n >= 1, nu={len(u_min)})")
        u_cmd = u_traj[0]
        if not np.all(np.isfinite(u_cmd)):
            raise LoopError(f"controller {controller.name!r} returned a non-finite action at step {k}: {u_cmd}")
        violations = int(np.sum((u_cmd < u_min - tol) | (u_cmd > u_max + tol)))
        y = np.asarray(building.step(u_cmd, values[k]), dtype=float)
        clipped_now = int(building.clipped_entries)
        writer.write(times[k], [
            *obs.y, *y_true, *lower[k], *upper[k],
            *building.last_u_applied, *u_cmd, *measured[k], *building.last_heat_w, building.last_gas_w,
            compute_ms, float(controller.last_fallback), violations, clipped_now - clipped_before,
        ])
        clipped_before = clipped_now
    bar.close()
    return steps
