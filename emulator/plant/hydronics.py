"""Central gas boiler and one radiator per zone: inputs ``u = [T_supply degC, m_1..m_nz kg/s]`` -> heat per zone, W.

Radiator model (effectiveness / NTU, water side): ``q_i = m_i c_p (T_supply - T_return,i)`` with
``T_return,i = T_zone,i + (T_supply - T_zone,i) exp(-UA_i / (m_i c_p))``, so the return temperature lies between
the zone and the supply temperature, ``q_i`` is zero for ``m_i = 0`` or ``T_supply <= T_zone,i``, and bilinear-like
in (flow, supply temperature). ``UA_i`` and ``m_max,i`` are sized so that the zone's nominal power ``q_max,i`` is
delivered at nominal conditions (70 degC supply, 50 degC return, 20 degC zone) with ``m = m_max,i``.
Boiler gas power = sum(q) / efficiency.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from emulator.plant.envelope import Envelope

__all__ = ["WATER_CP", "Hydronics", "HydronicsError"]

WATER_CP = 4186.0  # J/(kg K)


class HydronicsError(ValueError):
    """An input vector or a hydronics parameter has the wrong shape or value; the message names it."""


@dataclass(frozen=True)
class Hydronics:
    """Gas boiler + one radiator per zone. ``u = [T_supply degC, m_1..m_nz kg/s]``."""

    supply_min: float
    """Lowest supply temperature the boiler delivers, degC."""
    supply_max: float
    """Highest supply temperature, degC."""
    m_max: np.ndarray
    """(nz,) largest mass flow per radiator valve, kg/s."""
    ua: np.ndarray
    """(nz,) radiator heat-transfer coefficient UA, W/K."""
    efficiency: float
    """Boiler efficiency: gas power = delivered heat / efficiency (0, 1]."""
    zone_names: tuple[str, ...]
    """(nz,) zone names, for the input names."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "m_max", np.asarray(self.m_max, dtype=float))
        object.__setattr__(self, "ua", np.asarray(self.ua, dtype=float))
        nz = len(self.zone_names)
        if not self.supply_min < self.supply_max:
            raise HydronicsError(f"supply_min must be < supply_max, got {self.supply_min} >= {self.supply_max}")
        for name in ("m_max", "ua"):
            value = getattr(self, name)
            if value.shape != (nz,) or not np.all(value > 0):
                raise HydronicsError(f"{name} must be ({nz},) positive values, got {value.tolist()}")
        if not 0.0 < self.efficiency <= 1.0:
            raise HydronicsError(f"efficiency must be in (0, 1], got {self.efficiency}")

    @classmethod
    def for_envelope(cls, envelope: Envelope, *, supply_min: float = 20.0, supply_max: float = 80.0,
                     nominal_supply: float = 70.0, nominal_return: float = 50.0, nominal_zone: float = 20.0,
                     efficiency: float = 0.9) -> Hydronics:
        """Radiators sized so ``q_max`` is delivered at (nominal_supply, nominal_return, nominal_zone) degC."""
        if not nominal_zone < nominal_return < nominal_supply:
            raise HydronicsError("nominal temperatures must satisfy zone < return < supply, got "
                                 f"{nominal_zone}, {nominal_return}, {nominal_supply}")
        m_max = envelope.q_max / (WATER_CP * (nominal_supply - nominal_return))
        ua = -m_max * WATER_CP * np.log((nominal_return - nominal_zone) / (nominal_supply - nominal_zone))
        return cls(supply_min=supply_min, supply_max=supply_max, m_max=m_max, ua=ua, efficiency=efficiency,
                   zone_names=envelope.zone_names)

    @property
    def nz(self) -> int:
        """Number of radiators (zones)."""
        return len(self.zone_names)

    @property
    def nu(self) -> int:
        """Number of inputs: supply temperature + one flow per zone."""
        return 1 + self.nz

    @cached_property
    def u_min(self) -> np.ndarray:
        """(nu,) lower actuator limits."""
        return np.concatenate([[self.supply_min], np.zeros(self.nz)])

    @cached_property
    def u_max(self) -> np.ndarray:
        """(nu,) upper actuator limits."""
        return np.concatenate([[self.supply_max], self.m_max])

    @property
    def input_names(self) -> tuple[str, ...]:
        """(nu,) ``supply_temperature``, then ``mass_flow_<zone>``."""
        return ("supply_temperature", *(f"mass_flow_{z}" for z in self.zone_names))

    @property
    def input_units(self) -> tuple[str, ...]:
        """(nu,) ``degC`` then ``kg/s``."""
        return ("degC", *("kg/s" for _ in self.zone_names))

    def _check(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        if u.shape[-1:] != (self.nu,):
            raise HydronicsError(f"u must have last dimension nu={self.nu}, got shape {u.shape}")
        if not np.all(np.isfinite(u)):
            raise HydronicsError("u must be finite, found NaN or inf")
        return u

    def clip(self, u: np.ndarray) -> tuple[np.ndarray, int]:
        """Actuator clipping of u (..., nu) into [u_min, u_max]; returns the applied u and how many entries moved."""
        u = self._check(u)
        applied = np.clip(u, self.u_min, self.u_max)
        return applied, int(np.count_nonzero(applied != u))

    def conductance(self, u: np.ndarray) -> np.ndarray:
        """(..., nz) radiator conductance ``m c_p (1 - exp(-UA / (m c_p)))``, W/K, for inputs u (..., nu).

        ``heat = conductance * max(T_supply - T_zone, 0)``; zero for zero flow, at most UA.
        """
        capacity = np.maximum(self._check(u)[..., 1:], 0.0) * WATER_CP
        with np.errstate(divide="ignore"):
            return capacity * -np.expm1(-self.ua / capacity)

    def heat(self, u: np.ndarray, t_zone: np.ndarray) -> np.ndarray:
        """Heat into each zone, W, (..., nz) >= 0, for applied inputs u (..., nu) and zone temperatures (..., nz) degC.

        Zero where the flow is 0 or ``T_supply <= T_zone``.
        """
        u = self._check(u)
        return self.conductance(u) * np.maximum(u[..., :1] - np.asarray(t_zone, dtype=float), 0.0)

    def return_temperature(self, u: np.ndarray, t_zone: np.ndarray) -> np.ndarray:
        """(..., nz) radiator return temperature, degC (= supply temperature where there is no flow)."""
        u = self._check(u)
        flow = u[..., 1:]
        q = self.heat(u, t_zone)
        with np.errstate(divide="ignore", invalid="ignore"):
            drop = np.where(flow > 0, q / (np.maximum(flow, 0.0) * WATER_CP), 0.0)
        return u[..., :1] - drop

    def gas_power(self, heat_w: np.ndarray) -> np.ndarray:
        """Boiler gas power, W, for heat (..., nz) W: sum over zones / efficiency, shape (...)."""
        return np.sum(heat_w, axis=-1) / self.efficiency
