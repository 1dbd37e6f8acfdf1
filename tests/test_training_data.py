"""Dataset loading and validation (training/data.py), on small synthetic RC-plant datasets
(tests/fixtures/rc_dataset.py)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.fixtures.rc_dataset import write_rc_dataset
from training import data as data_module
from training.data import DatasetError, load_dataset, make_windows, window_starts


@pytest.fixture
def rc_csv(tmp_path: Path) -> Path:
    return write_rc_dataset(tmp_path / "rc.csv", zones=2, days=3.0)


def test_load_reads_columns_in_order_and_sidecar(rc_csv: Path) -> None:
    ds = load_dataset(rc_csv)
    assert ds.output_names == ("zone0", "zone1")
    assert ds.input_names == ("supply_temperature", "mass_flow_zone0", "mass_flow_zone1")
    assert ds.input_units == ("degC", "kg/s", "kg/s")
    assert ds.disturbance_names == ("ambient_temperature", "global_horizontal_irradiance")
    assert ds.sampling_time_s == 900.0
    assert (ds.y.shape, ds.u.shape, ds.d.shape) == ((288, 2), (288, 3), (288, 2))
    np.testing.assert_array_equal(ds.input_max, [70.0, 0.1, 0.1])
    assert ds.split == {"train": (0, 96), "dev": (96, 192), "test": (192, 288)}
    assert ds.times[1] - ds.times[0] == np.timedelta64(900, "s")
    assert ds.source["seed"] == 0


def test_without_sidecar_uses_observed_limits_and_thirds(tmp_path: Path) -> None:
    path = write_rc_dataset(tmp_path / "foreign.csv", days=1.0, meta=False)
    ds = load_dataset(path)
    np.testing.assert_allclose(ds.input_min, ds.u.min(axis=0))
    np.testing.assert_allclose(ds.input_max, ds.u.max(axis=0))
    assert ds.split == {"train": (0, 32), "dev": (32, 64), "test": (64, 96)}


def test_timestamps_with_other_utc_offset_are_converted(tmp_path: Path) -> None:
    path = tmp_path / "tz.csv"
    pd.DataFrame({"time": ["2026-01-01T01:00:00+01:00", "2026-01-01T01:15:00+01:00", "2026-01-01T01:30:00+01:00"],
                  "y:a[degC]": [20.0, 20.1, 20.2], "u:s[degC]": [40.0, 41, 42], "d:ambient_temperature[degC]": 0.0,
                  }).to_csv(path, index=False)
    ds = load_dataset(path)
    assert ds.times[0] == np.datetime64("2026-01-01T00:00:00")


def test_windows_align_past_inputs_and_next_outputs(rc_csv: Path) -> None:
    ds = load_dataset(rc_csv)
    w = make_windows(ds, "dev", past_window=8, horizon=4)
    start, stop = ds.split["dev"]
    assert w.starts[0] == start + 8 and w.starts[-1] == stop - 5  # row t - P holds the oldest past input
    i, t = 3, int(w.starts[3])
    np.testing.assert_allclose(w.y_past[i], ds.y[t - 7:t + 1], rtol=1e-6)
    np.testing.assert_allclose(w.u_past[i], ds.u[t - 8:t], rtol=1e-6)  # the step before each past output
    np.testing.assert_allclose(w.d_past[i], ds.d[t - 8:t], rtol=1e-6)
    np.testing.assert_allclose(w.u[i], ds.u[t:t + 4], rtol=1e-6)
    np.testing.assert_allclose(w.d[i], ds.d[t:t + 4], rtol=1e-6)
    np.testing.assert_allclose(w.y_next[i], ds.y[t + 1:t + 5], rtol=1e-6)
    assert w.y_past.dtype == np.float32


def _corrupt(path: Path, edit) -> Path:
    edit(pd.read_csv(path)).to_csv(path, index=False)
    return path


def _set(column: str, value_where):
    return lambda f: f.assign(**{column: value_where(f)})


@pytest.mark.parametrize(("edit", "message"), [
    (lambda f: f.drop(columns=["time"]), "missing column 'time'"),
    (lambda f: f.drop(columns=[c for c in f.columns if c.startswith("d:")]), "no 'd:' columns"),
    (lambda f: f.drop(columns=[c for c in f.columns if c.startswith("y:")]), "no 'y:' columns"),
    (lambda f: f.rename(columns={"y:zone0[degC]": "zone0"}), "column 'zone0' is not of the form"),
    (lambda f: f.rename(columns={"y:zone0[degC]": "y:zone0[K]"}), "unit 'K', expected 'degC'"),
    (_set("y:zone1[degC]", lambda f: f["y:zone1[degC]"].astype(object).where(f.index != 17, "err")),
     "column 'y:zone1[degC]' has 1 non-numeric/infinite values (first at row 17, value 'err'); expected finite "
     "numbers (or an empty cell for a gap)"),
    (_set("u:mass_flow_zone0[kg/s]", lambda f: f["u:mass_flow_zone0[kg/s]"].where(f.index != 5, np.inf)),
     "column 'u:mass_flow_zone0[kg/s]' has 1 non-numeric/infinite values (first at row 5, value 'inf')"),
    (_set("d:ambient_temperature[degC]", lambda f: np.nan),
     "column 'd:ambient_temperature[degC]' is empty in every row; expected measured values"),
    (_set("time", lambda f: f["time"].where(f.index != 40, "2026-01-01T10:07:00+00:00")),
     "irregular sampling: 'time' step at row 40"),
    (_set("time", lambda f: "yesterday"), "column 'time' at row 0 is 'yesterday', without a UTC offset"),
    (_set("time", lambda f: f["time"].str.replace("+00:00", "", regex=False)),
     "column 'time' at row 0 is '2026-01-01T00:00:00', without a UTC offset; expected ISO 8601 with one"),
], ids=["no-time", "no-disturbance", "no-output", "bad-name", "bad-unit", "text", "inf", "all-empty", "irregular",
        "bad-time", "naive-time"])
def test_bad_dataset_errors_name_the_problem(rc_csv: Path, edit, message: str) -> None:
    _corrupt(rc_csv, edit)
    with pytest.raises(DatasetError) as info:
        load_dataset(rc_csv)
    assert message in str(info.value)


@pytest.mark.parametrize(("meta_edit", "message"), [
    ({"sampling_time_s": 600}, "sampling interval of 'time' is 900 s but meta 'sampling_time_s' is 600 s"),
    ({"sampling_time_s": "900"}, "meta 'sampling_time_s' must be a number of seconds, got '900'"),
    ({"input_min": [0.0, 0.0]}, "meta 'input_min' must be a list of nu=3 finite numbers"),
    ({"input_max": [70.0, None, 1.0]}, "meta 'input_max' must be a list of nu=3 finite numbers (one per 'u:' "
                                       "column), got [70.0, None, 1.0]"),
    ({"input_min": [0.0, float("nan"), 0.0]}, "meta 'input_min' must be a list of nu=3 finite numbers"),
    ({"input_min": [80.0, 0.0, 0.0]}, "input_min 80.0 >= input_max 70.0; expected input_min < input_max"),
    ({"input_min": [70.0, 0.0, 0.0]}, "input_min 70.0 >= input_max 70.0"),
    ({"split": {"train": [0, 96], "dev": [96, 192], "test": [192, 999]}}, "meta split 'test' must be [start, stop]"),
    ({"split": {"train": [0, 30], "dev": [0, 30], "test": [0, 30]}}, "meta split 'train' [0, 30] and 'dev' [0, 30] "
                                                                     "overlap; expected disjoint row ranges"),
    ({"split": {"train": [False, True], "dev": [96, 192], "test": [192, 288]}},
     "meta split 'train' must be [start, stop]"),
    ({"input_max": [45.0, 0.1, 0.1]}, "outside the meta input limits [20, 45]; expected applied inputs within the "
                                      "actuator limits"),
    ({"utc_offset_h": "-5"}, "meta 'utc_offset_h' must be a number of hours in [-14, 14] (local time minus UTC), "
                             "got '-5'"),
    ({"utc_offset_h": 30}, "meta 'utc_offset_h' must be a number of hours in [-14, 14]"),
], ids=["wrong-interval", "interval-text", "limits-length", "limits-null", "limits-nan", "limits-order", "limits-equal",
        "split-range", "split-overlap", "split-booleans", "input-outside-limits", "offset-text", "offset-range"])
def test_bad_sidecar_errors_name_the_field(rc_csv: Path, meta_edit: dict, message: str) -> None:
    meta_path = data_module.meta_path_for(rc_csv)
    meta = json.loads(meta_path.read_text()) | meta_edit
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError) as info:
        load_dataset(rc_csv)
    assert message in str(info.value)


def test_the_occupants_utc_offset_comes_from_the_sidecar(rc_csv: Path) -> None:
    assert load_dataset(rc_csv).utc_offset_h == 0.0
    meta_path = data_module.meta_path_for(rc_csv)
    meta_path.write_text(json.dumps(json.loads(meta_path.read_text()) | {"utc_offset_h": -5}))
    ds = load_dataset(rc_csv)
    assert ds.utc_offset_h == -5.0 and "utc_offset_h" not in ds.source


def test_two_columns_of_one_name_are_refused(rc_csv: Path) -> None:
    frame = pd.read_csv(rc_csv)
    frame["u:mass_flow_zone1[l/h]"] = frame["u:mass_flow_zone1[kg/s]"] * 3600
    frame.to_csv(rc_csv, index=False)
    with pytest.raises(DatasetError, match=r"columns 'u:mass_flow_zone1\[kg/s\]' and 'u:mass_flow_zone1\[l/h\]' share "
                                           r"the name 'mass_flow_zone1'; expected one column per 'u' name"):
        load_dataset(rc_csv)


@pytest.mark.parametrize("column", ["y:zone0[degC]", "u:mass_flow_zone1[kg/s]", "d:global_horizontal_irradiance[W/m2]"])
def test_column_constant_over_the_train_split_is_refused(rc_csv: Path, column: str) -> None:
    frame = pd.read_csv(rc_csv)
    train_stop = data_module.load_dataset(rc_csv).split["train"][1]
    frame.loc[: train_stop - 1, column] = frame.loc[0, column]
    frame.to_csv(rc_csv, index=False)
    ds = load_dataset(rc_csv)  # a valid file: the check is about what can be learnt from it
    with pytest.raises(DatasetError, match=rf"dataset column '{re.escape(column)}' is constant \(.*\) over the "
                                           rf"train split, rows 0 to {train_stop - 1}; expected it to vary there"):
        data_module.check_varies(ds)


def test_too_few_samples_for_horizon(rc_csv: Path) -> None:
    ds = load_dataset(rc_csv)
    with pytest.raises(DatasetError, match=r"split 'train' has 96 samples, too few for the horizon: expected at "
                                           r"least past_window \+ horizon \+ 1 = 64 \+ 40 \+ 1 = 105"):
        window_starts(ds, "train", past_window=64, horizon=40)


def _with_gaps(path: Path, cells: dict[str, list[tuple[int, int]]]) -> Path:
    """Empty the cells of each column in its row ranges [first, stop): gaps as the contract writes them."""
    frame = pd.read_csv(path)
    for column, ranges in cells.items():
        for first, stop in ranges:
            frame.loc[first:stop - 1, column] = np.nan
    frame.to_csv(path, index=False)
    return path


GAPS = {"y:zone0[degC]": [(30, 42), (150, 151)], "u:mass_flow_zone1[kg/s]": [(100, 110)],
        "d:global_horizontal_irradiance[W/m2]": [(240, 260)]}
"""Gap rows of the 288-row rc_csv (splits 0-95, 96-191, 192-287): 30-41 (train), 100-109 and 150 (dev), 240-259
(test)."""


def test_empty_cells_are_gap_rows(rc_csv: Path) -> None:
    ds = load_dataset(_with_gaps(rc_csv, GAPS))
    expected = np.ones(288, dtype=bool)
    for ranges in GAPS.values():
        for first, stop in ranges:
            expected[first:stop] = False
    np.testing.assert_array_equal(ds.valid, expected)
    assert int((~ds.valid).sum()) == 12 + 1 + 10 + 20
    np.testing.assert_array_equal(data_module.valid_rows(ds, "dev"), np.r_[96:100, 110:150, 151:192])
    assert np.isnan(ds.y[35, 0]) and np.isfinite(ds.y[35, 1])  # the other sensors of a gap row are kept
    data_module.check_varies(ds)  # NaN neither hides nor fakes a constant column


@pytest.mark.parametrize(("past_window", "horizon", "stride"), [(1, 1, 1), (8, 4, 1), (16, 20, 1), (3, 10, 4)],
                         ids=["P1-N1", "P8-N4", "P16-N20", "P3-N10-stride4"])
def test_windows_never_straddle_a_gap(rc_csv: Path, past_window: int, horizon: int, stride: int) -> None:
    ds = load_dataset(_with_gaps(rc_csv, GAPS))
    previous_stop = -1
    for split in ("train", "dev", "test"):
        starts = window_starts(ds, split, past_window=past_window, horizon=horizon, stride=stride)
        start, stop = ds.split[split]
        candidates = np.arange(start + past_window, stop - horizon, stride)
        clean = [t for t in candidates if ds.valid[t - past_window:t + horizon + 1].all()]
        np.testing.assert_array_equal(starts, clean)  # exactly the gap-free windows, in time order
        assert len(starts) < len(candidates)  # every split holds a gap that costs windows
        assert starts[0] - past_window + 1 > previous_stop  # the splits stay in time order, disjoint
        previous_stop = int(starts[-1] + horizon)
        w = make_windows(ds, split, past_window=past_window, horizon=horizon, stride=stride)
        for array in (w.y_past, w.u, w.d, w.y_next):
            assert np.isfinite(array).all()


def test_a_split_whose_gaps_leave_no_window_is_refused(rc_csv: Path) -> None:
    ds = load_dataset(_with_gaps(rc_csv, {"y:zone1[degC]": [(96 + 20, 96 + 21), (96 + 60, 96 + 61)]}))
    with pytest.raises(DatasetError, match=r"^dataset split 'dev' \(rows 96 to 191\) has no window of past_window \+ "
                                           r"horizon \+ 1 = 49 rows without a gap; its longest gap-free run is 39 rows "
                                           r"\(2 gap rows\)$"):
        data_module.check_windows(ds, past_window=16, horizon=32)
    # runs of 20, 39, 35 rows, each holding run - (P + N + 1) + 1 windows of rows t-P..t+N
    assert len(window_starts(ds, "dev", past_window=8, horizon=8)) == 4 + 23 + 19


def test_baselines_and_the_free_run_skip_the_gaps(rc_csv: Path) -> None:
    from training.baselines import fit_arx, persistence
    from training.evaluation import free_run
    ds = load_dataset(_with_gaps(rc_csv, GAPS))
    arx = fit_arx(ds, lags=2)
    assert np.isfinite(arx.theta).all()
    rows, pred = free_run(persistence, ds, "test", past_window=4)
    # runs 192-239 and 260-287 of the test split, each observed from its own first window: the input row first,
    # then 4 past outputs (now = first + 4), predicted from the row after now
    np.testing.assert_array_equal(rows, np.r_[197:240, 265:288])
    np.testing.assert_array_equal(pred[:43], np.repeat(ds.y[196:197], 43, axis=0))
    np.testing.assert_array_equal(pred[43:], np.repeat(ds.y[264:265], 23, axis=0))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="file not found"):
        load_dataset(tmp_path / "nope.csv")
