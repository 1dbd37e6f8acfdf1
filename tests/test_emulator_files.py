"""Bring-your-own envelope and disturbance files: round trips, unit conversion, and every bad-file message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from emulator.plant.disturbances import DisturbanceError, load_disturbances, utc_timestamp
from emulator.plant.envelope import KELVIN_OFFSET, Envelope, EnvelopeError, load_envelope, save_envelope
from emulator.plant.hydronics import Hydronics
from emulator.plant.simulator import Building
from emulator.plant.six_zone_house import HouseNetwork, builtin_house, house_network


@pytest.fixture(scope="module")
def network() -> HouseNetwork:
    return house_network(exterior_layers=2, interior_layers=1)


@pytest.fixture(scope="module")
def house() -> Envelope:
    return builtin_house(exterior_layers=2, interior_layers=1)


def _continuous_file(path: Path, net: HouseNetwork, *, unit: str = "C", **override: object) -> Path:
    """Write the house network as a continuous-time envelope file in ``unit``, with keys replaced by ``override``."""
    offset = KELVIN_OFFSET if unit == "K" else 0.0
    keys: dict[str, object] = dict(
        A=net.a, B=net.b, E=net.e, C=net.c, continuous=True, temperature_unit=unit,
        ambient_index=net.ambient_index, q_max=net.q_max, x0=np.full(net.a.shape[0], 20.0 + offset),
        zone_names=np.array(net.zone_names), disturbance_names=np.array(net.disturbance_names),
        temperature_disturbances=np.array(net.temperature_disturbances),
    )
    keys.update(override)
    np.savez(path, **{k: v for k, v in keys.items() if v is not None})
    return path


def _run(env: Envelope, d: np.ndarray, steps: int = 96) -> np.ndarray:
    hyd = Hydronics.for_envelope(env)
    u = np.tile(np.r_[55.0, 0.6 * hyd.m_max], (steps, 1))
    return Building(env, hyd, noise_sigma_k=0.0).simulate(u, d[:steps]).true_outputs


def _weather(env: Envelope, steps: int, offset: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(0)
    d = np.zeros((steps + 32, env.nd))
    d[:, list(env.temperature_disturbances)] = rng.uniform(-5, 10, (steps + 32, 1)) + offset
    d[:, 2:7] = rng.uniform(0, 300, (steps + 32, 5))
    return d


def test_saved_envelope_round_trips_exactly(tmp_path: Path, house: Envelope) -> None:
    path = tmp_path / "house.npz"
    save_envelope(house, path)
    loaded = load_envelope(path)
    for name in ("A", "B", "E", "C", "q_max", "x0"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(house, name))
    assert loaded.zone_names == house.zone_names and loaded.disturbance_names == house.disturbance_names
    assert loaded.temperature_disturbances == house.temperature_disturbances == (0, 1)


@pytest.mark.parametrize("unit", ["C", "K"])
def test_continuous_file_reproduces_the_builtin_house(tmp_path: Path, network: HouseNetwork, house: Envelope,
                                                      unit: str) -> None:
    loaded = load_envelope(_continuous_file(tmp_path / "c.npz", network, unit=unit))
    np.testing.assert_allclose(loaded.A, house.A, atol=1e-12)
    np.testing.assert_allclose(loaded.x0, 20.0, atol=1e-9)
    assert loaded.source_temperature_unit == unit
    d = _weather(house, 96)
    file_rows = d.copy()
    file_rows[:, list(house.temperature_disturbances)] += KELVIN_OFFSET if unit == "K" else 0.0
    np.savez(tmp_path / "d.npz", D=file_rows)
    read = load_disturbances(tmp_path / "d.npz", loaded, steps=96, horizon=32)
    np.testing.assert_allclose(read.values, d, atol=1e-9)
    assert read.measured_names == ("ambient_temperature",) and read.measured_units == ("degC",)
    np.testing.assert_allclose(read.measured[:, 0], d[:, 0], atol=1e-9)
    np.testing.assert_allclose(_run(loaded, read.values), _run(house, d), atol=1e-8)


def test_disturbance_csv_by_name(tmp_path: Path, house: Envelope) -> None:
    d = _weather(house, 10)
    times = pd.date_range("2026-02-01", periods=len(d), freq="15min", tz="UTC")
    frame = pd.DataFrame(d[:, ::-1], columns=list(house.disturbance_names)[::-1])  # column order must not matter
    frame.insert(0, "time", [t.isoformat() for t in times])
    frame.to_csv(tmp_path / "d.csv", index=False)
    read = load_disturbances(tmp_path / "d.csv", house, steps=10, horizon=32)
    np.testing.assert_allclose(read.values, d)
    assert read.times[0] == times[0] and read.steps == 42


def test_disturbance_csv_is_read_from_the_row_at_start(tmp_path: Path, house: Envelope) -> None:
    d = _weather(house, 0)  # 32 rows
    times = pd.date_range("2026-02-01", periods=len(d), freq="15min", tz="UTC")
    frame = pd.DataFrame(d, columns=list(house.disturbance_names))
    frame.insert(0, "time", [t.isoformat() for t in times])
    frame.to_csv(tmp_path / "d.csv", index=False)
    read = load_disturbances(tmp_path / "d.csv", house, steps=8, horizon=4, start="2026-02-01T03:00:00+00:00")
    assert read.times[0] == times[12] and read.steps == 12
    np.testing.assert_allclose(read.values, d[12:24])
    np.testing.assert_allclose(read.measured[:, 0], d[12:24, house.ambient_index])
    with pytest.raises(DisturbanceError, match=r"'d.csv' has no row at 2026-01-31T00:00:00\+00:00; its rows run from "
                       r"2026-02-01T00:00:00\+00:00 to 2026-02-01T07:45:00\+00:00 every 900 s"):
        load_disturbances(tmp_path / "d.csv", house, steps=8, start="2026-01-31")
    with pytest.raises(DisturbanceError, match=r"has 8 rows from 2026-02-01T06:00:00\+00:00, needs at least 12"):
        load_disturbances(tmp_path / "d.csv", house, steps=8, horizon=4, start=times[24])


def test_disturbance_csv_errors_name_the_file_row(tmp_path: Path, house: Envelope) -> None:
    d = _weather(house, 0)  # 32 rows
    d[20, 4] = np.nan
    times = pd.date_range("2026-02-01", periods=len(d), freq="15min", tz="UTC")
    frame = pd.DataFrame(d, columns=list(house.disturbance_names))
    frame.insert(0, "time", [t.isoformat() for t in times])
    frame.to_csv(tmp_path / "d.csv", index=False)
    with pytest.raises(DisturbanceError, match=r"column 'solar_south' has NaN/inf at row 20 "
                       r"\(2026-02-01T05:00:00\+00:00\) of the file"):  # from the file's first row, not --start
        load_disturbances(tmp_path / "d.csv", house, steps=8, start=times[16])
    frame.loc[5, "time"] = ""
    frame.to_csv(tmp_path / "blank.csv", index=False)
    with pytest.raises(DisturbanceError, match=r"'blank.csv': column 'time' is empty at row 5; expected an ISO 8601"):
        load_disturbances(tmp_path / "blank.csv", house, steps=8)


@pytest.mark.parametrize("text", ["", "2026-13-01", "soon"], ids=["empty", "month-13", "word"])
def test_utc_timestamp_refuses_what_is_not_a_time(text: str) -> None:
    with pytest.raises(ValueError):
        utc_timestamp(text)
    assert utc_timestamp("2026-01-10T01:00:00+01:00") == pd.Timestamp("2026-01-10T00:00:00", tz="UTC")
    assert utc_timestamp("2026-01-10") == pd.Timestamp("2026-01-10T00:00:00", tz="UTC")


BAD_ENVELOPES = {
    "missing_key": (dict(q_max=None), r"missing keys \['q_max'\]"),
    "wrong_shape": (dict(C=np.zeros((3, 4))), r"key 'C' must have shape \(nz, nx\) = \(6, 65\), got \(3, 4\)"),
    "nan": (dict(B="nan"), r"key 'B' must be finite, found 1 NaN/inf"),
    "unstable": (dict(A="unstable"), r"key 'A' must be stable .*max real part"),
    "unit": (dict(temperature_unit="F"), r"key 'temperature_unit' must be 'C' or 'K', got 'F'"),
    "ambient_index": (dict(ambient_index=13), r"key 'ambient_index' must be in \[0, 13\), got 13"),
    "q_max_shape": (dict(q_max=np.ones(5)), r"key 'q_max' must have shape \(nz,\) = \(6,\), got \(5,\)"),
    "names": (dict(zone_names=np.array(["a", "b"])), r"key 'zone_names' must hold 6 names, got 2"),
    "ts_missing": (dict(continuous=False), r"key 'ts' is required when 'continuous' is false"),
    "ts_mismatch": (dict(continuous=False, ts=600.0), r"key 'ts' must equal the emulator's sampling time 900.0 s"),
    "ts_list": (dict(continuous=False, ts=np.array([900.0, 900.0])), r"key 'ts' must be a number of seconds, got "
                                                                      r"\[900.0, 900.0\]"),
    "ambient_index_float": (dict(ambient_index=0.7), r"key 'ambient_index' must be an integer column index, got 0.7"),
    "ambient_index_list": (dict(ambient_index=np.array([0, 1])), r"key 'ambient_index' must be an integer column"),
    "temperature_float": (dict(temperature_disturbances=np.array([0, 1.5])),
                          r"key 'temperature_disturbances' must be integer column indices, got \[0.0, 1.5\]"),
    "unit_list": (dict(temperature_unit=np.array(["C", "K"])), r"key 'temperature_unit' must be 'C' or 'K', got "
                                                               r"\['C', 'K'\]"),
    "continuous_5": (dict(continuous=5), r"key 'continuous' must be a boolean scalar, got 5"),
    "empty": (dict(A=np.zeros((0, 0)), B=np.zeros((0, 6)), E=np.zeros((0, 13)), C=np.zeros((6, 0)),
                   x0=np.zeros(0)), r"at least one state, zone and disturbance, got nx=0"),
    "zone_name_colon": (dict(zone_names=np.array(["a:b[x]", "b", "c", "d", "e", "f"])),
                        r"zone_names must be non-empty and free of .*got \['a:b\[x\]'\]"),
    "zone_name_empty": (dict(zone_names=np.array(["", "b", "c", "d", "e", "f"])), r"zone_names must be non-empty"),
    "continuous_labelled_discrete": (dict(continuous=False, ts=900.0), r"an envelope must be a thermal network: .* max "
                                                                 r"\|row sum\| is"),
    "negative_B": (dict(B="negative"), r"B must be >= 0 \(heat into a zone warms, never cools, a state\)"),
    "zero_C_row": (dict(C="zero_row"), r"heating a zone must warm it at steady state .* for \['living'\]"),
    "huge_q_max": (dict(q_max=np.full(6, 1e30)), r"q_max heats zone .*e\+28 K above the outdoor temperature at "
                                                 r"steady state .* is q_max in W and B per W\?"),
}


def _marker(override: dict[str, object], key: str) -> str | None:
    """The text that stands for a key built from the network in the test (None for a given value)."""
    value = override.get(key)
    return value if isinstance(value, str) else None


@pytest.mark.parametrize("case", list(BAD_ENVELOPES), ids=list(BAD_ENVELOPES))
def test_bad_envelope_file_is_refused_with_its_message(tmp_path: Path, network: HouseNetwork, case: str) -> None:
    override, message = BAD_ENVELOPES[case]
    override = dict(override)
    if _marker(override, "B") == "nan":
        b = network.b.copy()
        b[0, 0] = np.nan
        override["B"] = b
    if _marker(override, "A") == "unstable":
        override["A"] = network.a + np.eye(network.a.shape[0]) * 1e-2
    if _marker(override, "B") == "negative":
        override["B"] = -network.b
    if _marker(override, "C") == "zero_row":
        c = network.c.copy()
        c[0] = 0.0
        override["C"] = c
    with pytest.raises(EnvelopeError, match=message):
        load_envelope(_continuous_file(tmp_path / "bad.npz", network, **override))


def test_discrete_unstable_and_unreadable_files(tmp_path: Path, house: Envelope) -> None:
    path = tmp_path / "u.npz"
    save_envelope(house, path)
    keys = dict(np.load(path))
    keys["A"] = keys["A"] * 1.01 + 0.01 * np.eye(house.nx)
    np.savez(path, **keys)
    with pytest.raises(EnvelopeError, match=r"key 'A' must be stable \(discrete time: spectral radius < 1\)"):
        load_envelope(path)
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(EnvelopeError, match="is not a readable .npz archive"):
        load_envelope(tmp_path / "junk.npz")
    with pytest.raises(EnvelopeError, match="does not exist"):
        load_envelope(tmp_path / "absent.npz")


def test_kelvin_file_that_is_not_a_thermal_network_is_refused(tmp_path: Path, network: HouseNetwork) -> None:
    path = _continuous_file(tmp_path / "k.npz", network, unit="K", temperature_disturbances=np.array([0]))
    with pytest.raises(EnvelopeError, match=r"temperature_unit 'K' can only be converted .* \[0\]"):
        load_envelope(path)


def _kelvin_rows_off(net: HouseNetwork, relative: float, *, alternate: bool) -> np.ndarray:
    """The network's continuous A with each row's diagonal moved by ``relative`` of the sum of |entries| of its row of
    A and the temperature columns of E: in alternating directions (an export's rounding) or all down (extra losses
    to a temperature the file does not list: a stable model that is not a thermal network)."""
    size = np.abs(net.a).sum(axis=1) + np.abs(net.e[:, list(net.temperature_disturbances)]).sum(axis=1)
    signs = np.where(np.arange(len(size)) % 2 == 0, 1.0, -1.0) if alternate else -np.ones(len(size))
    return net.a + np.diag(relative * signs * size)


def test_kelvin_file_balanced_to_export_precision_loads_and_reports_the_removed_bias(
        tmp_path: Path, network: HouseNetwork, house: Envelope, capsys: pytest.CaptureFixture[str]) -> None:
    path = _continuous_file(tmp_path / "k.npz", network, unit="K", A=_kelvin_rows_off(network, 1e-5, alternate=True))
    loaded = load_envelope(path)
    message = capsys.readouterr().err
    bias = float(message.split("by up to ")[1].split(" K")[0])
    assert message.startswith("envelope k.npz: rows of (A - I) plus the temperature columns of E balance to ")
    assert 0.01 < bias < 5.0 and message.endswith("K: removed it from A's diagonal\n")
    residual = (loaded.A - np.eye(loaded.nx)).sum(axis=1) + loaded.E[:, list(loaded.temperature_disturbances)].sum(1)
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    np.testing.assert_allclose(loaded.A, house.A, atol=1e-4)
    d = _weather(house, 96)  # the shift to degC leaves no bias: it settles like the exact house
    np.testing.assert_allclose(_run(loaded, d), _run(house, d), atol=0.01)


def test_kelvin_file_ten_percent_off_is_refused(tmp_path: Path, network: HouseNetwork,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    path = _continuous_file(tmp_path / "k.npz", network, unit="K", A=_kelvin_rows_off(network, 0.1, alternate=False))
    with pytest.raises(EnvelopeError, match=r"^temperature_unit 'K' can only be converted to degC for a thermal "
                       r"network: rows of \(A - I\) plus the temperature-valued columns of E \[0, 1\] must sum to "
                       r"0 .* max \|row sum\| relative to the sum of \|entries\| of its row \(row \d+: .*\) is "
                       r"0\.\d+, expected <= 0\.0001; list every temperature-valued"):
        load_envelope(path)
    assert capsys.readouterr().err == ""


def test_exactly_balanced_kelvin_file_loads_silently(tmp_path: Path, network: HouseNetwork,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    load_envelope(_continuous_file(tmp_path / "k.npz", network, unit="K"))
    assert capsys.readouterr().err == ""


def test_bad_disturbance_files(tmp_path: Path, house: Envelope) -> None:
    d = _weather(house, 10)
    np.savez(tmp_path / "short.npz", D=d[:20])
    with pytest.raises(DisturbanceError, match=r"has 20 rows, needs at least 42 \(10 simulated steps \+ 32 forecast"):
        load_disturbances(tmp_path / "short.npz", house, steps=10, horizon=32)
    np.savez(tmp_path / "nokey.npz", X=d)
    with pytest.raises(DisturbanceError, match=r"missing key 'D' \(T, nd=13\); found keys \['X'\]"):
        load_disturbances(tmp_path / "nokey.npz", house, steps=10)
    np.savez(tmp_path / "shape.npz", D=d[:, :5])
    with pytest.raises(DisturbanceError, match=r"key 'D' must have shape \(T, nd=13\), got \(42, 5\)"):
        load_disturbances(tmp_path / "shape.npz", house, steps=10)
    bad = d.copy()
    bad[3, 4] = np.nan
    np.savez(tmp_path / "nan.npz", D=bad)
    with pytest.raises(DisturbanceError, match=r"column 'solar_south' has NaN/inf at row 3"):
        load_disturbances(tmp_path / "nan.npz", house, steps=10)
    frame = pd.DataFrame(d, columns=list(house.disturbance_names))
    frame.to_csv(tmp_path / "notime.csv", index=False)
    with pytest.raises(DisturbanceError, match="must have a 'time' column"):
        load_disturbances(tmp_path / "notime.csv", house, steps=10)
    frame.insert(0, "time", pd.date_range("2026-01-01", periods=len(d), freq="10min", tz="UTC").astype(str))
    frame.to_csv(tmp_path / "irregular.csv", index=False)
    with pytest.raises(DisturbanceError, match=r"column 'time' must step by 900.0 s, got steps from 600.0"):
        load_disturbances(tmp_path / "irregular.csv", house, steps=10)
    frame.drop(columns=["solar_roof"]).to_csv(tmp_path / "nocol.csv", index=False)
    with pytest.raises(DisturbanceError, match=r"lacks columns \['solar_roof'\]"):
        load_disturbances(tmp_path / "nocol.csv", house, steps=10)


def test_rounding_noise_in_B_and_a_hot_water_column_load(tmp_path: Path, house: Envelope) -> None:
    """An exporter's rounding (B at -1e-10 of its largest entry) is not a cooling radiator, and a temperature
    column that is not the outdoor air (a 65 degC tank) is not bounded like the weather."""
    from emulator.plant.disturbances import load_disturbances

    b = house.B.copy()
    b[b == 0.0] = -1e-10 * np.abs(house.B).max()
    path = tmp_path / "noisy.npz"
    save_envelope(house, path)
    keys = dict(np.load(path))
    keys["B"] = b
    np.savez(path, **keys)
    loaded = load_envelope(path)
    np.testing.assert_array_equal(loaded.B, b)
    ground = house.disturbance_names.index("ground_temperature")
    d = np.zeros((200, house.nd))
    d[:, house.ambient_index], d[:, ground] = 5.0, 65.0
    np.savez(tmp_path / "d.npz", D=d)
    assert load_disturbances(tmp_path / "d.npz", house, steps=100).values[0, ground] == 65.0
