"""``python -m training policy`` end to end on a tiny SSM artifact: files, parity figure, clear errors."""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from service.model_contract import INPUT_TENSORS, SCHEMA_VERSION, decode_metadata
from training.__main__ import main
from training.artifact import save_ssm
from training.config import SysidConfig
from training.ssm import NeuralSSM


@pytest.fixture(scope="module")
def artifact(tmp_path_factory, toy_dataset):
    data = toy_dataset(ny=2, steps=300)
    config = SysidConfig(latent_size=4, past_window=4, horizon=4)
    torch.manual_seed(0)
    model = NeuralSSM(ny=data.ny, nu=data.nu, nd=data.nd, config=config)
    directory = tmp_path_factory.mktemp("ssm")
    digest = save_ssm(directory, model=model, config=config, dataset=data, metrics={"note": "untrained, for tests"})
    return directory, digest, data


def test_policy_command_writes_onnx_evaluation_and_plot(artifact, tmp_path, capsys) -> None:
    directory, digest, data = artifact
    out = tmp_path / "policy.onnx"
    code = main(["policy", "--ssm", str(directory), "--out", str(out), "--updates", "6", "--horizon", "4",
                 "--batch-size", "16", "--parity-samples", "200", "--no-progress"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["parity_max_diff_of_range"] <= 1e-4 and summary["parameters"] > 0
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [node.name for node in session.get_inputs()] == list(INPUT_TENSORS)  # the observer's window included
    metadata = decode_metadata(session.get_modelmeta().custom_metadata_map)
    assert metadata["dpc_schema_version"] == SCHEMA_VERSION
    assert metadata["ssm_sha256"] == digest and metadata["horizon"] == 4 and metadata["past_window"] == 4
    start, stop = data.split["train"]
    np.testing.assert_allclose(metadata["past_input_default"], data.u[start:stop].mean(axis=0), rtol=1e-12)
    assert metadata["training_settings"]["updates"] == 6 and metadata["training_settings"]["batch_size"] == 16
    report = json.loads((tmp_path / "policy.evaluation.json").read_text())
    assert report["evaluation"]["export"]["parity_samples"] == 200
    assert report["evaluation"]["training"]["updates"] == 6
    assert [m["seed"] for m in report["evaluation"]["training"]["members"]] == [0]  # default ensemble: one policy
    assert metadata["training_settings"]["ensemble"] == 1
    assert metadata["training_settings"]["refine_iterations"] == 25  # the graph refines a start trajectory
    assert metadata["cold_start_passes"] == 4  # and is run 4 times for a request without a previous answer
    assert summary["refined_test_loss"] < summary["test_loss"]  # on the same test set, through the same model
    assert report["evaluation"]["refined"]["samples"] == report["evaluation"]["samples"]
    assert [h["update"] for h in report["history"]] == [0, 6]
    assert (tmp_path / "policy.evaluation.png").read_bytes()[:4] == b"\x89PNG"


def test_a_model_the_refinement_cannot_serve_exits_2_before_training(toy_dataset, tmp_path, capsys) -> None:
    data = toy_dataset(ny=2, steps=300)
    config = SysidConfig(latent_size=4, past_window=4, horizon=4, input_hidden=(8,))
    model = NeuralSSM(ny=data.ny, nu=data.nu, nd=data.nd, config=config)
    save_ssm(tmp_path / "ssm", model=model, config=config, dataset=data, metrics={"note": "untrained, for tests"})
    arguments = ["policy", "--ssm", str(tmp_path / "ssm"), "--out", str(tmp_path / "p.onnx"), "--updates", "2",
                 "--horizon", "4", "--batch-size", "8", "--parity-samples", "20", "--no-progress"]
    assert main(arguments) == 2
    assert capsys.readouterr().err == (
        "error: the trajectory refinement needs a model linear in its inputs and disturbances: the model has an MLP "
        "residual (SysidConfig input_hidden non-empty), expected (); identify it with those settings, or pass "
        "--refine-iterations 0 to serve the policy's own trajectory\n")
    assert not (tmp_path / "p.onnx").exists()
    assert main([*arguments, "--refine-iterations", "0"]) == 0
    assert (tmp_path / "p.onnx").is_file()


def test_missing_artifact_exits_2_naming_the_problem(tmp_path, capsys) -> None:
    code = main(["policy", "--ssm", str(tmp_path / "nothing"), "--out", str(tmp_path / "p.onnx")])
    assert code == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "p.onnx").exists()


def test_bad_config_field_exits_2(artifact, tmp_path, capsys) -> None:
    config = tmp_path / "policy.json"
    config.write_text(json.dumps({"updates": 3, "learning_rat": 0.1}))
    code = main(["policy", "--ssm", str(artifact[0]), "--out", str(tmp_path / "p.onnx"), "--config", str(config)])
    assert code == 2
    assert "PolicyConfig has no fields ['learning_rat']" in capsys.readouterr().err


def test_help_lists_the_options(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["policy", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--ssm", "--out", "--config", "--updates", "--ensemble", "--energy", "--comfort-margin",
                   "--refine-iterations", "--refine-step", "--parity-samples"):
        assert option in text
