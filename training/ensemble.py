"""An ensemble of DPC policies: the mean of the members' input trajectories, exported as one graph.

Policies trained alike from different seeds differ in how they hedge against their own imprecision: on the
built-in house the closed-loop energy of single seeds spread by about +-15 kWh over a fortnight, and their
discomfort by 0.3-2 K h per zone. The mean of several trajectories smooths that out. Each member's trajectory lies
inside the requested input bounds, and so does their mean (a convex combination), so the ensemble keeps the
policy's guarantee.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from training.policy import DPCPolicy, PolicyInputs

__all__ = ["PolicyEnsemble", "members_of"]

_DIMENSIONS = ("state_size", "horizon", "ny", "nu", "nd")


def _of_first_member(name: str) -> property:
    """A read-only attribute that is the first member's ``name`` (a normalisation buffer)."""
    return property(lambda self: getattr(self.members[0], name), doc=f"The first member's ``{name}``.")


class PolicyEnsemble(nn.Module):
    """``U_f = mean_k pi_k(xi)`` over members of equal dimensions; (B, N, nu) in physical input units.

    Dimensions and normalisation constants (``output_center``, ``input_min``, ...) are those of the first member;
    the members may differ in width, activation and scaling.
    """

    output_center = _of_first_member("output_center")
    output_scale = _of_first_member("output_scale")
    disturbance_center = _of_first_member("disturbance_center")
    disturbance_scale = _of_first_member("disturbance_scale")
    input_min = _of_first_member("input_min")
    input_span = _of_first_member("input_span")
    state_center = _of_first_member("state_center")

    def __init__(self, members: Sequence[DPCPolicy]) -> None:
        super().__init__()
        if len(members) < 1:
            raise ValueError("PolicyEnsemble needs at least one member, got none")
        first = members[0]
        for index, member in enumerate(members[1:], start=1):
            for name in _DIMENSIONS:
                if getattr(member, name) != getattr(first, name):
                    raise ValueError(f"PolicyEnsemble member {index} has {name}={getattr(member, name)}, expected "
                                     f"{getattr(first, name)} as member 0")
        self.members = nn.ModuleList(members)
        self.state_size, self.horizon, self.ny, self.nu, self.nd = (getattr(first, name) for name in _DIMENSIONS)

    def forward(self, *tensors: Tensor) -> Tensor:
        """Controls (B, N, nu): the members' mean; arguments as :class:`~training.policy.PolicyInputs`."""
        return torch.stack([member(*tensors) for member in self.members]).mean(dim=0)

    def act(self, inputs: PolicyInputs) -> Tensor:
        """``forward`` on a :class:`PolicyInputs`: controls (B, N, nu)."""
        return self(*inputs.as_tuple())

    def parameter_count(self) -> int:
        """Number of trainable parameters over all members."""
        return sum(p.numel() for p in self.parameters())


def members_of(policy: DPCPolicy | PolicyEnsemble) -> list[DPCPolicy]:
    """The policies whose mean ``policy`` is: its members, or the policy itself."""
    return list(policy.members) if isinstance(policy, PolicyEnsemble) else [policy]  # type: ignore[arg-type]
