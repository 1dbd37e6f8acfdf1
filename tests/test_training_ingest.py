"""Trend-log ingest (training/ingest.py, python -m training ingest) on a hand-made messy BMS log written here."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from training.__main__ import main
from training.data import load_dataset, window_starts
from training.ingest import IngestError, ingest, load_points_map

START = pd.Timestamp("2026-01-05T00:00:00+00:00")
DAYS = 3
REBOOT = (pd.Timestamp("2026-01-06T10:00:00+00:00"), pd.Timestamp("2026-01-06T13:00:00+00:00"))
"""The controller's 3-hour outage: no point logs in [start, end)."""
DROPOUT = (pd.Timestamp("2026-01-05T16:00:00+00:00"), pd.Timestamp("2026-01-05T16:30:00+00:00"))
"""The living-room sensor's 30-minute drop-out: no sample in [start, end)."""
STUCK = (pd.Timestamp("2026-01-07T00:00:00+00:00"), pd.Timestamp("2026-01-07T08:00:00+00:00"))
"""The bedroom sensor reads exactly 21.0 degC over [start, end] (it never reaches 21 otherwise)."""
GLITCH = pd.Timestamp("2026-01-05T08:00:00+00:00")
"""The bedroom sensor reads 185 degC once."""
NOT_A_NUMBER = pd.Timestamp("2026-01-05T12:00:00+00:00")
"""The outdoor sensor logs '---' once."""
VALVE = [("2026-01-05T00:00:00", 0.0), ("2026-01-05T06:05:00", 50.0), ("2026-01-05T18:40:00", 100.0),
         ("2026-01-06T02:00:00", 0.0), ("2026-01-06T07:10:00", 40.0), ("2026-01-07T01:00:00", 20.0)]
"""The living-room valve, logged on change: (UTC time, % open)."""
NOMINAL_KG_S = 0.05


def living_degf(t: pd.DatetimeIndex) -> np.ndarray:
    hours = np.asarray((t - START).total_seconds()) / 3600.0
    return 68.0 + 3.6 * np.sin(2 * np.pi * hours / 24.0)  # 20 +- 2 degC


def bedroom_degc(t: pd.DatetimeIndex) -> np.ndarray:
    hours = np.asarray((t - START).total_seconds()) / 3600.0
    return 19.0 + 1.0 * np.cos(2 * np.pi * hours / 24.0)


def ambient_degf(t: pd.DatetimeIndex) -> np.ndarray:
    hours = np.asarray((t - START).total_seconds()) / 3600.0
    return 41.0 + 9.0 * np.sin(2 * np.pi * (hours - 9.0) / 24.0)  # 5 +- 5 degC


def write_messy_log(directory: Path, *, wide: bool = False) -> tuple[Path, Path]:
    """A 3-day BMS trend log: zone sensors every 5 min with jitter and a drifting clock (living in degF), the
    outdoor temperature every 10 min in degF, the supply set-point and a valve in % logged on change, a second
    zone's flow in kg/h every 5 min; the reboot, drop-out, stuck sensor, glitch and text value above. Returns the
    log and the map paths."""
    rng = np.random.default_rng(4)
    end = START + pd.Timedelta(days=DAYS)
    five = pd.date_range(START, end, freq="5min", inclusive="left")
    rows: list[tuple[pd.Timestamp, str, str]] = []

    def add(point: str, times: pd.DatetimeIndex, values: np.ndarray | list[str]) -> None:
        keep = ~((times >= REBOOT[0]) & (times < REBOOT[1]))
        rows.extend(zip(times[keep], [point] * int(keep.sum()), np.asarray(values, dtype=object)[keep], strict=True))

    jitter = pd.to_timedelta(rng.integers(0, 20, len(five)), unit="s")
    drift = pd.to_timedelta((np.asarray((five - START).total_seconds()) / 3600.0 * 2.0).astype(int), unit="s")  # 2 s/h
    living_t = five + jitter + drift
    living_keep = ~((living_t >= DROPOUT[0]) & (living_t < DROPOUT[1]))
    add("ZN1.T", living_t[living_keep], [f"{v:.2f}" for v in living_degf(living_t[living_keep])])
    bedroom_t = five + pd.to_timedelta(rng.integers(0, 20, len(five)), unit="s")
    bedroom = bedroom_degc(bedroom_t)
    bedroom[(bedroom_t >= STUCK[0]) & (bedroom_t <= STUCK[1])] = 21.0
    bedroom[np.argmin(np.abs(bedroom_t - GLITCH))] = 185.0
    add("ZN2.T", bedroom_t, [f"{v:.2f}" for v in bedroom])
    ten = pd.date_range(START, end, freq="10min", inclusive="left")
    ambient = [f"{v:.2f}" for v in ambient_degf(ten)]
    ambient[int(np.flatnonzero(ten == NOT_A_NUMBER)[0])] = "---"
    add("OAT", ten, ambient)
    supply_t = pd.date_range(START, end, freq="2h", inclusive="left")
    add("SUP.SP", supply_t, [f"{45 + 10 * (i % 3)}" for i in range(len(supply_t))])
    valve_t = pd.DatetimeIndex([pd.Timestamp(t, tz="UTC") for t, _ in VALVE])
    add("ZN1.VLV", valve_t, [f"{v:g}" for _, v in VALVE])
    add("ZN2.FLOW", five, [f"{v:.1f}" for v in 90.0 + 30.0 * np.sin(np.arange(len(five)) / 9.0)])  # kg/h

    frame = pd.DataFrame(rows, columns=["time", "point", "value"]).sort_values("time", kind="stable")
    frame["time"] = [t.isoformat() for t in frame["time"]]
    log = directory / ("wide.csv" if wide else "log.csv")
    if wide:
        frame.pivot_table(index="time", columns="point", values="value", aggfunc="first").reset_index().to_csv(
            log, index=False)
    else:
        frame.to_csv(log, index=False)
    points = {
        "zones": ["living", "bedroom"],
        "utc_offset_h": 1,
        "points": {
            "ZN1.T": {"kind": "y", "zone": "living", "unit": "degF"},
            "ZN2.T": {"kind": "y", "zone": "bedroom", "unit": "degC"},
            "SUP.SP": {"kind": "u", "name": "supply_temperature", "unit": "degC", "rule": "last",
                       "limits": [20, 80]},
            "ZN1.VLV": {"kind": "u", "name": "mass_flow_living", "unit": "%", "rule": "last", "zone": "living",
                        "nominal_flow": NOMINAL_KG_S},
            "ZN2.FLOW": {"kind": "u", "name": "mass_flow_bedroom", "unit": "kg/h", "zone": "bedroom",
                         "limits": [0, 0.05]},
            "OAT": {"kind": "d", "name": "ambient_temperature", "unit": "degF"},
        },
    }
    path = directory / "points.json"
    path.write_text(json.dumps(points, indent=1))
    return log, path


@pytest.fixture(scope="module")
def messy(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return write_messy_log(tmp_path_factory.mktemp("log"))


@pytest.fixture(scope="module")
def ingested(messy: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    log, points = messy
    out = tmp_path_factory.mktemp("data") / "building.csv"
    assert main(["ingest", "--log", str(log), "--map", str(points), "--out", str(out), "--min-days", "2",
                 "--no-progress"]) == 0
    return out


def _row(frame: pd.DataFrame, time: str) -> int:
    return int(np.flatnonzero(frame["time"] == pd.Timestamp(time, tz="UTC").isoformat())[0])


def test_the_grid_the_columns_and_the_units(ingested: Path) -> None:
    frame = pd.read_csv(ingested)
    assert list(frame.columns) == [
        "time", "y:living[degC]", "y:bedroom[degC]", "u:supply_temperature[degC]", "u:mass_flow_living[kg/s]",
        "u:mass_flow_bedroom[kg/s]", "d:ambient_temperature[degC]", "aux:filled_living[bool]",
        "aux:filled_bedroom[bool]", "aux:filled_supply_temperature[bool]", "aux:filled_mass_flow_living[bool]",
        "aux:filled_mass_flow_bedroom[bool]", "aux:filled_ambient_temperature[bool]"]
    times = pd.to_datetime(frame["time"], utc=True)
    assert len(frame) == DAYS * 96 and times.iloc[0] == START
    assert (times.diff().iloc[1:] == pd.Timedelta(seconds=900)).all()
    valid = frame.filter(regex="^[yud]:").notna().all(axis=1).to_numpy()
    # inside: rows whose interval [t - 7.5 min, t + 7.5 min) the log covers (not the first, nor one beside a gap,
    # which hold only the samples of half their interval)
    valid = valid & np.r_[False, valid[:-1]] & np.r_[valid[1:], False]
    grid = pd.DatetimeIndex(times)
    # the zone in degF is in degC: the centred mean of the 5-minute samples is the value at the row's time, up to
    # the clock's drift (2.4 min after 3 days: 0.02 K) and the log's 0.01 degF
    np.testing.assert_allclose(frame["y:living[degC]"][valid], (living_degf(grid[valid]) - 32) * 5 / 9, atol=0.025)
    np.testing.assert_allclose(frame["d:ambient_temperature[degC]"][valid],
                               (ambient_degf(grid[valid]) - 32) * 5 / 9, atol=0.06)
    # the valve in % is a flow through the nominal 0.05 kg/s; 'last': the opening in force at the row's end
    flow = frame["u:mass_flow_living[kg/s]"]
    assert [flow[_row(frame, t)] for t in ("2026-01-05T05:45", "2026-01-05T06:00", "2026-01-05T18:30",
                                           "2026-01-06T01:45", "2026-01-06T02:00", "2026-01-07T23:45")] == \
        pytest.approx([0.0, 0.025, 0.05, 0.05, 0.0, 0.01])
    supply = frame["u:supply_temperature[degC]"]  # the set-point logged every 2 h, held in between
    assert supply[_row(frame, "2026-01-05T01:45")] == 45 and supply[_row(frame, "2026-01-05T02:00")] == 55
    kg_h = np.round(90.0 + 30.0 * np.sin(np.arange(DAYS * 288) / 9.0), 1).reshape(-1, 3).mean(axis=1)
    flow = frame["u:mass_flow_bedroom[kg/s]"].to_numpy()  # the mean of the 3 samples in [t, t + 15 min), per s
    np.testing.assert_allclose(flow[np.isfinite(flow)], (kg_h / 3600.0)[np.isfinite(flow)], rtol=1e-6)


def test_the_reboot_is_a_gap_and_the_drop_out_is_filled(ingested: Path) -> None:
    frame = pd.read_csv(ingested)
    data = frame.filter(regex="^[yud]:")
    gap = ~data.notna().all(axis=1).to_numpy()
    first, last = _row(frame, "2026-01-06T10:00"), _row(frame, "2026-01-06T12:45")
    np.testing.assert_array_equal(np.flatnonzero(gap), np.arange(first, last + 1))  # 12 rows, 3 h
    # the inputs' interval [t, t + 15 min) is empty from 10:00, the outputs' [t - 7.5, t + 7.5) from 10:15
    assert data["u:mass_flow_bedroom[kg/s]"].isna().sum() == 12 and data["y:living[degC]"].isna().sum() == 11
    assert data["u:supply_temperature[degC]"].notna().all()  # a set-point is held through the outage
    filled = frame["aux:filled_living[bool]"]
    dropped = _row(frame, "2026-01-05T16:15")
    assert np.flatnonzero(filled).tolist() == [dropped]  # the 30-minute drop-out leaves one empty row: filled
    living = frame["y:living[degC]"]
    assert living[dropped] == pytest.approx((living[dropped - 1] + living[dropped + 1]) / 2, abs=1e-6)
    # and the outdoor sensor's text value leaves its 12:00 row, which only that 10-minute sample fell in, empty: filled
    assert np.flatnonzero(frame["aux:filled_ambient_temperature[bool]"]).tolist() == [_row(frame, "2026-01-05T12:00")]
    assert frame.filter(like="aux:filled_").to_numpy().sum() == 2


def test_the_quality_report(ingested: Path) -> None:
    report = json.loads(ingested.with_name("building.quality.json").read_text())
    grid = report["grid"]
    assert (grid["rows"], grid["valid_rows"], grid["gap_rows"], grid["filled_cells"]) == (288, 276, 12, 2)
    assert grid["valid_days"] == pytest.approx(276 / 96) and grid["start"] == "2026-01-05T00:00:00+00:00"
    assert report["gaps"] == [{"first_row": 136, "last_row": 147, "start": "2026-01-06T10:00:00+00:00",
                               "end": "2026-01-06T12:45:00+00:00",
                               "rows": 12, "hours": 3.0, "points": ["ZN1.T", "ZN2.T", "ZN2.FLOW", "OAT"]}]
    assert report["fills"] == [{"point": "ZN1.T", "first_row": 65, "start": "2026-01-05T16:15:00+00:00", "rows": 1},
                               {"point": "OAT", "first_row": 48, "start": "2026-01-05T12:00:00+00:00", "rows": 1}]
    points = report["points"]
    assert points["ZN1.T"]["coverage"] == pytest.approx(1 - 12 / 288, abs=1e-4)  # 11 outage rows + the drop-out
    assert points["ZN1.T"]["coverage_after_fill"] == pytest.approx(1 - 11 / 288, abs=1e-4)
    assert points["ZN2.FLOW"]["coverage"] == pytest.approx(1 - 12 / 288, abs=1e-4)
    assert points["SUP.SP"]["coverage"] == 1.0 and points["ZN1.T"]["median_interval_s"] == pytest.approx(300, abs=20)
    glitch = points["ZN2.T"]["out_of_range"]
    assert glitch["count"] == 1 and glitch["range"] == [0.0, 45.0] and glitch["range_unit"] == "degC"
    assert glitch["first"]["value"] == 185.0 and glitch["first"]["time"].startswith("2026-01-05T08:00")
    text = points["OAT"]["not_numeric"]
    assert text["count"] == 1 and text["first"]["value"] == "---"
    stuck = report["flatlines"]
    assert [(run["point"], run["value"]) for run in stuck] == [("ZN2.T", 21.0)]
    assert 7.9 <= stuck[0]["hours"] <= 7.93 and stuck[0]["start"].startswith("2026-01-07T00:00:")
    assert report["split"] == {"train": [0, 92], "dev": [92, 196], "test": [196, 288]}  # 92 rows without a gap each
    assert ingested.with_name("building.quality.png").stat().st_size > 10_000


def test_the_report_names_the_log_row_of_a_bad_value(messy: tuple[Path, Path]) -> None:
    log, points = messy
    rows = pd.read_csv(log, dtype=str)
    result = ingest(log, load_points_map(points), min_days=2, progress=False)
    glitch = result.report["points"]["ZN2.T"]["out_of_range"]["first"]
    assert rows.loc[glitch["row"], "point"] == "ZN2.T" and float(rows.loc[glitch["row"], "value"]) == 185.0
    text = result.report["points"]["OAT"]["not_numeric"]["first"]
    assert rows.loc[text["row"], "value"] == "---"


def test_the_dataset_meets_the_contract_and_windows_skip_the_gap(ingested: Path) -> None:
    meta = json.loads(ingested.with_name("building.meta.json").read_text())
    assert meta["input_min"] == [20.0, 0.0, 0.0] and meta["input_max"] == [80.0, NOMINAL_KG_S, 0.05]
    assert meta["utc_offset_h"] == 1 and meta["sampling_time_s"] == 900.0
    ds = load_dataset(ingested)
    assert ds.output_names == ("living", "bedroom") and ds.input_units == ("degC", "kg/s", "kg/s")
    gap = np.flatnonzero(~ds.valid)
    assert gap.tolist() == list(range(136, 148))
    starts = window_starts(ds, "dev", past_window=8, horizon=16)
    assert len(starts) > 0 and not np.any((starts + 16 >= 136) & (starts - 7 <= 147))


def test_a_wide_log_gives_the_same_dataset(messy: tuple[Path, Path], tmp_path: Path) -> None:
    log, points = messy
    wide, _ = write_messy_log(tmp_path, wide=True)
    long_result = ingest(log, load_points_map(points), min_days=2, progress=False)
    wide_result = ingest(wide, load_points_map(points), min_days=2, progress=False)
    assert wide_result.report["format"] == "wide"
    pd.testing.assert_frame_equal(long_result.frame, wide_result.frame)


def _edit_map(points: Path, tmp_path: Path, edit) -> Path:
    raw = json.loads(points.read_text())
    edit(raw)
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(raw))
    return path


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m["points"]["OAT"].update(unit="degR"),
     "point 'OAT' has unit 'degR'; expected one of ['%', 'K', 'W', 'W/m2', 'degC', 'degF', 'kW', 'kg/h', 'kg/s', "
     "'l/h', 'l/min', 'm3/h']"),
    (lambda m: m["points"].update({"ZN3.T": {"kind": "d", "name": "attic_temperature", "unit": "degC"}}),
     "point 'ZN3.T' is not in the log log.csv (long format: no row with that point); the log has 6 points"),
    (lambda m: m["zones"].append("kitchen"),
     "zone 'kitchen' has no output; expected a point with \"kind\": \"y\", \"zone\": \"kitchen\""),
    (lambda m: m["points"]["ZN1.VLV"].pop("nominal_flow"),
     "point 'ZN1.VLV' is a valve opening in '%'; expected \"nominal_flow\" > 0"),
    (lambda m: m["points"]["OAT"].update(rule="median"),
     "point 'OAT' has rule 'median'; expected one of ['last', 'mean']"),
    (lambda m: m["points"]["ZN2.T"].update(zone="attic"),
     "point 'ZN2.T' names zone 'attic', which is not in zones ['living', 'bedroom']"),
    (lambda m: m["points"]["OAT"].update(kind="x"), "points.OAT.kind: Input should be 'y', 'u' or 'd'"),
], ids=["unknown-unit", "point-not-in-log", "zone-without-output", "valve-without-nominal-flow", "unknown-rule",
        "unknown-zone", "bad-kind"])
def test_bad_maps_are_refused_naming_the_point(messy: tuple[Path, Path], tmp_path: Path, edit, message: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    log, points = messy
    out = tmp_path / "x.csv"
    assert main(["ingest", "--log", str(log), "--map", str(_edit_map(points, tmp_path, edit)), "--out", str(out),
                 "--min-days", "2", "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_too_few_days_without_a_gap_is_refused(messy: tuple[Path, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    log, points = messy
    assert main(["ingest", "--log", str(log), "--map", str(points), "--out", str(tmp_path / "x.csv"),
                 "--no-progress"]) == 2
    assert ("error: log log.csv: 2.88 days of rows without a gap are left of 3.00 days on the grid; expected at least "
            "14 (--min-days); the least covered point is 'ZN2.FLOW' (96% of rows, first missing in row 136 "
            "(2026-01-06T10:00:00+00:00))") in capsys.readouterr().err


def test_local_times_need_a_timezone(messy: tuple[Path, Path], tmp_path: Path) -> None:
    log, points = messy
    frame = pd.read_csv(log, dtype=str)
    frame["time"] = (pd.to_datetime(frame["time"], utc=True).dt.tz_convert("Europe/Berlin").dt.tz_localize(None)
                     .dt.strftime("%Y-%m-%d %H:%M:%S"))
    naive = tmp_path / "local.csv"
    frame.to_csv(naive, index=False)
    with pytest.raises(IngestError, match=r"^log local.csv: time '2026-01-05 01:00:00' at log row 0 has no UTC "
                                          r"offset; expected ISO 8601 with one .* or \"timezone\" in the map for "
                                          r"local times$"):
        ingest(naive, load_points_map(points), min_days=2, progress=False)
    berlin = _edit_map(points, tmp_path, lambda m: m.update(timezone="Europe/Berlin"))
    local = ingest(naive, load_points_map(berlin), min_days=2, progress=False)
    reference = ingest(log, load_points_map(points), min_days=2, progress=False)
    pd.testing.assert_frame_equal(local.frame, reference.frame)


@pytest.mark.parametrize(("module_name", "public"), [
    ("training.ingest", ["RULES", "UNITS", "IngestError", "IngestResult", "Point", "PointsMap", "default_range",
                         "ingest", "load_points_map", "read_log"]),
    ("training.ingest_report", ["STATE_COLOURS", "format_quality", "plot_quality"]),
    ("training.cli_ingest", ["HELP", "add_arguments", "report_paths", "run"]),
], ids=["ingest", "ingest_report", "cli_ingest"])
def test_public_surface(module_name: str, public: list[str]) -> None:
    module = importlib.import_module(module_name)
    assert sorted(module.__all__) == sorted(public)
    assert all(hasattr(module, name) for name in module.__all__)
