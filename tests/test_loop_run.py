"""The loop command end to end on a small plant from files, and an interrupted run's log."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from emulator.cli import compare as compare_command
from emulator.cli import loop as loop_command
from emulator.control.rbc import RuleBasedController
from emulator.loop.harness import LoopError, run_loop
from emulator.loop.trajectory import (
    ReportError,
    TrajectoryWriter,
    kpis_from_trajectory,
    read_trajectory,
    trajectory_columns,
)
from emulator.plant.disturbances import DisturbanceError
from emulator.plant.envelope import save_envelope
from tests.fixtures.toy_plant import toy_disturbances, toy_envelope, toy_plant


def _files(tmp_path, steps: int = 400):
    env = toy_envelope(("living", "bedroom", "office"))
    save_envelope(env, tmp_path / "env.npz")
    np.savez(tmp_path / "dist.npz", D=toy_disturbances(steps).values)
    return tmp_path / "env.npz", tmp_path / "dist.npz"


def _args(tmp_path, *extra: str) -> argparse.Namespace:
    envelope, disturbances = _files(tmp_path)
    parser = argparse.ArgumentParser()
    loop_command.add_arguments(parser)
    return parser.parse_args(["--envelope", str(envelope), "--disturbances", str(disturbances), "--days", "0.5",
                              "--warmup-days", "0.25", "--no-progress", "--out", str(tmp_path / "out"), *extra])


@pytest.mark.parametrize("controller", ["rbc", "mpc"])
def test_loop_command_writes_the_report(tmp_path, controller, capsys) -> None:
    assert loop_command.run(_args(tmp_path, "--controller", controller, "--horizon", "16")) == 0
    out = tmp_path / "out"
    kpis = json.loads((out / "kpis.json").read_text())
    frame = read_trajectory(out / "trajectory.csv")
    assert len(frame) == kpis["steps"] == 48 and kpis["complete"] is True and kpis["controller"] == controller
    assert kpis["zones"] == ["living", "bedroom", "office"] and kpis["input_violations"] == 0
    assert kpis["energy_kwh"] == pytest.approx(frame["aux:boiler_gas_power[W]"].sum() * 0.25 / 1000.0)
    assert (out / "plot.png").stat().st_size > 10_000
    assert str(frame.index[0]) == "2026-01-10 00:00:00+00:00"  # npz rows are placed so the log starts at --start
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["energy_kwh"] == pytest.approx(kpis["energy_kwh"])
    compare = argparse.ArgumentParser()
    compare_command.add_arguments(compare)
    assert compare_command.run(compare.parse_args([str(out), "--plot", str(tmp_path / "cmp.png")])) == 0
    row = capsys.readouterr().out.splitlines()[2].split()
    assert row[:2] == ["out", controller] and float(row[2]) == pytest.approx(kpis["energy_kwh"], abs=0.05)
    assert (tmp_path / "cmp.png").stat().st_size > 10_000


def test_interrupted_run_keeps_a_readable_log(tmp_path, monkeypatch) -> None:
    calls = {"n": 0}
    step = RuleBasedController.step

    def interrupted(self, obs):
        calls["n"] += 1
        if calls["n"] > 24 + 10:  # 24 warm-up steps, then 10 logged steps
            raise KeyboardInterrupt
        return step(self, obs)

    monkeypatch.setattr(RuleBasedController, "step", interrupted)
    assert loop_command.run(_args(tmp_path, "--controller", "rbc")) == 130
    kpis = json.loads((tmp_path / "out" / "kpis.json").read_text())
    assert kpis["complete"] is False and kpis["steps"] == 10
    assert len(read_trajectory(tmp_path / "out" / "trajectory.csv")) == 10


def test_a_torn_last_line_is_dropped(tmp_path) -> None:
    env, hyd, building = toy_plant()
    dist = toy_disturbances(40)
    lower, upper = np.full((40, 2), 20.0), np.full((40, 2), 24.0)
    cols = trajectory_columns(env.zone_names, hyd.input_names, hyd.input_units, dist.measured_names,
                              dist.measured_units)
    with TrajectoryWriter(tmp_path / "trajectory.csv", cols) as writer:
        run_loop(building, dist, RuleBasedController(hyd, ts=env.ts), writer, lower=lower, upper=upper, steps=5,
                 horizon=8, u_min=hyd.u_min, u_max=hyd.u_max, progress=False)
    text = (tmp_path / "trajectory.csv").read_text()
    (tmp_path / "trajectory.csv").write_text(text + "2026-01-12T01:15:00+00:00,21.0,21")  # killed mid-row
    frame = read_trajectory(tmp_path / "trajectory.csv")
    assert len(frame) == 5
    assert kpis_from_trajectory(frame, ts=env.ts).steps == 5


def test_loop_refuses_too_short_disturbances() -> None:
    env, hyd, building = toy_plant()
    dist = toy_disturbances(20)
    lower = upper = np.zeros((20, 2))
    with pytest.raises(LoopError, match=r"disturbances must have at least warmup_steps \+ steps \+ horizon = 28 "
                       r"rows, got 20"):
        run_loop(building, dist, RuleBasedController(hyd, ts=env.ts), None, lower=lower, upper=upper, steps=20,
                 horizon=8, u_min=hyd.u_min, u_max=hyd.u_max, progress=False)


def test_controller_with_a_bad_answer_is_refused(tmp_path) -> None:
    env, hyd, building = toy_plant()
    dist = toy_disturbances(20)

    class Broken:
        name, last_fallback = "broken", False

        def step(self, obs):
            return np.full((1, hyd.nu), np.nan)

    cols = trajectory_columns(env.zone_names, hyd.input_names, hyd.input_units, dist.measured_names,
                              dist.measured_units)
    with (TrajectoryWriter(tmp_path / "t.csv", cols) as writer,
          pytest.raises(LoopError, match="controller 'broken' returned a non-finite action at step 0")):
        run_loop(building, dist, Broken(), writer, lower=np.zeros((20, 2)), upper=np.ones((20, 2)), steps=4,
                 horizon=8, u_min=hyd.u_min, u_max=hyd.u_max, progress=False)


def test_terminated_run_writes_its_report_like_an_interrupted_one(tmp_path, monkeypatch) -> None:
    """SIGTERM (a stopped container, a killed make) ends the run as Ctrl-C does: the report of the steps so far,
    marked incomplete; the previous run's kpis.json and plot.png in that directory never stay beside the new log."""
    import os
    import signal

    out = tmp_path / "out"
    out.mkdir()
    (out / "kpis.json").write_text('{"controller": "mpc", "complete": true, "steps": 288}')
    (out / "plot.png").write_bytes(b"the previous run's plot")
    calls = {"n": 0}
    step = RuleBasedController.step

    def terminated(self, obs):
        calls["n"] += 1
        if calls["n"] == 24 + 10:
            os.kill(os.getpid(), signal.SIGTERM)
        return step(self, obs)

    monkeypatch.setattr(RuleBasedController, "step", terminated)
    before = signal.getsignal(signal.SIGTERM)
    assert loop_command.run(_args(tmp_path, "--controller", "rbc")) == 130
    assert signal.getsignal(signal.SIGTERM) is before
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["complete"] is False and kpis["controller"] == "rbc" and kpis["steps"] in (9, 10)
    assert (out / "plot.png").read_bytes()[:4] == b"\x89PNG"


def test_a_failing_run_leaves_no_previous_kpis_beside_its_log(tmp_path, monkeypatch) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "kpis.json").write_text('{"controller": "mpc", "complete": true}')

    def broken(self, obs):
        raise RuntimeError("controller bug")

    monkeypatch.setattr(RuleBasedController, "step", broken)
    with pytest.raises(RuntimeError, match="controller bug"):
        loop_command.run(_args(tmp_path, "--controller", "rbc"))
    assert not (out / "kpis.json").exists() and (out / "trajectory.csv").exists()


@pytest.mark.parametrize(("extra", "message"), [
    (("--days", "0.001"), r"--days 0.001 is less than one step of 900 s"),
    (("--profile", "attic=never"), r"--profile names zones \['attic'\] that the envelope does not have; its zones "
                                   r"are \['living', 'bedroom', 'office'\]"),
    (("--weather", "x.epw"), r"--weather feeds the built-in disturbances; --disturbances brings its own"),
], ids=["too-short", "unknown-zone", "weather-and-disturbances"])
def test_options_that_would_do_nothing_are_refused(tmp_path, extra: tuple[str, ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        loop_command.run(_args(tmp_path, "--controller", "rbc", *extra))


@pytest.mark.parametrize(("option", "value", "expected"), [
    ("--days", "inf", "a finite number > 0"), ("--days", "nan", "a finite number > 0"),
    ("--seed", "-1", "an integer >= 0"), ("--horizon", "0", "an integer >= 1"),
    ("--noise-sigma-k", "inf", "a finite number >= 0"), ("--forecast-noise-k", "-0.1", "a finite number >= 0"),
])
def test_numeric_options_are_checked_by_the_parser(tmp_path, capsys, option: str, value: str, expected: str) -> None:
    parser = argparse.ArgumentParser(prog="loop")
    loop_command.add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args([option, value, "--out", str(tmp_path)])
    assert f"argument {option}: expected {expected}, got '{value}'" in capsys.readouterr().err


def test_missing_trajectory_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(ReportError, match="trajectory file .* does not exist"):
        read_trajectory(tmp_path / "nothing.csv")


def test_bad_profile_option_names_the_flag(tmp_path) -> None:
    with pytest.raises(ValueError, match="--profile must be ZONE=PROFILE, got 'living'"):
        loop_command.run(_args(tmp_path, "--controller", "rbc", "--profile", "living"))


@pytest.mark.parametrize("start", ["", "2026-13-01"], ids=["empty", "month-13"])
def test_bad_start_names_the_flag(tmp_path, start: str) -> None:
    with pytest.raises(ValueError, match=r"^--start: "):
        loop_command.run(_args(tmp_path, "--controller", "rbc", "--start", start))


def test_too_short_disturbances_give_the_simulated_and_forecast_rows(tmp_path) -> None:
    # 0.25 warm-up day + 4 days = 408 simulated steps of 900 s, and the MPC's 16 forecast steps
    with pytest.raises(DisturbanceError, match=r"has 400 rows, needs at least 424 \(408 simulated steps \+ 16 "
                       r"forecast steps of 900 s\); the loop reads its disturbances from --start minus"):
        loop_command.run(_args(tmp_path, "--controller", "mpc", "--horizon", "16", "--days", "4"))


def test_weather_timezone_from_the_station_offset() -> None:
    assert loop_command.weather_timezone({"weather_station": {"utc_offset_h": -5.0}}) == "UTC-05:00"
    assert loop_command.weather_timezone({"weather_station": {"utc_offset_h": 5.5}}) == "UTC+05:30"
    assert loop_command.weather_timezone({}) == "UTC"


def test_unreachable_service_is_a_clear_error(tmp_path, capsys) -> None:
    args = _args(tmp_path, "--controller", "dpc", "--url", "http://127.0.0.1:9", "--timeout-s", "0.5")
    assert loop_command.run(args) == 2
    assert "error: the service at http://127.0.0.1:9 cannot control this plant: GET /v1/models failed: ConnectError" \
        in capsys.readouterr().err


class _CountingRbc(RuleBasedController):
    """The rule-based controller, counting its steps (the warm-up's and the run's, if it runs both)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.calls = 0

    def step(self, obs):
        self.calls += 1
        return super().step(obs)


def test_run_and_report_writes_the_report_of_a_controller_brought_by_the_caller(tmp_path) -> None:
    import pandas as pd

    from emulator.loop.comfort import ComfortConfig
    from emulator.loop.run import LoopPlant, run_and_report

    env, hyd, _ = toy_plant(("living", "bedroom"))
    plant = LoopPlant(envelope=env, hydronics=hyd, disturbances=toy_disturbances(24 + 32 + 16), comfort=ComfortConfig(),
                      start=pd.Timestamp("2026-01-12T06:00:00+00:00"), days=8 / 24, warmup_days=6 / 24, seed=3)
    assert (plant.steps, plant.warmup_steps) == (32, 24)
    controller = _CountingRbc(hyd, ts=env.ts, ambient_column=0)
    report = run_and_report(controller, plant, tmp_path / "out", horizon=16, title="own", warmup=controller,
                            controller="own", details=lambda: {"calls": controller.calls})
    kpis = json.loads((tmp_path / "out" / "kpis.json").read_text())
    assert kpis == report.payload and report.complete and kpis["complete"] is True
    assert kpis["steps"] == 32 and kpis["calls"] == 24 + 32  # details are read after the run, warm-up included
    assert kpis["controller"] == "own" and kpis["seed"] == 3 and kpis["days"] == pytest.approx(8 / 24)
    assert kpis["start"] == "2026-01-12T06:00:00+00:00" and kpis["horizon"] == 16
    frame = read_trajectory(tmp_path / "out" / "trajectory.csv")
    assert len(frame) == 32 and str(frame.index[0]) == "2026-01-12 06:00:00+00:00"
    assert report.kpis.energy_kwh == pytest.approx(frame["aux:boiler_gas_power[W]"].sum() * 0.25 / 1000.0)
    assert (tmp_path / "out" / "plot.png").stat().st_size > 10_000


def test_run_and_report_refuses_a_misplaced_start_and_clashing_names(tmp_path) -> None:
    import pandas as pd

    from emulator.loop.comfort import ComfortConfig
    from emulator.loop.run import LoopPlant, run_and_report
    from emulator.loop.trajectory import write_kpis

    env, hyd, _ = toy_plant(("living", "bedroom"))
    settings = {"envelope": env, "hydronics": hyd, "disturbances": toy_disturbances(24 + 32 + 16),
                "comfort": ComfortConfig(), "days": 8 / 24, "warmup_days": 6 / 24}
    with pytest.raises(ValueError, match=r"the disturbances' row after the 24 warm-up steps is at "
                       r"2026-01-12T06:00:00\+00:00, expected start 2026-01-12T07:00:00\+00:00"):
        LoopPlant(**settings, start=pd.Timestamp("2026-01-12T07:00:00+00:00"))
    plant = LoopPlant(**settings, start=pd.Timestamp("2026-01-12T06:00:00+00:00"))
    with pytest.raises(ValueError, match=r"extra \['seed'\] would overwrite the run's own settings"):
        run_and_report(plant.rule_based(), plant, tmp_path / "a", horizon=16, title="x", seed=1)
    assert not (tmp_path / "a").exists()  # refused before the run
    with pytest.raises(ValueError, match=r"details\(\) returned \['horizon'\], names kpis.json already has"):
        run_and_report(plant.rule_based(), plant, tmp_path / "b", horizon=16, title="x", details=lambda: {"horizon": 0})
    kpis = json.loads((tmp_path / "b" / "kpis.json").read_text())  # the report is still written, without the clash
    assert kpis["horizon"] == 16 and kpis["steps"] == 32
    with pytest.raises(ValueError, match=r"run information \['energy_kwh'\] would overwrite the KPIs"):
        write_kpis(tmp_path / "c.json", kpis_from_trajectory(read_trajectory(tmp_path / "b" / "trajectory.csv"),
                                                            ts=env.ts), energy_kwh=0.0)
    assert not (tmp_path / "c.json").exists()


def test_loop_reads_a_disturbance_csv_from_its_start(tmp_path) -> None:
    """A CSV carries its own times: the loop runs on the rows from --start minus the warm-up, not on its first."""
    import pandas as pd

    envelope, _ = _files(tmp_path)
    weather = toy_disturbances(400, start="2026-01-01")
    csv = tmp_path / "weather.csv"
    pd.DataFrame({"time": [t.isoformat() for t in weather.times],
                  "ambient_temperature": weather.values[:, 0]}).to_csv(csv, index=False)
    parser = argparse.ArgumentParser()
    loop_command.add_arguments(parser)
    base = ["--controller", "rbc", "--envelope", str(envelope), "--disturbances", str(csv), "--days", "0.5",
            "--warmup-days", "0.25", "--no-progress", "--out", str(tmp_path / "out")]
    assert loop_command.run(parser.parse_args([*base, "--start", "2026-01-02T06:00:00+00:00"])) == 0
    frame = read_trajectory(tmp_path / "out" / "trajectory.csv")
    assert str(frame.index[0]) == "2026-01-02 06:00:00+00:00" and len(frame) == 48
    row = 24 * 4 + 6 * 4  # the CSV's row at 2026-01-02 06:00
    np.testing.assert_allclose(frame["d:ambient_temperature[degC]"].to_numpy(), weather.values[row:row + 48, 0])
    with pytest.raises(ValueError, match=r"no row at 2025-12-31T18:00:00\+00:00; its rows run from "
                       r"2026-01-01T00:00:00\+00:00 .*from --start minus --warmup-days"):
        loop_command.run(parser.parse_args([*base, "--start", "2026-01-01T00:00:00+00:00"]))


@pytest.mark.parametrize("option", ["--offset-feedback", "--offset-track", "--offset-feedback-warm",
                                    "--coast-lookahead-h", "--coast-gain", "--coast-margin", "--coast-adapt"])
def test_the_client_side_feedback_options_are_gone(tmp_path, option: str, capsys) -> None:
    """The DPC client is a plain caller of the service: no band shift, no coasting limit of its own."""
    with pytest.raises(SystemExit):
        _args(tmp_path, "--controller", "dpc", option, "1")
    assert f"unrecognized arguments: {option} 1" in capsys.readouterr().err


def test_the_default_warm_up_fills_a_two_day_past_window(tmp_path) -> None:
    parser = argparse.ArgumentParser()
    loop_command.add_arguments(parser)
    assert parser.parse_args(["--out", str(tmp_path)]).warmup_days == 2.0
