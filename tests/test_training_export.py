"""ONNX export of the DPC policy: parity with torch, complete metadata, contract shapes, clear failures."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from service.model_contract import INPUT_TENSORS, METADATA_KEYS, OUTPUT_TENSOR, MetadataError, decode_metadata
from tests.test_training_policy import toy_dataset
from training.config import PolicyConfig
from training.dpc import build_policy
from training.export import (
    PARITY_TOLERANCE,
    ExportError,
    check_parity,
    export_checked,
    export_policy,
    graph_feed,
    policy_metadata,
    random_policy_inputs,
)

CONFIG = PolicyConfig(horizon=8, hidden=(32, 32, 32))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    data = toy_dataset(ny=3)
    torch.manual_seed(0)
    policy = build_policy(data, past_window=5, config=CONFIG)
    with torch.no_grad():  # a non-trivial network: larger weights than at initialisation
        policy.network[-1].weight.mul_(30.0)
    path = tmp_path_factory.mktemp("export") / "policy.onnx"
    metadata = policy_metadata(policy, dataset=data, ssm_sha256="ab" * 32, training_settings=CONFIG.to_dict())
    export_policy(policy, path, metadata=metadata)
    return policy, data, path, metadata


def test_onnxruntime_matches_torch_on_1000_random_feature_sets(exported) -> None:
    policy, _, path, _ = exported
    difference = check_parity(policy, path, samples=1000, seed=0)
    assert 0 <= difference <= PARITY_TOLERANCE


def test_float32_graph_folds_the_normalisation_into_the_first_layer(exported, tmp_path: Path) -> None:
    policy, _, path, metadata = exported
    folded = onnx.load(str(path))
    export_policy(policy, tmp_path / "policy64.onnx", metadata=metadata, precision="float64")
    unfolded = onnx.load(str(tmp_path / "policy64.onnx"))
    ops = [node.op_type for node in folded.graph.node if node.op_type != "Constant"]
    assert len(ops) < len([n for n in unfolded.graph.node if n.op_type not in ("Constant", "Cast")]) - 15
    assert "Slice" not in ops and ops.count("Sub") == 2  # only x - centre and upper - lower are left
    first = next(node for node in folded.graph.node if node.op_type == "Gemm")
    weight = next(t for t in folded.graph.initializer if t.name in first.input and len(t.dims) == 2)
    assert sorted(weight.dims) == sorted([32, policy.n_features])  # raw inputs in, first hidden layer out


@pytest.mark.parametrize("stretch", [0.0, 0.1])
def test_folded_graph_matches_the_unfolded_policy_with_either_output_map(stretch: float, tmp_path: Path) -> None:
    data = toy_dataset(ny=3)
    torch.manual_seed(2)
    policy = build_policy(data, past_window=5, config=dataclasses.replace(CONFIG, output_stretch=stretch))
    with torch.no_grad():
        policy.network[-1].weight.mul_(30.0)
    metadata = policy_metadata(policy, dataset=data, ssm_sha256="ab" * 32, training_settings=CONFIG.to_dict())
    path = tmp_path / "policy.onnx"
    export_policy(policy, path, metadata=metadata)
    assert check_parity(policy, path, samples=1000, seed=1) <= PARITY_TOLERANCE


def test_float64_graph_matches_torch_in_float64(exported, tmp_path: Path) -> None:
    policy, _, _, metadata = exported
    path = tmp_path / "policy64.onnx"
    export_policy(policy, path, metadata=metadata, precision="float64")
    difference = check_parity(policy, path, samples=1000, seed=0, precision="float64")
    assert 0 <= difference <= PARITY_TOLERANCE
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [node.type for node in session.get_inputs()] == ["tensor(float)"] * len(INPUT_TENSORS)  # the contract


def test_export_checked_falls_back_to_float64_when_float32_misses_the_tolerance(exported, tmp_path: Path) -> None:
    policy, _, _, metadata = exported
    path = tmp_path / "checked.onnx"
    export_policy(policy, path, metadata=metadata, precision="float32")
    error32 = check_parity(policy, path, samples=200, seed=3, tolerance=1.0)
    export_policy(policy, path, metadata=metadata, precision="float64")
    error64 = check_parity(policy, path, samples=200, seed=3, tolerance=1.0, precision="float64")
    assert error64 < error32  # float64 inside is the more faithful graph
    assert export_checked(policy, path, metadata=metadata, samples=200, seed=3) == ("float32", error32)
    between = (error32 + error64) / 2
    assert export_checked(policy, path, metadata=metadata, samples=200, seed=3, tolerance=between) == (
        "float64", error64)
    before = path.read_bytes()
    with pytest.raises(ExportError, match=r"max \|onnxruntime - torch\| / input range = .* on 200 random"):
        export_checked(policy, path, metadata=metadata, samples=200, seed=3, tolerance=error64 / 2)
    assert path.read_bytes() == before  # a failed export leaves the previous graph as it was
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checked.onnx"]  # and no partial file behind


def test_unknown_precision_lists_the_choices(exported, tmp_path: Path) -> None:
    policy, _, _, metadata = exported
    with pytest.raises(ValueError, match=r"precision must be one of \['float32', 'float64'\], got 'half'"):
        export_policy(policy, tmp_path / "x.onnx", metadata=metadata, precision="half")


def test_parity_check_detects_another_policy(exported) -> None:
    policy, data, path, _ = exported
    torch.manual_seed(1)
    other = build_policy(data, past_window=5, config=CONFIG)
    with pytest.raises(ExportError, match=r"max \|onnxruntime - torch\| / input range = .* on 50 random "
                                          r"feature sets, expected <="):
        check_parity(other, path, samples=50)


def test_metadata_is_complete_and_decodes_to_the_policy_and_dataset(exported) -> None:
    policy, data, path, metadata = exported
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    props = session.get_modelmeta().custom_metadata_map
    assert set(METADATA_KEYS) <= set(props)
    decoded = decode_metadata(props)
    assert (decoded["past_window"], decoded["horizon"], decoded["ny"], decoded["nu"], decoded["nd"]) == (5, 8, 3, 4, 1)
    assert decoded["sampling_time_s"] == 900.0
    assert decoded["output_names"] == list(data.output_names)
    assert decoded["input_names"][0] == "supply_temperature" and decoded["input_units"][1:] == ["kg/s"] * 3
    assert decoded["input_min"] == data.input_min.tolist() and decoded["input_max"] == data.input_max.tolist()
    train = slice(*data.split["train"])  # the mean applied input of the identification (train) data
    np.testing.assert_allclose(decoded["past_input_default"], data.u[train].mean(axis=0), rtol=1e-12)
    assert not np.allclose(decoded["past_input_default"], data.u.mean(axis=0), rtol=1e-9)
    assert decoded["disturbance_names"] == ["ambient_temperature"]
    assert decoded["ssm_sha256"] == "ab" * 32
    assert decoded["training_settings"]["hidden"] == [32, 32, 32]
    assert decoded["model_version"] == metadata["model_version"] and decoded["model_version"].startswith("dpc-")


def test_graph_has_the_contract_names_and_shapes_with_a_dynamic_batch(exported) -> None:
    policy, _, path, _ = exported
    model = onnx.load(str(path))
    dims = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim] for v in
            [*model.graph.input, *model.graph.output]}
    assert [v.name for v in model.graph.input] == list(INPUT_TENSORS)
    assert dims == {"past_outputs": ["batch", 5, 3], "past_inputs": ["batch", 5, 4],
                    "past_disturbances": ["batch", 5, 1], "output_lower": ["batch", 8, 3],
                    "output_upper": ["batch", 8, 3], "input_lower": ["batch", 8, 4], "input_upper": ["batch", 8, 4],
                    "disturbance_forecast": ["batch", 8, 1], OUTPUT_TENSOR: ["batch", 8, 4]}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 17):
        feed = {v.name: np.full([batch, *dims[v.name][1:]], 0.5, dtype=np.float32) for v in model.graph.input}
        feed["input_upper"] = feed["input_upper"] + 1.0
        (controls,) = session.run([OUTPUT_TENSOR], feed)
        assert controls.shape == (batch, 8, 4) and np.all((controls >= 0.5) & (controls <= 1.5))


@pytest.mark.parametrize("name", INPUT_TENSORS)
def test_wrong_shape_input_to_the_exported_model_fails_naming_the_input(exported, name: str) -> None:
    _, _, path, _ = exported
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {node.name: np.zeros([2, *node.shape[1:]], dtype=np.float32) for node in session.get_inputs()}
    feed[name] = np.zeros([2, feed[name].shape[1] + 1, feed[name].shape[2]], dtype=np.float32)
    with pytest.raises(Exception, match=rf"invalid dimensions for input: {name}"):
        session.run([OUTPUT_TENSOR], feed)


def test_export_refuses_incomplete_or_mismatched_metadata(exported, tmp_path) -> None:
    policy, _, _, metadata = exported
    incomplete = {k: v for k, v in metadata.items() if k != "ssm_sha256"}
    with pytest.raises(MetadataError, match=r"missing keys \['ssm_sha256'\]"):
        export_policy(policy, tmp_path / "a.onnx", metadata=incomplete)
    wrong = {**metadata, "nd": 2, "disturbance_names": ["a", "b"], "disturbance_units": ["1", "1"]}
    with pytest.raises(ValueError, match=r"metadata 'nd' is 2, expected the policy's 1"):
        export_policy(policy, tmp_path / "b.onnx", metadata=wrong)
    assert not (tmp_path / "a.onnx").exists() and not (tmp_path / "b.onnx").exists()


def test_model_version_is_deterministic_and_follows_the_weights(exported) -> None:
    policy, data, _, metadata = exported
    again = policy_metadata(policy, dataset=data, ssm_sha256="ab" * 32, training_settings={})
    assert again["model_version"] == metadata["model_version"]
    changed = dataclasses.replace(CONFIG)
    torch.manual_seed(2)
    other = build_policy(data, past_window=5, config=changed)
    assert policy_metadata(other, dataset=data, ssm_sha256="ab" * 32,
                           training_settings={})["model_version"] != metadata["model_version"]
    assert json.loads(json.dumps(metadata)) == metadata  # JSON-ready


def test_the_service_loads_the_export_and_answers_like_torch(exported) -> None:
    from service.policy import OnnxPolicy

    policy, _, path, metadata = exported
    served = OnnxPolicy.load(path)
    assert served.version == metadata["model_version"] and (served.horizon, served.nu) == (8, 4)
    inputs = random_policy_inputs(policy, 5, rng=np.random.default_rng(3))
    answer = served.predict(graph_feed(policy, inputs, rng=np.random.default_rng(4)))
    with torch.no_grad():
        expected = policy.act(inputs).numpy()
    np.testing.assert_allclose(answer.controls, expected, atol=PARITY_TOLERANCE)
    assert not answer.fallback.any()


def test_metadata_refuses_a_dataset_with_other_input_limits(exported) -> None:
    policy, data, _, _ = exported
    other = dataclasses.replace(data, input_max=data.input_max * 2.0)
    with pytest.raises(ValueError, match=r"policy_metadata: the policy was trained for input limits .* the dataset "
                       r"states .*; expected the dataset it was trained on"):
        policy_metadata(policy, dataset=other, ssm_sha256="ab" * 32, training_settings={})


def test_an_input_in_watts_passes_parity_in_float32(tmp_path: Path) -> None:
    """float32 resolves 2.4e-4 W at 2,633 W: an absolute 1e-4 failed a perfect graph, in both precisions. The
    tolerance is relative to each input's actuator range."""
    base = toy_dataset(ny=2)
    u = base.u.copy()
    u[:, 0] = np.linspace(0.0, 2633.0, len(u))
    data = dataclasses.replace(base, u=u, input_names=("heater_power", *base.input_names[1:]),
                               input_units=("W", *base.input_units[1:]), input_min=np.array([0.0, 0.0, 0.0]),
                               input_max=np.array([2633.0, 0.2, 0.2]))
    torch.manual_seed(0)
    policy = build_policy(data, past_window=5, config=CONFIG)
    with torch.no_grad():
        policy.network[-1].weight.mul_(30.0)
    metadata = policy_metadata(policy, dataset=data, ssm_sha256="ab" * 32, training_settings=CONFIG.to_dict())
    precision, difference = export_checked(policy, tmp_path / "watts.onnx", metadata=metadata, samples=500)
    assert precision == "float32" and difference <= PARITY_TOLERANCE
    session = ort.InferenceSession(str(tmp_path / "watts.onnx"), providers=["CPUExecutionProvider"])
    inputs = random_policy_inputs(policy, 200, rng=np.random.default_rng(1))
    (onnx_out,) = session.run([OUTPUT_TENSOR], graph_feed(policy, inputs, rng=np.random.default_rng(2)))
    with torch.no_grad():
        torch_out = policy(*inputs.as_tuple()).numpy()
    assert np.abs(onnx_out - torch_out)[..., 0].max() <= 2633.0 * PARITY_TOLERANCE
    assert np.abs(onnx_out - torch_out)[..., 1:].max() <= 0.2 * PARITY_TOLERANCE


def test_parity_catches_flows_off_by_a_small_share_of_their_range(exported) -> None:
    """Flows off by a few 1e-4 of their 0.2 kg/s range stay under an absolute 1e-4 kg/s, which let them pass;
    relative to the range the graph is refused."""
    import copy

    policy, _, path, _ = exported
    wrong = copy.deepcopy(policy)
    flows = torch.arange(policy.horizon * policy.nu) % policy.nu != 0  # every entry but the supply temperature's
    with torch.no_grad():
        wrong.network[-1].bias[flows] += 0.002
    inputs = random_policy_inputs(policy, 200, rng=np.random.default_rng(0))
    with torch.no_grad():
        shift = (wrong(*inputs.as_tuple()) - policy(*inputs.as_tuple())).abs().amax(dim=(0, 1)).numpy()
    assert shift[0] == 0 and 2e-5 < shift[1:].max() < 1e-4  # absolute: under the old bound
    with pytest.raises(ExportError, match=r"/ input range = .* expected <= 0.0001"):
        check_parity(wrong, path, samples=200)
