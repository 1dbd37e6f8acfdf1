"""What a controller sees and answers: the :class:`Observation` of step k, and the :class:`Controller` protocol
(``step(obs) -> u_traj``) that the loop (:func:`emulator.loop.harness.run_loop`) drives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pandas as pd

__all__ = ["HISTORY_STEPS", "Controller", "Observation", "bounds_ahead"]

HISTORY_STEPS = 672
"""Rows of measured history an observation carries (a week at 15 min)."""


@dataclass(frozen=True)
class Observation:
    """What a controller gets at step k. Shapes (time, dim); row 0 is now."""

    k: int
    """Step index from the start of the run."""
    time: pd.Timestamp
    """UTC time at the start of the step."""
    y: np.ndarray
    """Measured zone temperatures (nz,), degC, with sensor noise."""
    history: np.ndarray
    """Measured zone temperatures of the last steps (H, nz), degC, oldest first, last row = ``y``
    (H <= ``HISTORY_STEPS``; fewer at the start of a run, warm-up steps included)."""
    input_history: np.ndarray
    """Inputs applied (as the actuators clipped them) over the last steps (H, nu), input units, rows as
    ``history``: row i acted from the time of ``history`` row i-1 to that of row i, so the last row is the input
    applied over the last step, which led to ``y``. The first row of a run (the plant's reset) follows no step:
    there it is the plant's inputs at reset (:attr:`emulator.plant.simulator.Building.last_u_applied`)."""
    disturbance_history: np.ndarray
    """Measured disturbances over the last steps (H, nm) in ``Disturbances.measured_names`` order (the actual
    values, not a forecast), rows as ``input_history``: row i = over the step of ``input_history`` row i. The first
    row of a run follows no step: there it is the first step's."""
    lower: np.ndarray
    """Lower comfort bounds (N + 1, nz), degC: row 0 = now, row i = after i steps (N rows are accepted too)."""
    upper: np.ndarray
    """Upper comfort bounds (N + 1, nz), degC, rows as ``lower``."""
    forecast: np.ndarray
    """Forecast of the measured disturbances (N, nm) in ``Disturbances.measured_names`` order (with error if set)."""
    state: np.ndarray
    """True plant state (nx,); only the oracle MPC may use it."""
    disturbances: np.ndarray
    """True disturbance rows (N, nd) the envelope's E multiplies; only the oracle MPC may use them."""


def bounds_ahead(bounds: np.ndarray, n: int) -> np.ndarray:
    """The bound rows for the predicted outputs y_{k+1..k+n}: rows 1..n of an observation's ``lower`` or ``upper``
    (row 0 is the bound now), the last row repeated when the observation holds fewer. (n, nz)."""
    rows = np.asarray(bounds, dtype=float)
    ahead = rows[1:n + 1]
    if len(ahead) < n:
        ahead = np.vstack([ahead, np.repeat(rows[-1:], n - len(ahead), axis=0)])
    return ahead


class Controller(Protocol):
    """Anything with ``step(obs) -> u_traj`` (n, nu), row 0 applied now, and ``last_fallback`` (this step fell
    back to the rule-based controller)."""

    name: str
    last_fallback: bool

    def step(self, obs: Observation) -> np.ndarray: ...
