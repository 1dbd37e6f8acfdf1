"""The economic DPC loss of Drgona et al. (energy + input rate + squared-ReLU bound violations).

``dpc_loss`` averages each term over the batch and the horizon; per step, terms are summed over zones or inputs:

* energy, weight ``Q_umin``: one of ``ENERGY_TERMS``
  - ``"heat"`` (default): the heat the policy delivers, ``sum_i m_i c_p (T_supply - y_i)^+`` with ``y_i`` the zone
    temperature at the start of the step, divided by the largest deliverable heat
    ``c_p sum_i m_max_i max(T_supply_max - T_supply_min, 1 K)`` (so it is in [0, ~1] for any building). It needs
    inputs ``u = [T_supply, m_1..m_ny]`` (docs/contracts.md) and prices what the boiler actually pays for:
    hot water with no flow, or flow at the zone's temperature, costs nothing. It is the heat of a radiator that
    cools the water down to the zone's temperature, so it over-prices large flows, whose water returns warm.
  - ``"input"``: the paper's ``||u||^2`` with each input scaled to its actuator range, ``((u - u_min) / span)^2``,
    for actuators other than the hydronic layout.
* input rate, weight ``Q_du``: ``||(u_k - u_{k-1}) / span||^2`` within the trajectory;
* output bounds, weight ``Q_y``: ``relu(lower + margin - y)^2 + relu(y - upper + margin)^2`` in K^2, against the
  comfort band tightened by the back-off ``margin`` (capped at a third of the band's width);
* input bounds, weight ``Q_u``: ``relu(input_lower - u)^2 + relu(u - input_upper)^2``, scaled to the range.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from training.policy import PolicyInputs
from training.rollout import Rollout

__all__ = ["ENERGY_TERMS", "SPECIFIC_HEAT_WATER", "LossTerms", "dpc_loss", "energy_term", "heat_delivered",
           "tightened_bounds"]

SPECIFIC_HEAT_WATER = 4186.0
"""c_p of water, J/(kg K)."""


@dataclass(frozen=True)
class LossTerms:
    """The weighted total and its unweighted terms, each a scalar tensor (see the module docstring)."""

    total: Tensor
    energy: Tensor
    input_rate: Tensor
    output_violation: Tensor
    input_violation: Tensor
    per_sample: Tensor
    """(B,) the weighted total of each sample; its mean is ``total``."""

    def as_floats(self) -> dict[str, float]:
        """Every term as a Python float, keyed by field name."""
        return {name: float(getattr(self, name).detach()) for name in
                ("total", "energy", "input_rate", "output_violation", "input_violation")}


def heat_delivered(controls: Tensor, zone_temperatures: Tensor) -> Tensor:
    """Heat per zone, W, (B, N, ny) from ``controls`` (B, N, 1 + ny) = ``[T_supply degC, m_i kg/s]`` and
    ``zone_temperatures`` (B, N, ny) degC at the start of each step: ``m_i c_p (T_supply - y_i)^+``."""
    if controls.shape[-1] != zone_temperatures.shape[-1] + 1:
        raise ValueError(f"heat energy needs inputs [supply temperature, one mass flow per zone]: expected "
                         f"nu = ny + 1 = {zone_temperatures.shape[-1] + 1}, got nu = {controls.shape[-1]}; "
                         f"use energy='input' for other actuators")
    supply, flows = controls[..., :1], controls[..., 1:].clamp(min=0.0)
    return flows * SPECIFIC_HEAT_WATER * torch.relu(supply - zone_temperatures)


def _heat_energy(result: Rollout, inputs: PolicyInputs, input_min: Tensor, input_max: Tensor) -> Tensor:
    # zone temperature at the start of step k: the state's now, then the predictions; detached, so that the
    # energy term prices the policy's actions and never rewards warming the zones
    start = torch.cat([result.now[:, None], result.outputs[:, :-1]], dim=1).detach()
    heat = heat_delivered(result.controls, start).sum(dim=-1)
    supply_span = torch.clamp(input_max[0] - input_min[0], min=1.0)
    reference = SPECIFIC_HEAT_WATER * input_max[1:].clamp(min=1e-9).sum() * supply_span
    return heat / reference


def _input_energy(result: Rollout, inputs: PolicyInputs, input_min: Tensor, input_max: Tensor) -> Tensor:
    span = torch.clamp(input_max - input_min, min=1e-6)
    return (((result.controls - input_min) / span) ** 2).sum(dim=-1)


EnergyTerm = Callable[[Rollout, PolicyInputs, Tensor, Tensor], Tensor]
"""(rollout, inputs, input_min (nu,), input_max (nu,)) -> energy per step (B, N)."""

ENERGY_TERMS: dict[str, EnergyTerm] = {
    "heat": _heat_energy,
    "input": _input_energy,
}


def energy_term(name: str) -> EnergyTerm:
    """The energy term ``name`` (B, N) per step; ``ValueError`` listing ``ENERGY_TERMS`` if unknown."""
    if name not in ENERGY_TERMS:
        raise ValueError(f"energy term {name!r} is unknown; expected one of {sorted(ENERGY_TERMS)}")
    return ENERGY_TERMS[name]


def tightened_bounds(lower: Tensor, upper: Tensor, margin: float) -> tuple[Tensor, Tensor]:
    """``[lower + m, upper - m]`` with ``m = min(margin, (upper - lower) / 3)``, elementwise, degC."""
    m = torch.clamp((upper - lower) / 3.0, min=0.0).clamp(max=margin)
    return lower + m, upper - m


def dpc_loss(result: Rollout, inputs: PolicyInputs, *, input_min: np.ndarray | Tensor,
             input_max: np.ndarray | Tensor, energy: str = "heat", energy_weight: float = 1.0,
             rate_weight: float = 0.1, output_weight: float = 20.0, input_weight: float = 20.0,
             comfort_margin: float = 0.0) -> LossTerms:
    """The DPC loss of one rollout; ``input_min``/``input_max`` (nu,) are the physical actuator limits."""
    dtype = result.controls.dtype
    u_min = torch.as_tensor(input_min, dtype=dtype)
    u_max = torch.as_tensor(input_max, dtype=dtype)
    span = torch.clamp(u_max - u_min, min=1e-6)
    energy_per_step = energy_term(energy)(result, inputs, u_min, u_max)
    scaled = result.controls / span
    changes = scaled.diff(dim=1)  # (B, N - 1, nu); empty for N = 1
    lower, upper = tightened_bounds(inputs.output_lower, inputs.output_upper, comfort_margin)
    output_violation = (torch.relu(lower - result.outputs) ** 2 + torch.relu(result.outputs - upper) ** 2)
    input_violation = (torch.relu(inputs.input_lower - result.controls) / span) ** 2 + (
        torch.relu(result.controls - inputs.input_upper) / span) ** 2
    per_sample = {
        "energy": energy_per_step.mean(dim=1),
        "input_rate": (changes ** 2).sum(dim=(1, 2)) / max(changes.shape[1], 1),
        "output_violation": output_violation.sum(dim=-1).mean(dim=1),
        "input_violation": input_violation.sum(dim=-1).mean(dim=1),
    }
    terms = {
        "energy": energy_per_step.mean(),
        "input_rate": (changes ** 2).sum() / max(changes.shape[0] * changes.shape[1], 1),
        "output_violation": output_violation.sum(dim=-1).mean(),
        "input_violation": input_violation.sum(dim=-1).mean(),
    }

    def weighted(t: dict[str, Tensor]) -> Tensor:
        return (energy_weight * t["energy"] + rate_weight * t["input_rate"]
                + output_weight * t["output_violation"] + input_weight * t["input_violation"])

    # the total from the batch means (not the mean of per_sample, equal up to rounding), so that training on it
    # reproduces earlier runs bit for bit
    return LossTerms(total=weighted(terms), per_sample=weighted(per_sample), **terms)
