"""ONNX export of the served law (the SSM's observer, then the DPC policy): parity with torch, every contract input
read, complete metadata, contract shapes, clear failures."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from service.model_contract import (
    INPUT_TENSORS,
    METADATA_KEYS,
    OUTPUT_TENSOR,
    SCHEMA_VERSION,
    MetadataError,
    decode_metadata,
)
from training.config import PolicyConfig
from training.data import Dataset
from training.dpc import build_policy
from training.export import (
    PARITY_TOLERANCE,
    ExportError,
    ServedLaw,
    check_parity,
    export_checked,
    export_policy,
    policy_metadata,
    random_contract_inputs,
)
from training.observer import StateObserver
from training.policy import DPCPolicy
from training.sampling import ControlSampler

CONFIG = PolicyConfig(horizon=8, hidden=(32, 32, 32))
P = 5


class Exported(NamedTuple):
    policy: DPCPolicy
    observer: StateObserver
    data: Dataset
    path: Path
    metadata: dict


def _policy(data: Dataset, observer: StateObserver, *, seed: int = 0, config: PolicyConfig = CONFIG) -> DPCPolicy:
    """A policy built for ``data`` behind ``observer``, with larger last-layer weights than at initialisation (a
    non-trivial network)."""
    torch.manual_seed(seed)
    policy = build_policy(data, sampler=ControlSampler(data, observer=observer, horizon=config.horizon,
                                                       config=config), config=config)
    with torch.no_grad():
        policy.network[-1].weight.mul_(30.0)
    return policy


def _metadata(policy, observer: StateObserver, data: Dataset, **settings) -> dict:
    return policy_metadata(policy, observer=observer, dataset=data, ssm_sha256="ab" * 32,
                           training_settings=settings or CONFIG.to_dict())


def _run(path: Path, inputs: tuple[torch.Tensor, ...]) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run([OUTPUT_TENSOR], {n: t.numpy() for n, t in zip(INPUT_TENSORS, inputs, strict=True)})[0]


@pytest.fixture(scope="module")
def exported(tmp_path_factory, toy_dataset, random_ssm) -> Exported:
    """A three-zone policy behind the observer of an SSM with five latent states, an MLP and radiator products in
    its input map and a random observer gain (all of which the graph must reproduce)."""
    data = toy_dataset(ny=3)
    observer = StateObserver(random_ssm(data, past_window=P))
    policy = _policy(data, observer)
    path = tmp_path_factory.mktemp("export") / "policy.onnx"
    metadata = _metadata(policy, observer, data)
    export_policy(policy, path, observer=observer, metadata=metadata)
    return Exported(policy, observer, data, path, metadata)


def test_onnxruntime_matches_torch_on_1000_random_contract_inputs(exported) -> None:
    difference = check_parity(exported.policy, exported.path, observer=exported.observer, samples=1000, seed=0)
    assert 0 <= difference <= PARITY_TOLERANCE


def test_the_graph_is_the_served_law_and_reads_every_past_tensor(exported) -> None:
    """The graph answers policy(observer(past window), bounds, forecast); changing only the past inputs, only the
    past disturbances or only the past outputs moves the state and with it the graph's answer, as in torch."""
    policy, observer = exported.policy, exported.observer
    inputs = random_contract_inputs(policy, observer, 64, rng=np.random.default_rng(5))
    span = policy.input_span.numpy()
    with torch.no_grad():
        law = ServedLaw(observer, policy)
        expected = law(*inputs)
        torch.testing.assert_close(expected, policy(observer(*inputs[:3]), *inputs[3:-1]))  # no refinement
    answer = _run(exported.path, inputs)
    assert np.max(np.abs(answer - expected.numpy()) / span) <= PARITY_TOLERANCE
    g = np.random.default_rng(6)
    for index, name in enumerate(INPUT_TENSORS[:3]):
        changed = list(inputs)
        if name == "past_inputs":  # other inputs, inside the actuator range
            changed[index] = policy.input_min + policy.input_span * torch.as_tensor(
                g.uniform(size=inputs[index].shape), dtype=torch.float32)
        else:  # 2 K on the outputs, 2 units on the disturbances
            changed[index] = inputs[index] + torch.as_tensor(2.0 * g.standard_normal(inputs[index].shape),
                                                             dtype=torch.float32)
        with torch.no_grad():
            moved = observer(*changed[:3]) - observer(*inputs[:3])
            expected_changed = law(*changed).numpy()
        assert float(moved.abs().max()) > 0.1, name  # the observer reads it
        other = _run(exported.path, tuple(changed))
        assert np.max(np.abs(other - answer) / span) > 10 * PARITY_TOLERANCE, name  # so does the graph
        assert np.max(np.abs(other - expected_changed) / span) <= PARITY_TOLERANCE, name


def test_float32_graph_folds_the_normalisation_into_the_first_layer(exported, tmp_path: Path) -> None:
    policy, observer, _, path, metadata = exported
    export_policy(policy, tmp_path / "policy64.onnx", observer=observer, metadata=metadata, precision="float64")

    def policy_ops(model: onnx.ModelProto, skip: tuple[str, ...]) -> list[str]:
        return [n.op_type for n in model.graph.node if n.name.startswith("/policy/") and n.op_type not in skip]

    folded, unfolded = onnx.load(str(path)), onnx.load(str(tmp_path / "policy64.onnx"))
    ops = policy_ops(folded, ("Constant",))
    assert len(ops) < len(policy_ops(unfolded, ("Constant", "Cast"))) - 15
    assert "Slice" not in ops and ops.count("Sub") == 2  # only x - centre and upper - lower are left
    first = next(node for node in folded.graph.node if node.op_type == "Gemm")
    weight = next(t for t in folded.graph.initializer if t.name in first.input and len(t.dims) == 2)
    n_in = policy.state_size + 2 * 8 * 3 + 2 * 8 * 4 + 8 * 1  # the state and the bounds and forecast, raw
    assert list(weight.dims) == [32, n_in] and n_in == policy.n_features - policy.ny  # no level feature left


def test_float64_graph_matches_torch_in_float64(exported, tmp_path: Path) -> None:
    policy, observer, _, _, metadata = exported
    path = tmp_path / "policy64.onnx"
    export_policy(policy, path, observer=observer, metadata=metadata, precision="float64")
    difference = check_parity(policy, path, observer=observer, samples=1000, seed=0, precision="float64")
    assert 0 <= difference <= PARITY_TOLERANCE
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [node.type for node in session.get_inputs()] == ["tensor(float)"] * 9  # the contract either way


def test_export_checked_falls_back_to_float64_when_float32_misses_the_tolerance(exported, tmp_path: Path) -> None:
    policy, observer, _, _, metadata = exported
    path = tmp_path / "checked.onnx"
    export_policy(policy, path, observer=observer, metadata=metadata, precision="float32")
    error32 = check_parity(policy, path, observer=observer, samples=200, seed=3, tolerance=1.0)
    export_policy(policy, path, observer=observer, metadata=metadata, precision="float64")
    error64 = check_parity(policy, path, observer=observer, samples=200, seed=3, tolerance=1.0, precision="float64")
    assert error64 < error32  # float64 inside is the more faithful graph
    options = {"observer": observer, "metadata": metadata, "samples": 200, "seed": 3}
    assert export_checked(policy, path, **options) == ("float32", error32)
    between = (error32 + error64) / 2
    assert export_checked(policy, path, **options, tolerance=between) == ("float64", error64)
    before = path.read_bytes()
    with pytest.raises(ExportError, match=r"max \|onnxruntime - torch\| / input range = .* on 200 random"):
        export_checked(policy, path, **options, tolerance=error64 / 2)
    assert path.read_bytes() == before  # a failed export leaves the previous graph as it was
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checked.onnx"]  # and no partial file behind


def test_unknown_precision_lists_the_choices(exported, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"precision must be one of \['float32', 'float64'\], got 'half'"):
        export_policy(exported.policy, tmp_path / "x.onnx", observer=exported.observer, metadata=exported.metadata,
                      precision="half")


def test_parity_check_detects_another_policy_or_another_observer(exported, random_ssm) -> None:
    policy, observer, data, path, _ = exported
    other = _policy(data, observer, seed=1)
    with pytest.raises(ExportError, match=r"max \|onnxruntime - torch\| / input range = .* on 50 random "
                                          r"contract inputs, expected <="):
        check_parity(other, path, observer=observer, samples=50)
    other_observer = StateObserver(random_ssm(data, past_window=P, seed=1))
    with pytest.raises(ExportError, match=r"max \|onnxruntime - torch\| / input range = .* on 50 random"):
        check_parity(policy, path, observer=other_observer, samples=50)


def test_metadata_is_complete_and_decodes_to_the_policy_observer_and_dataset(exported) -> None:
    policy, _, data, path, metadata = exported
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    props = session.get_modelmeta().custom_metadata_map
    assert set(METADATA_KEYS) <= set(props)
    decoded = decode_metadata(props)
    assert decoded["dpc_schema_version"] == SCHEMA_VERSION == "3"
    assert decoded["cold_start_passes"] == 1  # the fixture's law has no refinement
    assert (decoded["past_window"], decoded["horizon"], decoded["ny"], decoded["nu"], decoded["nd"]) == (P, 8, 3, 4, 1)
    assert decoded["sampling_time_s"] == 900.0
    assert decoded["output_names"] == list(data.output_names)
    assert decoded["input_names"][0] == "supply_temperature" and decoded["input_units"][1:] == ["kg/s"] * 3
    assert decoded["input_min"] == data.input_min.tolist() and decoded["input_max"] == data.input_max.tolist()
    start, stop = data.split["train"]  # left-out past inputs default to the mean input applied in training
    np.testing.assert_allclose(decoded["past_input_default"], data.u[start:stop].mean(axis=0), rtol=1e-12)
    assert 20.0 < decoded["past_input_default"][0] < 70.0
    assert decoded["disturbance_names"] == ["ambient_temperature"]
    assert decoded["ssm_sha256"] == "ab" * 32
    assert decoded["training_settings"]["hidden"] == [32, 32, 32]
    assert decoded["model_version"] == metadata["model_version"] and decoded["model_version"].startswith("dpc-")


def test_graph_has_the_contract_names_and_shapes_with_a_dynamic_batch(exported) -> None:
    model = onnx.load(str(exported.path))
    dims = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim] for v in
            [*model.graph.input, *model.graph.output]}
    assert [v.name for v in model.graph.input] == list(INPUT_TENSORS)
    assert dims == {"past_outputs": ["batch", P, 3], "past_inputs": ["batch", P, 4],
                    "past_disturbances": ["batch", P, 1], "output_lower": ["batch", 8, 3],
                    "output_upper": ["batch", 8, 3], "input_lower": ["batch", 8, 4], "input_upper": ["batch", 8, 4],
                    "previous_controls": ["batch", 8, 4],
                    "disturbance_forecast": ["batch", 8, 1], OUTPUT_TENSOR: ["batch", 8, 4]}
    session = ort.InferenceSession(str(exported.path), providers=["CPUExecutionProvider"])
    for batch in (1, 17):
        feed = {v.name: np.full([batch, *dims[v.name][1:]], 0.5, dtype=np.float32) for v in model.graph.input}
        feed["input_upper"] = feed["input_upper"] + 1.0
        (controls,) = session.run([OUTPUT_TENSOR], feed)
        assert controls.shape == (batch, 8, 4) and np.all((controls >= 0.5) & (controls <= 1.5))


@pytest.mark.parametrize("name", INPUT_TENSORS)
def test_wrong_shape_input_to_the_exported_model_fails_naming_the_input(exported, name: str) -> None:
    session = ort.InferenceSession(str(exported.path), providers=["CPUExecutionProvider"])
    feed = {node.name: np.zeros([2, *node.shape[1:]], dtype=np.float32) for node in session.get_inputs()}
    feed[name] = np.zeros([2, feed[name].shape[1] + 1, feed[name].shape[2]], dtype=np.float32)
    with pytest.raises(Exception, match=rf"invalid dimensions for input: {name}"):
        session.run([OUTPUT_TENSOR], feed)


def test_export_refuses_incomplete_or_mismatched_metadata(exported, tmp_path) -> None:
    policy, observer, _, _, metadata = exported
    incomplete = {k: v for k, v in metadata.items() if k != "ssm_sha256"}
    with pytest.raises(MetadataError, match=r"missing keys \['ssm_sha256'\]"):
        export_policy(policy, tmp_path / "a.onnx", observer=observer, metadata=incomplete)
    wrong = {**metadata, "nd": 2, "disturbance_names": ["a", "b"], "disturbance_units": ["1", "1"]}
    with pytest.raises(ValueError, match=r"metadata 'nd' is 2, expected the served law's 1"):
        export_policy(policy, tmp_path / "b.onnx", observer=observer, metadata=wrong)
    with pytest.raises(ValueError, match=r"metadata 'past_window' is 6, expected the served law's 5"):
        export_policy(policy, tmp_path / "c.onnx", observer=observer, metadata={**metadata, "past_window": 6})
    unknown_default = {**metadata, "past_input_default": [40.0, 0.1]}
    with pytest.raises(MetadataError, match=r"metadata 'past_input_default' must be a list of nu=4 entries"):
        export_policy(policy, tmp_path / "d.onnx", observer=observer, metadata=unknown_default)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_model_version_is_deterministic_and_follows_the_weights(exported) -> None:
    policy, observer, data, _, metadata = exported
    again = policy_metadata(policy, observer=observer, dataset=data, ssm_sha256="ab" * 32, training_settings={})
    assert again["model_version"] == metadata["model_version"]
    other = _policy(data, observer, seed=2)
    assert policy_metadata(other, observer=observer, dataset=data, ssm_sha256="ab" * 32,
                           training_settings={})["model_version"] != metadata["model_version"]
    assert json.loads(json.dumps(metadata)) == metadata  # JSON-ready


def test_the_service_loads_the_export_and_answers_like_torch(exported) -> None:
    from service.policy import OnnxPolicy

    policy, observer, _, path, metadata = exported
    served = OnnxPolicy.load(path)
    assert served.version == metadata["model_version"] and (served.horizon, served.nu) == (8, 4)
    inputs = random_contract_inputs(policy, observer, 5, rng=np.random.default_rng(3))
    answer = served.predict({name: tensor.numpy() for name, tensor in zip(INPUT_TENSORS, inputs, strict=True)})
    with torch.no_grad():
        expected = ServedLaw(observer, policy)(*inputs).numpy()
    np.testing.assert_allclose(answer.controls, expected, atol=PARITY_TOLERANCE)
    assert not answer.fallback.any()


def test_metadata_refuses_a_dataset_with_other_input_limits(exported) -> None:
    other = dataclasses.replace(exported.data, input_max=exported.data.input_max * 2.0)
    with pytest.raises(ValueError, match=r"policy_metadata: the policy was trained for input limits .* the dataset "
                       r"states .*; expected the dataset it was trained on"):
        policy_metadata(exported.policy, observer=exported.observer, dataset=other, ssm_sha256="ab" * 32,
                        training_settings={})


def test_random_contract_inputs_are_plausible_and_ordered(exported) -> None:
    policy, observer = exported.policy, exported.observer
    inputs = dict(zip(INPUT_TENSORS, random_contract_inputs(policy, observer, 500, rng=np.random.default_rng(2)),
                      strict=True))
    shapes = {name: tuple(t.shape[1:]) for name, t in inputs.items()}
    assert shapes == {"past_outputs": (P, 3), "past_inputs": (P, 4), "past_disturbances": (P, 1),
                      "output_lower": (8, 3), "output_upper": (8, 3), "input_lower": (8, 4), "input_upper": (8, 4),
                      "disturbance_forecast": (8, 1), "previous_controls": (8, 4)}
    u_min, u_max = policy.input_min, policy.input_min + policy.input_span
    previous = inputs.pop("previous_controls")
    assert torch.isnan(previous[::2]).all() and not torch.isnan(previous[1::2]).any()  # none, then a start
    inputs["previous_controls"] = previous[1::2]
    for name in ("past_inputs", "input_lower", "input_upper", "previous_controls"):
        assert torch.all(inputs[name] >= u_min - 1e-5) and torch.all(inputs[name] <= u_max + 1e-5), name
    assert torch.all(inputs["input_lower"] < inputs["input_upper"])
    assert torch.all(inputs["output_lower"] < inputs["output_upper"])
    assert all(t.dtype == torch.float32 for t in inputs.values())


def test_an_input_in_watts_passes_parity_in_float32(toy_dataset, random_ssm, tmp_path: Path) -> None:
    """float32 resolves 2.4e-4 W at 2,633 W: an absolute 1e-4 failed a perfect graph, in both precisions. The
    tolerance is relative to each input's actuator range."""
    base = toy_dataset(ny=2)
    u = base.u.copy()
    u[:, 0] = np.linspace(0.0, 2633.0, len(u))
    data = dataclasses.replace(base, u=u, input_names=("heater_power", *base.input_names[1:]),
                               input_units=("W", *base.input_units[1:]), input_min=np.array([0.0, 0.0, 0.0]),
                               input_max=np.array([2633.0, 0.2, 0.2]))
    observer = StateObserver(random_ssm(data, past_window=P))
    policy = _policy(data, observer)
    metadata = _metadata(policy, observer, data)
    precision, difference = export_checked(policy, tmp_path / "watts.onnx", observer=observer, metadata=metadata,
                                           samples=500)
    assert precision == "float32" and difference <= PARITY_TOLERANCE
    inputs = random_contract_inputs(policy, observer, 200, rng=np.random.default_rng(1))
    onnx_out = _run(tmp_path / "watts.onnx", inputs)
    with torch.no_grad():
        torch_out = ServedLaw(observer, policy)(*inputs).numpy()
    assert np.abs(onnx_out - torch_out)[..., 0].max() <= 2633.0 * PARITY_TOLERANCE
    assert np.abs(onnx_out - torch_out)[..., 1:].max() <= 0.2 * PARITY_TOLERANCE


def test_parity_catches_flows_off_by_a_small_share_of_their_range(exported) -> None:
    """Flows off by a few 1e-4 of their 0.2 kg/s range stay under an absolute 1e-4 kg/s, which let them pass;
    relative to the range the graph is refused."""
    policy, observer, _, path, _ = exported
    wrong = copy.deepcopy(policy)
    flows = torch.arange(policy.horizon * policy.nu) % policy.nu != 0  # every entry but the supply temperature's
    with torch.no_grad():
        wrong.network[-1].bias[flows] += 0.002
    inputs = random_contract_inputs(policy, observer, 200, rng=np.random.default_rng(0))
    with torch.no_grad():
        state = observer(*inputs[:3])
        shift = (wrong(state, *inputs[3:-1]) - policy(state, *inputs[3:-1])).abs().amax(dim=(0, 1)).numpy()
    assert shift[0] == 0 and 2e-5 < shift[1:].max() < 1e-4  # absolute: under the old bound
    with pytest.raises(ExportError, match=r"/ input range = .* expected <= 0.0001"):
        check_parity(wrong, path, observer=observer, samples=200)
