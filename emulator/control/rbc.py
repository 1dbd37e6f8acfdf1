"""Rule-based baseline: weather-compensated supply temperature plus a PI valve per zone on the comfort band.

What a house has today, reasonably tuned and generic: every setting is relative to the hydronics limits and the
comfort bounds (no constant of one particular house). The supply temperature follows a heating curve from the
ambient temperature, raised when a zone is still too cold with its valve wide open; each zone's valve (mass
flow) is a PI controller aiming at the lower comfort bound plus a margin, looking ``preheat_h`` ahead so the
zone is warm when the occupied band starts (an optimum-start rule).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emulator.control.config_checks import require_nonnegative, require_positive
from emulator.control.observation import Observation
from emulator.plant.hydronics import Hydronics

__all__ = ["RbcConfig", "RuleBasedController"]


@dataclass(frozen=True)
class RbcConfig:
    """Tuning of the rule-based controller."""

    margin_k: float = 0.3
    """The zone setpoint is the lower comfort bound plus this margin, K."""
    preheat_h: float = 2.0
    """Look-ahead over the comfort schedule: the setpoint is the highest lower bound of the next hours, h."""
    design_ambient_c: float = -12.0
    """Ambient temperature at which the heating curve reaches the maximum supply temperature, degC."""
    curve_exponent: float = 1.3
    """Radiator exponent of the heating curve (1 = linear); the curve bends like radiator output."""
    boost_k_per_k: float = 10.0
    """Supply temperature raise per K of the coldest zone's error, K/K (demand-led correction)."""
    gain_per_k: float = 0.4
    """Proportional gain: share of the maximum mass flow per K of zone error, 1/K."""
    integral_time_h: float = 1.0
    """PI integral time, h."""

    def __post_init__(self) -> None:
        require_positive(self, "preheat_h", "curve_exponent", "gain_per_k", "integral_time_h")
        require_nonnegative(self, "margin_k", "boost_k_per_k")


class RuleBasedController:
    """Heating curve + per-zone PI; ``step(obs) -> u_traj`` (1, nu) with u = [T_supply degC, m_1..m_nz kg/s]."""

    name = "rbc"

    def __init__(self, hydronics: Hydronics, *, ts: float, ambient_column: int = 0,
                 config: RbcConfig | None = None) -> None:
        self.hydronics = hydronics
        self.config = config or RbcConfig()
        self.ts = float(ts)
        self.ambient_column = int(ambient_column)
        self.last_fallback = False
        self._integral: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the integral states."""
        self._integral = None

    def setpoint(self, lower: np.ndarray) -> np.ndarray:
        """Zone setpoints (nz,) degC from the lower bounds (N, nz) of the next steps."""
        ahead = max(1, min(len(lower), int(round(self.config.preheat_h * 3600.0 / self.ts)) + 1))
        return lower[:ahead].max(axis=0) + self.config.margin_k

    def supply_temperature(self, ambient_c: float, room_c: float) -> float:
        """Heating curve: supply temperature, degC, for an ambient and a room target temperature, degC."""
        hyd, cfg = self.hydronics, self.config
        span = max(room_c - cfg.design_ambient_c, 1e-6)
        load = float(np.clip((room_c - ambient_c) / span, 0.0, 1.0))
        supply = room_c + (hyd.supply_max - room_c) * load ** (1.0 / cfg.curve_exponent)
        return float(np.clip(supply, hyd.supply_min, hyd.supply_max))

    def step(self, obs: Observation) -> np.ndarray:
        """The action (1, nu) for this step."""
        hyd, cfg = self.hydronics, self.config
        y = np.asarray(obs.y, dtype=float)
        target = self.setpoint(np.asarray(obs.lower, dtype=float))
        error = target - y
        if self._integral is None or self._integral.shape != y.shape:
            self._integral = np.zeros_like(y)
        ki = cfg.gain_per_k * self.ts / (cfg.integral_time_h * 3600.0)
        raw = cfg.gain_per_k * error + self._integral
        valve = np.clip(raw, 0.0, 1.0)
        # Anti-windup: integrate only where the valve is not saturated in the direction of the error.
        free = ((raw > 0.0) | (error > 0.0)) & ((raw < 1.0) | (error < 0.0))
        self._integral = np.clip(self._integral + np.where(free, ki * error, 0.0), -1.0, 1.0)
        ambient = float(obs.forecast[0, self.ambient_column])
        supply = self.supply_temperature(ambient, float(target.max()))
        supply += cfg.boost_k_per_k * max(float(error.max()), 0.0)
        u = np.concatenate([[supply], valve * np.asarray(hyd.m_max, dtype=float)])
        u = np.clip(u, hyd.u_min, hyd.u_max)
        return u[None, :]
