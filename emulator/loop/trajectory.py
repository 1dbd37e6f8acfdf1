"""The record of a closed-loop run: ``trajectory.csv`` (one row per step, flushed as it is written, so an
interrupted run's log stays readable), ``kpis.json`` (recomputed from that log) and ``plot.png``.

Columns of ``trajectory.csv`` (``<zone>``, ``<input>``, ``<name>`` as in the dataset contract):
``time`` (ISO 8601, UTC), ``y:<zone>[degC]`` measured (with sensor noise), ``y_true:<zone>[degC]`` noise-free,
``lower:<zone>[degC]``, ``upper:<zone>[degC]`` comfort bounds, ``u:<input>[unit]`` as applied (after clipping),
``u_cmd:<input>[unit]`` as commanded (row 0 of the controller's answer), ``d:<name>[unit]`` measured disturbances,
``aux:heat_<zone>[W]``, ``aux:boiler_gas_power[W]``, then ``compute_ms``, ``fallback`` (0/1),
``input_violations`` and ``clipped`` (counts at that step).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import pandas as pd

from emulator.loop.kpis import Kpis, compute_kpis

__all__ = [
    "ReportError",
    "TrajectoryWriter",
    "kpis_from_trajectory",
    "plot_trajectory",
    "read_trajectory",
    "trajectory_columns",
    "write_kpis",
]

STATUS_COLUMNS: tuple[str, ...] = ("compute_ms", "fallback", "input_violations", "clipped")


class ReportError(ValueError):
    """A trajectory file is missing columns or rows; the message names the file and the column."""


def trajectory_columns(
    zone_names: Sequence[str],
    input_names: Sequence[str],
    input_units: Sequence[str],
    measured_names: Sequence[str],
    measured_units: Sequence[str],
) -> list[str]:
    """The header of ``trajectory.csv`` in order (see the module docstring)."""
    cols = ["time"]
    for kind in ("y", "y_true", "lower", "upper"):
        cols += [f"{kind}:{zone}[degC]" for zone in zone_names]
    for kind in ("u", "u_cmd"):
        cols += [f"{kind}:{name}[{unit}]" for name, unit in zip(input_names, input_units, strict=True)]
    cols += [f"d:{name}[{unit}]" for name, unit in zip(measured_names, measured_units, strict=True)]
    cols += [f"aux:heat_{zone}[W]" for zone in zone_names]
    cols += ["aux:boiler_gas_power[W]", *STATUS_COLUMNS]
    return cols


class TrajectoryWriter:
    """Appends rows to ``trajectory.csv`` and flushes each one; use as a context manager."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._file)
        self._csv.writerow(self.columns)
        self._file.flush()
        self.rows = 0

    def write(self, time: pd.Timestamp, values: Sequence[float]) -> None:
        """Write one row: the time stamp and the other columns' values in header order."""
        if len(values) != len(self.columns) - 1:
            raise ReportError(f"a row of {self.path} needs {len(self.columns) - 1} values, got {len(values)}")
        self._csv.writerow([time.isoformat(), *(format(float(v), ".10g") for v in values)])
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        """Close the file (idempotent)."""
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def read_trajectory(path: Path) -> pd.DataFrame:
    """Read ``trajectory.csv`` (indexed by UTC time); a partial last line of an interrupted run is dropped."""
    path = Path(path)
    if not path.is_file():
        raise ReportError(f"trajectory file {path} does not exist")
    frame = pd.read_csv(path, on_bad_lines="skip")
    if "time" not in frame.columns:
        raise ReportError(f"{path} has no 'time' column; columns are {list(frame.columns)[:5]}...")
    missing = [c for c in STATUS_COLUMNS if c not in frame.columns]
    if missing:
        raise ReportError(f"{path} is missing columns {missing}")
    frame = frame.dropna()
    frame.index = pd.DatetimeIndex(pd.to_datetime(frame.pop("time"), utc=True), name="time")
    return frame


def _block(frame: pd.DataFrame, kind: str) -> pd.DataFrame:
    return frame[[c for c in frame.columns if c.startswith(f"{kind}:")]]


def kpis_from_trajectory(frame: pd.DataFrame, *, ts: float) -> Kpis:
    """The KPIs of a trajectory as read by :func:`read_trajectory`; ``ts`` is the step, s."""
    y_true, lower, upper = (_block(frame, kind).to_numpy(float) for kind in ("y_true", "lower", "upper"))
    if not (y_true.shape == lower.shape == upper.shape) or y_true.shape[1] == 0:
        raise ReportError(
            f"trajectory needs as many y_true/lower/upper columns, got {y_true.shape[1]}/{lower.shape[1]}/"
            f"{upper.shape[1]}"
        )
    return compute_kpis(
        y_true, lower, upper,
        frame["aux:boiler_gas_power[W]"].to_numpy(float),
        frame["compute_ms"].to_numpy(float),
        ts=ts,
        input_violations=int(frame["input_violations"].sum()),
        clipped_entries=int(frame["clipped"].sum()),
        fallback_steps=int(frame["fallback"].sum()),
    )


def write_kpis(path: Path, kpis: Kpis, **extra: Any) -> dict[str, Any]:
    """Write ``kpis.json``: the KPIs plus ``extra`` run information (controller, complete, ...); returns it.

    Raises ``ValueError`` (and writes nothing) if an ``extra`` key is a KPI's name."""
    values = kpis.to_dict()
    clash = sorted(values.keys() & extra.keys())
    if clash:
        raise ValueError(f"kpis.json: run information {clash} would overwrite the KPIs of the same name; expected "
                         f"other names")
    payload = {**values, **extra}
    Path(path).write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return payload


def _label(column: str) -> str:
    return column.split(":", 1)[1]


def plot_trajectory(frame: pd.DataFrame, path: Path, *, title: str = "") -> None:
    """``plot.png``: zone temperatures with their bounds, the inputs, the weather and the gas power."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y_true, lower, upper = (_block(frame, kind) for kind in ("y_true", "lower", "upper"))
    inputs, dist = _block(frame, "u"), _block(frame, "d")
    nz = y_true.shape[1]
    fig, axes = plt.subplots(4, 1, figsize=(12, 11), sharex=True,
                             gridspec_kw={"height_ratios": [3, 1.4, 1.4, 1.2]})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i in range(nz):
        color = colors[i % len(colors)]
        axes[0].plot(frame.index, y_true.iloc[:, i], color=color, lw=1.0, label=_label(y_true.columns[i]))
        axes[0].plot(frame.index, lower.iloc[:, i], color=color, lw=0.6, ls="--")
        axes[0].plot(frame.index, upper.iloc[:, i], color=color, lw=0.6, ls=":")
    axes[0].set_ylabel("zone temperature [degC]\n(-- lower, .. upper)")
    axes[0].legend(ncol=min(nz, 6), fontsize=7, loc="upper left")
    axes[1].plot(frame.index, inputs.iloc[:, 0], color="tab:red", lw=1.0)
    axes[1].set_ylabel(_label(inputs.columns[0]))
    for i in range(1, inputs.shape[1]):
        axes[2].plot(frame.index, inputs.iloc[:, i], lw=0.8, color=colors[(i - 1) % len(colors)])
    axes[2].set_ylabel("mass flows [kg/s]")
    axes[3].plot(frame.index, dist.iloc[:, 0], color="tab:blue", lw=1.0)
    axes[3].set_ylabel(_label(dist.columns[0]))
    gas = axes[3].twinx()
    gas.fill_between(frame.index, frame["aux:boiler_gas_power[W]"] / 1000.0, color="tab:orange", alpha=0.3, lw=0)
    gas.set_ylabel("gas power [kW]")
    fallback = frame["fallback"].to_numpy(float) > 0
    if fallback.any():
        axes[0].plot(frame.index[fallback], y_true.iloc[:, 0][fallback], "kx", ms=4, label="fallback step")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
