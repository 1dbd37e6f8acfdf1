"""System-identification data: excite the plant, record it, write the dataset file of docs/contracts.md section 1.

How the plant is driven is a choice of :data:`EXCITATIONS`: ``mixed`` (the default) or ``none``.

``mixed`` switches between three modes in random segments (durations and shares in :class:`ExcitationConfig`):

* ``thermostat`` (code 1): heating curve for the supply temperature and one PI controller per zone on the measured
  temperature, around a random per-zone set-point with a night set-back: the region the controller will live in;
* ``excitation`` (code 2): random steps of the supply temperature over its whole range and, independently per
  zone, random steps of each mass flow (0, m_max, or uniform in between), with an overheat guard;
* ``off`` (code 0): heating off (supply at its minimum, no flow), with a frost guard.

``none`` (code 3, ``routine``) is routine operation, what a real building's logs hold: the rule-based controller of
the loop (:class:`emulator.control.rbc.RuleBasedController`: heating curve and a PI valve per zone) on the occupancy
schedule's comfort bounds (:func:`emulator.loop.comfort.comfort_bounds`, default :class:`ComfortConfig` bands, in the
occupants' local time), throughout, warm-up included; no random set-points, steps or heating-off segments.

Row k of the dataset holds the time t_k, the measured outputs y(t_k), the inputs applied over [t_k, t_k + ts) and the
disturbances at t_k, so that y[k+1] follows from (y[k], u[k], d[k]).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd
from tqdm import tqdm

from emulator.control.observation import Observation
from emulator.control.rbc import RbcConfig, RuleBasedController
from emulator.loop.comfort import ComfortConfig, comfort_bounds
from emulator.plant.disturbances import Disturbances
from emulator.plant.simulator import Building

__all__ = [
    "EXCITATIONS",
    "MODE_CODES",
    "DatasetError",
    "ExcitationConfig",
    "column_names",
    "excitation_settings",
    "generate_dataset",
    "split_rows",
    "write_dataset",
]

MODE_CODES = {"off": 0, "thermostat": 1, "excitation": 2, "routine": 3}


class DatasetError(ValueError):
    """A dataset request is inconsistent (too few disturbance rows, bad configuration); the message names it."""


@dataclass(frozen=True)
class ExcitationConfig:
    """How the identification data excites the plant."""

    mode_shares: tuple[float, float, float] = (0.45, 0.35, 0.20)
    """Probability of a new segment being (thermostat, excitation, off)."""
    thermostat_hours: tuple[float, float] = (24.0, 72.0)
    """Range of the duration of a thermostat segment, h."""
    excitation_hours: tuple[float, float] = (12.0, 48.0)
    """Range of the duration of an excitation segment, h."""
    off_hours: tuple[float, float] = (12.0, 48.0)
    """Range of the duration of a heating-off segment, h."""
    supply_hold_hours: tuple[float, float] = (1.0, 8.0)
    """Excitation: how long one random supply temperature is held, h."""
    flow_hold_hours: tuple[float, float] = (0.5, 6.0)
    """Excitation: how long one random mass flow is held (each zone independently), h."""
    flow_extremes_share: float = 0.5
    """Excitation: share of flow steps at exactly 0 or m_max (half each); the rest uniform in between."""
    setpoint_range: tuple[float, float] = (19.0, 23.0)
    """Thermostat: range of the per-zone day set-point, degC."""
    setback_range: tuple[float, float] = (0.0, 4.0)
    """Thermostat: range of the night set-back (22:00-06:00 local), K."""
    heating_curve_slope: float = 1.5
    """Thermostat: supply = set-point + offset + slope * (set-point - ambient), K/K."""
    heating_curve_offset: float = 10.0
    """Thermostat: supply offset above the highest set-point, K."""
    pi_gain: float = 0.6
    """Thermostat: proportional gain, share of m_max per K of error."""
    pi_integral_hours: float = 2.0
    """Thermostat: integral time, h."""
    overheat_c: float = 28.0
    """Excitation: a zone above this has its flow cut, degC (a safety thermostat)."""
    frost_c: float = 12.0
    """Heating off: a zone below this gets full flow at the heating curve's supply, degC (frost protection)."""
    warmup_days: float = 3.0
    """Days of thermostat operation simulated (and discarded) before row 0, from the first disturbance rows."""

    def __post_init__(self) -> None:
        shares = np.asarray(self.mode_shares, dtype=float)
        if shares.shape != (3,) or np.any(shares < 0) or not np.isclose(shares.sum(), 1.0):
            raise DatasetError(f"mode_shares must be 3 non-negative numbers summing to 1, got {self.mode_shares}")
        for name in ("thermostat_hours", "excitation_hours", "off_hours", "supply_hold_hours", "flow_hold_hours",
                     "setpoint_range", "setback_range"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise DatasetError(f"{name} must be (low, high) with low <= high, got {(lo, hi)}")
        if not 0.0 <= self.flow_extremes_share <= 1.0:
            raise DatasetError(f"flow_extremes_share must be in [0, 1], got {self.flow_extremes_share}")


def column_names(building: Building, disturbances: Disturbances) -> dict[str, list[str]]:
    """The dataset's column names by kind (``y``, ``u``, ``d``, ``aux``) in vector order."""
    env, hyd = building.envelope, building.hydronics
    return {
        "y": [f"y:{z}[degC]" for z in env.zone_names],
        "u": [f"u:{n}[{unit}]" for n, unit in zip(hyd.input_names, hyd.input_units, strict=True)],
        "d": [f"d:{n}[{unit}]" for n, unit in zip(disturbances.measured_names, disturbances.measured_units,
                                                  strict=True)],
        "aux": [*(f"aux:heat_{z}[W]" for z in env.zone_names), "aux:boiler_gas_power[W]",
                *(f"aux:true_{z}[degC]" for z in env.zone_names), "aux:mode[code]"],
    }


def split_rows(n: int) -> dict[str, list[int]]:
    """The fixed split by time in thirds: rows [0, n//3) train, [n//3, 2n//3) dev, [2n//3, n) test."""
    return {"train": [0, n // 3], "dev": [n // 3, 2 * n // 3], "test": [2 * n // 3, n]}


class _Law(Protocol):
    """How the generator drives the plant: inputs (nu,) at disturbance row ``k`` for measured outputs ``y`` (nz,)
    degC; ``warmup`` for the discarded steps before row 0. ``mode`` names the mode of the last call."""

    mode: str

    def __call__(self, k: int, y: np.ndarray, *, warmup: bool) -> np.ndarray: ...


class _Excitation:
    """``mixed``: the mode schedule and the input law of each mode (module docstring)."""

    def __init__(self, building: Building, disturbances: Disturbances, *, config: ExcitationConfig,
                 rng: np.random.Generator, utc_offset_h: float):
        self.hyd = building.hydronics
        self.cfg = config
        self.rng = rng
        self.ts_h = building.envelope.ts / 3600.0
        times = disturbances.times
        self.local_hour = ((times.hour + times.minute / 60.0 + utc_offset_h) % 24.0).to_numpy()
        self.ambient = disturbances.values[:, building.envelope.ambient_index]
        self.warming = True
        nz = self.hyd.nz
        self.mode = "thermostat"
        self.left = 0
        self.setpoint_day = np.full(nz, 21.0)
        self.setback = np.zeros(nz)
        self.integral = np.zeros(nz)
        self.supply = self.hyd.supply_min
        self.supply_left = 0
        self.flow = np.zeros(nz)
        self.flow_left = np.zeros(nz, dtype=int)

    def _steps(self, hours: tuple[float, float]) -> int:
        return max(1, int(round(self.rng.uniform(*hours) / self.ts_h)))

    def _new_segment(self, forced: str | None) -> None:
        cfg = self.cfg
        previous = self.mode
        self.mode = forced or str(self.rng.choice(["thermostat", "excitation", "off"], p=cfg.mode_shares))
        if self.mode == previous == "off":  # no back-to-back heating-off segments: a house is not left for weeks
            self.mode = "thermostat"
        hours = {"thermostat": cfg.thermostat_hours, "excitation": cfg.excitation_hours, "off": cfg.off_hours}
        self.left = self._steps(hours[self.mode])
        nz = self.hyd.nz
        self.setpoint_day = self.rng.uniform(*cfg.setpoint_range, nz)
        self.setback = self.rng.uniform(*cfg.setback_range, nz)
        self.integral = np.zeros(nz)
        self.supply_left = 0
        self.flow_left = np.zeros(nz, dtype=int)

    def _heating_curve(self, setpoint: np.ndarray, ambient: float) -> float:
        top = float(setpoint.max())
        supply = top + self.cfg.heating_curve_offset + self.cfg.heating_curve_slope * max(top - ambient, 0.0)
        return float(np.clip(supply, self.hyd.supply_min, self.hyd.supply_max))

    def __call__(self, k: int, y: np.ndarray, *, warmup: bool) -> np.ndarray:
        """Inputs (nu,) at row ``k`` for measured y (nz,) degC; the warm-up is thermostat operation."""
        if self.warming and not warmup:
            self.warming, self.left = False, 0  # row 0 starts a new random segment
        return self._inputs(y, float(self.ambient[k]), float(self.local_hour[k]),
                            forced="thermostat" if warmup else None)

    def _inputs(self, y: np.ndarray, ambient: float, local_hour: float, *, forced: str | None) -> np.ndarray:
        """Inputs (nu,) for measured y (nz,) degC, ambient degC, local hour of day."""
        if self.left <= 0 or (forced is not None and self.mode != forced):
            self._new_segment(forced)
        self.left -= 1
        hyd, cfg = self.hyd, self.cfg
        night = local_hour >= 22.0 or local_hour < 6.0
        setpoint = self.setpoint_day - (self.setback if night else 0.0)
        if self.mode == "thermostat":
            error = setpoint - y
            self.integral = np.clip(self.integral + error * self.ts_h / cfg.pi_integral_hours * cfg.pi_gain, 0.0, 1.0)
            share = np.clip(cfg.pi_gain * error + self.integral, 0.0, 1.0)
            return np.concatenate([[self._heating_curve(setpoint, ambient)], share * hyd.m_max])
        if self.mode == "excitation":
            if self.supply_left <= 0:
                self.supply = self.rng.uniform(hyd.supply_min, hyd.supply_max)
                self.supply_left = self._steps(cfg.supply_hold_hours)
            self.supply_left -= 1
            for i in np.flatnonzero(self.flow_left <= 0):
                draw = self.rng.uniform()
                if draw < cfg.flow_extremes_share:
                    share = float(draw < cfg.flow_extremes_share / 2)
                else:
                    share = self.rng.uniform()
                self.flow[i] = share * hyd.m_max[i]
                self.flow_left[i] = self._steps(cfg.flow_hold_hours)
            self.flow_left -= 1
            flow = np.where(y > cfg.overheat_c, 0.0, self.flow)
            return np.concatenate([[self.supply], flow])
        cold = y < cfg.frost_c
        if cold.any():
            supply = self._heating_curve(np.full(hyd.nz, cfg.frost_c), ambient)
            return np.concatenate([[supply], np.where(cold, hyd.m_max, 0.0)])
        return np.concatenate([[hyd.supply_min], np.zeros(hyd.nz)])


class _Routine:
    """``none``: the loop's rule-based controller on the occupancy schedule, warm-up included (module docstring)."""

    mode = "routine"

    def __init__(self, building: Building, disturbances: Disturbances, *, config: ExcitationConfig,
                 rng: np.random.Generator, utc_offset_h: float):
        env = building.envelope
        self.rbc = RuleBasedController(building.hydronics, ts=env.ts, ambient_column=0)  # measured: ambient first
        self.comfort = ComfortConfig(timezone=_fixed_offset_zone(utc_offset_h))
        self.lower, self.upper = comfort_bounds(env.zone_names, disturbances.times, config=self.comfort)
        self.ahead = int(round(self.rbc.config.preheat_h * 3600.0 / env.ts)) + 1  # the rows its set-point reads
        self.disturbances = disturbances
        self.nu = building.hydronics.nu

    def __call__(self, k: int, y: np.ndarray, *, warmup: bool) -> np.ndarray:
        rows = slice(k, k + self.ahead + 1)
        measured = self.disturbances.measured
        obs = Observation(k=k, time=self.disturbances.times[k], y=np.asarray(y, dtype=float), history=y[None],
                          input_history=np.zeros((1, self.nu)), disturbance_history=measured[k:k + 1],
                          lower=self.lower[rows], upper=self.upper[rows], forecast=measured[k:k + 1],
                          state=np.zeros(0), disturbances=self.disturbances.values[k:k + 1])
        return self.rbc.step(obs)[0]


EXCITATIONS: dict[str, type[_Law]] = {"mixed": _Excitation, "none": _Routine}
"""``--excitation`` choices: how the generator drives the plant (module docstring)."""


def _fixed_offset_zone(utc_offset_h: float) -> str:
    """The fixed-offset time zone name of ``utc_offset_h`` hours east of UTC, e.g. ``UTC-05:00``."""
    minutes = int(round(utc_offset_h * 60.0))
    sign = "-" if minutes < 0 else "+"
    return f"UTC{sign}{abs(minutes) // 60:02d}:{abs(minutes) % 60:02d}"


def generate_dataset(building: Building, disturbances: Disturbances, *, steps: int,
                     config: ExcitationConfig = ExcitationConfig(), excitation: str = "mixed", seed: int = 0,
                     utc_offset_h: float = 0.0, progress: bool = True) -> pd.DataFrame:
    """Drive the plant for ``steps`` rows of ``disturbances`` (T >= steps) and return the dataset frame.

    ``excitation`` is a key of :data:`EXCITATIONS` (``config`` sets ``mixed``; its ``warmup_days`` applies to
    both). Columns as in :func:`column_names`, plus ``time`` (ISO 8601, UTC). ``utc_offset_h`` places the night
    set-back and the occupancy schedule in local time. The building is reset to its envelope's x0 and then warmed
    up over the first ``config.warmup_days`` of disturbance rows (see :class:`ExcitationConfig`).
    """
    if excitation not in EXCITATIONS:
        raise DatasetError(f"excitation {excitation!r} is unknown; expected one of {sorted(EXCITATIONS)}")
    if steps < 1 or disturbances.steps < steps:
        raise DatasetError(f"steps must be in [1, {disturbances.steps}] (the disturbance rows), got {steps}")
    rng = np.random.default_rng(seed)
    env, hyd = building.envelope, building.hydronics
    law = EXCITATIONS[excitation](building, disturbances, config=config, rng=rng, utc_offset_h=utc_offset_h)
    y = building.reset()
    warmup = min(int(round(config.warmup_days * 86400.0 / env.ts)), steps)
    for k in range(warmup):
        y = building.step(law(k, y, warmup=True), disturbances.values[k])
    building.clipped_entries = 0
    nz, nu = env.nz, hyd.nu
    ys, us, heat, true = (np.empty((steps, nz)), np.empty((steps, nu)), np.empty((steps, nz)),
                          np.empty((steps, nz)))
    gas, modes = np.empty(steps), np.empty(steps, dtype=int)
    for k in tqdm(range(steps), desc="generate", unit="step", disable=not progress, mininterval=1.0):
        ys[k], true[k] = y, building.true_outputs
        u = law(k, y, warmup=False)
        y = building.step(u, disturbances.values[k])
        us[k], heat[k], gas[k] = building.last_u_applied, building.last_heat_w, building.last_gas_w
        modes[k] = MODE_CODES[law.mode]
    names = column_names(building, disturbances)
    frame = pd.DataFrame({"time": [t.isoformat() for t in disturbances.times[:steps]]})
    blocks = [(names["y"], ys), (names["u"], us), (names["d"], disturbances.measured[:steps]),
              (names["aux"][:nz], heat), (names["aux"][nz:nz + 1], gas[:, None]),
              (names["aux"][nz + 1:2 * nz + 1], true), (names["aux"][-1:], modes[:, None])]
    columns = {name: block[:, i] for cols, block in blocks for i, name in enumerate(cols)}
    return pd.concat([frame, pd.DataFrame(columns)], axis=1)


def write_dataset(frame: pd.DataFrame, path: Path, *, building: Building, seed: int,
                  source: dict[str, Any], utc_offset_h: float = 0.0) -> Path:
    """Write ``frame`` as ``path`` (CSV) and its sidecar ``<stem>.meta.json``; returns the sidecar path.
    ``utc_offset_h``: the occupants' local time minus UTC, h (docs/contracts.md section 1)."""
    path = Path(path)
    if path.suffix.lower() != ".csv":
        raise DatasetError(f"out must be a .csv path, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(path, index=False, float_format="%.7g")
    hyd = building.hydronics
    n = len(frame)
    meta = {
        "sampling_time_s": building.envelope.ts,
        "input_min": hyd.u_min.tolist(),
        "input_max": hyd.u_max.tolist(),
        "noise_sigma_k": building.noise_sigma_k,
        "seed": seed,
        "utc_offset_h": float(utc_offset_h),
        "split": split_rows(n),
        "source": source,
    }
    sidecar = path.with_name(path.stem + ".meta.json")
    sidecar.write_text(json.dumps(meta, indent=2) + "\n")
    return sidecar


def excitation_settings(config: ExcitationConfig, excitation: str = "mixed") -> dict[str, Any]:
    """The settings of ``excitation`` (a key of :data:`EXCITATIONS`) as a JSON-ready dict, for the sidecar's
    ``source``: the configuration for ``mixed``; the controller's and the comfort bands' for ``none``."""
    if excitation not in EXCITATIONS:
        raise DatasetError(f"excitation {excitation!r} is unknown; expected one of {sorted(EXCITATIONS)}")
    if excitation == "none":
        comfort = {key: value for key, value in asdict(ComfortConfig()).items() if key != "timezone"}
        parts = {"controller": "rbc", **asdict(RbcConfig()), "comfort": comfort,
                 "warmup_days": config.warmup_days}
        return {key: list(value) if isinstance(value, tuple) else value for key, value in parts.items()}
    return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(config).items()}
