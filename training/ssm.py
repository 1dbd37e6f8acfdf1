"""The physics-constrained neural state-space model (Hammerstein structure of Drgona et al.).

    x_{t+1} = A x_t + B_w w_t + f_u(u_t) + f_d(d_t)   A stable by construction: every eigenvalue in the band
    w_{t+1} = w_t                                     integrating disturbance (ny): the heat the model misses
    y_t     = C x_t + c                               linear output map
    [x_t, w_t] = observer over the past P steps       the model's own dynamics run over the applied inputs and
                                                      measured disturbances of the window, corrected by its
                                                      outputs (gain L)

The state the model works in is [x, w] (``nx = latent_size + ny``): w is the offset-free part, a constant heat
input per output direction that the observer estimates from how the measured outputs depart from the model's
prediction under the inputs actually applied, and that a prediction holds constant (Pannocchia and Rawlings'
disturbance model for offset-free MPC). Identification learns B_w and L with the rest.

The observer is a Luenberger filter, from the steady state of the window's mean drive P steps back (w = 0):
``s_{j+1} = s'_{j+1} + L (z_{j+1} - C x'_{j+1} - c)`` with the prediction ``s'_{j+1}`` of the state s = [x, w]
one step on under u_j and d_j, and z the normalised measured outputs. The outputs alone cannot reveal how warm
the walls and slabs are; the inputs and disturbances of the window can, through the model. The filter is linear
in the drives and outputs, so :meth:`NeuralSSM.observer_kernels` folds it into two kernels over the window (one
matrix product at serving time).

f_u and f_d are centred (f_u zero with the heating off, at the actuator lower limits; f_d zero at the mean
training disturbance). This loses nothing: a constant drive b
is the same model as a shifted latent state and output bias c, since (I - A) is invertible. It keeps the initial
model from drifting through the slow modes of A (a gain of up to 1 / (1 - lambda_max) on any offset).

All public methods take and return physical units (degC, input and disturbance units); normalisation statistics
are buffers of the module, so they are saved with the weights. Shapes are (batch, time, dim).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from training.config import SysidConfig

__all__ = ["InputMap", "NeuralSSM", "ObserverKernels", "Rollout", "mlp", "window_sum"]


def mlp(n_in: int, hidden: tuple[int, ...], n_out: int, *, out_scale: float = 1.0) -> nn.Sequential:
    """A GELU multilayer perceptron ``n_in -> hidden... -> n_out`` (linear if ``hidden`` is empty).

    The last layer's initial weights are multiplied by ``out_scale`` (small values start near zero contribution).
    """
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, h), nn.GELU()]
        width = h
    last = nn.Linear(width, n_out)
    with torch.no_grad():
        last.weight.mul_(out_scale)
        last.bias.zero_()
    layers.append(last)
    return nn.Sequential(*layers)


def _spread_logits(nx: int, lambda_min: float, lambda_max: float) -> Tensor:
    """Logits whose sigmoid puts nx values geometrically spread in time constant over the upper half of the band.

    From the band's midpoint up to 0.1 % below lambda_max: fast (air) to slow (thermal mass) modes from the start,
    so Adam need not push saturated logits for hundreds of steps to reach the slow modes.
    """
    lo = lambda_min + 0.5 * (lambda_max - lambda_min)
    hi = lambda_max - 1e-3 * (lambda_max - lambda_min)
    tau = torch.logspace(np.log10(-1.0 / np.log(lo)), np.log10(-1.0 / np.log(hi)), nx, dtype=torch.float64)
    frac = (torch.exp(-1.0 / tau) - lambda_min) / (lambda_max - lambda_min)
    return torch.log(frac / (1 - frac)).float()


class InputMap(nn.Module):
    """f_u on the input features: a linear path plus an MLP (``hidden`` non-empty).

    The linear path learns the dominant, heat-like part fast; the MLP adds the saturation of radiators and valves.
    """

    def __init__(self, n_features: int, hidden: tuple[int, ...], nx: int) -> None:
        super().__init__()
        self.linear = nn.Linear(n_features, nx, bias=False)
        with torch.no_grad():
            self.linear.weight.mul_(0.05)
        self.mlp = mlp(n_features, hidden, nx, out_scale=0.01) if hidden else None

    def forward(self, features: Tensor) -> Tensor:
        """(..., n_features) -> (..., nx)."""
        out = self.linear(features)
        return out if self.mlp is None else out + self.mlp(features)


class _SpectralA(nn.Module):
    """A = Q diag(s) Q^T, Q = exp(W - W^T) orthogonal, s = lambda_min + (lambda_max - lambda_min) sigmoid(p).

    Symmetric with every eigenvalue (= s) in the band. Building envelopes (RC networks) have real eigenvalues and
    are similar to a symmetric matrix, so this loses no generality for them: the similarity goes into B and C.
    """

    def __init__(self, nx: int, lambda_min: float, lambda_max: float) -> None:
        super().__init__()
        self.lambda_min, self.lambda_max = lambda_min, lambda_max
        self.skew = nn.Parameter(0.01 * torch.randn(nx, nx))
        self.logit = nn.Parameter(_spread_logits(nx, lambda_min, lambda_max))

    def forward(self) -> Tensor:
        # Q in float64: in float32 matrix_exp loses orthogonality for large skew entries and |eig| left the band
        q = torch.linalg.matrix_exp((self.skew - self.skew.T).double())
        s = self.lambda_min + (self.lambda_max - self.lambda_min) * torch.sigmoid(self.logit.double())
        return ((q * s) @ q.T).to(self.skew.dtype)


def window_sum(kernel: Tensor, window: Tensor) -> Tensor:
    """``sum_j kernel[j] @ window[:, j]``: kernel (P, nx, n), window (B, P, n) -> (B, nx), as one matrix product
    (ONNX: a MatMul rather than an Einsum)."""
    return window.reshape(window.shape[0], -1) @ kernel.permute(0, 2, 1).reshape(-1, kernel.shape[1])


class ObserverKernels(NamedTuple):
    """The observer folded over its window (:meth:`NeuralSSM.observer_kernels`), normalised latent units."""

    drive: Tensor
    """(P, nx, latent_size) weight of each step's drive f_u(u_j) + f_d(d_j)."""
    output: Tensor
    """(P, nx, ny) weight of each step's normalised measured output."""
    offset: Tensor
    """(nx,) constant term (the output bias c)."""


class Rollout(NamedTuple):
    """Internals of one multi-step rollout (normalised latent units), used by the training penalties."""

    y: Tensor
    """(B, N, ny) predicted outputs at t+1..t+N, degC."""
    y_now: Tensor
    """(B, ny) output of the state x_t the rollout starts from, degC (observed: should match the last past output)."""
    x: Tensor
    """(B, N + 1, nx) states [x, w]_t..[x, w]_{t+N}."""
    input_part: Tensor
    """(B, N, latent_size) f_u(u_k)."""
    disturbance_part: Tensor
    """(B, N, latent_size) f_d(d_k)."""


class NeuralSSM(nn.Module):
    """Neural state-space model ``x+ = A x + f_u(u) + f_d(d)``, ``y = C x + c``, ``x_t`` filtered from the past window.

    Build with the dimensions and a :class:`SysidConfig`, then set the normalisation statistics from the training
    split with :meth:`set_normalization` (they default to zero mean, unit scale).
    """

    def __init__(self, *, ny: int, nu: int, nd: int, config: SysidConfig) -> None:
        super().__init__()
        for name, value in (("ny", ny), ("nu", nu), ("nd", nd)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"NeuralSSM {name} must be an integer >= 1, got {value!r}")
        self.ny, self.nu, self.nd = ny, nu, nd
        self.latent_size, self.past_window, self.horizon = config.latent_size, config.past_window, config.horizon
        self.nx = config.latent_size + ny
        """Size of the state [x, w]: the latent state and the integrating disturbance."""
        self.lambda_min, self.lambda_max = config.lambda_min, config.lambda_max
        nx = self.latent_size
        self.observer_gain = nn.Parameter(torch.zeros(self.nx, ny))
        self.disturbance_gain = nn.Parameter(0.05 * torch.randn(nx, ny))
        """B_w (latent_size, ny): how the integrating disturbance drives the latent state."""
        self.transition = _SpectralA(nx, config.lambda_min, config.lambda_max)
        # products need a supply temperature and at least one flow; without them f_u sees the scaled inputs
        self.input_products = config.input_products and nu >= 2
        # log k of the radiator flow law per flow input, k = UA / (m_max c_p) ~ 0.5 for a radiator sized 70/50/20
        self.log_radiator_k = nn.Parameter(torch.full((nu - 1,), float(np.log(0.5)))) if self.input_products else None
        self.input_map = InputMap(nu - 1 if self.input_products else nu, config.input_hidden, nx)
        self.output_map = nn.Linear(nx, ny)
        self.disturbance_map = mlp(nd, config.disturbance_hidden, nx, out_scale=0.1)
        for name, size in (("y", ny), ("u", nu), ("d", nd)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_scale", torch.ones(size))

    def set_normalization(self, *, y_mean: np.ndarray, y_scale: np.ndarray, u_mean: np.ndarray,
                          u_scale: np.ndarray, d_mean: np.ndarray, d_scale: np.ndarray) -> None:
        """Store the normalisation statistics (physical = normalised * scale + mean); scales must be > 0."""
        values = {"y_mean": y_mean, "y_scale": y_scale, "u_mean": u_mean, "u_scale": u_scale,
                  "d_mean": d_mean, "d_scale": d_scale}
        for name, value in values.items():
            buffer = getattr(self, name)
            array = np.asarray(value, dtype=float)
            if array.shape != tuple(buffer.shape):
                raise ValueError(f"normalisation {name} must have shape {tuple(buffer.shape)}, got {array.shape}")
            if name.endswith("scale") and not np.all(array > 0):
                raise ValueError(f"normalisation {name} must be > 0, got {array.tolist()}")
            buffer.copy_(torch.as_tensor(array, dtype=buffer.dtype))

    def transition_matrix(self) -> Tensor:
        """A (latent_size, latent_size), with every eigenvalue in the band: the dynamics of the latent state (the
        integrating disturbance only adds B_w w)."""
        return self.transition()

    def state_transition(self) -> Tensor:
        """The dynamics (nx, nx) of the state [x, w]: ``[[A, B_w], [0, I]]``."""
        a = self.transition_matrix()
        bottom = torch.cat([a.new_zeros(self.ny, self.latent_size), torch.eye(self.ny, dtype=a.dtype)], dim=1)
        return torch.cat([torch.cat([a, self.disturbance_gain], dim=1), bottom], dim=0)

    def output_matrix(self) -> Tensor:
        """The output map of the state [x, w]: ``[C, 0]`` (ny, nx), normalised units."""
        c = self.output_map.weight
        return torch.cat([c, c.new_zeros(self.ny, self.ny)], dim=1)

    def observer_kernels(self) -> ObserverKernels:
        """The observer folded over its window: ``x_t = sum_j drive[j] g_j + output[j] z_j + offset``.

        With the state's dynamics A_s and output map C_s (:meth:`state_transition`, :meth:`output_matrix`),
        F = (I - L C_s) A_s, G = (I - L C_s) E (E (nx, latent_size) puts a drive into the latent part), S = E (I -
        A)^-1 and the window's drives g_j = f_u(u_j) + f_d(d_j) and normalised outputs z_j (j = 0..P-1, oldest
        first): ``drive[j] = F^P S / P + F^(P-1-j) G``, ``output[j] = F^(P-1-j) L`` and ``offset = -sum_j output[j]
        c``. Differentiable; a frozen model computes them once.
        """
        p = self.past_window
        a = self.transition_matrix()
        c0 = self.output_map.bias
        eye = torch.eye(self.nx, dtype=a.dtype)
        into_latent = eye[:, :self.latent_size]
        g = (eye - self.observer_gain @ self.output_matrix())
        f = g @ self.state_transition()
        powers = [eye]
        for _ in range(p):
            powers.append(f @ powers[-1])
        backwards = torch.stack(powers[:p][::-1])  # (P, nx, nx): F^(P-1-j)
        steady = into_latent @ torch.linalg.inv(torch.eye(self.latent_size, dtype=a.dtype) - a)
        output = backwards @ self.observer_gain
        return ObserverKernels(drive=powers[p] @ steady / p + backwards @ (g @ into_latent), output=output,
                               offset=-(output @ c0).sum(0))

    def observe(self, y_past: Tensor, u_past: Tensor, d_past: Tensor, *,
                kernels: ObserverKernels | None = None) -> Tensor:
        """Latent state now from the past window -> x_t (B, nx).

        y_past (B, P, ny) degC, the measured outputs at t-P+1..t; u_past (B, P, nu) and d_past (B, P, nd) the
        inputs applied and the disturbances measured over the P steps before each of those measurements (rows
        t-P..t-1); oldest first. ``kernels`` defaults to :meth:`observer_kernels` (pass them to reuse).
        """
        self._check(y_past, "y_past", (self.past_window, self.ny))
        self._check(u_past, "u_past", (self.past_window, self.nu))
        self._check(d_past, "d_past", (self.past_window, self.nd))
        return self.filter_window(y_past, u_past, d_past, self.observer_kernels() if kernels is None else kernels)

    def filter_window(self, y_past: Tensor, u_past: Tensor, d_past: Tensor, kernels: ObserverKernels) -> Tensor:
        """:meth:`observe` without its shape checks (the exported graph's observer calls it): the state (B, nx)."""
        drive = self.input_contribution(u_past) + self.disturbance_contribution(d_past)
        z = (y_past - self.y_mean) / self.y_scale
        return window_sum(kernels.drive, drive) + window_sum(kernels.output, z) + kernels.offset

    def step(self, x: Tensor, u: Tensor, d: Tensor) -> Tensor:
        """One step: the state [x_t, w_t] (B, nx), u_t (B, nu), d_t (B, nd) in physical units -> (B, nx)."""
        return self._advance(x, self.input_contribution(u) + self.disturbance_contribution(d),
                             self.transition_matrix().T)

    def _advance(self, state: Tensor, drive: Tensor, a_t: Tensor) -> Tensor:
        """[x, w] (B, nx) one step on under the drive (B, latent_size), with A^T given."""
        x, w = state[:, :self.latent_size], state[:, self.latent_size:]
        return torch.cat([x @ a_t + w @ self.disturbance_gain.T + drive, w], dim=1)

    def output(self, x: Tensor) -> Tensor:
        """Outputs of states: [x, w] (..., nx) -> y (..., ny) degC (w is not measured directly)."""
        return self.output_map(x[..., :self.latent_size]) * self.y_scale + self.y_mean

    def input_features(self, u: Tensor) -> Tensor:
        """phi(u): u (..., nu) -> (..., nu - 1): the radiator products s_0+ * e_j(s_j+) for j >= 1 (see
        ``SysidConfig.input_products``), s = (u - u_mean) / u_scale; without ``input_products``, s itself (..., nu).

        ``fit_normalization`` sets u_mean/u_scale to the actuator range, so s is in [0, 1] and the products (supply
        temperature x flow, i.e. heat) are non-decreasing in both inputs on the actuator box.
        """
        s = (u - self.u_mean) / self.u_scale
        if not self.input_products:
            return s
        positive = torch.relu(s)  # below the actuator minimum a product would turn decreasing
        flows = positive[..., 1:]
        # e(s) = s (1 - exp(-k / s)) / (1 - exp(-k)), e(0) = 0, e(1) = 1, concave
        k = self.radiator_constants()
        safe = flows.clamp(min=1e-6)
        # 1 - exp rather than -expm1, which ONNX lacks (k / s >= 0.01: no cancellation to speak of)
        flows = torch.where(flows > 1e-6, safe * (1.0 - torch.exp(-k / safe)), flows) / (1.0 - torch.exp(-k))
        return positive[..., :1] * flows

    def radiator_constants(self) -> Tensor | None:
        """k (nu - 1,) of each zone's radiator flow law, k = UA / (m_max c_p), learnt with ``input_products``
        (clamped to 0.01..20; radiators are ~0.1..3), else None."""
        if self.log_radiator_k is None:
            return None
        return self.log_radiator_k.clamp(min=-4.6, max=3.0).exp()

    def input_contribution(self, u: Tensor) -> Tensor:
        """f_u(u): u (..., nu) in input units -> (..., latent_size); zero at u = u_mean (heating off, see
        fit_normalization)."""
        return self.input_map(self.input_features(u)) - self.input_map(self.input_features(self.u_mean))

    def disturbance_contribution(self, d: Tensor) -> Tensor:
        """f_d(d): d (..., nd) in disturbance units -> (..., latent_size); zero at the mean training disturbance
        ``d_mean``."""
        return (self.disturbance_map((d - self.d_mean) / self.d_scale)
                - self.disturbance_map(self.d_mean.new_zeros(self.nd)))

    def rollout(self, y_past: Tensor, u_past: Tensor, d_past: Tensor, u: Tensor, d: Tensor) -> Rollout:
        """Observe (see :meth:`observe`), then simulate N steps with u (B, N, nu), d (B, N, nd): a :class:`Rollout`."""
        return self.simulate(self.observe(y_past, u_past, d_past), u, d)

    def simulate(self, x: Tensor, u: Tensor, d: Tensor) -> Rollout:
        """Simulate N steps from the state [x, w] (B, nx) with u (B, N, nu), d (B, N, nd): a :class:`Rollout`."""
        horizon = u.shape[1]
        self._check(u, "u", (horizon, self.nu))
        self._check(d, "d", (horizon, self.nd))
        a_t = self.transition_matrix().T
        input_part = self.input_contribution(u)
        disturbance_part = self.disturbance_contribution(d)
        drive = input_part + disturbance_part
        states = [x]
        for k in range(horizon):
            x = self._advance(x, drive[:, k], a_t)
            states.append(x)
        xs = torch.stack(states, dim=1)
        return Rollout(y=self.output(xs[:, 1:]), y_now=self.output(xs[:, 0]), x=xs, input_part=input_part,
                       disturbance_part=disturbance_part)

    def forward(self, y_past: Tensor, u_past: Tensor, d_past: Tensor, u: Tensor, d: Tensor) -> Tensor:
        """Predictions: the past window as in :meth:`observe`, u (B, N, nu), d (B, N, nd) -> y (B, N, ny) degC.

        ``y[:, k]`` is the output at step t+k+1, after applying ``u[:, k]`` and ``d[:, k]`` (any N >= 1).
        """
        return self.rollout(y_past, u_past, d_past, u, d).y

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of A, complex (latent_size,), computed in float64."""
        with torch.no_grad():
            return torch.linalg.eigvals(self.transition_matrix().double()).numpy()

    def spectral_radius(self) -> float:
        """max |eig(A)|."""
        return float(np.abs(self.eigenvalues()).max())

    def parameter_count(self) -> int:
        """Number of trainable scalars (all parameters, whether currently frozen or not)."""
        return sum(p.numel() for p in self.parameters())

    def _check(self, tensor: Tensor, name: str, tail: tuple[int, int]) -> None:
        if tensor.dim() != 3 or tuple(tensor.shape[1:]) != tail:
            raise ValueError(f"NeuralSSM {name} must have shape (B, {tail[0]}, {tail[1]}), got {tuple(tensor.shape)}")
