"""The served law's last stage: a fixed number of Adam steps on the DPC loss through the identified model, started
from the caller's previous answer or from the policy's trajectory, with the gradient written out so that the ONNX
graph holds it.

The policy is an amortised solution: trained on the DPC loss on average over sampled situations, it lands well
above the loss that the same model allows in the situation at hand (docs/experiments.md, "Learning to coast").
The identified model is linear in its state, in the disturbances and in the input features ``phi(u)`` (the
radiator products; ``SysidConfig.input_hidden = ()`` and ``disturbance_hidden = ()``), so its N predicted
outputs are an affine map of the state, the forecast and ``phi``::

    y = F_x x + F_d vec(d) + f_0 + T vec(phi(u) - phi(u_off))        y: (N, ny), T: (N ny, N nq)

with ``u_off`` the heating-off input (the actuator lower limits). The loss of ``training.losses.dpc_loss`` and its
gradient with respect to the logits ``z`` of ``u = lower + sigmoid(z) (upper - lower)`` are then a few matrix
products per step, which :class:`TrajectoryRefinement` unrolls ``iterations`` times (Adam, its step falling
linearly to zero so that the answer settles instead of bouncing about the optimum). Every request gets the same
fixed work: no convergence test, no state kept between requests.

The start is the warm start of real-time MPC: the answer to the caller's previous call, advanced one step, when the
request carries it, refined with small steps (``warm_step``) that follow the optimum as it moves from one call to
the next. The policy's trajectory is refined beside it, with larger steps (``step``), in the same batch, and the
answer is whichever of the two ends with the lower loss: a stale or wrong start costs nothing but that second
refinement, which runs alongside the first for up to about 12 % more time on one request (the graph's time is
then mostly its number of nodes), 1.8 x on 64 at once. Without a start only the policy's trajectory is refined,
and a request without a previous answer is refined ``cold_passes`` times, each time from the last answer
(:class:`RefinedPolicy`; the service does the same).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import Tensor, nn

from training.config import PolicyConfig
from training.losses import SPECIFIC_HEAT_WATER
from training.policy import PolicyInputs
from training.ssm import NeuralSSM

__all__ = ["RefinedPolicy", "RefinementError", "TrajectoryRefinement", "affine_prediction"]

_BETA1, _BETA2, _EPSILON = 0.9, 0.999, 1e-8
"""Adam's constants (torch.optim.Adam's defaults)."""
_SHARE_FLOOR = 1e-3
"""The policy's trajectory enters the logits at shares clamped to [floor, 1 - floor] of its bounds."""


class RefinementError(ValueError):
    """The model cannot be refined through: its input or disturbance map is not linear."""


def affine_prediction(model: NeuralSSM, *, horizon: int) -> dict[str, Tensor]:
    """The model's N-step prediction as affine maps, float64: ``state`` (N ny, nx), ``disturbance``
    (N ny, N nd), ``offset`` (N ny,) with the heating off, and ``features`` (N ny, N nq): the outputs' response
    to ``phi(u_k) - phi(u_off)`` (row ``k ny + i`` is y_{t+k+1, i}, column ``j nq + q`` is phi_q at step t+j).

    Raises :class:`RefinementError` if the model's input or disturbance map is not linear (an MLP residual)."""
    nonlinear = [name for name, linear in (("input_hidden", model.input_map.mlp is None),
                                           ("disturbance_hidden", len(model.disturbance_map) == 1)) if not linear]
    if nonlinear:
        raise RefinementError(f"the trajectory refinement needs a model linear in its inputs and disturbances: "
                              f"the model has an MLP residual (SysidConfig {', '.join(nonlinear)} non-empty), "
                              f"expected ()")
    m = copy.deepcopy(model).double().eval()
    nx, nd, ny = m.nx, m.nd, m.ny
    with torch.no_grad():
        off = m.u_mean.expand(1, horizon, m.nu)
        mean_d = m.d_mean.expand(1, horizon, nd)
        base = m.simulate(torch.zeros(1, nx, dtype=torch.float64), off, mean_d).y.reshape(-1)
        eye = torch.eye(nx, dtype=torch.float64)
        state = m.simulate(eye, off.expand(nx, -1, -1), mean_d.expand(nx, -1, -1)).y.reshape(nx, -1) - base
        probes = torch.eye(horizon * nd, dtype=torch.float64).reshape(-1, horizon, nd)
        disturbance = m.simulate(torch.zeros(len(probes), nx, dtype=torch.float64), off.expand(len(probes), -1, -1),
                                 mean_d + probes).y.reshape(len(probes), -1) - base
        offset = base - mean_d.reshape(-1) @ disturbance
        # the response to a unit step of one feature at one step: the model's linear drive, then A's powers
        phi_off = m.input_features(m.u_mean)
        nq = phi_off.shape[-1]
        drive = m.input_map(phi_off + torch.eye(nq, dtype=torch.float64)) - m.input_map(phi_off)  # (nq, latent)
        a_t = m.transition_matrix().T
        latent = m.latent_size
        response = torch.zeros(horizon, nq, ny, dtype=torch.float64)  # y_{j+1+lag} per unit phi at step j
        x = torch.cat([drive, torch.zeros(nq, ny, dtype=torch.float64)], dim=1)
        for lag in range(horizon):
            response[lag] = m.output(x) - m.output(torch.zeros_like(x))
            x = torch.cat([x[:, :latent] @ a_t, x[:, latent:]], dim=1)
        features = torch.zeros(horizon, ny, horizon, nq, dtype=torch.float64)
        for k in range(horizon):
            for j in range(k + 1):
                features[k, :, j, :] = response[k - j].T
    return {"state": state.T.contiguous(), "disturbance": disturbance.T.contiguous(), "offset": offset,
            "features": features.reshape(horizon * ny, horizon * nq)}


class TrajectoryRefinement(nn.Module):
    """``iterations`` Adam steps on the logits (their first size ``step`` or ``warm_step``, falling linearly to
    1 / iterations of it) on the DPC loss of ``config`` through ``model``; ``forward(state, output_lower,
    output_upper, input_lower, input_upper, disturbance_forecast, controls, start=None) -> controls`` (B, N, nu),
    shapes as :class:`training.policy.PolicyInputs`.

    ``controls`` (B, N, nu) is the policy's trajectory, inside the bounds. ``start`` (B, N, nu), when given, is a
    start on the same horizon for each sample (NaN anywhere in a sample's: none): clipped into the input bounds, it
    is refined with the step ``warm_step`` beside the policy's trajectory, and replaces that trajectory's
    refinement where it ends with a loss no higher.

    The loss is :func:`training.losses.dpc_loss` without its input-bound term (the sigmoid keeps every input
    between its bounds), the heat of each step priced at the zone temperatures predicted for its start, as in
    training. The gradient is exact for input bounds inside the actuator limits; for bounds beyond them (the graph
    gets a request's bounds as sent, and the service clips its answer into the limits after it) it treats the
    radiator law as continued below an actuator's lower limit.
    With 0 iterations ``forward`` returns ``controls`` as given.
    """

    def __init__(self, model: NeuralSSM, *, config: PolicyConfig, input_min: np.ndarray, input_max: np.ndarray,
                 iterations: int, step: float, warm_step: float, cold_passes: int) -> None:
        super().__init__()
        if iterations < 0 or not step > 0 or not warm_step > 0 or cold_passes < 1:
            raise ValueError(f"refinement iterations must be >= 0, step and warm_step > 0 and cold_passes >= 1, got "
                             f"{iterations}, {step}, {warm_step} and {cold_passes}")
        if config.energy == "heat" and model.nu != model.ny + 1:
            raise ValueError(f"energy 'heat' needs inputs [supply temperature, one flow per zone]: nu = "
                             f"{model.nu}, ny = {model.ny}")
        self.iterations, self.step, self.warm_step = int(iterations), float(step), float(warm_step)
        self.horizon = config.horizon
        self.cold_passes = int(cold_passes)
        """Calls of the law for a request without a previous answer: the first from the policy's trajectory, each
        further one from the last call's answer (the service does this, ``cold_start_passes`` in the metadata)."""
        self.ny, self.energy = model.ny, config.energy
        self.margin = config.comfort_margin
        self.input_products = bool(model.input_products)
        maps = affine_prediction(model, horizon=self.horizon)
        n, output_weight = self.horizon, config.output_weight
        self.nq = maps["features"].shape[1] // n
        """Number of input features phi."""
        with torch.no_grad():
            phi_off = model.input_features(model.u_mean).double().reshape(-1).repeat(n)
            k = model.radiator_constants().double() if self.input_products else torch.ones(1, dtype=torch.float64)
            # the radiator law's normalisation 1 / (1 - exp(-k)) goes into the maps' columns (see features)
            norm = (1.0 / (1.0 - torch.exp(-k))).repeat(n) if self.input_products else torch.ones_like(phi_off)
        self.register_buffer("map_state", maps["state"].float())
        self.register_buffer("map_disturbance", maps["disturbance"].float())
        self.register_buffer("map_base", (maps["offset"] - maps["features"] @ phi_off).float())
        self.register_buffer("map_features", (maps["features"] * norm).float())
        # d (output term) / d phi = 2 w_y / N * violation @ T
        self.register_buffer("map_output_gradient", (2.0 * output_weight / n * maps["features"] * norm).float())
        self.output_scale = output_weight / n
        """The output term's weight per squared violation, 1 / K^2 (``output_weight`` over the horizon)."""
        with torch.no_grad():
            self.register_buffer("output_map", (model.output_matrix() * model.y_scale[:, None]).float())
            self.register_buffer("output_bias", (model.output_map.bias * model.y_scale + model.y_mean).float())
            self.register_buffer("u_mean", model.u_mean.float().clone())
            self.register_buffer("u_scale", model.u_scale.float().clone())
            self.register_buffer("negative_k", (-k).float())
        energy_weight, rate_weight = config.energy_weight, config.rate_weight
        u_min = torch.as_tensor(np.asarray(input_min, dtype=np.float64))
        u_span = torch.clamp(torch.as_tensor(np.asarray(input_max, dtype=np.float64)) - u_min, min=1e-6)
        self.register_buffer("input_min", u_min.float())
        # the input rate term's gradient: 2 w_du / (N - 1) (D^T D u) / span^2, D the first difference over time
        difference = torch.eye(n, dtype=torch.float64)[1:] - torch.eye(n, dtype=torch.float64)[:-1]
        self.register_buffer("rate_operator", (difference.T @ difference).float())
        self.register_buffer("rate_scale", (2.0 * rate_weight / max(n - 1, 1) / u_span ** 2).float())
        if config.energy == "heat":  # d heat / d T_supply = c_p sum_i m_i [lift_i > 0], d heat / d m_i = c_p lift_i
            reference = SPECIFIC_HEAT_WATER * float(np.clip(input_max[1:], 1e-9, None).sum()) * max(
                float(input_max[0] - input_min[0]), 1.0)
            self.register_buffer("energy_scale", torch.tensor(energy_weight / n * SPECIFIC_HEAT_WATER / reference,
                                                              dtype=torch.float32))
        else:  # d/du of ((u - u_min) / span)^2
            self.register_buffer("energy_scale", (2.0 * energy_weight / n / u_span ** 2).float())

    def features(self, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``phi`` (B, N, nq) at the scaled inputs ``s = (u - u_mean) / u_scale`` (B, N, nu) and its derivatives
        in s, each without the radiator law's normalisation ``1 / (1 - exp(-k))``, which the maps' columns hold:
        with the radiator products ``phi_j = s_0 s_j (1 - exp(-k_j / s_j))``, ``d phi_j / d s_0 = s_j (1 -
        exp(-k_j / s_j))`` and ``d phi_j / d s_j = s_0 (1 - exp(-k_j / s_j) (1 + k_j / s_j))``; without them ``phi =
        s`` and both derivatives 1. Inside the actuator box (s >= 0) this is the model's ``input_features``, the
        flows below 1e-6 taken at 1e-6."""
        if not self.input_products:
            ones = torch.ones_like(s)
            return s, ones, ones
        supply = s[..., :1]
        flows = s[..., 1:].clamp(min=1e-6)
        ratio = self.negative_k / flows  # -k / s
        decay = torch.exp(ratio)
        rest = 1.0 - decay
        effect = flows * rest
        return supply * effect, effect, supply * (rest + ratio * decay)

    def _outputs(self, free: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The predicted outputs (B, N ny) at the scaled inputs ``s`` (B, N, nu), with the two derivatives of
        :meth:`features`."""
        phi, d_supply, d_flow = self.features(s)
        return free + phi.flatten(1) @ self.map_features.T, d_supply, d_flow

    def _start_of_steps(self, now: Tensor, y: Tensor) -> Tensor:
        """The zone temperatures (B, N, ny) at the start of each step: now, then the predictions (B, N ny)."""
        return torch.cat([now, y[:, :-self.ny]], dim=1).reshape(-1, self.horizon, self.ny)

    def _loss(self, free: Tensor, now: Tensor, lower: Tensor, upper: Tensor, u: Tensor) -> Tensor:
        """Each sample's loss (B, 1, 1) of the controls ``u`` (B, N, nu), inside the input bounds: the
        refinement's loss, :func:`training.losses.dpc_loss` less its input-bound term."""
        y, _, _ = self._outputs(free, (u - self.u_mean) / self.u_scale)
        violation = y - torch.minimum(torch.maximum(y, lower), upper)
        total = self.output_scale * (violation * violation).sum(1)
        change = u[:, 1:] - u[:, :-1]
        total = total + 0.5 * (change * change * self.rate_scale).sum((1, 2))
        if self.energy == "heat":
            lift = torch.relu(u[..., :1] - self._start_of_steps(now, y))
            total = total + self.energy_scale * (u[..., 1:] * lift).sum((1, 2))
        else:
            above = u - self.input_min
            total = total + 0.5 * (above * above * self.energy_scale).sum((1, 2))
        return total[:, None, None]

    def forward(self, state: Tensor, output_lower: Tensor, output_upper: Tensor, input_lower: Tensor,
                input_upper: Tensor, disturbance_forecast: Tensor, controls: Tensor,
                start: Tensor | None = None) -> Tensor:
        if self.iterations == 0:
            return controls
        # the outputs with every feature at phi_off (the free response), as (B, N ny)
        free = state @ self.map_state.T + disturbance_forecast.flatten(1) @ self.map_disturbance.T + self.map_base
        now = state @ self.output_map.T + self.output_bias
        margin = torch.clamp(torch.clamp(output_upper - output_lower, min=0.0) / 3.0, max=self.margin)
        lower, upper = (output_lower + margin).flatten(1), (output_upper - margin).flatten(1)
        first_step = torch.full_like(controls[:, :1, :1], self.step)  # (B, 1, 1)
        if start is None:
            return self._descend(free, now, lower, upper, input_lower, input_upper, controls, first_step)
        # both starts side by side, as one batch of 2B: the policy's trajectory with its step, and the start where
        # it is complete (else the policy's trajectory again), clipped into the bounds, with the warm step
        given = torch.isnan(start).float().sum((1, 2), keepdim=True) == 0.0
        candidate = torch.minimum(torch.maximum(torch.where(given, start, controls), input_lower), input_upper)
        pair = [torch.cat([t, t]) for t in (free, now, lower, upper, input_lower, input_upper)]
        refined = self._descend(*pair, torch.cat([controls, candidate]),
                                torch.cat([first_step, torch.where(given, torch.full_like(first_step, self.warm_step),
                                                            first_step)]))
        from_policy, from_start = refined.chunk(2)
        loss_policy, loss_start = self._loss(*pair[:4], refined).chunk(2)
        # the refined start where it ends no higher than the refined policy's trajectory
        return torch.where(given & (loss_start <= loss_policy), from_start, from_policy)

    def _descend(self, free: Tensor, now: Tensor, lower: Tensor, upper: Tensor, input_lower: Tensor,
                 input_upper: Tensor, controls: Tensor, first_step: Tensor) -> Tensor:
        """``iterations`` Adam steps from ``controls`` (B, N, nu), inside the input bounds, each sample's first
        step ``first_step`` (B, 1, 1); the free response, the outputs now and the tightened band (B, N ny) as
        :meth:`forward` makes them. Returns the refined controls (B, N, nu)."""
        n = self.horizon
        span = input_upper - input_lower
        scaled_lower = (input_lower - self.u_mean) / self.u_scale
        scaled_span = span / self.u_scale
        share = ((controls - input_lower) / torch.clamp(span, min=1e-6)).clamp(_SHARE_FLOOR, 1.0 - _SHARE_FLOOR)
        logits = torch.log(share / (1.0 - share))
        # Adam's moments without their (1 - beta) factors, which the step's constant takes
        first = torch.zeros_like(logits)
        second = torch.zeros_like(logits)
        for step in range(1, self.iterations + 1):
            sigma = torch.sigmoid(logits)
            moved = sigma * span
            u = input_lower + moved
            y, d_supply, d_flow = self._outputs(free, scaled_lower + sigma * scaled_span)  # (B, N ny)
            violation = y - torch.minimum(torch.maximum(y, lower), upper)  # bands lower <= upper (the service's)
            d_phi = (violation @ self.map_output_gradient).reshape(-1, n, self.nq)
            if self.input_products:
                d_s = torch.cat([(d_phi * d_supply).sum(-1, keepdim=True), d_phi * d_flow], dim=-1)
            else:
                d_s = d_phi
            grad = d_s / self.u_scale + self.rate_operator @ u * self.rate_scale
            if self.energy == "heat":  # each step's heat priced at the zone temperatures at its start
                lift = torch.relu(u[..., :1] - self._start_of_steps(now, y))
                d_supply_heat = (u[..., 1:] * torch.sign(lift)).sum(-1, keepdim=True)
                grad = grad + torch.cat([d_supply_heat, lift], dim=-1) * self.energy_scale
            else:
                grad = grad + (u - self.input_min) * self.energy_scale
            grad = grad * (moved - moved * sigma)  # d u / d logits = sigma (1 - sigma) span
            first = _BETA1 * first + grad
            second = _BETA2 * second + grad * grad
            # Adam's bias-corrected step, its size falling linearly to first_step / iterations: a constant step
            # keeps bouncing about the optimum, so that float32 rounding moved the answer by 4-12 % of an input's
            # range
            fall = (self.iterations - step + 1) / self.iterations
            first_share, second_share = (1.0 - _BETA1) / (1.0 - _BETA1 ** step), (1.0 - _BETA2) / (1.0 - _BETA2 ** step)
            logits = logits - (first_step * (fall * first_share / second_share ** 0.5)) * first / (
                torch.sqrt(second) + _EPSILON / second_share ** 0.5)
        refined = input_lower + torch.sigmoid(logits) * span
        return torch.minimum(torch.maximum(refined, input_lower), input_upper)


class RefinedPolicy(nn.Module):
    """A policy followed by a refinement of its trajectory, as the served graph computes it; ``act(inputs)``
    (B, N, nu) like :class:`training.policy.DPCPolicy`'s, so that ``training.dpc.evaluate_policy`` scores it."""

    def __init__(self, policy: nn.Module, refinement: TrajectoryRefinement) -> None:
        super().__init__()
        self.policy, self.refinement = policy, refinement
        self.ny, self.nu, self.nd = policy.ny, policy.nu, policy.nd
        self.state_size, self.horizon = policy.state_size, policy.horizon

    def act(self, inputs: PolicyInputs) -> Tensor:
        """The answer to a request without a previous answer: ``cold_passes`` calls of the refinement, each
        from the last one's answer."""
        tensors = inputs.as_tuple()
        proposal = self.policy.act(inputs)
        controls = self.refinement(*tensors, proposal)
        for _ in range(self.refinement.cold_passes - 1):
            controls = self.refinement(*tensors, proposal, controls)
        return controls
