"""Closed-loop key performance indicators, computed from the logged trajectory.

Conventions: row k of the log holds the zone temperatures at the start of step k and the gas power burnt during
step k, so every integral is a left Riemann sum with step ``ts``. Comfort KPIs use the true (noise-free) zone air
temperatures, not the noisy measurements the controller saw. A known one-step edge of that convention: row 0's
temperatures are the warm-up's result (the same for every controller) and the temperatures after the last step,
the result of the last action, are not scored; over a 14-day run that is 1 of 1,344 steps.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Kpis", "KpiError", "compute_kpis", "violation_k"]


class KpiError(ValueError):
    """The arrays given to :func:`compute_kpis` disagree in shape or are not finite; the message names the array."""


@dataclass(frozen=True)
class Kpis:
    """The KPIs of one closed-loop run (``kpis.json``)."""

    energy_kwh: float
    """Boiler gas energy over the run, kWh."""
    discomfort_kh: float
    """Sum over zones of the time integral of max(lower - y, 0, y - upper), K h (true zone temperatures)."""
    discomfort_kh_per_zone: float
    """``discomfort_kh`` divided by the number of zones, K h per zone (as BOPTEST's ``tdis_tot``)."""
    max_violation_k: float
    """Largest comfort-band violation of any zone at any step, K."""
    comfort_fraction: float
    """Share of zone-steps inside the comfort band, 0..1."""
    input_violations: int
    """Entries of the commanded inputs (row 0) outside the actuator limits before clipping; must be 0."""
    clipped_entries: int
    """Entries the actuators clipped (equal to ``input_violations`` unless within the tolerance)."""
    fallback_steps: int
    """Steps at which the controller fell back to the rule-based controller."""
    steps: int
    """Number of control steps logged."""
    compute_ms_p50: float
    """Median controller time per step, ms (for dpc the HTTP round trip)."""
    compute_ms_p99: float
    """99th percentile of the controller time per step, ms."""
    hours: float
    """Simulated time covered, h."""

    def to_dict(self) -> dict[str, float | int]:
        """Plain dict for JSON."""
        return asdict(self)


def violation_k(y: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Comfort violation max(lower - y, 0, y - upper), K, element-wise over (T, nz) arrays."""
    return np.maximum(np.maximum(lower - y, 0.0), y - upper)


def _check(name: str, array: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(array, dtype=float)
    if array.shape != shape:
        raise KpiError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise KpiError(f"{name} must be finite, got {int(np.sum(~np.isfinite(array)))} non-finite entries")
    return array


def compute_kpis(
    y_true: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    gas_w: np.ndarray,
    compute_ms: np.ndarray,
    *,
    ts: float,
    input_violations: int = 0,
    clipped_entries: int = 0,
    fallback_steps: int = 0,
) -> Kpis:
    """KPIs from a trajectory of T steps: ``y_true``, ``lower``, ``upper`` (T, nz) degC, ``gas_w`` (T,) W and
    ``compute_ms`` (T,) ms; ``ts`` is the step, s."""
    y_true = np.asarray(y_true, dtype=float)
    if y_true.ndim != 2:
        raise KpiError(f"y_true must be 2-D (time, zone), got shape {y_true.shape}")
    steps, nz = y_true.shape
    y_true = _check("y_true", y_true, (steps, nz))
    lower = _check("lower", lower, (steps, nz))
    upper = _check("upper", upper, (steps, nz))
    gas_w = _check("gas_w", gas_w, (steps,))
    compute_ms = _check("compute_ms", compute_ms, (steps,))
    if not ts > 0:
        raise KpiError(f"ts must be > 0 s, got {ts}")
    hours_per_step = ts / 3600.0
    violation = violation_k(y_true, lower, upper)
    discomfort = float(violation.sum() * hours_per_step)
    empty = steps == 0
    return Kpis(
        energy_kwh=float(gas_w.sum() * hours_per_step / 1000.0),
        discomfort_kh=discomfort,
        discomfort_kh_per_zone=discomfort / nz if nz else 0.0,
        max_violation_k=0.0 if empty else float(violation.max(initial=0.0)),
        comfort_fraction=1.0 if empty or nz == 0 else float(np.mean(violation <= 0.0)),
        input_violations=int(input_violations),
        clipped_entries=int(clipped_entries),
        fallback_steps=int(fallback_steps),
        steps=int(steps),
        compute_ms_p50=0.0 if empty else float(np.percentile(compute_ms, 50)),
        compute_ms_p99=0.0 if empty else float(np.percentile(compute_ms, 99)),
        hours=float(steps * hours_per_step),
    )
