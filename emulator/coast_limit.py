"""Coasting limit around a served policy: no zone is heated above what its comfort band asks for soon.

A policy trained through a learned model hedges against that model's errors: it pre-heats a zone hours before its
occupied band and keeps heating through a set-back, holding the zone well above every bound it will meet. The
measurement shows the hedge. :class:`CoastLimit` cuts the flow of the policy's control for now (row 0) for every
zone already warmer than the highest lower bound of its look-ahead plus ``margin_k``, in proportion to the excess,
so that such a zone coasts; the policy's supply temperature, and the flows of zones at or below that level, pass
unchanged. It only ever lowers a flow.

The look-ahead is per zone. With ``adapt_h_per_k`` > 0 it learns, like a building management system's adaptive
optimum start, how early each zone must be let heat: whenever a zone's lower bound rises, its look-ahead grows by
that many hours per K the zone is below the new ``lower + margin_k`` then, and shrinks per K it is above.

Inputs follow the emulator's hydronic layout ``u = [T_supply, m_1 .. m_nz]`` (docs/emulator.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from emulator.fields import require_nonnegative, require_positive

__all__ = ["CoastLimit"]


@dataclass(frozen=True)
class CoastLimit:
    """Cut a zone's flow while the zone is warmer than its band needs within its look-ahead.

    For zone i with look-ahead ``L_i`` steps, ``need_i = max(lower_i over the steps t+1 .. t+L_i) + margin_k`` and
    ``excess_i = y_i - need_i``; its flow is moved from the policy's value towards the actuator minimum by the
    share ``clip(gain_per_k * excess_i, 0, 1)``: shut at ``1 / gain_per_k`` K above ``need_i``."""

    lookahead_h: float
    """Look-ahead of every zone at the start, h (with ``adapt_h_per_k`` 0, throughout): long enough for the heating
    to reach a raised band in time, short enough that a coming band does not hold the zone warm through the
    set-back before it."""
    gain_per_k: float = 1.0
    """Share of the flow range (above the minimum) cut per K of excess, 1/K."""
    margin_k: float = 0.0
    """Level above the highest lower bound that counts as warm enough, K (the loop sets the feedback's track)."""
    adapt_h_per_k: float = 0.0
    """Change of a zone's look-ahead at each rise of its lower bound, h per K that the zone is below (longer) or
    above (shorter) the new ``lower + margin_k`` at that step; kept within 1 step and ``max_steps`` (the client:
    the N steps of bounds a request carries). 0 = fixed."""

    def __post_init__(self) -> None:
        require_positive(self, "lookahead_h", "gain_per_k")
        require_nonnegative(self, "margin_k", "adapt_h_per_k")

    def lookahead_steps(self, ts: float) -> int:
        """The starting look-ahead in steps of ``ts`` s (at least 1)."""
        return max(1, round(self.lookahead_h * 3600.0 / _step_s(ts)))

    def adapt(self, lookahead: np.ndarray, y: np.ndarray, lower_now: np.ndarray, lower_before: np.ndarray, *,
              ts: float, max_steps: int) -> np.ndarray:
        """The look-ahead (nz,) steps after this step: ``lookahead`` (nz,) steps, changed for the zones whose
        lower bound rose from ``lower_before`` (nz,) to ``lower_now`` (nz,) degC, by the distance of the measured
        ``y`` (nz,) degC below ``lower_now + margin_k``; within 1 .. ``max_steps`` steps of ``ts`` s."""
        y = _zone_values(y)
        nz = y.shape[0]
        lookahead = _steps(lookahead, nz)
        lower_now, lower_before = _finite("lower_now", lower_now), _finite("lower_before", lower_before)
        if lower_now.shape != (nz,) or lower_before.shape != (nz,):
            raise ValueError(f"CoastLimit.adapt expects y, lower_now and lower_before of one value per zone ({nz},); "
                             f"got {y.shape}, {lower_now.shape}, {lower_before.shape}")
        if max_steps < 1:
            raise ValueError(f"CoastLimit.adapt expects max_steps >= 1, got {max_steps}")
        rose = lower_now > lower_before
        change = self.adapt_h_per_k * 3600.0 / _step_s(ts) * (lower_now + self.margin_k - y)
        return np.where(rose, np.clip(lookahead + change, 1.0, float(max_steps)), lookahead)

    @staticmethod
    def effective_steps(lookahead: np.ndarray) -> np.ndarray:
        """The whole steps (nz,) a look-ahead (nz,) of fractional steps reads: rounded (half to even), at least 1."""
        return np.maximum(1, np.round(np.asarray(lookahead, float))).astype(int)

    def apply(self, u_now: np.ndarray, y: np.ndarray, lower: np.ndarray, *, u_min: np.ndarray, ts: float,
              lookahead: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The limited control for now and the zones whose flow it cut.

        ``u_now`` (nu,) = [T_supply, m_1 .. m_nz], ``y`` (nz,) measured degC, ``lower`` (>= 2, nz) degC with row 0
        the bound now and row i the bound after i steps (a look-ahead past the last row reads up to the last),
        ``u_min`` (nu,) the actuator minimum, ``ts`` the step, s, ``lookahead`` (nz,) steps per zone (default: the
        starting look-ahead; fractional steps are rounded, see :meth:`effective_steps`). Returns ((nu,) controls,
        (nz,) bool)."""
        u_now, y, lower = np.asarray(u_now, float), _zone_values(y), _finite("lower", lower)
        u_min = np.asarray(u_min, float)
        nz = y.shape[0]
        if (u_now.shape != (nz + 1,) or u_min.shape != (nz + 1,) or lower.ndim != 2 or lower.shape[1] != nz
                or len(lower) < 2):
            raise ValueError(f"CoastLimit.apply expects u_now and u_min ({nz + 1},) = [T_supply, one flow per zone] "
                             f"and lower (>= 2, {nz}); got u_now {u_now.shape}, u_min {u_min.shape}, lower "
                             f"{lower.shape}")
        steps = np.full(nz, self.lookahead_steps(ts)) if lookahead is None else _steps(lookahead, nz)
        ahead = np.arange(1, len(lower))[:, None] <= self.effective_steps(steps)[None, :]
        need = np.where(ahead, lower[1:], -np.inf).max(axis=0) + self.margin_k
        flow, flow_min = u_now[1:], u_min[1:]
        cut = np.where(flow > flow_min, np.clip(self.gain_per_k * (y - need), 0.0, 1.0), 0.0)
        limited = u_now.copy()
        limited[1:] = flow - (flow - flow_min) * cut
        return limited, cut > 0.0


def _step_s(ts: float) -> float:
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"CoastLimit: the step ts must be a finite number > 0 s, got {ts}")
    return float(ts)


def _steps(lookahead: np.ndarray, nz: int) -> np.ndarray:
    steps = np.asarray(lookahead, float)
    if steps.shape != (nz,) or not np.all(np.isfinite(steps)) or np.any(steps < 0):
        raise ValueError(f"CoastLimit: lookahead must be ({nz},) finite steps >= 0, one per zone; got "
                         f"{steps.tolist()} of shape {steps.shape}")
    return steps


def _zone_values(y: np.ndarray) -> np.ndarray:
    """The measured ``y`` as finite (nz,) degC, the length that sets the zone count of every other argument."""
    values = _finite("y", y)
    if values.ndim != 1:
        raise ValueError(f"CoastLimit: y must be one temperature per zone, (nz,) degC; got shape {values.shape}")
    return values


def _finite(name: str, values: np.ndarray) -> np.ndarray:
    array = np.asarray(values, float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"CoastLimit: {name} must be finite degC, got {array.tolist()}")
    return array
