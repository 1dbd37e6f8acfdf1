"""Identification (training/sysid.py), baselines and evaluation on small synthetic RC-plant datasets."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.fixtures.rc_dataset import write_rc_dataset
from training import cli_sysid
from training.artifact import load_ssm
from training.baselines import fit_arx, persistence
from training.config import SysidConfig
from training.data import Dataset, load_dataset, make_windows
from training.evaluation import open_loop_errors, ssm_predictor
from training.ssm import NeuralSSM
from training.sysid import train_ssm

TINY = SysidConfig(latent_size=8, past_window=8, horizon=8, input_hidden=(16,),
                   disturbance_hidden=(), epochs=25, batch_size=32, patience=25, threads=1)


@pytest.fixture(scope="module")
def rc_dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return load_dataset(write_rc_dataset(tmp_path_factory.mktemp("rc") / "rc.csv", zones=2, days=9.0, seed=3))


@pytest.fixture(scope="module")
def trained(rc_dataset: Dataset):
    return train_ssm(rc_dataset, TINY, progress=False)


def test_training_decreases_loss_and_keeps_the_best_dev_weights(trained) -> None:
    history = trained.history
    assert len(history) == 25 and trained.stop_reason == "epochs"
    assert history[-1]["train_loss"] < 0.5 * history[0]["train_loss"]
    dev = [h["dev_prediction"] for h in history]
    assert min(dev) < 0.5 * dev[0]
    assert trained.best_epoch == int(np.argmin(dev)) + 1


def test_trained_model_respects_the_eigenvalue_band(trained) -> None:
    eig = np.abs(trained.model.eigenvalues())
    assert eig.max() <= TINY.lambda_max + 1e-5 and eig.min() >= TINY.lambda_min - 1e-5


def test_trained_model_beats_persistence(trained, rc_dataset: Dataset) -> None:
    """On the same test windows: over the horizon on average, and at every step of its second half, where the
    model's dynamics (not the observer's copy of the last output) decide; at the last step by a fifth at least.
    (The tiny model, 25 epochs, is behind persistence at the first steps: 0.44 against 0.21 K at one step.)"""
    w = make_windows(rc_dataset, "test", past_window=8, horizon=8)
    ssm = open_loop_errors(ssm_predictor(trained.model), w)
    still = open_loop_errors(persistence, w)
    assert ssm["mae_mean_k"] < still["mae_mean_k"]
    ssm_steps, still_steps = np.array(ssm["mae_by_step_k"]), np.array(still["mae_by_step_k"])
    assert np.all(ssm_steps[4:] < still_steps[4:])
    assert ssm_steps[-1] < 0.8 * still_steps[-1]


def test_training_is_deterministic_for_a_seed(rc_dataset: Dataset, trained) -> None:
    again = train_ssm(rc_dataset, TINY, progress=False)
    assert [h["train_loss"] for h in again.history] == [h["train_loss"] for h in trained.history]
    assert [h["dev_prediction"] for h in again.history] == [h["dev_prediction"] for h in trained.history]


def test_dataset_too_short_for_horizon_is_refused(rc_dataset: Dataset) -> None:
    with pytest.raises(ValueError, match=r"split 'train' has 288 samples, too few for the horizon: expected at least "
                                         r"past_window \+ horizon \+ 1 = 200 \+ 100 \+ 1 = 301"):
        train_ssm(rc_dataset, SysidConfig(past_window=200, horizon=100), progress=False)


def test_persistence_repeats_the_current_output() -> None:
    y_past = np.arange(12, dtype=float).reshape(1, 4, 3)
    out = persistence(y_past, np.zeros((1, 4, 2)), np.zeros((1, 4, 1)), np.zeros((1, 5, 2)), np.zeros((1, 5, 1)))
    np.testing.assert_array_equal(out, np.tile([[9.0, 10.0, 11.0]], (1, 5, 1)))


def _arx_plant_dataset(n: int = 600, seed: int = 0) -> tuple[Dataset, np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free data of a known 2-output, 2-lag ARX system."""
    rng = np.random.default_rng(seed)
    a1 = np.array([[0.6, 0.1], [0.05, 0.5]])
    a2 = np.array([[0.2, 0.0], [0.0, 0.3]])
    b = np.array([[0.5, 0.1, -0.2], [0.0, 0.4, 0.3]])
    u, d = rng.normal(size=(n, 2)), rng.normal(size=(n, 1))
    y = np.zeros((n, 2))
    for t in range(1, n - 1):
        y[t + 1] = a1 @ y[t] + a2 @ y[t - 1] + b[:, :2] @ u[t] + b[:, 2:] @ d[t] + 1.0
    times = np.datetime64("2026-01-01") + np.arange(n).astype("timedelta64[m]") * 15
    ds = Dataset(times=times.astype("datetime64[s]"), y=y, u=u, d=d, output_names=("a", "b"),
                 output_units=("degC", "degC"), input_names=("p", "q"), input_units=("-", "-"),
                 disturbance_names=("r",), disturbance_units=("-",), input_min=u.min(0), input_max=u.max(0),
                 sampling_time_s=900.0,
                 split={"train": (0, n // 3), "dev": (n // 3, 2 * n // 3), "test": (2 * n // 3, n)})
    return ds, a1, a2, b


def test_arx_recovers_a_known_arx_system_and_its_gain() -> None:
    ds, a1, a2, b = _arx_plant_dataset()
    arx = fit_arx(ds, lags=2, ridge=0.0)
    np.testing.assert_allclose(arx.theta[:2].T, a1, atol=1e-8)
    np.testing.assert_allclose(arx.theta[2:4].T, a2, atol=1e-8)
    np.testing.assert_allclose(arx.theta[4:7].T, b, atol=1e-8)
    np.testing.assert_allclose(arx.steady_state_gain(), np.linalg.solve(np.eye(2) - a1 - a2, b[:, :2]), atol=1e-8)
    w = make_windows(ds, "test", past_window=3, horizon=10)
    assert open_loop_errors(arx, w)["mae_mean_k"] < 1e-5  # float32 windows


def test_arx_needs_enough_transitions() -> None:
    ds, *_ = _arx_plant_dataset(n=30)
    with pytest.raises(ValueError, match="has 7 one-step transitions for ARX with lags=3, expected at least 10"):
        fit_arx(ds, lags=3)


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli_sysid.add_arguments(parser)
    return cli_sysid.run(parser.parse_args(argv))


def test_cli_writes_an_artifact_whose_metrics_reproduce(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    csv = write_rc_dataset(tmp_path / "rc.csv", zones=2, days=4.0, seed=5)
    config = tmp_path / "sysid.json"
    config.write_text(json.dumps(TINY.to_dict() | {"epochs": 3}))
    out = tmp_path / "ssm"
    assert _cli(["--data", str(csv), "--out", str(out), "--config", str(config), "--horizon", "6",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "6-step open-loop MAE / RMSE on the test split" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["horizon"] == 6 and metrics["training"]["epochs"] == 3
    assert (out / "prediction.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    artifact = load_ssm(out)
    assert artifact.sysid_config.horizon == 6 and artifact.sysid_config.latent_size == 8
    w = make_windows(artifact.dataset, "test", past_window=8, horizon=6)
    again = open_loop_errors(ssm_predictor(artifact.model), w)
    assert again["mae_k"] == pytest.approx(metrics["models"]["neural_ssm"]["mae_k"], rel=1e-6)  # BLAS threads
    still = open_loop_errors(persistence, w)
    assert still["mae_mean_k"] == pytest.approx(metrics["models"]["persistence"]["mae_mean_k"], rel=1e-12)
    assert metrics["eigenvalues"]["in_band"] is True
    assert metrics["eigenvalues"]["max_modulus"] == pytest.approx(artifact.model.spectral_radius(), rel=1e-9)
    assert np.array(metrics["gains"]["neural_ssm"]["step_response_k"]).shape == (2, 3)


def test_cli_reports_bad_dataset(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    csv = write_rc_dataset(tmp_path / "rc.csv", zones=2, days=1.0)
    assert _cli(["--data", str(csv), "--out", str(tmp_path / "ssm"), "--no-progress"]) == 2
    assert "error: dataset split 'train' has 32 samples, too few for the horizon" in capsys.readouterr().err
    assert not (tmp_path / "ssm").exists()


def test_cli_reports_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    config = tmp_path / "bad.json"
    config.write_text(json.dumps({"latent_size": 8, "horizn": 4}))
    assert _cli(["--data", str(tmp_path / "x.csv"), "--out", str(tmp_path / "o"), "--config", str(config)]) == 2
    assert "SysidConfig has no fields ['horizn']" in capsys.readouterr().err


@pytest.mark.slow
def test_identified_gains_have_the_physical_sign(rc_dataset: Dataset) -> None:
    """Heating a zone (its flow, or the supply temperature) must warm it, in the identified model and in ARX."""
    import dataclasses

    from training.evaluation import ssm_gains
    config = dataclasses.replace(TINY, horizon=16, past_window=16, epochs=60, patience=60)
    result = train_ssm(rc_dataset, config, progress=False)
    start, stop = rc_dataset.split["train"]
    step = 0.25 * (rc_dataset.input_max - rc_dataset.input_min)
    gains = ssm_gains(result.model, rc_dataset.u[start:stop].mean(0), rc_dataset.d[start:stop].mean(0), step=step,
                      horizon=16)
    response = np.array(gains["step_response_k"])
    assert np.all(response[:, 0] > 0.05), response  # supply temperature warms every zone
    assert np.all(np.diag(response[:, 1:]) > 0.1), response  # a zone's own flow warms it
    assert np.all(np.diag(response[:, 1:]) > np.abs(response[:, 1:][~np.eye(2, dtype=bool)]))
    torch.testing.assert_close(torch.tensor(np.array(gains["steady_state_k_per_unit"])[:, 1:].diagonal() > 0),
                               torch.tensor([True, True]))


def test_step_response_gains_match_a_simulated_step() -> None:
    """For a linear input path the linearised gains are exact: compare with stepping the model from steady state."""
    from training.sysid import step_response_gains
    config = SysidConfig(latent_size=5, past_window=2, horizon=6, input_hidden=(), input_products=False)
    torch.manual_seed(4)
    model = NeuralSSM(ny=2, nu=3, nd=1, config=config).double()
    model.set_normalization(y_mean=np.array([20.0, 21.0]), y_scale=np.array([1.5, 1.5]), u_mean=np.zeros(3),
                            u_scale=np.array([60.0, 0.02, 0.02]), d_mean=np.zeros(1), d_scale=np.ones(1))
    u0 = torch.tensor([40.0, 0.01, 0.005], dtype=torch.float64)
    gains = step_response_gains(model, u0[None], horizons=(6, 24, None)).detach()
    steady = model.output_map.weight @ torch.linalg.solve(torch.eye(5, dtype=torch.float64) - model.transition_matrix(),
                                                          torch.func.jacrev(model.input_contribution)(u0))
    torch.testing.assert_close(gains[0, 2], (steady * model.u_scale).detach())
    d0 = torch.zeros(1, 1, dtype=torch.float64)
    with torch.no_grad():
        a = model.transition_matrix()
        x_ss = torch.linalg.solve(torch.eye(5, dtype=torch.float64) - a, model.input_contribution(u0))
        for j in range(3):
            x = torch.cat([x_ss, torch.zeros(2, dtype=torch.float64)])[None]  # no integrating disturbance
            stepped = u0.clone()
            stepped[j] += model.u_scale[j]
            for k in range(1, 25):
                x = model.step(x, stepped[None], d0)
                if k in (6, 24):
                    change = (model.output(x) - model.output_map(x_ss[None]) * model.y_scale - model.y_mean)[0] \
                        / model.y_scale
                    torch.testing.assert_close(gains[0, (6, 24).index(k), :, j], change)


@pytest.mark.slow
def test_beats_persistence_and_arx_on_a_short_emulator_dataset(tmp_path: Path) -> None:
    """45 days of the built-in house from ``python -m emulator generate``, default model and horizon."""
    import dataclasses

    from emulator.__main__ import main as emulator_main
    from training.evaluation import evaluate
    csv = tmp_path / "house.csv"
    assert emulator_main(["generate", "--days", "45", "--seed", "2", "--out", str(csv), "--no-plot"]) == 0
    dataset = load_dataset(csv)
    config = dataclasses.replace(SysidConfig(), epochs=8, patience=8, threads=1)
    result = train_ssm(dataset, config, progress=False)
    metrics = evaluate(result.model, dataset, arx=fit_arx(dataset, lags=4))
    models = metrics["models"]
    assert models["neural_ssm"]["mae_mean_k"] < models["persistence"]["mae_mean_k"]
    assert models["neural_ssm"]["mae_mean_k"] < models["arx"]["mae_mean_k"]
    assert metrics["beats_baselines"] is True and metrics["eigenvalues"]["in_band"] is True


def test_diverging_training_is_an_error_and_leaves_the_artifact_alone(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture) -> None:
    """A learning rate that makes the loss NaN must not save the initial weights as if trained (NaN < best is
    never true) nor touch an artifact already at --out."""
    from training.__main__ import main

    csv = write_rc_dataset(tmp_path / "rc.csv", zones=2, days=4.0, seed=5)
    config = tmp_path / "sysid.json"
    config.write_text(json.dumps(TINY.to_dict() | {"epochs": 3}))
    out = tmp_path / "ssm"
    out.mkdir()
    (out / "weights.pt").write_bytes(b"the good artifact")
    code = main(["sysid", "--data", str(csv), "--out", str(out), "--config", str(config), "--learning-rate", "1e30",
                 "--no-progress"])
    assert code == 2
    assert "SSM training diverged at epoch 1" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["weights.pt"]
    assert (out / "weights.pt").read_bytes() == b"the good artifact"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rc.csv", "rc.meta.json", "ssm", "sysid.json"]


def test_cli_refuses_an_input_that_never_moves_in_the_train_split(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture) -> None:
    import pandas as pd

    csv = write_rc_dataset(tmp_path / "rc.csv", zones=2, days=4.0, seed=5)
    frame = pd.read_csv(csv)
    frame["u:mass_flow_zone1[kg/s]"] = 0.0
    frame.to_csv(csv, index=False)
    config = tmp_path / "sysid.json"
    config.write_text(json.dumps(TINY.to_dict()))
    assert _cli(["--data", str(csv), "--out", str(tmp_path / "ssm"), "--config", str(config), "--no-progress"]) == 2
    assert ("dataset column 'u:mass_flow_zone1[kg/s]' is constant (0) over the train split"
            in capsys.readouterr().err)
    assert not (tmp_path / "ssm").exists()


def test_radiator_physics_takes_flows_in_any_unit(tmp_path: Path) -> None:
    """The products scale every input to its range: flows logged in kg/h are as good as kg/s."""
    from training.sysid import check_input_layout

    csv = write_rc_dataset(tmp_path / "rc.csv", zones=2, days=4.0, seed=5)
    dataset = load_dataset(csv)
    import dataclasses

    check_input_layout(dataclasses.replace(dataset, input_units=("degC", "kg/h", "l/h")), TINY)


def test_cli_refuses_radiator_physics_for_other_actuators(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The default f_u multiplies supply temperature and flow: with a heater in W first it could never learn that
    one input alone heats. Asked to, it names the layout and the setting; with the setting off it trains."""
    import pandas as pd

    csv = write_rc_dataset(tmp_path / "rc.csv", zones=2, days=4.0, seed=5)
    frame = pd.read_csv(csv).rename(columns={"u:supply_temperature[degC]": "u:heater_power[W]"})
    frame.to_csv(csv, index=False)
    tiny = tmp_path / "tiny.json"
    tiny.write_text(json.dumps(TINY.to_dict()))
    assert _cli(["--data", str(csv), "--out", str(tmp_path / "ssm"), "--config", str(tiny), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "SysidConfig.input_products (radiator physics: heat ~ supply temperature x flow) needs" in err
    assert "the first input must be the supply temperature (unit degC), got 'heater_power' in 'W'" in err
    assert 'set "input_products": false in --config' in err
    config = tmp_path / "generic.json"
    config.write_text(json.dumps(TINY.to_dict() | {"epochs": 2, "input_products": False}))
    assert _cli(["--data", str(csv), "--out", str(tmp_path / "ssm"), "--config", str(config), "--no-progress"]) == 0
    assert load_ssm(tmp_path / "ssm").dataset.input_units == ("W", "kg/s", "kg/s")


def _linear_plant_dataset(model: NeuralSSM, *, steps: int, seed: int) -> Dataset:
    """The noiseless outputs of ``model`` (a linear NeuralSSM, float64) under random piecewise-constant inputs and a
    random-walk disturbance, as a Dataset of three equal splits."""
    rng = np.random.default_rng(seed)
    holds = np.repeat(rng.uniform(0.0, 1.0, size=(steps // 16 + 1, model.nu)), 16, axis=0)[:steps]
    d = np.cumsum(rng.normal(0.0, 0.05, size=(steps, model.nd)), axis=0)
    x = torch.zeros(1, model.nx, dtype=torch.float64)
    y = np.empty((steps, model.ny))
    with torch.no_grad():
        for k in range(steps):
            y[k] = model.output(x)[0].numpy()
            x = model.step(x, torch.as_tensor(holds[k:k + 1]), torch.as_tensor(d[k:k + 1]))
    third = steps // 3
    return Dataset(times=(np.arange(steps) * 900).astype("datetime64[s]"), y=y, u=holds, d=d,
                   output_names=("a", "b"), output_units=("degC", "degC"), input_names=("q_a", "q_b"),
                   input_units=("kW", "kW"), disturbance_names=("ambient_temperature",), disturbance_units=("degC",),
                   input_min=np.zeros(2), input_max=np.ones(2), sampling_time_s=900.0,
                   split={"train": (0, third), "dev": (third, 2 * third), "test": (2 * third, steps)})


@pytest.mark.slow
def test_a_linear_plant_identified_from_its_own_data_recovers_its_step_responses() -> None:
    """Identification of a plant the model class holds exactly (linear maps, two heat inputs, one disturbance):
    the identified model's responses to a step of each input are the plant's within 5 % of the largest response
    after 8 hours, and within 10 % in steady state (the slowest mode, 0.95 per step, is the hardest to pin)."""
    from training.evaluation import ssm_gains

    structure = SysidConfig(latent_size=3, past_window=200, horizon=96, input_hidden=(), input_products=False,
                            lambda_min=0.5, lambda_max=0.95, gain_sign_weight=0.0,
                            contribution_weight=0.0, smoothness_weight=0.0, epochs=40, patience=40, batch_size=32,
                            learning_rate=1e-2, threads=1)
    torch.manual_seed(11)
    plant = NeuralSSM(ny=2, nu=2, nd=1, config=structure).double()
    with torch.no_grad():
        plant.input_map.linear.weight.copy_(torch.tensor([[0.5, 0.0], [0.1, 0.4], [0.0, 0.2]]))
    dataset = _linear_plant_dataset(plant, steps=3600, seed=12)
    result = train_ssm(dataset, dataclasses.replace(structure, seed=1), progress=False)
    u0, d0, step = np.full(2, 0.5), np.zeros(1), np.full(2, 0.25)
    true, found = (ssm_gains(m, u0, d0, step=step, horizon=32) for m in (plant, result.model))
    for key, share in (("step_response_k", 0.05), ("steady_state_k_per_unit", 0.10)):
        expected = np.array(true[key])
        np.testing.assert_allclose(np.array(found[key]), expected, rtol=0, atol=share * np.abs(expected).max())


def test_free_run_metric_of_a_hand_made_trajectory(rc_dataset: Dataset) -> None:
    """A predictor 0.25 K too warm at every step scores 0.25 K; persistence scores the mean distance from the
    output it starts at; both over the rows after the first window."""
    from training.evaluation import free_run

    start, stop = rc_dataset.split["test"]
    now = start + 8

    def warm(y_past, u_past, d_past, u, d):
        assert u.shape[1] == stop - 1 - now and np.array_equal(y_past[0, -1], rc_dataset.y[now])
        return rc_dataset.y[None, now + 1:stop] + 0.25

    rows, pred = free_run(warm, rc_dataset, "test", past_window=8)
    assert rows[0] == now + 1 and rows[-1] == stop - 1
    assert np.abs(pred - rc_dataset.y[rows]).mean() == pytest.approx(0.25, abs=1e-12)
    rows, pred = free_run(persistence, rc_dataset, "test", past_window=8)
    assert np.abs(pred - rc_dataset.y[rows]).mean() == pytest.approx(
        np.abs(rc_dataset.y[now + 1:stop] - rc_dataset.y[now]).mean(), rel=1e-12)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("past_window", 0, "SysidConfig.past_window must be an integer >= 1, got 0"),
    ("past_window", 1.5, "SysidConfig.past_window must be an integer, got 1.5"),
    ("horizon", -3, "SysidConfig.horizon must be an integer >= 1, got -3"),
], ids=["window-zero", "window-fraction", "horizon-negative"])
def test_bad_windows_are_refused_with_the_field_named(field: str, value, message: str) -> None:
    from training.config import ConfigError

    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SysidConfig(**{field: value})
