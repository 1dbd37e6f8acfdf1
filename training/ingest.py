"""A building's trend log -> the dataset file (docs/contracts.md section 1), with a data-quality report.

``ingest(log, points)`` reads a BMS trend log, long (columns ``time``, ``point``, ``value``) or wide (``time`` and
one column per point; an empty cell = no sample), with irregular times, clock drift and logging on change or every
few minutes, and a points map (:class:`PointsMap`, JSON) that names each used point's role (``y`` zone output,
``u`` input, ``d`` disturbance), unit and resampling rule. Per point, in this order:

1. values that are not numbers are counted and dropped; a point with none left is refused;
2. the unit is converted (:data:`UNITS`: degF and K to degC, kg/h, l/h, l/min and m3/h to kg/s at 1 kg/l,
   % valve opening to a flow through the point's ``nominal_flow``, kW to W);
3. values outside the point's plausible ``range`` (default :func:`default_range`) are counted and dropped;
4. the samples are resampled onto the grid (``sampling_time_s``, 900 s) by the point's rule (:data:`RULES`):
   ``mean`` of the samples in the interval, ``last`` value logged in it, held into later intervals without samples
   for up to ``hold_h`` (set-points, logging on change). The interval of a ``u`` row t is [t, t + ts) (inputs act
   over the step); of a ``y`` or ``d`` row [t - ts/2, t + ts/2) (a measurement at t). Drifting clocks need no
   correction: each sample falls in the interval its own time stamp names;
5. runs of empty rows of ``mean`` points no longer than ``fill_max_h`` (1 h) between two values are filled by
   linear interpolation and marked (``aux:filled_<name>[bool]`` = 1); longer ones stay empty: gaps.

Rows before every point has started and after one has ended are cut. A row with any empty ``y``/``u``/``d`` cell is
a gap row (``training.data``: windows never read one). The split is by time in thirds of the rows that are not in
a gap. Flat-lined sensors (``y``/``d`` points whose logged value stays identical over at least ``flatline_h``; not
an irradiance of 0, which is night) are reported, not removed.

Errors: :class:`IngestError` (a ``ValueError``) names the map or log, the point and, for values, the log row, and
what was expected: a map that is not valid JSON or misses a field, an unknown unit or rule, a point the log does not
have, a zone without an output, a time stamp that cannot be read, fewer than ``min_days`` of rows without a gap.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import pydantic
from tqdm import tqdm

__all__ = ["RULES", "UNITS", "IngestError", "IngestResult", "Point", "PointsMap", "default_range", "ingest",
           "load_points_map", "read_log"]

WATER_KG_PER_L = 1.0
"""Density used for volume flows, kg/l (water between 10 and 60 degC is within 1.7 % of it)."""

UNITS: dict[str, tuple[str, Callable[[np.ndarray, float], np.ndarray]]] = {
    "degC": ("degC", lambda v, nominal: v),
    "degF": ("degC", lambda v, nominal: (v - 32.0) * 5.0 / 9.0),
    "K": ("degC", lambda v, nominal: v - 273.15),
    "kg/s": ("kg/s", lambda v, nominal: v),
    "kg/h": ("kg/s", lambda v, nominal: v / 3600.0),
    "l/min": ("kg/s", lambda v, nominal: v * WATER_KG_PER_L / 60.0),
    "l/h": ("kg/s", lambda v, nominal: v * WATER_KG_PER_L / 3600.0),
    "m3/h": ("kg/s", lambda v, nominal: v * 1000.0 * WATER_KG_PER_L / 3600.0),
    "%": ("kg/s", lambda v, nominal: v / 100.0 * nominal),
    "W": ("W", lambda v, nominal: v),
    "kW": ("W", lambda v, nominal: v * 1000.0),
    "W/m2": ("W/m2", lambda v, nominal: v),
}
"""Log unit -> (dataset unit, conversion ``f(values, nominal_flow_kg_s)``). ``%`` is a valve opening: the flow is
the opening times the point's nominal flow (a linear valve)."""

RULES: dict[str, str] = {
    "mean": "mean of the samples in the interval (sensors logged every few minutes)",
    "last": "last value logged in the interval, held through intervals without samples for up to hold_h "
            "(set-points, commands, logging on change)",
}
"""Resampling rules of a point (module docstring, step 4)."""

_FLOW_UNITS = tuple(unit for unit, (target, _) in UNITS.items() if target == "kg/s" and unit != "%")


class IngestError(ValueError):
    """The log or the points map cannot give a dataset; the message names the point, the row and what was
    expected."""


class Point(pydantic.BaseModel):
    """One logged point's role in the dataset (a value of :attr:`PointsMap.points`)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    kind: Literal["y", "u", "d"]
    """``y`` a zone's measured air temperature, ``u`` an applied input, ``d`` a measured disturbance."""
    unit: str
    """The unit in the log, a key of :data:`UNITS`."""
    zone: str | None = None
    """``y``: the zone it measures (required; its output is named after it). ``u``: the zone it heats (optional)."""
    name: str | None = None
    """The dataset column's name (``u``/``d``: required; ``y``: the zone)."""
    rule: str = "mean"
    """Resampling rule, a key of :data:`RULES`."""
    hold_h: float = 24.0
    """``last``: how long a value is held into intervals without samples, h."""
    nominal_flow: float | None = None
    """``%``: the flow at 100 % opening, in ``nominal_unit``."""
    nominal_unit: str = "kg/s"
    """Unit of ``nominal_flow``: kg/s, kg/h, l/min, l/h or m3/h."""
    range: tuple[float, float] | None = None
    """Plausible values in the dataset unit, [low, high]; outside = a bad sample (default :func:`default_range`)."""
    limits: tuple[float, float] | None = None
    """``u``: the actuator limits in the dataset unit for the sidecar (default: 0 to the nominal flow for ``%``,
    else the observed range)."""


class PointsMap(pydantic.BaseModel):
    """The map of a log's points onto the dataset (JSON; ``python -m training ingest --map``)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    zones: tuple[str, ...]
    """The zones in output order; each needs exactly one ``y`` point."""
    points: dict[str, Point]
    """Log point name (long format: the ``point`` value; wide: the column) -> its role. Within ``u`` and ``d`` the
    order of this object is the column order (the contract's hydronic layout: supply temperature first, then one
    flow per zone in zone order)."""
    timezone: str | None = None
    """IANA time zone of log times without a UTC offset (e.g. ``Europe/Berlin``); such times are refused without."""
    utc_offset_h: float = 0.0
    """The occupants' local standard time minus UTC, h, for the sidecar (docs/contracts.md)."""


@dataclass(frozen=True)
class IngestResult:
    """What :func:`ingest` made of a log."""

    frame: pd.DataFrame
    """The dataset: ``time`` (ISO 8601, UTC), ``y:``, ``u:``, ``d:`` columns (empty = gap), ``aux:filled_*``."""
    meta: dict[str, Any]
    """The ``.meta.json`` sidecar."""
    report: dict[str, Any]
    """The data-quality report (JSON-ready; :mod:`training.ingest_report` prints and plots it)."""
    states: np.ndarray
    """(n_points, T) int8 per point and row: 0 missing, 1 logged, 2 filled, 3 flat-lined (for the plot)."""
    times: pd.DatetimeIndex
    """(T,) the grid, UTC."""


def default_range(kind: str, unit: str, nominal_flow_kg_s: float | None = None) -> tuple[float, float]:
    """Plausible values of a point of ``kind`` in dataset ``unit``: zone air 0-45 degC, other temperatures -60-60
    (``d``) or 0-100 degC (``u``), flows 0 to the nominal flow (``%``) or unbounded above, irradiance -20-1500 W/m2,
    powers unbounded."""
    if unit == "degC":
        return {"y": (0.0, 45.0), "d": (-60.0, 60.0), "u": (0.0, 100.0)}[kind]
    if unit == "kg/s":
        return (0.0, nominal_flow_kg_s if nominal_flow_kg_s is not None else math.inf)
    if unit == "W/m2":
        return (-20.0, 1500.0)
    return (-math.inf, math.inf)


def load_points_map(path: Path) -> PointsMap:
    """Read and check a points map JSON file (:class:`PointsMap`); :class:`IngestError` names the field."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise IngestError(f"map {path}: not a readable JSON file ({exc})") from None
    try:
        points_map = PointsMap.model_validate(raw)
    except pydantic.ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise IngestError(f"map {path}: {where}: {first['msg']} (got {first.get('input')!r:.80})") from None
    _check_map(points_map, str(path))
    return points_map


def _check_map(points_map: PointsMap, name: str) -> None:
    zones = points_map.zones
    if not zones or len(set(zones)) != len(zones):
        raise IngestError(f"map {name}: zones must be distinct zone names, at least one, got {list(zones)}")
    outputs: dict[str, str] = {}
    columns: dict[str, str] = {}
    for point, spec in points_map.points.items():
        where = f"map {name}: point {point!r}"
        if spec.unit not in UNITS:
            raise IngestError(f"{where} has unit {spec.unit!r}; expected one of {sorted(UNITS)}")
        if spec.rule not in RULES:
            raise IngestError(f"{where} has rule {spec.rule!r}; expected one of {sorted(RULES)}")
        target = UNITS[spec.unit][0]
        if spec.kind == "y":
            if spec.zone is None:
                raise IngestError(f"{where} is a zone output (kind 'y') without a zone; expected \"zone\": one of "
                                  f"{list(zones)}")
            if target != "degC":
                raise IngestError(f"{where} is a zone output in {spec.unit!r}; expected a temperature unit (degC, "
                                  f"degF or K)")
            if spec.zone in outputs:
                raise IngestError(f"{where} and point {outputs[spec.zone]!r} are both the output of zone "
                                  f"{spec.zone!r}; expected one output per zone")
            outputs[spec.zone] = point
        elif spec.name is None:
            raise IngestError(f"{where} (kind {spec.kind!r}) has no name; expected \"name\", the dataset column's "
                              f"name, e.g. {'supply_temperature' if spec.kind == 'u' else 'ambient_temperature'!r}")
        if spec.zone is not None and spec.zone not in zones:
            raise IngestError(f"{where} names zone {spec.zone!r}, which is not in zones {list(zones)}")
        if spec.unit == "%":
            if spec.nominal_flow is None or not spec.nominal_flow > 0:
                raise IngestError(f"{where} is a valve opening in '%'; expected \"nominal_flow\" > 0, the flow at "
                                  f"100 % (in \"nominal_unit\", default kg/s), got {spec.nominal_flow!r}")
            if spec.nominal_unit not in _FLOW_UNITS:
                raise IngestError(f"{where} has nominal_unit {spec.nominal_unit!r}; expected one of "
                                  f"{sorted(_FLOW_UNITS)}")
        if not spec.hold_h > 0:
            raise IngestError(f"{where} has hold_h {spec.hold_h!r}; expected a number of hours > 0")
        for field in ("range", "limits"):
            pair = getattr(spec, field)
            if pair is not None and not pair[0] < pair[1]:
                raise IngestError(f"{where} has {field} {list(pair)}; expected [low, high] with low < high")
        if spec.limits is not None and spec.kind != "u":
            raise IngestError(f"{where} has limits but kind {spec.kind!r}; actuator limits are for inputs ('u')")
        column = _column_name(spec)
        if column in columns:
            raise IngestError(f"{where} and point {columns[column]!r} both give the column name {column!r}; "
                              f"expected one point per name")
        columns[column] = point
        for bad in "[]:,":
            if bad in column:
                raise IngestError(f"{where} gives the name {column!r}, which holds {bad!r}; expected a name without "
                                  f"'[', ']', ':' or ','")
    missing = [zone for zone in zones if zone not in outputs]
    if missing:
        raise IngestError(f"map {name}: zone {missing[0]!r} has no output; expected a point with \"kind\": \"y\", "
                          f"\"zone\": {json.dumps(missing[0])} (the zone's measured air temperature)")
    for kind, meaning in (("u", "input"), ("d", "disturbance")):
        if not any(spec.kind == kind for spec in points_map.points.values()):
            raise IngestError(f"map {name}: no point of kind {kind!r}; expected at least one {meaning}")


def _column_name(spec: Point) -> str:
    return str(spec.zone if spec.kind == "y" else spec.name)


def _nominal_kg_s(spec: Point) -> float:
    if spec.unit != "%":
        return math.nan
    return float(UNITS[spec.nominal_unit][1](np.array([spec.nominal_flow]), math.nan)[0])


def read_log(path: Path) -> tuple[pd.DataFrame, str]:
    """The log as a long frame (``time`` text, ``point``, ``value`` text, ``row`` = the log's 0-based data row) and
    its format ('long' or 'wide'); :class:`IngestError` for a file without a ``time`` column."""
    path = Path(path)
    try:
        raw = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise IngestError(f"log {path}: not a readable CSV ({exc})") from None
    lowered = {column.strip().lower(): column for column in raw.columns}
    if "time" not in lowered:
        raise IngestError(f"log {path}: no 'time' column; expected columns time,point,value (long) or time and one "
                          f"column per point (wide), got {list(raw.columns)[:10]}")
    if set(lowered) == {"time", "point", "value"}:
        long = pd.DataFrame({"time": raw[lowered["time"]], "point": raw[lowered["point"]].str.strip(),
                             "value": raw[lowered["value"]], "row": np.arange(len(raw))})
        return long, "long"
    time_column = lowered["time"]
    parts = []
    for column in raw.columns:
        if column == time_column:
            continue
        present = raw[column].str.strip() != ""  # an empty cell: no sample of that point at that time
        parts.append(pd.DataFrame({"time": raw.loc[present, time_column], "point": column.strip(),
                                   "value": raw.loc[present, column], "row": np.flatnonzero(present.to_numpy())}))
    long = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=["time", "point", "value", "row"])
    return long, "wide"


def _parse_times(text: pd.Series, rows: np.ndarray, timezone: str | None, name: str) -> pd.DatetimeIndex:
    """UTC times of the log's time stamps; NaT where a local time does not exist or is ambiguous (DST)."""
    stripped = text.str.strip()
    has_offset = stripped.str.contains(r"(?:Z|[+-]\d\d:?\d\d)$", regex=True)
    if not has_offset.all() and timezone is None:
        i = int(np.flatnonzero(~has_offset.to_numpy())[0])
        raise IngestError(f"log {name}: time {stripped.iloc[i]!r} at log row {rows[i]} has no UTC offset; expected "
                          f"ISO 8601 with one (2026-01-01T00:15:00+01:00), or \"timezone\" in the map for local times")
    out = pd.Series(pd.NaT, index=text.index, dtype="datetime64[ns, UTC]")
    for aware, frame in ((True, stripped[has_offset]), (False, stripped[~has_offset])):
        if frame.empty:
            continue
        parsed = pd.to_datetime(frame, utc=aware, format="ISO8601" if aware else None, errors="coerce")
        bad = parsed.isna().to_numpy()
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise IngestError(f"log {name}: time {frame.iloc[i]!r} at log row {rows[frame.index[i]]} is not a "
                              f"time stamp; expected ISO 8601, e.g. 2026-01-01T00:15:00+00:00")
        if not aware:
            parsed = parsed.dt.tz_localize(timezone, ambiguous="NaT", nonexistent="NaT").dt.tz_convert("UTC")
        out[frame.index] = parsed.astype("datetime64[ns, UTC]")
    return pd.DatetimeIndex(out)


def ingest(log: Path, points_map: PointsMap, *, map_name: str = "map", sampling_time_s: float = 900.0,
           fill_max_h: float = 1.0, min_days: float = 14.0, flatline_h: float = 6.0,
           progress: bool = True) -> IngestResult:
    """Turn the trend log at ``log`` into a dataset by ``points_map`` (module docstring); see :class:`IngestResult`.

    ``fill_max_h``: the longest run of empty rows filled by interpolation, h; ``min_days``: the fewest days of rows
    without a gap accepted; ``flatline_h``: the shortest run of identical logged values reported as a flat line, h.
    """
    log = Path(log)
    for label, value in (("sampling_time_s", sampling_time_s), ("fill_max_h", fill_max_h), ("min_days", min_days),
                         ("flatline_h", flatline_h)):
        if not (math.isfinite(value) and value >= 0) or (label == "sampling_time_s" and value <= 0):
            raise IngestError(f"{label} must be a finite number >= 0 (sampling_time_s > 0), got {value!r}")
    long, log_format = read_log(log)
    present = set(long["point"].unique())
    missing = [point for point in points_map.points if point not in present]
    if missing:
        where = "no row with that point" if log_format == "long" else "no such column"
        raise IngestError(f"map {map_name}: point {missing[0]!r} is not in the log {log.name} ({log_format} format: "
                          f"{where}); the log has {len(present)} points, e.g. {sorted(present)[:8]}")
    long = long[long["point"].isin(list(points_map.points))].reset_index(drop=True)
    times = _parse_times(long["time"], long["row"].to_numpy(), points_map.timezone, log.name)
    dropped_times = int(times.isna().sum())
    long = long.assign(t=times)[times.notna()].sort_values("t", kind="stable")

    ts = pd.Timedelta(seconds=sampling_time_s)
    grid = pd.date_range(long["t"].min().floor(ts), long["t"].max().floor(ts), freq=ts)
    fill_rows = int(math.floor(fill_max_h * 3600.0 / sampling_time_s + 1e-9))
    series: dict[str, pd.Series] = {}
    filled: dict[str, np.ndarray] = {}
    logged: dict[str, np.ndarray] = {}
    points_report: dict[str, dict[str, Any]] = {}
    flatlines: list[dict[str, Any]] = []
    bar = tqdm(points_map.points.items(), desc="ingest", unit="point", disable=not progress)
    for point, spec in bar:
        rows = long[long["point"] == point]
        values, report, kept = _clean(point, spec, rows, log.name)
        shift = pd.Timedelta(0) if spec.kind == "u" else ts / 2
        binned = pd.Series(values, index=pd.DatetimeIndex(kept["t"]) + shift).resample(
            ts, origin=grid[0], closed="left", label="left")
        on_grid = (binned.mean() if spec.rule == "mean" else binned.last()).reindex(grid)
        if spec.rule == "last":
            hold = max(int(math.floor(spec.hold_h * 3600.0 / sampling_time_s + 1e-9)), 0)
            on_grid = on_grid.ffill(limit=hold) if hold else on_grid
        logged[point] = on_grid.notna().to_numpy()  # from the log: logged in the row, or held into it
        if spec.rule == "last":
            filled[point] = np.zeros(len(grid), dtype=bool)
        else:
            on_grid, filled[point] = _fill_short(on_grid, fill_rows)
        series[point] = on_grid
        if spec.kind in ("y", "d"):
            runs = _flatlines(kept["t"], values, flatline_h)
            if UNITS[spec.unit][0] == "W/m2":
                runs = [run for run in runs if run["value"] > 0]  # no irradiance at night is no stuck sensor
            report["flatlines"] = runs
            flatlines += [{"point": point, **run} for run in runs]
        points_report[point] = report
    bar.close()

    complete = np.logical_and.reduce([s.notna().to_numpy() for s in series.values()])
    if not complete.any():
        raise IngestError(f"log {log.name}: no row of the {sampling_time_s:g} s grid has a value of every mapped "
                          f"point; coverage per point: {_coverage_text(series)}")
    first, last = int(np.flatnonzero(complete)[0]), int(np.flatnonzero(complete)[-1])
    keep = slice(first, last + 1)
    grid_kept = grid[keep]
    valid = complete[keep]
    days_valid = float(valid.sum()) * sampling_time_s / 86400.0
    days_total = len(grid_kept) * sampling_time_s / 86400.0
    if days_valid < min_days:
        worst = min(series, key=lambda p: float(series[p].iloc[keep].notna().mean()))
        present_rows = series[worst].iloc[keep].notna().to_numpy()
        where = ""
        if not present_rows.all():
            row = int(np.flatnonzero(~present_rows)[0])
            where = f", first missing in row {row} ({grid_kept[row].isoformat()})"
        raise IngestError(
            f"log {log.name}: {days_valid:.2f} days of rows without a gap are left of {days_total:.2f} days on the "
            f"grid; expected at least {min_days:g} (--min-days); the least covered point is {worst!r} "
            f"({present_rows.mean():.0%} of rows{where})")

    outputs = {s.zone: p for p, s in points_map.points.items() if s.kind == "y"}
    ordered = ([outputs[zone] for zone in points_map.zones]
               + [p for p, s in points_map.points.items() if s.kind == "u"]
               + [p for p, s in points_map.points.items() if s.kind == "d"])
    frame = pd.DataFrame({"time": [t.isoformat() for t in grid_kept]})
    columns: dict[str, Any] = {}
    for point in ordered:
        spec = points_map.points[point]
        columns[f"{spec.kind}:{_column_name(spec)}[{UNITS[spec.unit][0]}]"] = series[point].to_numpy()[keep]
    for point in ordered:
        columns[f"aux:filled_{_column_name(points_map.points[point])}[bool]"] = filled[point][keep].astype(np.int8)
    frame = pd.concat([frame, pd.DataFrame(columns)], axis=1)

    split = _split_valid(valid)
    inputs = [p for p in ordered if points_map.points[p].kind == "u"]
    limits = {p: _limits(points_map.points[p], series[p].to_numpy()[keep]) for p in inputs}
    meta = {"sampling_time_s": sampling_time_s, "input_min": [limits[p][0] for p in inputs],
            "input_max": [limits[p][1] for p in inputs], "utc_offset_h": points_map.utc_offset_h, "split": split,
            "source": {"ingest": {"log": log.name, "map": Path(map_name).name, "format": log_format,
                                  "fill_max_h": fill_max_h, "rules": {p: s.rule for p, s in
                                                                      points_map.points.items()}}}}

    states = np.zeros((len(ordered), len(grid_kept)), dtype=np.int8)
    for i, point in enumerate(ordered):
        states[i, logged[point][keep]] = 1
        states[i, filled[point][keep]] = 2
        for run in points_report[point].get("flatlines", []):
            inside = (grid_kept >= pd.Timestamp(run["start"])) & (grid_kept <= pd.Timestamp(run["end"]))
            states[i, inside & (states[i] > 0)] = 3
        cells = series[point].to_numpy()[keep]
        points_report[point].update({
            "column": f"{points_map.points[point].kind}:{_column_name(points_map.points[point])}"
                      f"[{UNITS[points_map.points[point].unit][0]}]",
            "coverage": round(float(logged[point][keep].mean()), 4),
            "coverage_after_fill": round(float(np.isfinite(cells).mean()), 4),
            "filled_rows": int(filled[point][keep].sum()),
            "missing_rows": int((~np.isfinite(cells)).sum()),
        })
        if point in limits:
            points_report[point]["limits"] = list(limits[point])
    report = {
        "log": log.name, "map": Path(map_name).name, "format": log_format, "sampling_time_s": sampling_time_s,
        "fill_max_h": fill_max_h, "flatline_h": flatline_h,
        "grid": {"start": grid_kept[0].isoformat(), "end": grid_kept[-1].isoformat(), "rows": len(grid_kept),
                 "days": round(days_total, 3), "valid_rows": int(valid.sum()), "valid_days": round(days_valid, 3),
                 "gap_rows": int((~valid).sum()), "cut_rows_start": first, "cut_rows_end": len(grid) - 1 - last,
                 "filled_cells": int(sum(f[keep].sum() for f in filled.values())),
                 "times_dropped": dropped_times},
        "points": {p: points_report[p] for p in ordered},
        "gaps": _gap_runs(valid, grid_kept, {p: series[p].to_numpy()[keep] for p in ordered}, sampling_time_s),
        "fills": [run for p in ordered for run in _fill_runs(p, filled[p][keep], grid_kept)],
        "flatlines": flatlines,
        "split": split,
    }
    return IngestResult(frame=frame, meta=meta, report=report, states=states, times=grid_kept)


def _clean(point: str, spec: Point, rows: pd.DataFrame, name: str) -> tuple[np.ndarray, dict[str, Any], pd.DataFrame]:
    """Numeric, converted, in-range values of one point (steps 1-3) and their rows; the report's counts."""
    numbers = pd.to_numeric(rows["value"].str.strip(), errors="coerce").to_numpy(dtype=float)
    text = ~np.isfinite(numbers)
    if text.all():
        raise IngestError(f"log {name}: point {point!r} has no numeric value in its {len(rows)} rows (first at log "
                          f"row {int(rows['row'].iloc[0])}: {rows['value'].iloc[0]!r}); expected numbers")
    report: dict[str, Any] = {"unit": spec.unit, "rule": spec.rule, "samples": int((~text).sum())}
    report["not_numeric"] = {"count": int(text.sum())}
    if text.any():
        i = int(np.flatnonzero(text)[0])
        report["not_numeric"]["first"] = {"row": int(rows["row"].iloc[i]), "value": str(rows["value"].iloc[i])}
    nominal = _nominal_kg_s(spec)
    target = UNITS[spec.unit][0]
    values = UNITS[spec.unit][1](numbers, nominal)
    lo, hi = spec.range if spec.range is not None else default_range(
        spec.kind, target, nominal if spec.unit == "%" else None)
    outside = ~text & ((values < lo) | (values > hi))
    report["out_of_range"] = {"count": int(outside.sum()), "range": [lo, hi], "range_unit": target}
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        report["out_of_range"]["first"] = {"row": int(rows["row"].iloc[i]), "time": rows["t"].iloc[i].isoformat(),
                                           "value": float(numbers[i]), "unit": spec.unit}
    keep = ~text & ~outside
    kept = rows[keep]
    dt = np.diff(pd.DatetimeIndex(kept["t"]).as_unit("s").asi8)
    report["median_interval_s"] = float(np.median(dt)) if len(dt) else None
    return values[keep], report, kept


def _fill_short(values: pd.Series, max_rows: int) -> tuple[pd.Series, np.ndarray]:
    """Linear interpolation of the runs of NaN of at most ``max_rows`` rows with a value on both sides."""
    array = values.to_numpy(dtype=float).copy()
    filled = np.zeros(len(array), dtype=bool)
    missing = np.isnan(array)
    edges = np.flatnonzero(np.diff(np.r_[0, missing.astype(np.int8), 0]))
    present = np.flatnonzero(~missing)
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if stop - start <= max_rows and start > 0 and stop < len(array):
            rows = np.arange(start, stop)
            array[rows] = np.interp(rows, present, array[present])
            filled[rows] = True
    return pd.Series(array, index=values.index), filled


def _flatlines(times: pd.Series, values: np.ndarray, hours: float) -> list[dict[str, Any]]:
    """Runs of at least 3 identical consecutive logged values spanning ``hours`` or more."""
    if len(values) < 3 or hours <= 0:
        return []
    starts = np.flatnonzero(np.r_[True, values[1:] != values[:-1]])
    ends = np.r_[starts[1:], len(values)] - 1  # last member of each run
    stamps = pd.DatetimeIndex(times)
    seconds = stamps.as_unit("s").asi8
    span_h = (seconds[ends] - seconds[starts]) / 3600.0
    long = np.flatnonzero((ends - starts >= 2) & (span_h >= hours))
    return [{"start": stamps[starts[i]].isoformat(), "end": stamps[ends[i]].isoformat(),
             "hours": round(float(span_h[i]), 2), "value": float(values[starts[i]])} for i in long]


def _gap_runs(valid: np.ndarray, grid: pd.DatetimeIndex, cells: dict[str, np.ndarray],
              sampling_time_s: float) -> list[dict[str, Any]]:
    """Runs of gap rows: first and last row (index and time), length, and the points missing in them."""
    edges = np.flatnonzero(np.diff(np.r_[0, (~valid).astype(np.int8), 0]))
    runs = []
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        runs.append({"first_row": int(start), "last_row": int(stop - 1), "start": grid[start].isoformat(),
                     "end": grid[stop - 1].isoformat(), "rows": int(stop - start),
                     "hours": round((stop - start) * sampling_time_s / 3600.0, 3),
                     "points": [p for p, c in cells.items() if np.isnan(c[start:stop]).any()]})
    return runs


def _fill_runs(point: str, filled: np.ndarray, grid: pd.DatetimeIndex) -> list[dict[str, Any]]:
    edges = np.flatnonzero(np.diff(np.r_[0, filled.astype(np.int8), 0]))
    return [{"point": point, "first_row": int(a), "start": grid[a].isoformat(), "rows": int(b - a)}
            for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _split_valid(valid: np.ndarray) -> dict[str, list[int]]:
    """Train, dev, test in time order, each a third of the rows without a gap (boundaries between rows)."""
    n = len(valid)
    cumulative = np.cumsum(valid)
    total = int(cumulative[-1])
    first = int(np.searchsorted(cumulative, total // 3, side="left")) + 1
    second = int(np.searchsorted(cumulative, 2 * total // 3, side="left")) + 1
    first, second = min(max(first, 1), n - 2), min(max(second, first + 1), n - 1)
    return {"train": [0, first], "dev": [first, second], "test": [second, n]}


def _limits(spec: Point, values: np.ndarray) -> tuple[float, float]:
    """The sidecar's actuator limits of an input: the map's (or 0 to the nominal flow), widened to what was applied
    (the contract refuses applied inputs outside them), else the observed range."""
    observed = float(np.nanmin(values)), float(np.nanmax(values))
    if spec.limits is not None:
        lo, hi = min(float(spec.limits[0]), observed[0]), max(float(spec.limits[1]), observed[1])
    elif spec.unit == "%":
        lo, hi = min(0.0, observed[0]), max(_nominal_kg_s(spec), observed[1])
    else:
        lo, hi = observed
    if hi <= lo:
        hi = lo + max(abs(lo) * 1e-6, 1e-9)  # a constant input; sysid's check_varies names it
    return lo, hi


def _coverage_text(series: dict[str, pd.Series]) -> str:
    return ", ".join(f"{p}: {float(s.notna().mean()):.0%}" for p, s in series.items())
