"""The closed-loop harness, one for every controller (dpc over HTTP, rbc, oracle mpc).

Every step k: measure the zone temperatures (with sensor noise), build an
:class:`~emulator.control.observation.Observation` (the measured outputs, applied inputs and measured disturbances
of the past steps, comfort bounds and measured-disturbance forecast for the next N steps; the true state and
disturbances for the oracle only), time ``controller.step(obs) -> u_traj``, apply row 0 (receding horizon; the
actuators clip and count), advance the plant by one step, and log the row (see :mod:`emulator.loop.trajectory`).
"""

from __future__ import annotations

import collections
import time as _time
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from emulator.control.observation import HISTORY_STEPS, Controller, Observation

if TYPE_CHECKING:
    from emulator.loop.trajectory import TrajectoryWriter
    from emulator.plant.disturbances import Disturbances
    from emulator.plant.simulator import Building

__all__ = ["LoopError", "forecast_with_error", "run_loop"]


class LoopError(ValueError):
    """Inputs of the loop disagree (lengths, shapes, names) or a controller answered a bad shape."""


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
    warmup: Controller | None = None,
    warmup_steps: int = 0,
    forecast_noise_k: float = 0.0,
    seed: int = 0,
    progress: bool = True,
) -> int:
    """Run ``warmup_steps`` unlogged steps with ``warmup`` (e.g. the rule-based controller, so that every
    controller starts from the same settled state and measured history), then ``steps`` closed-loop steps with
    ``controller``, writing one row per step to ``writer`` (a :class:`emulator.loop.trajectory.TrajectoryWriter`);
    returns the number of steps logged.

    ``building`` is an :class:`emulator.plant.simulator.Building` (reset here), ``disturbances`` an
    :class:`emulator.plant.disturbances.Disturbances` with at least ``warmup_steps + steps + horizon`` rows from the
    start of the warm-up, ``lower``/``upper`` (T, nz) the comfort bounds on the same time grid, ``u_min``/``u_max``
    (nu,) the actuator limits. Rows are flushed as they are written, so an interruption (KeyboardInterrupt)
    loses nothing that was logged.
    """
    times, values, measured = disturbances.times, disturbances.values, disturbances.measured
    if warmup_steps < 0 or (warmup_steps > 0 and warmup is None):
        raise LoopError(f"warmup_steps must be >= 0 and needs a warmup controller, got {warmup_steps} and {warmup}")
    total = warmup_steps + steps
    need = total + horizon
    for name, array in (("disturbances", values), ("lower", lower), ("upper", upper)):
        if len(array) < need:
            raise LoopError(f"{name} must have at least warmup_steps + steps + horizon = {need} rows, "
                            f"got {len(array)}")
    rng = np.random.default_rng(seed)
    tol = 1e-6 * np.maximum(1.0, np.abs(u_max))
    y = np.asarray(building.reset(), dtype=float)
    history = collections.deque([y.copy()], maxlen=HISTORY_STEPS)
    input_history = collections.deque([np.array(building.last_u_applied, dtype=float)], maxlen=HISTORY_STEPS)
    disturbance_history = collections.deque([np.array(measured[0], dtype=float)], maxlen=HISTORY_STEPS)
    clipped_before = int(building.clipped_entries)
    bar = tqdm(range(total), desc=f"loop {controller.name}", unit="step", disable=not progress, mininterval=2.0)
    for k in bar:
        active = warmup if k < warmup_steps else controller
        window = slice(k, k + horizon)
        bounds = slice(k, k + horizon + 1)  # row 0 = now, rows 1..N for the outputs after each of the N steps
        y_true = np.asarray(building.true_outputs, dtype=float)
        obs = Observation(
            k=k - warmup_steps, time=times[k], y=y.copy(), history=np.array(history),
            input_history=np.array(input_history), disturbance_history=np.array(disturbance_history),
            lower=lower[bounds], upper=upper[bounds],
            forecast=forecast_with_error(measured[window], sigma_k=forecast_noise_k, column=0, rng=rng),
            state=np.array(building.state, dtype=float), disturbances=values[window],
        )
        started = _time.perf_counter()
        u_traj = np.asarray(active.step(obs), dtype=float)
        compute_ms = (_time.perf_counter() - started) * 1000.0
        if u_traj.ndim != 2 or u_traj.shape[1] != len(u_min) or u_traj.shape[0] < 1:
            raise LoopError(f"controller {active.name!r} returned u_traj of shape {u_traj.shape}, "
                            f"expected (n >= 1, nu={len(u_min)})")
        u_cmd = u_traj[0]
        if not np.all(np.isfinite(u_cmd)):
            raise LoopError(f"controller {active.name!r} returned a non-finite action at step {k}: {u_cmd}")
        violations = int(np.sum((u_cmd < u_min - tol) | (u_cmd > u_max + tol)))
        y = np.asarray(building.step(u_cmd, values[k]), dtype=float)
        history.append(y.copy())
        input_history.append(np.array(building.last_u_applied, dtype=float))
        disturbance_history.append(np.array(measured[k], dtype=float))
        clipped_now = int(building.clipped_entries)
        if k >= warmup_steps:
            writer.write(times[k], [
                *obs.y, *y_true, *lower[k], *upper[k],
                *building.last_u_applied, *u_cmd, *measured[k], *building.last_heat_w, building.last_gas_w,
                compute_ms, float(active.last_fallback), violations, clipped_now - clipped_before,
            ])
        clipped_before = clipped_now
    bar.close()
    return steps
