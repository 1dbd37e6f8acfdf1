"""The identification dataset: columns, length, split, sidecar, ranges; the generate command on own files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from emulator.__main__ import main
from emulator.identification.dataset import DatasetError, ExcitationConfig, generate_dataset, split_rows
from emulator.plant.disturbances import builtin_disturbances
from emulator.plant.envelope import save_envelope
from emulator.plant.hydronics import Hydronics
from emulator.plant.simulator import Building
from emulator.plant.six_zone_house import builtin_house

ZONES = ("living", "kitchen", "bathroom", "bedroom_1", "bedroom_2", "bedroom_3")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[pd.DataFrame, dict, Path]:
    out = tmp_path_factory.mktemp("data") / "sysid.csv"
    assert main(["generate", "--days", "4", "--seed", "3", "--out", str(out)]) == 0
    return pd.read_csv(out), json.loads(out.with_name("sysid.meta.json").read_text()), out


def test_columns_follow_the_contract(dataset: tuple[pd.DataFrame, dict, Path]) -> None:
    frame, _, _ = dataset
    columns = list(frame.columns)
    assert columns[0] == "time"
    assert [c for c in columns if c.startswith("y:")] == [f"y:{z}[degC]" for z in ZONES]
    assert [c for c in columns if c.startswith("u:")] == ["u:supply_temperature[degC]",
                                                         *(f"u:mass_flow_{z}[kg/s]" for z in ZONES)]
    assert [c for c in columns if c.startswith("d:")] == ["d:ambient_temperature[degC]",
                                                         "d:global_horizontal_irradiance[W/m2]"]
    assert all(c == "time" or c.split(":")[0] in ("y", "u", "d", "aux") for c in columns)


def test_length_time_step_and_split(dataset: tuple[pd.DataFrame, dict, Path]) -> None:
    frame, meta, _ = dataset
    assert len(frame) == 4 * 96
    times = pd.to_datetime(frame["time"], utc=True)
    assert frame["time"].iloc[0] == "2026-10-11T00:00:00+00:00"
    assert (times.diff().dt.total_seconds().iloc[1:] == 900.0).all()
    assert meta["split"] == {"train": [0, 128], "dev": [128, 256], "test": [256, 384]}
    assert split_rows(8640) == {"train": [0, 2880], "dev": [2880, 5760], "test": [5760, 8640]}
    assert meta["sampling_time_s"] == 900.0 and meta["seed"] == 3 and meta["noise_sigma_k"] == 0.05


def test_inputs_stay_in_the_sidecar_limits_and_heat_matches_gas(dataset: tuple[pd.DataFrame, dict, Path]) -> None:
    frame, meta, _ = dataset
    u = frame.filter(like="u:").to_numpy()
    assert np.all(u >= np.array(meta["input_min"]) - 1e-9) and np.all(u <= np.array(meta["input_max"]) * (1 + 1e-6))
    assert meta["input_min"][0] == 20.0 and meta["input_max"][0] == 80.0
    heat = frame.filter(regex=r"^aux:heat_").to_numpy()
    np.testing.assert_allclose(frame["aux:boiler_gas_power[W]"], heat.sum(axis=1) / 0.9, rtol=1e-5, atol=1e-3)
    noise = frame.filter(like="y:").to_numpy() - frame.filter(regex=r"^aux:true_").to_numpy()
    assert 0.03 < noise.std() < 0.07
    assert set(frame["aux:mode[code]"].unique()) <= {0, 1, 2}


def test_sidecar_records_the_weather_dates(dataset: tuple[pd.DataFrame, dict, Path]) -> None:
    _, meta, out = dataset
    source = meta["source"]["disturbances"]
    assert source["weather_file"] == "723170TYA.CSV"
    # 2026-10-11 00:00 UTC is 10-10 19:00 at the station (UTC-5): the TMY row ending 20:00 (October is from 1980)
    assert source["weather_first_source_time"] == "1980-10-10T20:00:00-05:00"
    assert source["weather_last_source_time"] == "1980-10-14T19:00:00-05:00"  # last row: 10-14 23:45 UTC
    assert meta["source"]["n_states"] == 150
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_every_mode_and_the_whole_input_range_appear_in_a_long_run(tmp_path: Path) -> None:
    out = tmp_path / "long.csv"
    assert main(["generate", "--days", "30", "--seed", "0", "--out", str(out), "--no-plot"]) == 0
    frame = pd.read_csv(out)
    shares = frame["aux:mode[code]"].value_counts(normalize=True)
    assert set(shares.index) == {0, 1, 2} and shares.min() > 0.05
    supply = frame["u:supply_temperature[degC]"]
    assert supply.min() == 20.0 and supply.max() > 75.0
    meta = json.loads(out.with_name("long.meta.json").read_text())
    for i, column in enumerate(c for c in frame.columns if c.startswith("u:mass_flow")):
        flow = frame[column]
        assert (flow == 0).mean() > 0.1 and flow.max() == pytest.approx(meta["input_max"][i + 1], rel=1e-6)
    flows = frame.filter(like="u:mass_flow").to_numpy()[frame["aux:mode[code]"] == 2]
    correlation = np.corrcoef(flows.T)[np.triu_indices(6, 1)]
    assert np.max(np.abs(correlation)) < 0.5  # excited independently per zone


def test_generate_on_own_envelope_and_disturbances(tmp_path: Path) -> None:
    house = builtin_house(exterior_layers=2, interior_layers=1)
    save_envelope(house, tmp_path / "env.npz")
    steps = 96 + 32
    d = np.zeros((steps, house.nd))
    d[:, 0], d[:, 1] = 2.0, 10.0
    np.savez(tmp_path / "d.npz", D=d)
    out = tmp_path / "own.csv"
    args = ["generate", "--days", "1", "--out", str(out), "--envelope", str(tmp_path / "env.npz"),
            "--disturbances", str(tmp_path / "d.npz"), "--no-plot"]
    assert main(args) == 0
    frame = pd.read_csv(out)
    assert len(frame) == 96 and [c for c in frame.columns if c.startswith("d:")] == ["d:ambient_temperature[degC]"]
    assert np.all(frame["d:ambient_temperature[degC]"] == 2.0)
    np.savez(tmp_path / "d.npz", D=d[:95])  # one row short of the simulated day
    assert main(args) == 2
    assert frame["time"].iloc[0] == "2026-10-11T00:00:00+00:00"  # an .npz is placed at the default start
    # a CSV carries its own times: from its first row, or from the row at --start
    times = pd.date_range("2026-03-01", periods=2 * steps, freq="15min", tz="UTC")
    csv = pd.DataFrame(np.repeat(d[:1], 2 * steps, axis=0), columns=list(house.disturbance_names))
    csv["ambient_temperature"] = np.arange(2 * steps, dtype=float) / 8.0  # row r at r / 8 degC
    csv.insert(0, "time", [t.isoformat() for t in times])
    csv.to_csv(tmp_path / "d.csv", index=False)
    csv_args = [*args[:-2], str(tmp_path / "d.csv"), "--no-plot"]
    assert main(csv_args) == 0
    frame = pd.read_csv(out)
    assert frame["time"].iloc[0] == times[0].isoformat() and frame["d:ambient_temperature[degC]"].iloc[0] == 0.0
    assert main([*csv_args, "--start", times[40].isoformat()]) == 0
    frame = pd.read_csv(out)
    assert frame["time"].iloc[0] == times[40].isoformat() and frame["d:ambient_temperature[degC]"].iloc[0] == 5.0


def test_generate_refuses_a_short_disturbance_file_naming_the_rows(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    house = builtin_house(exterior_layers=1, interior_layers=1)
    save_envelope(house, tmp_path / "env.npz")
    np.savez(tmp_path / "d.npz", D=np.zeros((50, house.nd)))
    code = main(["generate", "--days", "1", "--out", str(tmp_path / "x.csv"), "--envelope", str(tmp_path / "env.npz"),
                 "--disturbances", str(tmp_path / "d.npz")])
    assert code == 2
    assert "has 50 rows, needs at least 96 (96 simulated steps + 0 forecast steps" in capsys.readouterr().err
    np.savez(tmp_path / "d.npz", D=np.zeros((96, house.nd)))  # exactly the simulated steps: a dataset has no forecast
    assert main(["generate", "--days", "1", "--out", str(tmp_path / "x.csv"), "--envelope", str(tmp_path / "env.npz"),
                 "--disturbances", str(tmp_path / "d.npz"), "--no-plot"]) == 0
    assert len(pd.read_csv(tmp_path / "x.csv")) == 96


def test_bad_excitation_config_is_refused() -> None:
    with pytest.raises(DatasetError, match=r"mode_shares must be 3 non-negative numbers summing to 1"):
        ExcitationConfig(mode_shares=(0.5, 0.5, 0.5))
    with pytest.raises(DatasetError, match=r"setpoint_range must be \(low, high\) with low <= high"):
        ExcitationConfig(setpoint_range=(23.0, 19.0))


def test_generate_is_deterministic_per_seed(tmp_path: Path) -> None:
    frames = []
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        out = tmp_path / f"{name}.csv"
        assert main(["generate", "--days", "1", "--seed", str(seed), "--out", str(out), "--no-plot"]) == 0
        frames.append(out.read_text())
    assert frames[0] == frames[1] and frames[0] != frames[2]


def test_generate_refuses_a_disturbance_file_in_another_unit(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A CSV in K beside an envelope in degC gave a house at 240 degC, rc 0."""
    house = builtin_house(exterior_layers=1, interior_layers=1)
    save_envelope(house, tmp_path / "env.npz")
    times = pd.date_range("2026-03-01", periods=200, freq="15min", tz="UTC")
    csv = pd.DataFrame(np.zeros((200, house.nd)), columns=list(house.disturbance_names))
    csv["ambient_temperature"], csv["ground_temperature"] = 278.15, 283.15
    csv.insert(0, "time", [t.isoformat() for t in times])
    csv.to_csv(tmp_path / "d.csv", index=False)
    assert main(["generate", "--days", "1", "--out", str(tmp_path / "x.csv"), "--envelope", str(tmp_path / "env.npz"),
                 "--disturbances", str(tmp_path / "d.csv"), "--no-plot"]) == 2
    assert ("column 'ambient_temperature' is 278.15 degC at row 0 (2026-03-01T00:00:00+00:00) of the file (96 rows "
            "outside -90 to 60 degC); expected temperatures in degC, the envelope's unit") in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_generate_refuses_to_overwrite_its_own_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    house = builtin_house(exterior_layers=1, interior_layers=1)
    save_envelope(house, tmp_path / "env.npz")
    times = pd.date_range("2026-03-01", periods=200, freq="15min", tz="UTC")
    csv = pd.DataFrame(np.zeros((200, house.nd)), columns=list(house.disturbance_names))
    csv.insert(0, "time", [t.isoformat() for t in times])
    csv.to_csv(tmp_path / "weather.csv", index=False)
    before = (tmp_path / "weather.csv").read_bytes()
    assert main(["generate", "--days", "1", "--out", str(tmp_path / "weather.csv"), "--envelope",
                 str(tmp_path / "env.npz"), "--disturbances", str(tmp_path / "weather.csv"), "--no-plot"]) == 2
    assert f"--out {tmp_path / 'weather.csv'} would overwrite the input" in capsys.readouterr().err
    assert (tmp_path / "weather.csv").read_bytes() == before


def test_generate_places_the_set_back_at_the_given_utc_offset(tmp_path: Path) -> None:
    house = builtin_house(exterior_layers=1, interior_layers=1)
    save_envelope(house, tmp_path / "env.npz")
    np.savez(tmp_path / "d.npz", D=np.zeros((200, house.nd)))
    args = ["generate", "--days", "1", "--out", str(tmp_path / "x.csv"), "--envelope", str(tmp_path / "env.npz"),
            "--disturbances", str(tmp_path / "d.npz"), "--no-plot"]
    assert main(args) == 0
    assert json.loads((tmp_path / "x.meta.json").read_text())["utc_offset_h"] == 0.0
    assert main([*args, "--utc-offset-h", "9"]) == 0
    assert json.loads((tmp_path / "x.meta.json").read_text())["utc_offset_h"] == 9.0


def test_routine_operation_is_the_rule_based_controller_on_the_occupancy_schedule(tmp_path: Path) -> None:
    out = tmp_path / "routine.csv"
    assert main(["generate", "--days", "6", "--start", "2026-12-01T00:00:00+00:00", "--excitation", "none",
                 "--out", str(out), "--no-plot"]) == 0
    frame, meta = pd.read_csv(out), json.loads(out.with_name("routine.meta.json").read_text())
    assert set(frame["aux:mode[code]"]) == {3}
    assert meta["source"]["excitation_mode"] == "none" and meta["source"]["excitation"]["controller"] == "rbc"
    assert meta["source"]["excitation"]["comfort"]["occupied_lower"] == 21.0
    local = pd.to_datetime(frame["time"], utc=True).dt.tz_convert("UTC-05:00")  # Greensboro's standard time
    evening = ((local.dt.hour >= 18) & (local.dt.hour < 22)).to_numpy()  # occupied on every day profile
    living = frame["y:living[degC]"].to_numpy()
    assert living[evening].min() > 20.3 and living[evening].mean() > 21.0  # held at 21 + margin
    night = ((local.dt.hour >= 1) & (local.dt.hour < 4)).to_numpy()  # unoccupied: the 17 degC set-back
    assert living[night].mean() < living[evening].mean() - 0.5
    mixed = tmp_path / "mixed.csv"
    assert main(["generate", "--days", "6", "--start", "2026-12-01T00:00:00+00:00", "--out", str(mixed),
                 "--no-plot"]) == 0
    assert set(pd.read_csv(mixed)["aux:mode[code]"]) != {3}


def test_unknown_excitation_lists_the_valid_ones() -> None:
    house = builtin_house(exterior_layers=1, interior_layers=1)
    building = Building(house, Hydronics.for_envelope(house))
    disturbances = builtin_disturbances(house, start=pd.Timestamp("2026-12-01T00:00:00+00:00"), steps=8)
    with pytest.raises(DatasetError, match=r"^excitation 'random' is unknown; expected one of \['mixed', 'none'\]$"):
        generate_dataset(building, disturbances, steps=8, excitation="random")
