"""The served law's trajectory refinement: the affine prediction is the model's, the written-out Adam steps are
torch's Adam on ``dpc_loss``, the ONNX graph computes them, and settings and models it cannot serve are refused."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import onnxruntime as ort
import pytest
import torch

from service.model_contract import INPUT_TENSORS
from training.config import ConfigError, PolicyConfig
from training.export import (
    REFINED_PARITY_MAX,
    ExportError,
    ServedLaw,
    check_parity,
    export_checked,
    export_policy,
    policy_metadata,
    random_contract_inputs,
)
from training.losses import dpc_loss
from training.observer import StateObserver
from training.policy import DPCPolicy, FeatureScaling, PolicyInputs
from training.refinement import RefinedPolicy, RefinementError, TrajectoryRefinement, affine_prediction
from training.rollout import Rollout

HORIZON = 6


@pytest.fixture(scope="module")
def model(toy_dataset, random_ssm):
    """An untrained model linear in its inputs (radiator products with random k) and disturbances, 2 zones."""
    dataset = toy_dataset()
    ssm = random_ssm(dataset, input_hidden=(), latent_size=4, seed=3)
    with torch.no_grad():
        ssm.log_radiator_k.copy_(torch.tensor([-1.0, 0.5]))
        ssm.input_map.linear.weight.mul_(20.0)  # heat that matters against the comfort band
    ssm.eval()
    ssm.requires_grad_(False)
    return ssm, dataset


def situations(model, dataset, batch: int, seed: int = 0) -> PolicyInputs:
    """``batch`` random situations: states around the data's, comfort bands of 1-4 K near the zones' temperature,
    input bounds inside the actuator limits with lower < upper."""
    g = torch.Generator().manual_seed(seed)
    ny, nu, nd = dataset.ny, dataset.nu, dataset.nd
    u_min, u_max = (torch.as_tensor(a, dtype=torch.float32) for a in (dataset.input_min, dataset.input_max))
    state = torch.randn(batch, model.nx, generator=g)
    now = model.output(state)[:, None, :]
    lower = now - 1.5 + 3 * torch.rand(batch, HORIZON, ny, generator=g)
    share = torch.rand(batch, HORIZON, nu, generator=g) * 0.4
    input_lower = u_min + share * (u_max - u_min)
    input_upper = input_lower + (0.2 + 0.4 * torch.rand(batch, HORIZON, nu, generator=g)) * (u_max - u_min)
    return PolicyInputs(state=state, output_lower=lower, output_upper=lower + 1 + 3 * torch.rand(
        batch, HORIZON, ny, generator=g), input_lower=input_lower, input_upper=input_upper,
        disturbance_forecast=dataset.d.mean() + 5 * torch.randn(batch, HORIZON, nd, generator=g))


def loss_of(model, dataset, inputs: PolicyInputs, controls: torch.Tensor, config: PolicyConfig):
    simulation = model.simulate(inputs.state, controls, inputs.disturbance_forecast)
    result = Rollout(controls=controls, outputs=simulation.y, now=model.output(inputs.state), states=simulation.x)
    return dpc_loss(result, inputs, input_min=dataset.input_min, input_max=dataset.input_max, energy=config.energy,
                    energy_weight=config.energy_weight, rate_weight=config.rate_weight,
                    output_weight=config.output_weight, input_weight=config.input_weight,
                    comfort_margin=config.comfort_margin)


def start_inside(inputs: PolicyInputs, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return inputs.input_lower + torch.rand(inputs.input_lower.shape, generator=g) * (
        inputs.input_upper - inputs.input_lower)


def test_affine_prediction_is_the_models_simulation(model):
    ssm, dataset = model
    maps = affine_prediction(ssm, horizon=HORIZON)
    inputs = situations(ssm, dataset, 16)
    controls = start_inside(inputs)
    m = ssm.double()
    try:
        expected = m.simulate(inputs.state.double(), controls.double(), inputs.disturbance_forecast.double()).y
        phi = m.input_features(controls.double()) - m.input_features(m.u_mean)
    finally:
        ssm.float()
    predicted = (inputs.state.double() @ maps["state"].T + inputs.disturbance_forecast.double().flatten(1)
                 @ maps["disturbance"].T + maps["offset"] + phi.flatten(1) @ maps["features"].T)
    np.testing.assert_allclose(predicted.reshape(expected.shape).numpy(), expected.numpy(), atol=1e-9)
    # causal: y_{t+k+1} responds to the inputs of steps t..t+k, none later, and to the one of t+k at once
    blocks = maps["features"].reshape(HORIZON, dataset.ny, HORIZON, -1)
    for k in range(HORIZON - 1):
        assert float(blocks[k, :, k + 1:].abs().max()) == 0.0
        assert float(blocks[k, :, k].abs().max()) > 0.0


@pytest.mark.parametrize("energy", ["heat", "input"])
def test_refinement_is_adam_with_a_falling_step_on_the_dpc_loss(model, energy):
    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON, energy=energy, comfort_margin=0.3)
    inputs = situations(ssm, dataset, 32, seed=2)
    start = start_inside(inputs)
    refinement = TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min,
                                      input_max=dataset.input_max, iterations=12, step=0.1,
                                      warm_step=0.05, cold_passes=1)
    with torch.no_grad():
        refined = refinement(*inputs.as_tuple(), start)
    span = inputs.input_upper - inputs.input_lower
    share = ((start - inputs.input_lower) / span).clamp(1e-3, 1 - 1e-3)
    logits = torch.log(share / (1 - share)).requires_grad_(True)
    optimizer = torch.optim.Adam([logits], lr=0.1)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda done: (12 - done) / 12)  # falls to 0.1 / 12
    for _ in range(12):
        loss = loss_of(ssm, dataset, inputs, inputs.input_lower + torch.sigmoid(logits) * span, config)
        optimizer.zero_grad()
        loss.per_sample.sum().backward()
        optimizer.step()
        schedule.step()
    expected = inputs.input_lower + torch.sigmoid(logits.detach()) * span
    assert float(((refined - expected).abs() / span).max()) < 1e-4
    with torch.no_grad():
        before = loss_of(ssm, dataset, inputs, start, config).total
        after = loss_of(ssm, dataset, inputs, refined, config).total
    assert float(after) < float(before)
    assert bool(((refined >= inputs.input_lower) & (refined <= inputs.input_upper)).all())


def test_zero_iterations_return_the_start(model):
    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON)
    inputs = situations(ssm, dataset, 8)
    start = start_inside(inputs)
    refinement = TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min,
                                      input_max=dataset.input_max, iterations=0, step=0.1,
                                      warm_step=0.05, cold_passes=1)
    with torch.no_grad():
        same = refinement(*inputs.as_tuple(), start)
    assert torch.equal(same, start)


def test_a_model_with_an_input_mlp_is_refused(toy_dataset, random_ssm):
    dataset = toy_dataset()
    ssm = random_ssm(dataset, input_hidden=(8,))
    with pytest.raises(RefinementError, match=r"linear in its inputs and disturbances: the model has an MLP residual "
                                         r"\(SysidConfig input_hidden non-empty\), expected \(\)"):
        TrajectoryRefinement(ssm, config=dataclasses.replace(PolicyConfig(), horizon=HORIZON),
                             input_min=dataset.input_min, input_max=dataset.input_max, iterations=3, step=0.1,
                                      warm_step=0.05, cold_passes=1)


@pytest.mark.parametrize(("fields", "message"), [
    ({"refine_iterations": -1}, "refine_iterations must be an integer >= 0 and refine_cold_passes >= 1, got -1 and 4"),
    ({"refine_cold_passes": 0}, "refine_iterations must be an integer >= 0 and refine_cold_passes >= 1, got 25 and 0"),
    ({"refine_step": 0.0}, "refine_step and refine_warm_step must be > 0, got 0.0 and 0.1"),
    ({"refine_warm_step": -1.0}, "refine_step and refine_warm_step must be > 0, got 1.0 and -1.0"),
])
def test_refinement_settings_are_checked(fields, message):
    with pytest.raises(ConfigError, match=message):
        PolicyConfig(**fields)


def _law(ssm, dataset) -> tuple[StateObserver, DPCPolicy]:
    """The model's observer and a fresh small policy for it (eval mode)."""
    observer = StateObserver(ssm)
    torch.manual_seed(0)
    scaling = FeatureScaling.from_data(dataset.y, dataset.d, np.random.default_rng(0).normal(size=(50, ssm.nx)),
                                       output_map=(ssm.output_matrix() * ssm.y_scale[:, None]).detach().numpy(),
                                       output_bias=(ssm.output_map.bias * ssm.y_scale + ssm.y_mean).detach().numpy(),
                                       input_min=dataset.input_min, input_max=dataset.input_max)
    policy = DPCPolicy(state_size=ssm.nx, horizon=HORIZON, ny=dataset.ny, nu=dataset.nu, nd=dataset.nd,
                       scaling=scaling, hidden=(16,)).eval()
    return observer, policy


def test_the_exported_graph_refines_as_torch_does(model, tmp_path):
    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON)
    observer, policy = _law(ssm, dataset)
    refinement = TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min, input_max=dataset.input_max,
                                      iterations=10, step=0.1,
                                      warm_step=0.05, cold_passes=1)
    metadata = policy_metadata(policy, observer=observer, dataset=dataset, ssm_sha256="0" * 64,
                               training_settings=config.to_dict())
    path = tmp_path / "refined.onnx"
    precision, difference = export_checked(policy, path, observer=observer, metadata=metadata, samples=200,
                                           refinement=refinement)
    assert (precision, difference < 1e-4) == ("float32", True)
    tensors = random_contract_inputs(policy, observer, 20, rng=np.random.default_rng(5))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (answer,) = session.run(None, {name: t.numpy() for name, t in zip(INPUT_TENSORS, tensors, strict=True)})
    with torch.no_grad():
        plain = ServedLaw(observer, policy)(*tensors).numpy()
        refined = ServedLaw(observer, policy, refinement)(*tensors).numpy()
    span = dataset.input_max - dataset.input_min
    assert np.max(np.abs(answer - refined) / span) < 1e-4
    assert np.max(np.abs(answer - plain) / span) > 1e-2  # the refinement moved the policy's answer
    assert np.all(answer >= tensors[5].numpy()) and np.all(answer <= tensors[6].numpy())


def test_zero_width_bounds_hold_their_input_and_stay_finite(model):
    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON)
    inputs = situations(ssm, dataset, 8)
    pinned = inputs.input_lower.clone()
    pinned[..., 1] = 0.05  # the first zone's flow pinned at 0.05 kg/s
    inputs = dataclasses.replace(inputs, input_lower=pinned,
                                 input_upper=torch.maximum(inputs.input_upper, pinned).clone())
    upper = inputs.input_upper.clone()
    upper[..., 1] = 0.05
    inputs = dataclasses.replace(inputs, input_upper=upper)
    refinement = TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min,
                                      input_max=dataset.input_max, iterations=10, step=0.25,
                                      warm_step=0.05, cold_passes=1)
    with torch.no_grad():
        refined = refinement(*inputs.as_tuple(), start_inside(inputs))
    assert bool(torch.isfinite(refined).all())
    assert float((refined[..., 1] - 0.05).abs().max()) < 1e-7


def test_a_model_with_a_disturbance_mlp_is_refused(model):
    from training.ssm import mlp

    ssm, dataset = model
    other = copy.deepcopy(ssm)
    other.disturbance_map = mlp(dataset.nd, (8,), ssm.latent_size)
    with pytest.raises(RefinementError, match=r"\(SysidConfig disturbance_hidden non-empty\)"):
        affine_prediction(other, horizon=HORIZON)


def test_a_refined_graph_that_is_not_the_law_fails_parity(model, tmp_path):
    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON)
    observer, policy = _law(ssm, dataset)
    made = {step: TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min,
                                       input_max=dataset.input_max, iterations=10, step=step,
                                      warm_step=0.05, cold_passes=1)
            for step in (0.25, 0.05)}
    metadata = policy_metadata(policy, observer=observer, dataset=dataset, ssm_sha256="0" * 64,
                               training_settings=config.to_dict(), refinement=made[0.25])
    path = tmp_path / "refined.onnx"
    export_policy(policy, path, observer=observer, metadata=metadata, refinement=made[0.25])
    assert check_parity(policy, path, observer=observer, samples=100, refinement=made[0.25]) < REFINED_PARITY_MAX
    with pytest.raises(ExportError, match=r"of the refined law is .* on average, above 0.001 for .* of the "
                                          r"controls and .* at most on 100 random contract inputs"):
        check_parity(policy, path, observer=observer, samples=100, refinement=made[0.05])
    other = policy_metadata(policy, observer=observer, dataset=dataset, ssm_sha256="0" * 64,
                            training_settings=config.to_dict(), refinement=made[0.05])
    plain = policy_metadata(policy, observer=observer, dataset=dataset, ssm_sha256="0" * 64,
                            training_settings=config.to_dict())
    assert len({metadata["model_version"], other["model_version"], plain["model_version"]}) == 3


def test_the_refinements_loss_is_the_dpc_loss_inside_the_bounds(model):
    ssm, dataset = model
    for energy in ("heat", "input"):
        config = dataclasses.replace(PolicyConfig(), horizon=HORIZON, energy=energy, comfort_margin=0.3)
        refinement = TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min,
                                          input_max=dataset.input_max, iterations=1, step=0.1, warm_step=0.1,
                                          cold_passes=1)
        inputs = situations(ssm, dataset, 16, seed=4)
        controls = start_inside(inputs)
        with torch.no_grad():
            free = (inputs.state @ refinement.map_state.T + inputs.disturbance_forecast.flatten(1)
                    @ refinement.map_disturbance.T + refinement.map_base)
            now = inputs.state @ refinement.output_map.T + refinement.output_bias
            margin = torch.clamp((inputs.output_upper - inputs.output_lower) / 3.0, max=0.3)
            ours = refinement._loss(free, now, (inputs.output_lower + margin).flatten(1),
                                    (inputs.output_upper - margin).flatten(1), controls)
            expected = loss_of(ssm, dataset, inputs, controls, config).per_sample
        np.testing.assert_allclose(ours.flatten().numpy(), expected.numpy(), rtol=1e-4, atol=1e-7)


def test_a_start_is_refined_beside_the_policys_trajectory_and_the_better_kept(model):
    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON, comfort_margin=0.3)
    made = {step: TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min, input_max=dataset.input_max,
                                       iterations=10, step=step,
                                      warm_step=0.05, cold_passes=1)
            for step in (0.25, 0.05)}
    inputs = situations(ssm, dataset, 48, seed=6)
    lower, upper = inputs.input_lower, inputs.input_upper
    proposal = start_inside(inputs)
    with torch.no_grad():
        better = made[0.25](*inputs.as_tuple(), proposal)  # the refined answer: a lower loss than the proposal's
    start = better.clone()
    start[16:] = lower[16:] + upper[16:] - better[16:] + 0.5 * (upper[16:] - lower[16:])  # mirrored, partly beyond
    start[16:32] = 0.5 * (start[16:32] + better[16:32])  # half-way back: some of these end better, some worse
    candidate = torch.minimum(torch.maximum(start, lower), upper)
    start[:8] = float("nan")  # no start
    start[8:12, 0, 0] = float("nan")  # an incomplete start is none
    with torch.no_grad():
        answer = made[0.25](*inputs.as_tuple(), proposal, start)
        cold = made[0.25](*inputs.as_tuple(), proposal)  # the policy's trajectory refined with its step
        warm = made[0.05](*inputs.as_tuple(), candidate)  # the start refined with the warm step
        taken = (loss_of(ssm, dataset, inputs, warm, config).per_sample
                 <= loss_of(ssm, dataset, inputs, cold, config).per_sample)
        before = (loss_of(ssm, dataset, inputs, candidate, config).per_sample
                  <= loss_of(ssm, dataset, inputs, proposal, config).per_sample)
    taken[:12] = False
    assert bool(taken[12:16].all()) and 0 < int(taken[16:].sum()) < 32  # both kinds among the moved starts
    assert bool((taken[12:] != before[12:]).any())  # a choice before refining would answer otherwise
    expected = torch.where(taken[:, None, None], warm, cold)
    np.testing.assert_allclose(((answer - expected) / (upper - lower)).numpy(), 0.0, atol=1e-5)


def test_a_cold_request_is_refined_pass_after_pass(model):
    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON, comfort_margin=0.3)
    observer, policy = _law(ssm, dataset)
    inputs = situations(ssm, dataset, 16, seed=7)
    refinement = TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min, input_max=dataset.input_max,
                                      iterations=5, step=0.25, warm_step=0.05, cold_passes=3)
    with torch.no_grad():
        answer = RefinedPolicy(policy, refinement).act(inputs)
        proposal = policy.act(inputs)
        chain = refinement(*inputs.as_tuple(), proposal)  # the first pass: no start
        for _ in range(2):  # then each from the last answer, against the policy's trajectory
            chain = refinement(*inputs.as_tuple(), proposal, chain)
        one = refinement(*inputs.as_tuple(), proposal)
    torch.testing.assert_close(answer, chain, rtol=0, atol=0)
    losses = [float(loss_of(ssm, dataset, inputs, c, config).total) for c in (proposal, one, answer)]
    assert losses[2] < losses[1] < losses[0]


def test_the_served_graph_answers_as_the_refined_law(model, tmp_path):
    """Through the service's own processing (OnnxPolicy): a request without a previous answer gets the cold
    passes of RefinedPolicy, one with it the refinement from it advanced one step."""
    from service.policy import OnnxPolicy

    ssm, dataset = model
    config = dataclasses.replace(PolicyConfig(), horizon=HORIZON, comfort_margin=0.3)
    observer, policy = _law(ssm, dataset)
    refinement = TrajectoryRefinement(ssm, config=config, input_min=dataset.input_min, input_max=dataset.input_max,
                                      iterations=6, step=0.25, warm_step=0.05, cold_passes=3)
    metadata = policy_metadata(policy, observer=observer, dataset=dataset, ssm_sha256="0" * 64,
                               training_settings=config.to_dict(), refinement=refinement)
    path = tmp_path / "policy.onnx"
    export_checked(policy, path, observer=observer, metadata=metadata, samples=100, refinement=refinement)
    served = OnnxPolicy.load(path)
    assert served.cold_start_passes == 3
    tensors = dict(zip(INPUT_TENSORS, random_contract_inputs(policy, observer, 8, rng=np.random.default_rng(9)),
                       strict=True))
    tensors["input_lower"] = torch.maximum(tensors["input_lower"], torch.as_tensor(served.input_min))
    tensors["input_upper"] = torch.minimum(tensors["input_upper"], torch.as_tensor(served.input_max))
    request = {name: t.numpy() for name, t in tensors.items() if name != "previous_controls"}
    with torch.no_grad():
        state = observer(tensors["past_outputs"], tensors["past_inputs"], tensors["past_disturbances"])
        inputs = PolicyInputs(state, *(tensors[name] for name in INPUT_TENSORS[3:-1]))
        cold = RefinedPolicy(policy, refinement).act(inputs)
        previous = cold.clone()
        advanced = torch.cat([previous[:, 1:], previous[:, -1:]], dim=1)
        warm = refinement(*inputs.as_tuple(), policy.act(inputs), advanced)
    span = dataset.input_max - dataset.input_min
    answer = served.predict({**request, "previous_controls": None}).controls
    assert np.max(np.abs(answer - cold.numpy()) / span) < 1e-4
    answer = served.predict({**request, "previous_controls": previous.numpy()}).controls
    assert np.max(np.abs(answer - warm.numpy()) / span) < 1e-4
    with torch.no_grad():  # not advanced, the start would be another one
        unshifted = refinement(*inputs.as_tuple(), policy.act(inputs), previous)
    assert np.max(np.abs(answer - unshifted.numpy()) / span) > 1e-3
