"""Coasting limit around a served policy: no zone is heated above what its comfort band asks for soon.

A policy trained through a learned model hedges against that model's errors: it pre-heats a zone hours before its
occupied band and keeps heating through a set-back, holding the zone well above every bound it will meet. The
measurement shows the hedge. :class:`CoastLimit` cuts the flow of the policy's control for now (row 0) for every
zone already warmer than the highest lower bound of the next ``lookahead_h`` hours plus ``margin_k``, in
proportion to the excess, so that such a zone coasts; the policy's supply temperature, and the flows of zones at or
below that level, pass unchanged. It never adds heat.

Inputs follow the emulator's hydronic layout ``u = [T_supply, m_1 .. m_nz]`` (docs/emulator.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CoastLimit"]


@dataclass(frozen=True)
class CoastLimit:
    """Cut a zone's flow while the zone is warmer than its band needs within ``lookahead_h``.

    For zone i, ``need_i = max(lower_i over the steps t+1 .. t+L) + margin_k`` with ``L`` the look-ahead in steps,
    and ``excess_i = y_i - need_i``; its flow is moved from the policy's value towards the actuator minimum by the
    share ``clip(gain_per_k * excess_i, 0, 1)``: shut at ``1 / gain_per_k`` K above ``need_i``."""

    lookahead_h: float
    """How far ahead the highest lower bound is looked for, h: long enough for the heating to reach a raised band
    in time, short enough that a coming band does not hold the zone warm through the set-back before it."""
    gain_per_k: float = 1.0
    """Share of the flow range (above the minimum) cut per K of excess, 1/K."""
    margin_k: float = 0.0
    """Level above the highest lower bound that counts as warm enough, K (the loop sets the feedback's track)."""

    def __post_init__(self) -> None:
        for name in ("lookahead_h", "gain_per_k"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CoastLimit.{name} must be a finite number > 0, got {value}")
        if not (math.isfinite(self.margin_k) and self.margin_k >= 0):
            raise ValueError(f"CoastLimit.margin_k must be a finite number >= 0, got {self.margin_k}")

    def lookahead_steps(self, ts: float) -> int:
        """The look-ahead in steps of ``ts`` s (at least 1)."""
        return max(1, round(self.lookahead_h * 3600.0 / ts))

    def apply(self, u_now: np.ndarray, y: np.ndarray, lower: np.ndarray, *, u_min: np.ndarray,
              ts: float) -> tuple[np.ndarray, np.ndarray]:
        """The limited control for now and the zones whose flow it cut.

        ``u_now`` (nu,) = [T_supply, m_1 .. m_nz], ``y`` (nz,) measured degC, ``lower`` (>= 2, nz) degC with row 0
        the bound now and row i the bound after i steps (rows past the last count as the last), ``u_min`` (nu,)
        the actuator minimum, ``ts`` the step, s. Returns ((nu,) controls, (nz,) bool)."""
        u_now, y, lower = np.asarray(u_now, float), np.asarray(y, float), np.asarray(lower, float)
        nz = y.shape[0]
        if u_now.shape != (nz + 1,) or lower.ndim != 2 or lower.shape[1] != nz or len(lower) < 2:
            raise ValueError(f"CoastLimit.apply expects u_now ({nz + 1},) = [T_supply, one flow per zone] and lower "
                             f"(>= 2, {nz}); got u_now {u_now.shape}, lower {lower.shape}")
        need = lower[1:self.lookahead_steps(ts) + 1].max(axis=0) + self.margin_k
        cut = np.clip(self.gain_per_k * (y - need), 0.0, 1.0)
        flow_min = np.asarray(u_min, float)[1:]
        limited = u_now.copy()
        limited[1:] = u_now[1:] - (u_now[1:] - flow_min) * cut
        return limited, (cut > 0.0) & (u_now[1:] > flow_min)
