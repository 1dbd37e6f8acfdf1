"""The served law's state estimate: the identified model's observer, frozen, as a module of the policy's graph.

:class:`StateObserver` takes the contract's past window (measured outputs, applied inputs, measured disturbances;
``service/model_contract.py``) and returns the model's latent state now, with the filter folded into constant
kernels (:meth:`training.ssm.NeuralSSM.observer_kernels`): one product over the window at serving time. This is
the feedback of the served law: the state, and with it every prediction the policy was trained on, is corrected
by what the building actually did under the inputs it actually got.

It also carries what a policy needs to read a state: the output map (the zone temperatures the state stands for)
and the model's steady-state shift of a state for given output changes (:meth:`StateObserver.shift_outputs`), with
which the training samples move a state to another temperature level without leaving the model's physics.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from training.ssm import NeuralSSM, ObserverKernels, window_sum

__all__ = ["StateObserver"]


class StateObserver(nn.Module):
    """``[x_t, w_t] = observer(y_past, u_past, d_past)`` of a frozen copy of ``model``; shapes (batch, time, dim)."""

    def __init__(self, model: NeuralSSM) -> None:
        super().__init__()
        self.model = copy.deepcopy(model).float().eval()
        self.model.requires_grad_(False)
        self.past_window, self.nx = self.model.past_window, self.model.nx
        self.ny, self.nu, self.nd = self.model.ny, self.model.nu, self.model.nd
        with torch.no_grad():
            kernels = self.model.observer_kernels()
            a = self.model.transition_matrix().double()
            c = self.model.output_map.weight.double()
            steady = torch.linalg.inv(torch.eye(self.model.latent_size, dtype=torch.float64) - a)
            # x + S C^T (C S C^T)^-1 dz has outputs moved by dz, mostly along the slow modes (S weighs 1/(1-eig));
            # the integrating disturbance w stays as it was
            shift = torch.cat([steady @ c.T @ torch.linalg.inv(c @ steady @ c.T),
                               torch.zeros(self.ny, self.ny, dtype=torch.float64)])
        self.register_buffer("drive_kernel", kernels.drive.detach().clone())
        self.register_buffer("output_kernel", kernels.output.detach().clone())
        self.register_buffer("offset", kernels.offset.detach().clone())
        self.register_buffer("output_shift", shift.float())

    def forward(self, y_past: Tensor, u_past: Tensor, d_past: Tensor) -> Tensor:
        """State now (B, nx) from y_past (B, P, ny) degC, u_past (B, P, nu), d_past (B, P, nd) (rows as in
        :meth:`training.ssm.NeuralSSM.observe`)."""
        kernels = ObserverKernels(drive=self.drive_kernel, output=self.output_kernel, offset=self.offset)
        return self.model.filter_window(y_past, u_past, d_past, kernels)

    def output_noise(self, noise: Tensor) -> Tensor:
        """The change of the state (B, nx) when the window's measured outputs change by ``noise`` (B, P * ny) K,
        rows oldest first (the observer is linear in its outputs)."""
        return window_sum(self.output_kernel, noise.reshape(noise.shape[0], self.past_window, self.ny)
                          / self.model.y_scale)

    def output(self, state: Tensor) -> Tensor:
        """Zone temperatures (..., ny) degC of states (..., nx)."""
        return self.model.output(state)

    def shift_outputs(self, state: Tensor, delta_y: Tensor) -> Tensor:
        """States (B, nx) moved so that their outputs change by ``delta_y`` (B, ny) K, along the model's steady
        state (the walls move with the air, as after a long time at another temperature)."""
        return state + (delta_y / self.model.y_scale) @ self.output_shift.T
