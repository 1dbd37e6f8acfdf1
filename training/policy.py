"""The explicit DPC control law: an MLP from the physical feature tensors to a whole input trajectory.

Features ``xi = [Y_p, Ymin_f, Ymax_f, Umin_f, Umax_f, D_f]`` arrive in physical units as the six tensors of
:class:`PolicyInputs` (six of the ONNX graph inputs of ``service/model_contract.py``, same names, in contract
order; this policy reads neither ``past_inputs`` nor ``past_disturbances``, which the export adds as graph
inputs). The module normalises them itself and maps its output through a sigmoid between the requested input
bounds, so the trajectory it returns is in physical input units and inside ``[input_lower, input_upper]`` by
construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from service.model_contract import INPUT_TENSORS

__all__ = ["ACTIVATIONS", "FEATURE_TENSORS", "DPCPolicy", "FeatureScaling", "PolicyInputs"]

FEATURE_TENSORS: tuple[str, ...] = tuple(name for name in INPUT_TENSORS
                                         if name not in ("past_inputs", "past_disturbances"))
"""The contract's graph inputs this policy reads, in contract order: the fields of :class:`PolicyInputs`."""

ACTIVATIONS: dict[str, type[nn.Module]] = {"gelu": nn.GELU, "relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


@dataclass(frozen=True)
class PolicyInputs:
    """The policy's features as named tensors, physical units, shapes (batch, time, dim).

    Field names and order are those of :data:`FEATURE_TENSORS`.
    """

    past_outputs: Tensor
    """(B, P, ny) measured zone temperatures, degC, oldest first, last = now."""
    output_lower: Tensor
    """(B, N, ny) lower comfort bounds for steps t+1..t+N, degC."""
    output_upper: Tensor
    """(B, N, ny) upper comfort bounds for steps t+1..t+N, degC."""
    input_lower: Tensor
    """(B, N, nu) lower input bounds for steps t..t+N-1, input units."""
    input_upper: Tensor
    """(B, N, nu) upper input bounds for steps t..t+N-1, input units."""
    disturbance_forecast: Tensor
    """(B, N, nd) forecast of the measured disturbances for steps t..t+N-1, their units."""

    def as_tuple(self) -> tuple[Tensor, ...]:
        """The six tensors in contract order (:data:`FEATURE_TENSORS`)."""
        return tuple(getattr(self, name) for name in FEATURE_TENSORS)

    @property
    def batch_size(self) -> int:
        return int(self.past_outputs.shape[0])

    def select(self, index: Tensor | slice) -> PolicyInputs:
        """The samples ``index`` of the batch (a slice or a 1-D index tensor)."""
        return PolicyInputs(*(tensor[index] for tensor in self.as_tuple()))

    def to(self, dtype: torch.dtype) -> PolicyInputs:
        """The same features as ``dtype`` tensors."""
        return PolicyInputs(*(tensor.to(dtype) for tensor in self.as_tuple()))


@dataclass(frozen=True)
class FeatureScaling:
    """Affine normalisation constants, physical units; the policy computes ``(value - center) / scale``.

    Comfort bounds share the outputs' constants (they are zone temperatures too); input bounds are scaled to the
    actuator range ``[input_min, input_max]``.
    """

    output_center: np.ndarray
    """(ny,) degC, e.g. the training split's mean zone temperature."""
    output_scale: np.ndarray
    """(ny,) K, > 0, e.g. the training split's standard deviation."""
    disturbance_center: np.ndarray
    """(nd,) disturbance units."""
    disturbance_scale: np.ndarray
    """(nd,) disturbance units, > 0."""
    input_min: np.ndarray
    """(nu,) physical actuator lower limits."""
    input_max: np.ndarray
    """(nu,) physical actuator upper limits, >= input_min."""

    def __post_init__(self) -> None:
        for name in ("output_scale", "disturbance_scale"):
            value = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise ValueError(f"FeatureScaling.{name} must be finite and > 0, got {value.tolist()}")
        if np.shape(self.output_center) != np.shape(self.output_scale):
            raise ValueError(f"FeatureScaling.output_center has shape {np.shape(self.output_center)}, expected "
                             f"the shape of output_scale {np.shape(self.output_scale)}")
        if np.shape(self.disturbance_center) != np.shape(self.disturbance_scale):
            raise ValueError(f"FeatureScaling.disturbance_center has shape {np.shape(self.disturbance_center)}, "
                             f"expected the shape of disturbance_scale {np.shape(self.disturbance_scale)}")
        if np.shape(self.input_min) != np.shape(self.input_max) or np.any(
                np.asarray(self.input_min) > np.asarray(self.input_max)):
            raise ValueError(f"FeatureScaling.input_min must have the shape of input_max and be <= it, got "
                             f"{np.asarray(self.input_min).tolist()} and {np.asarray(self.input_max).tolist()}")

    @classmethod
    def from_data(cls, y: np.ndarray, d: np.ndarray, *, input_min: np.ndarray, input_max: np.ndarray,
                  min_scale: float = 1e-3) -> FeatureScaling:
        """Mean and standard deviation of outputs ``y`` (T, ny) and disturbances ``d`` (T, nd); scales are
        floored at ``min_scale`` so that a constant column does not divide by zero."""
        y, d = np.asarray(y, dtype=float), np.asarray(d, dtype=float)
        return cls(output_center=y.mean(axis=0), output_scale=np.maximum(y.std(axis=0), min_scale),
                   disturbance_center=d.mean(axis=0), disturbance_scale=np.maximum(d.std(axis=0), min_scale),
                   input_min=np.asarray(input_min, dtype=float), input_max=np.asarray(input_max, dtype=float))


def _buffer(values: np.ndarray) -> Tensor:
    return torch.as_tensor(np.asarray(values, dtype=np.float32))


class DPCPolicy(nn.Module):
    """``U_f = pi(xi)``: MLP on the normalised features, output ``(B, N, nu)`` in physical input units.

    ``u = input_lower + s(z) * (input_upper - input_lower)`` with ``z`` the network output and
    ``s(z) = clip((1 + 2 e) sigmoid(z) - e, 0, 1)``, ``e = output_stretch``, so every input lies between the
    requested bounds (when ``input_lower <= input_upper``). With ``e = 0`` this is the plain sigmoid, which reaches
    a bound only as ``z -> +-inf``: a valve is never quite shut. With ``e > 0`` both bounds are reached at a
    finite ``z`` (``|z| >= log((1 + e) / e)``).
    """

    def __init__(self, *, past_window: int, horizon: int, ny: int, nu: int, nd: int, scaling: FeatureScaling,
                 hidden: Sequence[int] = (100, 100, 100, 100), activation: str = "gelu",
                 output_stretch: float = 0.0) -> None:
        super().__init__()
        for name, value in (("past_window", past_window), ("horizon", horizon), ("ny", ny), ("nu", nu), ("nd", nd)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"DPCPolicy {name} must be an integer >= 1, got {value!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"DPCPolicy activation {activation!r} is unknown; expected one of {sorted(ACTIVATIONS)}")
        if not 0.0 <= output_stretch <= 0.5:
            raise ValueError(f"DPCPolicy output_stretch must be in [0, 0.5], got {output_stretch!r}")
        expected = {"output_center": ny, "disturbance_center": nd, "input_min": nu}
        for name, size in expected.items():
            if np.shape(getattr(scaling, name)) != (size,):
                raise ValueError(f"FeatureScaling.{name} has shape {np.shape(getattr(scaling, name))}, expected "
                                 f"({size},)")
        self.past_window, self.horizon, self.ny, self.nu, self.nd = past_window, horizon, ny, nu, nd
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        self.output_stretch = float(output_stretch)
        span = np.maximum(np.asarray(scaling.input_max) - np.asarray(scaling.input_min), 1e-6)
        self.register_buffer("output_center", _buffer(scaling.output_center))
        self.register_buffer("output_scale", _buffer(scaling.output_scale))
        self.register_buffer("disturbance_center", _buffer(scaling.disturbance_center))
        self.register_buffer("disturbance_scale", _buffer(scaling.disturbance_scale))
        self.register_buffer("input_min", _buffer(scaling.input_min))
        self.register_buffer("input_span", _buffer(span))
        n_features = past_window * ny + 2 * horizon * ny + 2 * horizon * nu + horizon * nd
        widths = (n_features, *self.hidden)
        layers: list[nn.Module] = []
        for width_in, width_out in zip(widths[:-1], widths[1:], strict=True):
            layers += [nn.Linear(width_in, width_out), ACTIVATIONS[activation]()]
        last = nn.Linear(widths[-1], horizon * nu)
        with torch.no_grad():  # start near the middle of the bounds with a small, smooth trajectory
            last.weight.mul_(0.1)
            last.bias.zero_()
        self.network = nn.Sequential(*layers, last)

    @property
    def n_features(self) -> int:
        return int(self.network[0].in_features)

    def parameter_count(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters())

    def check_inputs(self, inputs: PolicyInputs) -> None:
        """Raise ``ValueError`` naming the first tensor whose shape is not (B, P|N, dim) with a common B."""
        batch = inputs.batch_size
        expected = {
            "past_outputs": (batch, self.past_window, self.ny),
            "output_lower": (batch, self.horizon, self.ny),
            "output_upper": (batch, self.horizon, self.ny),
            "input_lower": (batch, self.horizon, self.nu),
            "input_upper": (batch, self.horizon, self.nu),
            "disturbance_forecast": (batch, self.horizon, self.nd),
        }
        for name, shape in expected.items():
            actual = tuple(getattr(inputs, name).shape)
            if actual != shape:
                raise ValueError(f"policy input {name!r} has shape {actual}, expected (batch, time, dim) = {shape}")

    def features(self, inputs: PolicyInputs) -> Tensor:
        """The normalised feature vector xi, (B, n_features).

        Temperatures are given relative to the current measurement ``y_t = past_outputs[:, -1]`` (what a feedback
        law needs: how far each zone is from its bounds and how it has been moving), plus ``y_t`` itself; all
        divided by the per-zone output scale. Input bounds are scaled to the actuator range, disturbances
        standardised.
        """
        now = inputs.past_outputs[:, -1:]

        def relative(t: Tensor) -> Tensor:
            return ((t - now) / self.output_scale).flatten(1)

        def input_bound(t: Tensor) -> Tensor:
            return ((t - self.input_min) / self.input_span - 0.5).flatten(1)

        level = ((now - self.output_center) / self.output_scale).flatten(1)
        disturbances = ((inputs.disturbance_forecast - self.disturbance_center) / self.disturbance_scale).flatten(1)
        return torch.cat([relative(inputs.past_outputs[:, :-1]), level, relative(inputs.output_lower),
                          relative(inputs.output_upper), input_bound(inputs.input_lower),
                          input_bound(inputs.input_upper), disturbances], dim=1)

    def forward(self, past_outputs: Tensor, output_lower: Tensor, output_upper: Tensor, input_lower: Tensor,
                input_upper: Tensor, disturbance_forecast: Tensor) -> Tensor:
        """Controls (B, N, nu), physical units, row 0 = the action to apply now; arguments as :class:`PolicyInputs`."""
        inputs = PolicyInputs(past_outputs, output_lower, output_upper, input_lower, input_upper,
                              disturbance_forecast)
        if not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()):
            self.check_inputs(inputs)
        return self.controls(self.network(self.features(inputs)), input_lower, input_upper)

    def controls(self, z: Tensor, input_lower: Tensor, input_upper: Tensor) -> Tensor:
        """The output map: network output ``z`` (B, N * nu) to controls (B, N, nu) between the input bounds."""
        return self.between(self.share(z), input_lower, input_upper)

    @staticmethod
    def between(share: Tensor, input_lower: Tensor, input_upper: Tensor) -> Tensor:
        """Controls (B, N, nu) at ``share`` (B, N, nu) in [0, 1] of the way from the lower to the upper bound, held
        inside the bounds (at share 1, ``lower + (upper - lower)`` can round one float32 step above ``upper``)."""
        controls = input_lower + share * (input_upper - input_lower)
        return torch.minimum(torch.maximum(controls, input_lower), input_upper)

    def share(self, z: Tensor) -> Tensor:
        """Where each control lies between its bounds, (B, N, nu) in [0, 1], for network output ``z`` (B, N * nu)."""
        share = torch.sigmoid(z.reshape(-1, self.horizon, self.nu))
        if self.output_stretch > 0.0:
            share = ((1.0 + 2.0 * self.output_stretch) * share - self.output_stretch).clamp(0.0, 1.0)
        return share

    def act(self, inputs: PolicyInputs) -> Tensor:
        """``forward`` on a :class:`PolicyInputs`: controls (B, N, nu)."""
        return self(*inputs.as_tuple())
