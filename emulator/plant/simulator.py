"""The plant: an :class:`Envelope` heated by :class:`Hydronics`, stepped at ``ts`` with sensor noise on the outputs.

Per step k: the actuators clip ``u[k]``; the radiators deliver ``q[k] = heat(u_applied, T_zone[k])`` from the true
zone temperatures at the start of the step (held over the step); ``x[k+1] = A x[k] + B q[k] + E d[k]``; the sensors
return ``y[k+1] = C x[k+1] + noise`` with Gaussian noise of standard deviation ``noise_sigma_k`` K.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emulator.plant.envelope import Envelope
from emulator.plant.hydronics import WATER_CP, Hydronics

__all__ = ["Building", "BuildingError", "Trajectory"]


class BuildingError(ValueError):
    """A state, input or disturbance given to the building has the wrong shape or is not finite."""


@dataclass(frozen=True)
class Trajectory:
    """Result of :meth:`Building.simulate` over T steps (time first)."""

    outputs: np.ndarray
    """(T, nz) measured zone temperatures after each step, degC."""
    true_outputs: np.ndarray
    """(T, nz) noise-free zone temperatures after each step, degC."""
    inputs: np.ndarray
    """(T, nu) inputs as applied (after clipping)."""
    heat_w: np.ndarray
    """(T, nz) heat delivered to each zone, W."""
    gas_w: np.ndarray
    """(T,) boiler gas power, W."""


class Building:
    """Multi-zone building: ``reset`` then ``step(u, d) -> y`` (degC)."""

    def __init__(self, envelope: Envelope, hydronics: Hydronics, *, noise_sigma_k: float = 0.05, seed: int = 0):
        if hydronics.nz != envelope.nz:
            raise BuildingError(f"hydronics has {hydronics.nz} radiators, envelope has nz={envelope.nz} zones")
        if not noise_sigma_k >= 0.0:
            raise BuildingError(f"noise_sigma_k must be >= 0 K, got {noise_sigma_k}")
        self.envelope = envelope
        self.hydronics = hydronics
        self.noise_sigma_k = float(noise_sigma_k)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._zone_rows = self._zone_selector(envelope.C)
        self._u_min, self._u_max = hydronics.u_min, hydronics.u_max
        self._ua = hydronics.ua
        self._a = np.ascontiguousarray(envelope.A)
        self._be = np.ascontiguousarray(np.hstack([envelope.B, envelope.E]))
        self.reset()

    @staticmethod
    def _zone_selector(c: np.ndarray) -> np.ndarray | None:
        """Indices of the states that C picks out, if C is a 0/1 selection (a fast path), else None."""
        if np.all((c == 0.0) | (c == 1.0)) and np.all(c.sum(axis=1) == 1.0):
            return np.argmax(c, axis=1)
        return None

    def _zones(self, x: np.ndarray) -> np.ndarray:
        return x[self._zone_rows] if self._zone_rows is not None else self.envelope.C @ x

    def reset(self, x0: np.ndarray | None = None) -> np.ndarray:
        """Set the state (default: the envelope's x0, (nx,) degC) and return the measured y (nz,) degC."""
        x = self.envelope.x0 if x0 is None else np.asarray(x0, dtype=float)
        if x.shape != (self.envelope.nx,) or not np.all(np.isfinite(x)):
            raise BuildingError(f"x0 must be finite with shape (nx,) = ({self.envelope.nx},), got {x.shape}")
        self.state = x.copy()
        self.true_outputs = self._zones(self.state)
        self.last_u_applied = self._u_min.copy()
        self.last_heat_w = np.zeros(self.envelope.nz)
        self.last_gas_w = 0.0
        self.clipped_entries = 0
        return self._measure(self.true_outputs)

    def _measure(self, y: np.ndarray) -> np.ndarray:
        if self.noise_sigma_k == 0.0:
            return y.copy()
        return y + self._rng.normal(0.0, self.noise_sigma_k, y.shape)

    def step(self, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Clip ``u`` (nu,), apply it for one ``ts`` with disturbance row ``d`` (nd,); return measured y (nz,) degC.

        Afterwards: ``last_u_applied`` (nu,), ``last_heat_w`` (nz,), ``last_gas_w`` (W), ``clipped_entries``
        (cumulative count), ``true_outputs`` (nz,) noise-free, ``state`` (nx,).
        """
        u = np.asarray(u, dtype=float)
        d = np.asarray(d, dtype=float)
        if u.shape != self._u_min.shape or d.shape != (self.envelope.nd,) or not np.isfinite(u.sum() + d.sum()):
            raise BuildingError(f"u must be finite (nu,) = ({self.hydronics.nu},) and d finite (nd,) = "
                                f"({self.envelope.nd},), got shapes {u.shape}, {d.shape}")
        applied = np.minimum(np.maximum(u, self._u_min), self._u_max)
        capacity = applied[1:] * WATER_CP
        gain = capacity * -np.expm1(-self._ua / np.maximum(capacity, 1e-300))  # exactly 0 W/K without flow
        q = gain * np.maximum(applied[0] - self.true_outputs, 0.0)
        self.state = self._a @ self.state + self._be @ np.concatenate([q, d])
        self.true_outputs = self._zones(self.state)
        self.last_u_applied = applied
        self.last_heat_w = q
        self.last_gas_w = float(q.sum()) / self.hydronics.efficiency
        self.clipped_entries += int(np.count_nonzero(applied != u))
        return self._measure(self.true_outputs)

    def simulate(self, u: np.ndarray, d: np.ndarray) -> Trajectory:
        """Open-loop run from the current state: u (T, nu) and d (T, nd) -> :class:`Trajectory`; updates the state.

        Same result as T calls of :meth:`step` (same noise draws), with the disturbance term and the radiator
        conductances precomputed for all steps.
        """
        u = np.asarray(u, dtype=float)
        d = np.asarray(d, dtype=float)
        env, hyd = self.envelope, self.hydronics
        if u.ndim != 2 or d.ndim != 2 or u.shape[0] != d.shape[0] or d.shape[1] != env.nd:
            raise BuildingError(f"u must be (T, nu={hyd.nu}) and d (T, nd={env.nd}) with equal T, got {u.shape}, "
                                f"{d.shape}")
        if not np.all(np.isfinite(d)):
            raise BuildingError("d must be finite, found NaN or inf")
        applied, clipped = hyd.clip(u)
        steps = u.shape[0]
        forced = d @ env.E.T
        a_t, b_t = env.A.T.copy(), env.B.T.copy()
        supply = applied[:, :1]
        gain = hyd.conductance(applied)  # (T, nz) W/K: q = gain * max(T_supply - T_zone, 0)
        x = self.state.copy()
        t_zone = self.true_outputs.copy()
        true = np.empty((steps, env.nz))
        heat = np.empty((steps, env.nz))
        rows = self._zone_rows
        for k in range(steps):
            q = gain[k] * np.maximum(supply[k] - t_zone, 0.0)
            x = x @ a_t + q @ b_t + forced[k]
            t_zone = x[rows] if rows is not None else env.C @ x
            heat[k] = q
            true[k] = t_zone
        measured = true.copy()
        if self.noise_sigma_k > 0.0:
            measured += self._rng.normal(0.0, self.noise_sigma_k, (steps, env.nz))
        self.state = x
        self.true_outputs = t_zone.copy()
        self.last_u_applied = applied[-1]
        self.last_heat_w = heat[-1]
        self.last_gas_w = float(heat[-1].sum() / hyd.efficiency)
        self.clipped_entries += clipped
        return Trajectory(outputs=measured, true_outputs=true, inputs=applied, heat_w=heat,
                          gas_w=heat.sum(axis=1) / hyd.efficiency)
