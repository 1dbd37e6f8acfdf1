"""Policy ensembles: the mean of the members' trajectories, inside the bounds, trained by seed, exported as one."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR
from training.config import ConfigError, PolicyConfig
from training.data import Dataset
from training.dpc import train_ensemble
from training.ensemble import PolicyEnsemble, members_of
from training.export import (
    PARITY_TOLERANCE,
    ExportError,
    _StackedEnsemble,
    check_parity,
    export_checked,
    policy_metadata,
    random_contract_inputs,
)
from training.observer import StateObserver
from training.policy import DPCPolicy, FeatureScaling


def _members(make_policy, count: int = 3) -> list:
    members = [make_policy(seed=seed) for seed in range(count)]
    with torch.no_grad():  # outputs that differ and saturate: the mean is not any one member
        for member in members:
            member.network[-1].weight.mul_(50.0)
    return members


def test_ensemble_is_the_mean_of_its_members_and_stays_inside_the_bounds(make_policy, random_inputs) -> None:
    members = _members(make_policy)
    ensemble = PolicyEnsemble(members)
    inputs = random_inputs(members[0], 32)
    with torch.no_grad():
        each = torch.stack([member.act(inputs) for member in members])
        mean = ensemble.act(inputs)
    torch.testing.assert_close(mean, each.mean(dim=0))
    assert not torch.allclose(each[0], each[1])
    assert torch.all(mean >= inputs.input_lower) and torch.all(mean <= inputs.input_upper)
    assert ensemble.parameter_count() == 3 * members[0].parameter_count()
    assert (ensemble.horizon, ensemble.nu) == (members[0].horizon, members[0].nu)
    torch.testing.assert_close(ensemble.input_min, members[0].input_min)
    assert members_of(ensemble) == members and members_of(members[0]) == [members[0]]


def test_members_of_other_dimensions_are_refused_naming_the_dimension(make_policy) -> None:
    with pytest.raises(ValueError, match=r"member 1 has horizon=5, expected 6 as member 0"):
        PolicyEnsemble([make_policy(horizon=6), make_policy(horizon=5)])
    with pytest.raises(ValueError, match=r"member 1 has state_size=3, expected 2 as member 0"):
        PolicyEnsemble([make_policy(state_size=2), make_policy(state_size=3)])
    with pytest.raises(ValueError, match="at least one member"):
        PolicyEnsemble([])


LIMITS = {"input_min": np.zeros(3), "input_max": np.array([1.0, 1.5, 2.0])}
"""The input limits ``make_policy`` trains for (the metadata must state those)."""


@pytest.fixture
def served(toy_dataset, toy_ssm) -> tuple[Dataset, StateObserver]:
    """The toy dataset with the limits of ``make_policy`` and the observer of a toy SSM for them (ny = 2, the state
    [x, w] nx = 4)."""
    return dataclasses.replace(toy_dataset(ny=2), **LIMITS), StateObserver(toy_ssm(ny=2, **LIMITS))


def test_ensemble_exports_as_one_graph_that_matches_the_mean(served, make_policy, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    data, observer = served
    members = [make_policy(state_size=4, horizon=6, ny=2, nu=3, nd=1, seed=seed) for seed in range(3)]
    ensemble = PolicyEnsemble(members).eval()
    metadata = policy_metadata(ensemble, observer=observer, dataset=data, ssm_sha256="cd" * 32,
                               training_settings={"ensemble": 3})
    path = tmp_path / "ensemble.onnx"
    precision, parity = export_checked(ensemble, path, observer=observer, metadata=metadata, samples=500)
    assert precision == "float32" and parity <= PARITY_TOLERANCE
    inputs = random_contract_inputs(members[0], observer, 8, rng=np.random.default_rng(3))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {name: t.numpy() for name, t in zip(INPUT_TENSORS, inputs, strict=True)}
    with torch.no_grad():  # every member reads the one state of the observer
        state = observer(*inputs[:3])
        expected = torch.stack([member(state, *inputs[3:-1]) for member in members]).mean(dim=0).numpy()
    np.testing.assert_allclose(session.run([OUTPUT_TENSOR], feed)[0], expected, atol=PARITY_TOLERANCE, rtol=0)
    with pytest.raises(ExportError, match="max"):  # one member alone is another policy
        check_parity(members[0], path, observer=observer, samples=100)
    monkeypatch.setattr(_StackedEnsemble, "fits", staticmethod(lambda members: False))
    export_checked(ensemble, tmp_path / "side_by_side.onnx", observer=observer, metadata=metadata, samples=10)
    stacked, side_by_side = (len([n for n in onnx.load(str(p)).graph.node if n.name.startswith("/policy/")])
                             for p in (path, tmp_path / "side_by_side.onnx"))  # the observer's part is the same
    assert stacked < 0.75 * side_by_side  # one network over the member axis, not three graphs and their mean


def test_train_ensemble_trains_one_member_per_seed_and_evaluates_their_mean(toy_dataset, toy_ssm) -> None:
    data = toy_dataset(ny=2, steps=300)
    config = PolicyConfig(horizon=4, hidden=(8,), updates=4, batch_size=8, dev_size=16, test_size=16, eval_every=2,
                          closed_loop_share=0.0, ensemble=2, seed=5)
    result = train_ensemble(toy_ssm(ny=2), data, config=config, progress=False)
    assert isinstance(result.policy, PolicyEnsemble) and len(result.members) == 2
    assert all(member.observer is result.observer for member in result.members)  # one observer for all
    first, second = (member.policy for member in result.members)
    assert not torch.allclose(first.network[0].weight, second.network[0].weight)  # seeds 5 and 6
    solo = train_ensemble(toy_ssm(ny=2), data, config=dataclasses.replace(config, ensemble=1), progress=False)
    torch.testing.assert_close(solo.policy.network[0].weight, first.network[0].weight)  # member 0 = seed 5 alone
    members = result.evaluation["training"]["members"]
    assert [m["seed"] for m in members] == [5, 6] and result.seconds == pytest.approx(sum(m["seconds"]
                                                                                        for m in members))
    assert result.evaluation["training"]["parameter_count"] == 2 * first.parameter_count()
    assert solo.evaluation["training"]["members"][0]["seed"] == 5 and solo.members == ()  # the same shape of JSON
    # every member is judged on the ensemble's test set: member 0's figures are its own evaluation's
    assert members[0]["loss"] == result.members[0].evaluation["loss"]


def test_members_may_differ_in_width_activation_and_scaling(served, make_policy, tmp_path: Path) -> None:
    data, observer = served
    wide = make_policy(state_size=4, horizon=6, ny=2, nu=3, nd=1, hidden=(24, 8), seed=1)
    other_scaling = FeatureScaling(state_center=np.array([1.0, -1.0, 0.1, -0.2]),
                                   state_scale=np.array([0.5, 3.0, 0.2, 0.4]),
                                   output_map=np.array([[1.0, 0.2, 0.0, 0.0], [0.0, 0.8, 0.0, 0.0]]),
                                   output_bias=np.array([19.0, 21.0]),
                                   output_center=np.array([18.0, 23.0]), output_scale=np.array([0.5, 4.0]),
                                   disturbance_center=np.array([-3.0]), disturbance_scale=np.array([2.0]),
                                   input_min=np.zeros(3), input_max=np.array([1.0, 1.5, 2.0]))
    tanh = DPCPolicy(state_size=4, horizon=6, ny=2, nu=3, nd=1, scaling=other_scaling, hidden=(16,),
                     activation="tanh")
    ensemble = PolicyEnsemble([make_policy(state_size=4, horizon=6, ny=2, nu=3, nd=1), wide, tanh]).eval()
    metadata = policy_metadata(ensemble, observer=observer, dataset=data, ssm_sha256="cd" * 32, training_settings={})
    _, parity = export_checked(ensemble, tmp_path / "mixed.onnx", observer=observer, metadata=metadata, samples=500)
    assert parity <= PARITY_TOLERANCE


@pytest.mark.parametrize("value", [0, -1, 2.5, True])
def test_ensemble_size_must_be_a_positive_integer(value) -> None:
    with pytest.raises(ConfigError, match=rf"PolicyConfig.ensemble must be an integer( >= 1)?, got {value}"):
        PolicyConfig(ensemble=value)
