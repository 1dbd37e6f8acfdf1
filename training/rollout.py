"""The closed loop of DPC on the learned model: policy trajectory applied to the frozen SSM, step by step.

``rollout`` is written out explicitly (observe, then N times step and output) with named tensors, so the loss reads
``result.outputs`` and ``result.controls`` instead of keys of a graph.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from training.policy import DPCPolicy, PolicyInputs

__all__ = ["Rollout", "StateSpaceModel", "reachable_outputs", "rollout"]


class StateSpaceModel(Protocol):
    """What DPC needs of the identified model (``training.ssm.NeuralSSM``); physical units in and out."""

    ny: int
    nu: int
    nd: int
    nx: int
    past_window: int

    def observe(self, y_past: Tensor) -> Tensor:
        """(B, P, ny) degC, oldest first -> x_t (B, nx)."""
        ...

    def step(self, x: Tensor, u: Tensor, d: Tensor) -> Tensor:
        """x_t (B, nx), u_t (B, nu), d_t (B, nd) -> x_{t+1} (B, nx)."""
        ...

    def output(self, x: Tensor) -> Tensor:
        """(B, nx) -> y (B, ny) degC."""
        ...

    def __call__(self, y_past: Tensor, u: Tensor, d: Tensor) -> Tensor:
        """y_past (B, P, ny), u (B, N, nu), d (B, N, nd) -> y (B, N, ny): the same as observe, then N times step
        and output, in one batched call."""
        ...


@dataclass(frozen=True)
class Rollout:
    """One closed-loop prediction, shapes (batch, time, dim)."""

    controls: Tensor
    """(B, N, nu) the policy's input trajectory, physical units; controls[:, k] acts from t+k to t+k+1."""
    outputs: Tensor
    """(B, N, ny) predicted zone temperatures at t+1..t+N, degC (aligned with the comfort bounds)."""
    states: Tensor | None
    """(B, N + 1, nx) latent states x_t..x_{t+N}, states[:, 0] estimated by the observer from the past outputs;
    only from a ``stepwise`` rollout, else None."""


def rollout(policy: DPCPolicy, model: StateSpaceModel, inputs: PolicyInputs, *,
            input_gain: Tensor | None = None, stepwise: bool = False) -> Rollout:
    """Apply ``policy(inputs)`` to ``model`` from the state it observes in ``inputs.past_outputs``.

    ``stepwise=True`` writes the loop out (``observe``, then N times ``step`` and ``output``) and returns the
    states too; the default hands the whole trajectory to the model's batched N-step prediction
    ``model(y_past, u, d)``, the same outputs (tested) about 3x faster for the neural SSM, whose per-step call
    rebuilds A and the input features.

    ``input_gain`` (B, nu), optional: a perturbed plant for robust training; the model then receives
    ``u_min + gain * (u - u_min)`` (``u_min`` = the policy's actuator lower limits) instead of ``u``, i.e. each input
    acts more or less strongly than the model believes, while ``controls`` stay the policy's. Gradients flow through
    the model into the policy; whether the model's own parameters get gradients depends only on their
    ``requires_grad`` (DPC training freezes them).
    """
    if (policy.ny, policy.nu, policy.nd) != (model.ny, model.nu, model.nd):
        raise ValueError(f"policy dimensions (ny, nu, nd) = {(policy.ny, policy.nu, policy.nd)} do not match the "
                         f"model's {(model.ny, model.nu, model.nd)}")
    if policy.past_window != model.past_window:
        raise ValueError(f"policy past_window={policy.past_window} does not match the model's {model.past_window}")
    controls = policy.act(inputs)
    applied = _perturbed(policy, controls, input_gain)
    if not stepwise:
        return Rollout(controls=controls, outputs=model(inputs.past_outputs, applied, inputs.disturbance_forecast),
                       states=None)
    x = model.observe(inputs.past_outputs)
    states, outputs = [x], []
    for k in range(policy.horizon):
        x = model.step(x, applied[:, k], inputs.disturbance_forecast[:, k])
        states.append(x)
        outputs.append(model.output(x))
    return Rollout(controls=controls, outputs=torch.stack(outputs, dim=1), states=torch.stack(states, dim=1))


@torch.no_grad()
def reachable_outputs(policy: DPCPolicy, model: StateSpaceModel, inputs: PolicyInputs, *,
                      input_gain: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """(warmest, coolest) outputs (B, N, ny) degC of ``model`` from the state it observes in ``inputs``, with every
    input held at ``inputs.input_upper`` and at ``inputs.input_lower`` (the same ``input_gain`` as :func:`rollout`).

    For a building whose every input adds heat these bound what any input trajectory inside the bounds can reach;
    no gradients (the loss uses them as bounds)."""
    extremes = [model(inputs.past_outputs, _perturbed(policy, bound, input_gain), inputs.disturbance_forecast)
                for bound in (inputs.input_upper, inputs.input_lower)]
    return extremes[0], extremes[1]


def _perturbed(policy: DPCPolicy, controls: Tensor, input_gain: Tensor | None) -> Tensor:
    """What the model receives for ``controls`` (B, N, nu): ``u_min + gain * (u - u_min)``, or ``controls``."""
    if input_gain is None:
        return controls
    if tuple(input_gain.shape) != (controls.shape[0], policy.nu):
        raise ValueError(f"input_gain has shape {tuple(input_gain.shape)}, expected (batch, nu) = "
                         f"{(controls.shape[0], policy.nu)}")
    return policy.input_min + input_gain[:, None, :] * (controls - policy.input_min)
