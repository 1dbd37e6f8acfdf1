"""The explicit DPC control law: an MLP from the state estimate and the physical feature tensors to a whole input
trajectory.

Features ``xi = [x_t, Ymin_f, Ymax_f, Umin_f, Umax_f, D_f]`` arrive as the six tensors of :class:`PolicyInputs`:
the identified model's latent state now (estimated by :class:`training.observer.StateObserver` from the past
window of the contract, ``service/model_contract.py``), then the bounds and forecast in physical units. The module
normalises them itself and maps its output through a sigmoid between the requested input bounds, so the
trajectory it returns is in physical input units and inside ``[input_lower, input_upper]`` by construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["ACTIVATIONS", "POLICY_TENSORS", "DPCPolicy", "FeatureScaling", "PolicyInputs"]

ACTIVATIONS: dict[str, type[nn.Module]] = {"gelu": nn.GELU, "relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}

POLICY_TENSORS: tuple[str, ...] = ("state", "output_lower", "output_upper", "input_lower", "input_upper",
                                   "disturbance_forecast")
"""The policy's arguments in order: the state, then the contract's bounds and forecast (same names)."""


@dataclass(frozen=True)
class PolicyInputs:
    """The policy's features as named tensors, shapes (batch, time, dim); order :data:`POLICY_TENSORS`."""

    state: Tensor
    """(B, nx) the identified model's latent state now (normalised latent units)."""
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
        """The six tensors in the order of :data:`POLICY_TENSORS`."""
        return tuple(getattr(self, name) for name in POLICY_TENSORS)

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])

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
    actuator range ``[input_min, input_max]``. The state's zone temperatures are ``output_map @ state +
    output_bias`` (the identified model's output map in degC).
    """

    state_center: np.ndarray
    """(nx,) e.g. the mean state of the observed training windows."""
    state_scale: np.ndarray
    """(nx,) > 0, e.g. their standard deviation."""
    output_map: np.ndarray
    """(ny, nx) degC per latent unit."""
    output_bias: np.ndarray
    """(ny,) degC."""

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
        for name in ("output_scale", "disturbance_scale", "state_scale"):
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
    def from_data(cls, y: np.ndarray, d: np.ndarray, states: np.ndarray, *, output_map: np.ndarray,
                  output_bias: np.ndarray, input_min: np.ndarray, input_max: np.ndarray,
                  min_scale: float = 1e-3) -> FeatureScaling:
        """Mean and standard deviation of outputs ``y`` (T, ny), disturbances ``d`` (T, nd) and observed states
        (T', nx); scales are floored at ``min_scale`` so that a constant column does not divide by zero."""
        y, d, states = (np.asarray(a, dtype=float) for a in (y, d, states))
        return cls(output_center=y.mean(axis=0), output_scale=np.maximum(y.std(axis=0), min_scale),
                   disturbance_center=d.mean(axis=0), disturbance_scale=np.maximum(d.std(axis=0), min_scale),
                   input_min=np.asarray(input_min, dtype=float), input_max=np.asarray(input_max, dtype=float),
                   state_center=states.mean(axis=0), state_scale=np.maximum(states.std(axis=0), min_scale),
                   output_map=np.asarray(output_map, dtype=float), output_bias=np.asarray(output_bias, dtype=float))


def _buffer(values: np.ndarray) -> Tensor:
    return torch.as_tensor(np.asarray(values, dtype=np.float32))


class DPCPolicy(nn.Module):
    """``U_f = pi(xi)``: MLP on the normalised features, output ``(B, N, nu)`` in physical input units.

    ``u = input_lower + sigmoid(z) * (input_upper - input_lower)`` with ``z`` the network output, so every input
    lies between the requested bounds (when ``input_lower <= input_upper``).
    """

    def __init__(self, *, state_size: int, horizon: int, ny: int, nu: int, nd: int, scaling: FeatureScaling,
                 hidden: Sequence[int] = (100, 100, 100, 100), activation: str = "gelu") -> None:
        super().__init__()
        for name, value in (("state_size", state_size), ("horizon", horizon), ("ny", ny), ("nu", nu), ("nd", nd)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"DPCPolicy {name} must be an integer >= 1, got {value!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"DPCPolicy activation {activation!r} is unknown; expected one of {sorted(ACTIVATIONS)}")
        expected = {"output_center": (ny,), "output_scale": (ny,), "disturbance_center": (nd,),
                    "disturbance_scale": (nd,), "input_min": (nu,), "input_max": (nu,), "state_center": (state_size,),
                    "state_scale": (state_size,), "output_map": (ny, state_size), "output_bias": (ny,)}
        for name, shape in expected.items():
            if np.shape(getattr(scaling, name)) != shape:
                raise ValueError(f"FeatureScaling.{name} has shape {np.shape(getattr(scaling, name))}, expected "
                                 f"{shape}")
        self.state_size, self.horizon, self.ny, self.nu, self.nd = state_size, horizon, ny, nu, nd
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        span = np.maximum(np.asarray(scaling.input_max) - np.asarray(scaling.input_min), 1e-6)
        for name in ("output_center", "output_scale", "disturbance_center", "disturbance_scale", "input_min",
                     "state_center", "state_scale", "output_map", "output_bias"):
            self.register_buffer(name, _buffer(getattr(scaling, name)))
        self.register_buffer("input_span", _buffer(span))
        n_features = state_size + ny + 2 * horizon * ny + 2 * horizon * nu + horizon * nd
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
        """Raise ``ValueError`` naming the first tensor whose shape is not (B, [N,] dim) with a common B."""
        batch = inputs.batch_size
        expected = {
            "state": (batch, self.state_size),
            "output_lower": (batch, self.horizon, self.ny),
            "output_upper": (batch, self.horizon, self.ny),
            "input_lower": (batch, self.horizon, self.nu),
            "input_upper": (batch, self.horizon, self.nu),
            "disturbance_forecast": (batch, self.horizon, self.nd),
        }
        for name, shape in expected.items():
            actual = tuple(getattr(inputs, name).shape)
            if actual != shape:
                raise ValueError(f"policy input {name!r} has shape {actual}, expected {shape}")

    def outputs_of(self, state: Tensor) -> Tensor:
        """The zone temperatures (B, ny) degC a state (B, nx) stands for (the model's output map)."""
        return state @ self.output_map.T + self.output_bias

    def features(self, inputs: PolicyInputs) -> Tensor:
        """The normalised feature vector xi, (B, n_features).

        The state, standardised; the zone temperatures it stands for, ``y_t``, standardised; the comfort bounds
        relative to ``y_t`` (how far each zone is from its band), divided by the per-zone output scale. Input bounds
        are scaled to the actuator range, disturbances standardised.
        """
        now = self.outputs_of(inputs.state)[:, None, :]

        def relative(t: Tensor) -> Tensor:
            return ((t - now) / self.output_scale).flatten(1)

        def input_bound(t: Tensor) -> Tensor:
            return ((t - self.input_min) / self.input_span - 0.5).flatten(1)

        state = (inputs.state - self.state_center) / self.state_scale
        level = ((now - self.output_center) / self.output_scale).flatten(1)
        disturbances = ((inputs.disturbance_forecast - self.disturbance_center) / self.disturbance_scale).flatten(1)
        return torch.cat([state, level, relative(inputs.output_lower), relative(inputs.output_upper),
                          input_bound(inputs.input_lower), input_bound(inputs.input_upper), disturbances], dim=1)

    def forward(self, state: Tensor, output_lower: Tensor, output_upper: Tensor, input_lower: Tensor,
                input_upper: Tensor, disturbance_forecast: Tensor) -> Tensor:
        """Controls (B, N, nu), physical units, row 0 = the action to apply now; arguments as :class:`PolicyInputs`."""
        inputs = PolicyInputs(state, output_lower, output_upper, input_lower, input_upper, disturbance_forecast)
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
        return torch.sigmoid(z.reshape(-1, self.horizon, self.nu))

    def act(self, inputs: PolicyInputs) -> Tensor:
        """``forward`` on a :class:`PolicyInputs`: controls (B, N, nu)."""
        return self(*inputs.as_tuple())
