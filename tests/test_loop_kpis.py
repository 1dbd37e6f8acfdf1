"""KPIs on hand-made trajectories with known answers, and the compare table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from emulator.cli.compare import format_table, load_runs
from emulator.loop import kpis as kpis_module
from emulator.loop.kpis import KpiError, compute_kpis, violation_k


def test_public_surface() -> None:
    assert sorted(kpis_module.__all__) == ["KpiError", "Kpis", "compute_kpis", "violation_k"]


def test_violation_is_distance_outside_band() -> None:
    y = np.array([[19.0, 21.0, 25.5]])
    lower, upper = np.full((1, 3), 20.0), np.full((1, 3), 24.0)
    np.testing.assert_allclose(violation_k(y, lower, upper), [[1.0, 0.0, 1.5]])


def test_known_violation_gives_known_kelvin_hours() -> None:
    # 2 zones, 8 steps of 15 min. Zone 0 is 1 K too cold for 4 steps (1 h): 1 K h. Zone 1 is 2 K too warm for
    # 2 steps (0.5 h): 1 K h. Total 2 K h, 1 K h per zone, max violation 2 K, 6 of 16 zone-steps outside.
    steps, ts = 8, 900.0
    lower, upper = np.full((steps, 2), 21.0), np.full((steps, 2), 24.0)
    y = np.full((steps, 2), 22.0)
    y[2:6, 0] = 20.0
    y[0:2, 1] = 26.0
    gas = np.full(steps, 2000.0)  # 2 kW for 2 h = 4 kWh
    k = compute_kpis(y, lower, upper, gas, np.arange(steps, dtype=float), ts=ts, input_violations=0,
                     clipped_entries=3, fallback_steps=1)
    assert k.discomfort_kh == pytest.approx(2.0)
    assert k.discomfort_kh_per_zone == pytest.approx(1.0)
    assert k.max_violation_k == pytest.approx(2.0)
    assert k.comfort_fraction == pytest.approx(10 / 16)
    assert k.energy_kwh == pytest.approx(4.0)
    assert k.hours == pytest.approx(2.0)
    assert k.steps == 8 and k.fallback_steps == 1 and k.clipped_entries == 3 and k.input_violations == 0
    assert k.compute_ms_p50 == pytest.approx(3.5)
    assert k.compute_ms_p99 == pytest.approx(np.percentile(np.arange(8.0), 99))


def test_inside_band_has_zero_discomfort() -> None:
    y = np.full((5, 3), 22.0)
    k = compute_kpis(y, y - 1, y + 1, np.zeros(5), np.ones(5), ts=900.0)
    assert k.discomfort_kh == 0.0 and k.max_violation_k == 0.0 and k.comfort_fraction == 1.0


@pytest.mark.parametrize(
    ("field", "kwargs", "message"),
    [
        ("lower", {"lower": np.zeros((4, 3))}, r"lower must have shape \(5, 2\), got \(4, 3\)"),
        ("gas_w", {"gas_w": np.array([1.0, np.nan, 0, 0, 0])}, "gas_w must be finite, got 1 non-finite"),
        ("ts", {"ts": 0.0}, "ts must be > 0 s, got 0.0"),
    ],
    ids=["shape", "nan", "ts"],
)
def test_bad_input_names_the_array(field: str, kwargs: dict, message: str) -> None:
    args = {"y_true": np.zeros((5, 2)), "lower": np.zeros((5, 2)), "upper": np.ones((5, 2)),
            "gas_w": np.zeros(5), "compute_ms": np.zeros(5), "ts": 900.0}
    args.update(kwargs)
    with pytest.raises(KpiError, match=message):
        compute_kpis(args.pop("y_true"), args.pop("lower"), args.pop("upper"), args.pop("gas_w"),
                     args.pop("compute_ms"), **args)


def _kpis(energy: float, discomfort: float, ms: float, controller: str) -> dict:
    y = np.full((4, 1), 22.0)
    k = compute_kpis(y, y - 1, y + 1, np.full(4, energy * 1000.0), np.full(4, ms), ts=3600.0 / 4)
    payload = {**k.to_dict(), "controller": controller, "complete": True}
    payload["discomfort_kh_per_zone"] = discomfort
    return payload


def test_compare_table_has_ratios_against_mpc(tmp_path) -> None:
    for name, energy, ms in (("dpc", 110.0, 2.0), ("mpc", 100.0, 50.0), ("rbc", 130.0, 0.01)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "kpis.json").write_text(json.dumps(_kpis(energy, 0.5, ms, name)))
    runs = load_runs([tmp_path / "dpc", tmp_path / "mpc", tmp_path / "rbc"])
    table = format_table(runs, reference="mpc").splitlines()
    assert table[0].split()[:3] == ["run", "controller", "energy"]
    dpc = table[2].split()
    assert dpc[0] == "dpc" and dpc[-2] == "1.100" and dpc[-1] == "25"
    assert table[3].split()[-2] == "1.000"


def test_compare_refuses_a_directory_without_kpis(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no kpis.json in"):
        load_runs([tmp_path])


@pytest.mark.parametrize(("text", "message"), [
    ("{broken", r"kpis.json is not readable JSON \(Expecting property name"),
    ("[1, 2]", r"kpis.json must hold a JSON object of KPIs, got list"),
    ("null-energy", r"kpis.json: KPIs \['energy_kwh'\] must be numbers, got \[None\]"),
], ids=["not-json", "list", "null-energy"])
def test_compare_names_the_broken_kpis_file(tmp_path, text: str, message: str) -> None:
    (tmp_path / "dpc").mkdir()
    if text == "null-energy":
        text = json.dumps(_kpis(110.0, 0.5, 2.0, "dpc") | {"energy_kwh": None})
    (tmp_path / "dpc" / "kpis.json").write_text(text)
    with pytest.raises(ValueError, match=message):
        load_runs([tmp_path / "dpc"])


@pytest.mark.parametrize(
    ("module", "names"),
    [
        ("emulator.control.client", {"ClientError", "ControlClient"}),
        ("emulator.control.observation", {"HISTORY_STEPS", "Controller", "Observation", "bounds_ahead"}),
        ("emulator.loop.harness", {"LoopError", "forecast_with_error", "run_loop"}),
        ("emulator.control.rbc", {"RbcConfig", "RuleBasedController"}),
        ("emulator.control.mpc", {"MpcConfig", "OracleMpc", "heat_to_inputs"}),
        ("emulator.loop.trajectory", {"ReportError", "TrajectoryWriter", "kpis_from_trajectory", "plot_trajectory",
                                      "read_trajectory", "trajectory_columns", "write_kpis"}),
    ],
)
def test_loop_module_surfaces_are_small(module: str, names: set[str]) -> None:
    import importlib

    loaded = importlib.import_module(module)
    assert set(loaded.__all__) == names
    assert all(hasattr(loaded, name) for name in names)


def test_forecast_error_is_zero_now_and_grows_to_sigma() -> None:
    from emulator.loop.harness import forecast_with_error

    rng = np.random.default_rng(0)
    base = np.zeros((32, 2))
    errors = np.stack([forecast_with_error(base, sigma_k=1.0, column=0, rng=rng) for _ in range(2000)])
    assert np.all(errors[:, 0, 0] == 0.0) and np.all(errors[:, :, 1] == 0.0)
    assert errors[:, -1, 0].std() == pytest.approx(1.0, rel=0.05)
    assert errors[:, 8, 0].std() == pytest.approx(np.sqrt(8 / 31), rel=0.1)


def test_compare_plots_beside_a_run_stopped_before_its_first_step(tmp_path) -> None:
    import argparse

    from emulator.cli import compare as compare_command
    from emulator.loop.trajectory import trajectory_columns

    for name in ("dpc", "mpc"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "kpis.json").write_text(json.dumps(_kpis(100.0, 0.5, 2.0, name)))
        (tmp_path / name / "trajectory.csv").write_text(
            ",".join(trajectory_columns(["a"], ["supply", "flow_a"], ["degC", "kg/s"], ["ambient"], ["degC"])) + "\n")
    parser = argparse.ArgumentParser()
    compare_command.add_arguments(parser)
    args = parser.parse_args([str(tmp_path / "dpc"), str(tmp_path / "mpc"), "--plot", str(tmp_path / "cmp.png")])
    assert compare_command.run(args) == 0
    assert (tmp_path / "cmp.png").read_bytes()[:4] == b"\x89PNG"
