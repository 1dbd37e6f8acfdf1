"""The dataset file (docs/contracts.md section 1): loading, validation and multi-step windows.

Gaps: an empty cell in a ``y:``, ``u:`` or ``d:`` column marks a row that was not measured (a long gap of a real
log, see ``python -m training ingest``). Such a row is invalid (:attr:`Dataset.valid`); windows never read one
(:func:`window_starts`), and statistics of a split use its valid rows (:func:`valid_rows`).

Errors: every problem with a dataset raises :class:`DatasetError` (a ``ValueError``) whose message names the file,
the column or field, and what was expected.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from training.config import is_finite_number

__all__ = ["KINDS", "Dataset", "DatasetError", "Windows", "check_varies", "check_windows", "hydronic_layout_problem",
           "load_dataset", "make_windows", "meta_path_for", "valid_rows", "window_starts"]

KINDS: tuple[str, ...] = ("y", "u", "d", "aux")
SPLITS: tuple[str, ...] = ("train", "dev", "test")
_COLUMN = re.compile(r"^(?P<kind>[a-z]+):(?P<name>[^\[\]]+)\[(?P<unit>[^\[\]]*)\]$")


class DatasetError(ValueError):
    """The dataset file is missing, malformed or unusable; the message names the problem."""


@dataclass(frozen=True)
class Dataset:
    """One validated dataset: outputs, inputs and disturbances on a regular time grid.

    Arrays are float64 with time first: ``y`` (T, ny) degC, ``u`` (T, nu) input units, ``d`` (T, nd). Row t holds
    the outputs measured at ``times[t]`` and the inputs and disturbances acting from ``times[t]`` to
    ``times[t + 1]``, so ``y[t + 1]`` is the first output that ``u[t]`` affects. A gap row holds NaN (see
    :attr:`valid`).
    """

    times: np.ndarray
    """(T,) datetime64[s], UTC."""
    y: np.ndarray
    """(T, ny) measured zone temperatures, degC."""
    u: np.ndarray
    """(T, nu) applied inputs, in ``input_units``."""
    d: np.ndarray
    """(T, nd) measured disturbances, in ``disturbance_units``."""
    output_names: tuple[str, ...]
    output_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    disturbance_units: tuple[str, ...]
    input_min: np.ndarray
    """(nu,) physical actuator lower limits."""
    input_max: np.ndarray
    """(nu,) physical actuator upper limits."""
    sampling_time_s: float
    """Constant sampling interval, s."""
    split: dict[str, tuple[int, int]]
    """Row ranges [start, stop) of 'train', 'dev' and 'test'."""
    source: dict[str, Any] = field(default_factory=dict)
    """Free-form provenance from the sidecar (seed, noise level, generator settings); may be empty."""
    utc_offset_h: float = 0.0
    """The occupants' local (standard) time minus UTC, h, from the sidecar's ``utc_offset_h`` (0 without): where
    their day begins, for the comfort schedules of policy training."""

    @cached_property
    def valid(self) -> np.ndarray:
        """(T,) bool: row t is measured (every y, u and d value finite); False in a gap."""
        return np.isfinite(self.y).all(axis=1) & np.isfinite(self.u).all(axis=1) & np.isfinite(self.d).all(axis=1)

    @property
    def ny(self) -> int:
        return int(self.y.shape[1])

    @property
    def nu(self) -> int:
        return int(self.u.shape[1])

    @property
    def nd(self) -> int:
        return int(self.d.shape[1])

    def __len__(self) -> int:
        return int(self.y.shape[0])


def meta_path_for(path: Path) -> Path:
    """The sidecar path of a dataset CSV: ``<name>.meta.json`` beside ``<name>.csv``."""
    path = Path(path)
    return path.with_name(path.name.removesuffix(".csv") + ".meta.json")


def load_dataset(path: Path) -> Dataset:
    """Read and validate a dataset CSV (and its ``.meta.json`` sidecar if present).

    Raises :class:`DatasetError` for a missing file, unparsable or missing columns, non-numeric or infinite values
    (an empty cell is a gap), an irregular time grid or one that disagrees with the sidecar's ``sampling_time_s``,
    and inconsistent sidecar fields.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset {path}: file not found")
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise DatasetError(f"dataset {path}: not a readable CSV ({exc})") from None
    meta_path = meta_path_for(path)
    meta = _read_meta(meta_path) if meta_path.is_file() else {}
    return dataset_from_frame(frame, meta, name=str(path))


def dataset_from_frame(frame: pd.DataFrame, meta: dict[str, Any], *, name: str = "dataset") -> Dataset:
    """Validate a parsed CSV ``frame`` and sidecar ``meta`` into a :class:`Dataset` (see :func:`load_dataset`)."""
    if "time" not in frame.columns:
        raise DatasetError(f"{name}: missing column 'time' (ISO 8601 timestamps with UTC offset)")
    columns: dict[str, list[tuple[str, str, str]]] = {kind: [] for kind in KINDS}
    for column in frame.columns:
        if column == "time":
            continue
        match = _COLUMN.match(column)
        if match is None or match["kind"] not in KINDS:
            raise DatasetError(f"{name}: column {column!r} is not of the form '<kind>:<name>[<unit>]' with kind in "
                               f"{list(KINDS)}")
        columns[match["kind"]].append((column, match["name"], match["unit"]))
    for kind, meaning in (("y", "zone temperature outputs"), ("u", "inputs"), ("d", "disturbances")):
        if not columns[kind]:
            raise DatasetError(f"{name}: no '{kind}:' columns ({meaning}); expected at least one, e.g. "
                               f"'{kind}:<name>[<unit>]'")
    for kind in ("y", "u", "d"):
        seen: dict[str, str] = {}
        for column, column_name, _ in columns[kind]:
            if column_name in seen:
                raise DatasetError(f"{name}: columns {seen[column_name]!r} and {column!r} share the name "
                                   f"{column_name!r}; expected one column per {kind!r} name")
            seen[column_name] = column
    for column, _, unit in columns["y"]:
        if unit != "degC":
            raise DatasetError(f"{name}: output column {column!r} has unit {unit!r}, expected 'degC'")

    times = _parse_times(frame["time"], name)
    n = len(times)
    if n < 3:
        raise DatasetError(f"{name}: {n} rows, expected at least 3")
    steps = np.diff(times.astype("datetime64[s]").astype(np.int64)).astype(float)
    dt = float(steps[0])
    if dt <= 0 or not np.all(steps == dt):
        bad = int(np.flatnonzero(steps != dt)[0]) + 1 if dt > 0 else 1
        raise DatasetError(f"{name}: irregular sampling: 'time' step at row {bad} is {steps[bad - 1]:g} s, "
                           f"expected the constant {dt:g} s of the first step (strictly increasing, no gaps)")
    if "sampling_time_s" in meta:
        stated = meta["sampling_time_s"]
        if not is_finite_number(stated):
            raise DatasetError(f"{name}: meta 'sampling_time_s' must be a number of seconds, got {stated!r}")
        if float(stated) != dt:
            raise DatasetError(f"{name}: sampling interval of 'time' is {dt:g} s but meta 'sampling_time_s' is "
                               f"{float(stated):g} s")

    arrays = {kind: _numeric(frame, [c for c, _, _ in columns[kind]], name) for kind in ("y", "u", "d")}
    nu = arrays["u"].shape[1]
    input_min, input_max = _input_limits(meta, arrays["u"], nu, name)
    _check_inputs_within_limits(frame, arrays["u"], [c for c, _, _ in columns["u"]], input_min, input_max, name)
    split = _split(meta, n, name)
    utc_offset_h = meta.get("utc_offset_h", 0.0)
    if not (is_finite_number(utc_offset_h) and -14.0 <= utc_offset_h <= 14.0):
        raise DatasetError(f"{name}: meta 'utc_offset_h' must be a number of hours in [-14, 14] (local time minus "
                           f"UTC), got {utc_offset_h!r}")
    source = {k: v for k, v in meta.items()
              if k not in ("sampling_time_s", "input_min", "input_max", "split", "utc_offset_h")}
    return Dataset(
        times=times.astype("datetime64[s]"),
        y=arrays["y"], u=arrays["u"], d=arrays["d"],
        output_names=tuple(c[1] for c in columns["y"]), output_units=tuple(c[2] for c in columns["y"]),
        input_names=tuple(c[1] for c in columns["u"]), input_units=tuple(c[2] for c in columns["u"]),
        disturbance_names=tuple(c[1] for c in columns["d"]), disturbance_units=tuple(c[2] for c in columns["d"]),
        input_min=input_min, input_max=input_max, sampling_time_s=dt, split=split, source=source,
        utc_offset_h=float(utc_offset_h),
    )


@dataclass(frozen=True)
class Windows:
    """Multi-step windows of one split, float32, shapes (batch, time, dim).

    For start time t: ``y_past`` = y[t-P+1..t], ``u_past`` = u[t-P..t-1], ``d_past`` = d[t-P..t-1] (the inputs
    and disturbances over the step before each past output), ``u`` = u[t..t+N-1], ``d`` = d[t..t+N-1], ``y_next``
    = y[t+1..t+N]; ``starts`` holds t (row index into the dataset).
    """

    y_past: np.ndarray
    """(B, P, ny) degC, oldest first, last = now."""
    u_past: np.ndarray
    """(B, P, nu) inputs applied over the step before each past output."""
    d_past: np.ndarray
    """(B, P, nd) disturbances over the step before each past output."""
    u: np.ndarray
    """(B, N, nu) inputs applied from now on."""
    d: np.ndarray
    """(B, N, nd) disturbances from now on."""
    y_next: np.ndarray
    """(B, N, ny) degC, measured outputs at steps t+1..t+N."""
    starts: np.ndarray
    """(B,) int64 row index of 'now'."""


def window_starts(dataset: Dataset, split: str, *, past_window: int, horizon: int, stride: int = 1) -> np.ndarray:
    """Row indices t of 'now' whose whole window [t-P, t+N] lies inside ``split`` (row t-P holds the input and
    disturbance before the oldest past output) and reads no gap row (every row of it :attr:`Dataset.valid`), every
    ``stride``-th candidate from the split's first; increasing, so in time order."""
    check_windows(dataset, past_window=past_window, horizon=horizon, splits=(split,))
    return _gap_free_starts(dataset, split, past_window=past_window, horizon=horizon, stride=stride)


def valid_rows(dataset: Dataset, split: str) -> np.ndarray:
    """(T',) int64 indices of the rows of ``split`` that are not in a gap (:attr:`Dataset.valid`), in time order: the
    rows a split's statistics (normalisation, operating point) are taken over."""
    start, stop = dataset.split[split]
    return start + np.flatnonzero(dataset.valid[start:stop]).astype(np.int64)


def _gap_free_starts(dataset: Dataset, split: str, *, past_window: int, horizon: int, stride: int = 1) -> np.ndarray:
    start, stop = dataset.split[split]
    candidates = np.arange(start + past_window, stop - horizon, stride, dtype=np.int64)
    invalid = np.concatenate([[0], np.cumsum(~dataset.valid)])  # invalid[i] = gap rows before row i
    return candidates[invalid[candidates + horizon + 1] == invalid[candidates - past_window]]


def check_windows(dataset: Dataset, *, past_window: int, horizon: int, splits: tuple[str, ...] = SPLITS) -> None:
    """Raise :class:`DatasetError` if a split is too short for one window of P past and N future samples, or its
    gaps leave none."""
    for split in splits:
        if split not in dataset.split:
            raise DatasetError(f"dataset has no split {split!r}; expected one of {sorted(dataset.split)}")
        start, stop = dataset.split[split]
        needed = past_window + horizon + 1
        if stop - start < needed:
            raise DatasetError(f"dataset split {split!r} has {stop - start} samples, too few for the horizon: expected"
                               f" at least past_window + horizon + 1 = {past_window} + {horizon} + 1 = {needed}")
        if not len(_gap_free_starts(dataset, split, past_window=past_window, horizon=horizon)):
            runs = np.diff(np.flatnonzero(np.diff(np.r_[0, dataset.valid[start:stop].astype(int), 0])))[::2]
            raise DatasetError(f"dataset split {split!r} (rows {start} to {stop - 1}) has no window of past_window + "
                               f"horizon + 1 = {needed} rows without a gap; its longest gap-free run is "
                               f"{int(runs.max()) if len(runs) else 0} rows ({int((~dataset.valid[start:stop]).sum())} "
                               f"gap rows)")


def check_varies(dataset: Dataset, *, split: str = "train") -> None:
    """Raise :class:`DatasetError` naming the first output, input or disturbance column that is constant over
    ``split``: the model cannot learn the effect of (or on) a column that never moves there."""
    start, stop = dataset.split[split]
    rows = valid_rows(dataset, split)
    for kind, values, names, units in (("y", dataset.y, dataset.output_names, dataset.output_units),
                                       ("u", dataset.u, dataset.input_names, dataset.input_units),
                                       ("d", dataset.d, dataset.disturbance_names, dataset.disturbance_units)):
        part = values[rows]
        constant = part.max(axis=0, initial=-np.inf) == part.min(axis=0, initial=np.inf)
        if constant.any():
            j = int(np.flatnonzero(constant)[0])
            raise DatasetError(f"dataset column '{kind}:{names[j]}[{units[j]}]' is constant ({part[0, j]:g}) over "
                               f"the {split} split, rows {start} to {stop - 1}; expected it to vary there (an input "
                               f"never moved, a sensor stuck or a disturbance that never changes cannot be "
                               f"identified)")


def hydronic_layout_problem(dataset: Dataset) -> str | None:
    """Why the inputs are not the contract's hydronic layout (docs/contracts.md section 1: supply temperature in
    degC first, then one mass flow per zone in kg/s), or None if they are. What assumes that layout (the SSM's
    radiator products, the 'heat' energy term) asks this first."""
    units = list(dataset.input_units)
    if dataset.nu != dataset.ny + 1:
        return f"nu = ny + 1 = {dataset.ny + 1} inputs expected, got nu = {dataset.nu} with units {units}"
    if units[0] != "degC" or any(unit != "kg/s" for unit in units[1:]):
        return (f"input units ['degC', {', '.join(repr('kg/s') for _ in units[1:])}] expected, got {units} "
                f"(inputs {list(dataset.input_names)})")
    return None


def make_windows(dataset: Dataset, split: str, *, past_window: int, horizon: int, stride: int = 1) -> Windows:
    """All windows of ``split`` as float32 arrays (see :class:`Windows`)."""
    starts = window_starts(dataset, split, past_window=past_window, horizon=horizon, stride=stride)
    past = starts[:, None] + np.arange(-past_window + 1, 1)[None, :]
    ahead = starts[:, None] + np.arange(horizon)[None, :]
    f32 = np.float32
    return Windows(y_past=dataset.y[past].astype(f32), u_past=dataset.u[past - 1].astype(f32),
                   d_past=dataset.d[past - 1].astype(f32), u=dataset.u[ahead].astype(f32),
                   d=dataset.d[ahead].astype(f32), y_next=dataset.y[ahead + 1].astype(f32), starts=starts)


def _read_meta(path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"sidecar {path}: not readable JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"sidecar {path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def _parse_times(column: pd.Series, name: str) -> np.ndarray:
    text = column.astype(str)
    naive = ~text.str.contains(r"(?:Z|[+-]\d\d:?\d\d)$", regex=True) & column.notna()
    if naive.any():
        row = int(np.flatnonzero(naive.to_numpy())[0])
        raise DatasetError(f"{name}: column 'time' at row {row} is {text.iloc[row]!r}, without a UTC offset; "
                           f"expected ISO 8601 with one, e.g. 2026-01-01T00:15:00+00:00")
    try:
        parsed = pd.to_datetime(column, utc=True, format="ISO8601")
    except (ValueError, TypeError) as exc:
        raise DatasetError(f"{name}: column 'time' is not ISO 8601 with UTC offset ({exc})") from None
    if parsed.isna().any():
        row = int(np.flatnonzero(parsed.isna().to_numpy())[0])
        raise DatasetError(f"{name}: column 'time' is empty at row {row}")
    return parsed.dt.tz_convert("UTC").dt.tz_localize(None).to_numpy().astype("datetime64[s]")


def _numeric(frame: pd.DataFrame, columns: list[str], name: str) -> np.ndarray:
    """The columns as (T, len(columns)) float64; an empty cell (NaN) is a gap, anything else must be finite."""
    out = np.empty((len(frame), len(columns)))
    for j, column in enumerate(columns):
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=float)
        bad = np.isinf(values) | (np.isnan(values) & frame[column].notna().to_numpy())
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DatasetError(f"{name}: column {column!r} has {int(bad.sum())} non-numeric/infinite values "
                               f"(first at row {row}, value {str(frame[column].iloc[row])!r}); expected finite numbers "
                               f"(or an empty cell for a gap)")
        if np.isnan(values).all():
            raise DatasetError(f"{name}: column {column!r} is empty in every row; expected measured values")
        out[:, j] = values
    return out


def _input_limits(meta: dict[str, Any], u: np.ndarray, nu: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    if "input_min" not in meta and "input_max" not in meta:
        return np.nanmin(u, axis=0), np.nanmax(u, axis=0)
    limits = []
    for key in ("input_min", "input_max"):
        value = meta.get(key)
        if not isinstance(value, list) or len(value) != nu or not all(is_finite_number(v) for v in value):
            raise DatasetError(f"{name}: meta {key!r} must be a list of nu={nu} finite numbers (one per 'u:' "
                               f"column), got {value!r}")
        limits.append(np.asarray(value, dtype=float))
    lo, hi = limits
    if np.any(lo >= hi):
        j = int(np.flatnonzero(lo >= hi)[0])
        raise DatasetError(f"{name}: meta input limits of input {j} have input_min {lo[j]} >= input_max {hi[j]}; "
                           f"expected input_min < input_max (an actuator range)")
    return lo, hi


def _check_inputs_within_limits(frame: pd.DataFrame, u: np.ndarray, columns: list[str], lo: np.ndarray,
                                hi: np.ndarray, name: str) -> None:
    """Applied inputs must lie inside the actuator limits (up to rounding in the file: 1e-6 of the range)."""
    slack = 1e-6 * (hi - lo)
    outside = (u < lo - slack) | (u > hi + slack)
    if outside.any():
        row, j = (int(v) for v in np.argwhere(outside)[0])
        raise DatasetError(f"{name}: column {columns[j]!r} is {u[row, j]:g} at row {row} "
                           f"({frame['time'].iloc[row]}), outside the meta input limits [{lo[j]:g}, {hi[j]:g}]; "
                           f"expected applied inputs within the actuator limits "
                           f"({int(outside[:, j].sum())} rows outside)")


def _split(meta: dict[str, Any], n: int, name: str) -> dict[str, tuple[int, int]]:
    if "split" not in meta:
        return {"train": (0, n // 3), "dev": (n // 3, 2 * n // 3), "test": (2 * n // 3, n)}
    raw = meta["split"]
    if not isinstance(raw, dict) or any(k not in raw for k in SPLITS):
        raise DatasetError(f"{name}: meta 'split' must map {list(SPLITS)} to [start, stop], got {raw!r}")
    split: dict[str, tuple[int, int]] = {}
    for key in SPLITS:
        value = raw[key]
        if (not isinstance(value, list | tuple) or len(value) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
                or not 0 <= value[0] < value[1] <= n):
            raise DatasetError(f"{name}: meta split {key!r} must be [start, stop] with 0 <= start < stop <= {n} "
                               f"rows, got {value!r}")
        split[key] = (int(value[0]), int(value[1]))
    ranges = sorted(split.items(), key=lambda item: item[1])
    for (first, (_, stop)), (second, (start, _)) in zip(ranges[:-1], ranges[1:], strict=True):
        if start < stop:
            raise DatasetError(f"{name}: meta split {first!r} {list(split[first])} and {second!r} "
                               f"{list(split[second])} overlap; expected disjoint row ranges (no window may serve two "
                               f"splits)")
    return split
