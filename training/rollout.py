"""The closed loop of DPC on the learned model: the policy's trajectory applied to the frozen SSM from a state.

``rollout`` is written out explicitly (the policy's trajectory, then the model's N-step simulation from the state
the sample holds) with named tensors, so the loss reads ``result.outputs`` and ``result.controls`` instead of keys
of a graph.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from torch import Tensor

from training.policy import DPCPolicy, PolicyInputs

__all__ = ["Rollout", "StateSpaceModel", "rollout"]


class Simulation(Protocol):
    """What :meth:`StateSpaceModel.simulate` returns (``training.ssm.Rollout``)."""

    y: Tensor
    """(B, N, ny) outputs at t+1..t+N, degC."""
    x: Tensor
    """(B, N + 1, nx) states x_t..x_{t+N}."""


class StateSpaceModel(Protocol):
    """What DPC needs of the identified model (``training.ssm.NeuralSSM``); physical units in and out."""

    ny: int
    nu: int
    nd: int
    nx: int

    def step(self, x: Tensor, u: Tensor, d: Tensor) -> Tensor:
        """x_t (B, nx), u_t (B, nu), d_t (B, nd) -> x_{t+1} (B, nx)."""
        ...

    def output(self, x: Tensor) -> Tensor:
        """(..., nx) -> y (..., ny) degC."""
        ...

    def simulate(self, x: Tensor, u: Tensor, d: Tensor) -> Simulation:
        """N steps from x (B, nx) with u (B, N, nu) and d (B, N, nd)."""
        ...


@dataclass(frozen=True)
class Rollout:
    """One closed-loop prediction, shapes (batch, time, dim)."""

    controls: Tensor
    """(B, N, nu) the policy's input trajectory, physical units; controls[:, k] acts from t+k to t+k+1."""
    outputs: Tensor
    """(B, N, ny) predicted zone temperatures at t+1..t+N, degC (aligned with the comfort bounds)."""
    now: Tensor
    """(B, ny) the zone temperatures of the state the rollout starts from, degC."""
    states: Tensor
    """(B, N + 1, nx) latent states x_t..x_{t+N}."""


def rollout(policy: DPCPolicy, model: StateSpaceModel, inputs: PolicyInputs) -> Rollout:
    """Apply ``policy(inputs)`` to ``model`` from the state ``inputs.state``.

    Gradients flow through the model into the policy; whether the model's own parameters get gradients depends
    only on their ``requires_grad`` (DPC training freezes them).
    """
    if (policy.ny, policy.nu, policy.nd, policy.state_size) != (model.ny, model.nu, model.nd, model.nx):
        raise ValueError(f"policy dimensions (ny, nu, nd, nx) = {(policy.ny, policy.nu, policy.nd, policy.state_size)}"
                         f" do not match the model's {(model.ny, model.nu, model.nd, model.nx)}")
    controls = policy.act(inputs)
    simulation = model.simulate(inputs.state, controls, inputs.disturbance_forecast)
    return Rollout(controls=controls, outputs=simulation.y, now=model.output(inputs.state), states=simulation.x)
