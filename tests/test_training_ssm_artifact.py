"""The SSM artifact (training/artifact.py): round trip, frozen model, format version and hash checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.fixtures.rc_dataset import write_rc_dataset
from training.artifact import FORMAT_VERSION, ArtifactError, load_ssm, save_ssm
from training.config import SysidConfig
from training.data import load_dataset, make_windows
from training.ssm import NeuralSSM

CONFIG = SysidConfig(latent_size=5, past_window=6, horizon=4, input_hidden=(6,),
                     disturbance_hidden=())


@pytest.fixture
def saved(tmp_path: Path):
    dataset = load_dataset(write_rc_dataset(tmp_path / "rc.csv", zones=2, days=1.5))
    torch.manual_seed(0)
    model = NeuralSSM(ny=dataset.ny, nu=dataset.nu, nd=dataset.nd, config=CONFIG)
    model.set_normalization(y_mean=dataset.y.mean(0), y_scale=dataset.y.std(0), u_mean=dataset.u.mean(0),
                            u_scale=dataset.u.std(0), d_mean=dataset.d.mean(0), d_scale=dataset.d.std(0) + 1)
    digest = save_ssm(tmp_path / "ssm", model=model, config=CONFIG, dataset=dataset, metrics={"mae_k": 0.25})
    return tmp_path / "ssm", model, dataset, digest


def test_round_trip_reproduces_predictions_exactly(saved) -> None:
    directory, model, dataset, digest = saved
    artifact = load_ssm(directory)
    w = make_windows(dataset, "test", past_window=6, horizon=4)
    args = tuple(torch.from_numpy(a) for a in (w.y_past, w.u_past, w.d_past, w.u, w.d))
    with torch.no_grad():
        torch.testing.assert_close(artifact.model(*args), model.eval()(*args), rtol=0, atol=0)
    assert artifact.sha256 == digest and len(digest) == 64
    assert artifact.metrics == {"mae_k": 0.25}
    assert artifact.sysid_config == CONFIG
    assert not artifact.model.training
    assert all(not p.requires_grad for p in artifact.model.parameters())


def test_config_describes_columns_and_normalisation(saved) -> None:
    directory, model, dataset, _ = saved
    config = json.loads((directory / "config.json").read_text())
    assert config["format_version"] == FORMAT_VERSION
    assert (config["ny"], config["nu"], config["nd"], config["nx"]) == (2, 3, 2, 7)  # 5 latent + 2 w
    assert (config["past_window"], config["horizon"], config["sampling_time_s"]) == (6, 4, 900.0)
    assert config["input_names"] == ["supply_temperature", "mass_flow_zone0", "mass_flow_zone1"]
    assert config["input_max"] == [70.0, 0.1, 0.1]
    np.testing.assert_allclose(config["normalization"]["y_mean"], dataset.y.mean(0), rtol=1e-6)
    assert config["parameter_count"] == model.parameter_count()


def test_dataset_round_trip(saved) -> None:
    directory, _, dataset, _ = saved
    loaded = load_ssm(directory).dataset
    np.testing.assert_array_equal(loaded.times, dataset.times)
    np.testing.assert_array_equal(loaded.y, dataset.y)
    np.testing.assert_array_equal(loaded.u, dataset.u)
    np.testing.assert_array_equal(loaded.d, dataset.d)
    assert loaded.split == dataset.split
    assert loaded.disturbance_units == ("degC", "W/m2")
    assert loaded.source == dataset.source
    import dataclasses

    shifted = dataclasses.replace(dataset, utc_offset_h=-5.0)
    save_ssm(directory, model=load_ssm(directory).model, config=CONFIG, dataset=shifted, metrics={})
    assert load_ssm(directory).dataset.utc_offset_h == -5.0


def test_tampered_weights_are_refused(saved) -> None:
    directory = saved[0]
    with (directory / "weights.pt").open("ab") as f:
        f.write(b"x")
    with pytest.raises(ArtifactError, match="weights.pt sha256 is .*, config.json expects"):
        load_ssm(directory)


def test_other_format_version_is_refused(saved) -> None:
    directory = saved[0]
    config = json.loads((directory / "config.json").read_text())
    (directory / "config.json").write_text(json.dumps(config | {"format_version": 99}))
    with pytest.raises(ArtifactError, match=r"format_version is 99, expected 2 \(version 1 observed past outputs only; "
                                            r"identify again with python -m training sysid\)"):
        load_ssm(directory)


def test_missing_file_is_named(saved) -> None:
    directory = saved[0]
    (directory / "data.npz").unlink()
    with pytest.raises(ArtifactError, match="missing data.npz"):
        load_ssm(directory)


def test_an_artifact_of_format_version_1_is_refused_with_what_to_do(saved) -> None:
    """Version 1 artifacts held an MLP observer over past outputs; their weights cannot serve the filter."""
    directory, *_ = saved
    config = json.loads((directory / "config.json").read_text())
    (directory / "config.json").write_text(json.dumps(config | {"format_version": 1}))
    with pytest.raises(ArtifactError, match=r"format_version is 1, expected 2 \(version 1 observed past outputs only"):
        load_ssm(directory)


REMOVED_SYSID_FIELDS = {"a_parametrization": "spectral", "monotone_inputs": False, "radiator_products": True,
                        "input_linear_terms": False}
"""SysidConfig fields removed after format version 2 was introduced (docs/experiments.md), as every artifact of
the default settings written before holds them in config.json's "sysid"."""


def test_an_artifact_written_before_options_were_removed_loads_and_predicts_alike(saved) -> None:
    """An artifact of the default settings from before the removal (the removed fields at their defaults, which the
    code now always does) loads to the same model; one identified with a removed alternative is refused by name."""
    directory, model, dataset, digest = saved
    config = json.loads((directory / "config.json").read_text())
    assert not set(REMOVED_SYSID_FIELDS) & set(config["sysid"])  # written without them now
    old = config | {"sysid": config["sysid"] | REMOVED_SYSID_FIELDS}
    (directory / "config.json").write_text(json.dumps(old))
    artifact = load_ssm(directory)
    w = make_windows(dataset, "test", past_window=6, horizon=4)
    args = tuple(torch.from_numpy(a) for a in (w.y_past, w.u_past, w.d_past, w.u, w.d))
    with torch.no_grad():
        torch.testing.assert_close(artifact.model(*args), model.eval()(*args), rtol=0, atol=0)
    assert artifact.sysid_config == CONFIG and artifact.sha256 == digest
    for field, value in (("monotone_inputs", True), ("a_parametrization", "perron_frobenius")):
        (directory / "config.json").write_text(json.dumps(old | {"sysid": old["sysid"] | {field: value}}))
        with pytest.raises(ArtifactError, match=rf"config.json does not describe a model: SysidConfig.{field} was "
                                                rf"removed \(tried and off, docs/experiments.md\)"):
            load_ssm(directory)


def test_failed_save_leaves_the_existing_artifact_whole(saved) -> None:
    """Files are written into a staging directory and moved into place together: a save that fails half-way
    (here in the plot) keeps the previous artifact loadable and leaves no staging directory behind."""
    directory, model, dataset, digest = saved
    other = SysidConfig(**{**CONFIG.to_dict(), "latent_size": 7, "input_hidden": (6,),
                           "disturbance_hidden": (), "seed": 7})
    torch.manual_seed(7)
    changed = NeuralSSM(ny=dataset.ny, nu=dataset.nu, nd=dataset.nd, config=other)

    def failing_plot(path: Path) -> None:
        path.write_bytes(b"half a plot")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        save_ssm(directory, model=changed, config=other, dataset=dataset, metrics={"mae_k": 9.0},
                 plot=failing_plot)
    artifact = load_ssm(directory)
    assert artifact.sha256 == digest and artifact.metrics == {"mae_k": 0.25}
    assert not (directory / "prediction.png").exists()
    assert sorted(p.name for p in directory.parent.iterdir()) == ["rc.csv", "rc.meta.json", "ssm"]


def test_save_replaces_the_whole_artifact(saved) -> None:
    directory, model, dataset, _ = saved
    (directory / "prediction.png").write_bytes(b"an earlier run's plot")
    digest = save_ssm(directory, model=model, config=CONFIG, dataset=dataset, metrics={"mae_k": float("nan")})
    assert sorted(p.name for p in directory.iterdir()) == ["config.json", "data.npz", "metrics.json", "weights.pt"]
    assert load_ssm(directory).sha256 == digest
    assert json.loads((directory / "metrics.json").read_text()) == {"mae_k": None}  # JSON has no NaN


def test_data_of_another_artifact_is_refused(saved, tmp_path: Path) -> None:
    """data.npz is hashed into config.json: another dataset next to these weights is not accepted."""
    directory, model, _, _ = saved
    other = load_dataset(write_rc_dataset(tmp_path / "other.csv", zones=2, days=1.5, seed=9))
    save_ssm(tmp_path / "other", model=model, config=CONFIG, dataset=other, metrics={})
    (directory / "data.npz").write_bytes((tmp_path / "other" / "data.npz").read_bytes())
    with pytest.raises(ArtifactError, match="data.npz is not the dataset these weights were identified from"):
        load_ssm(directory)


def test_dataset_that_contradicts_config_is_refused(saved) -> None:
    """Also without the hash (artifacts written before it): the dataset must be the one config.json describes."""
    directory = saved[0]
    path = directory / "config.json"
    config = json.loads(path.read_text())
    del config["data_sha256"]
    path.write_text(json.dumps(config | {"sampling_time_s": 1800.0}))
    with pytest.raises(ArtifactError, match=r"data.npz has sampling_time_s 900.0, config.json 1800.0"):
        load_ssm(directory)


@pytest.mark.parametrize(("damage", "message"), [
    ("config_not_json", r"config.json is not readable JSON"),
    ("config_without_sysid", r"config.json lacks \['sysid'\]"),
    ("config_other_latent_size", r"weights.pt does not fit config.json"),
    ("metrics_not_json", r"metrics.json is not readable JSON"),
    ("data_not_npz", r"data.npz is not a readable dataset archive"),
], ids=lambda v: v if "_" in v and " " not in v else "")
def test_damaged_file_is_named(saved, damage: str, message: str) -> None:
    directory = saved[0]
    path = directory / "config.json"
    config = json.loads(path.read_text())
    if damage == "config_not_json":
        path.write_text("{\n  'format_version': 1")
    elif damage == "config_without_sysid":
        path.write_text(json.dumps({k: v for k, v in config.items() if k != "sysid"}))
    elif damage == "config_other_latent_size":
        path.write_text(json.dumps(config | {"sysid": config["sysid"] | {"latent_size": 7}}))
    elif damage == "metrics_not_json":
        (directory / "metrics.json").write_text("{")
    else:
        (directory / "data.npz").write_bytes(b"garbage")
        path.write_text(json.dumps({k: v for k, v in config.items() if k != "data_sha256"}))
    with pytest.raises(ArtifactError, match=message):
        load_ssm(directory)


def test_a_directory_holding_other_files_is_refused_before_anything_is_lost(saved, tmp_path: Path) -> None:
    """save_ssm replaces the whole directory: --out artifacts (beside policy.onnx) would have deleted the models."""
    from training.artifact import check_target

    _, model, dataset, _ = saved
    models = tmp_path / "models"
    models.mkdir()
    (models / "policy.onnx").write_bytes(b"a served model")
    with pytest.raises(ArtifactError, match=r"holds other files \['policy.onnx'\], which writing the artifact would "
                                            r"delete"):
        check_target(models)
    with pytest.raises(ArtifactError, match="holds other files"):
        save_ssm(models, model=model, config=CONFIG, dataset=dataset, metrics={})
    assert (models / "policy.onnx").read_bytes() == b"a served model"
    check_target(tmp_path / "new")  # a new directory, and an earlier artifact, are fine
    check_target(saved[0])
