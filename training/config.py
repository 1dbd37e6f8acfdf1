"""Training configuration: frozen dataclasses, one per learning step, with a docstring per field."""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from training.losses import ENERGY_TERMS
from training.policy import ACTIVATIONS

__all__ = ["ConfigError", "PolicyConfig", "SysidConfig", "config_from_mapping", "is_finite_number",
           "load_config_json"]


class ConfigError(ValueError):
    """A configuration field has a value of the wrong type or outside its range; the message names the field."""


def _is_integer(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    """A finite real number (Python's or numpy's), not a boolean (JSON's true is no number here), not None or text;
    an integer too large for a float (a 400-digit JSON number) is not finite either."""
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _same(value: Any) -> Any:
    return value


_FIELD_TYPES: dict[str, tuple[str, Callable[[Any], bool], Callable[[Any], Any]]] = {
    "int": ("an integer", _is_integer, int),
    "float": ("a finite number", is_finite_number, float),
    "bool": ("true or false", lambda v: isinstance(v, bool), _same),
    "str": ("a string", lambda v: isinstance(v, str), _same),
    "tuple[int, ...]": ("a tuple of integers (a list in JSON)",
                        lambda v: isinstance(v, tuple) and all(map(_is_integer, v)),
                        lambda v: tuple(int(x) for x in v)),
    "tuple[float, float]": ("a pair of finite numbers ([low, high] in JSON)",
                            lambda v: isinstance(v, tuple) and len(v) == 2 and all(map(is_finite_number, v)),
                            lambda v: tuple(float(x) for x in v)),
}
"""A field's declared type -> (what the message expects, the check, the plain Python value stored: numpy scalars
are accepted and kept as int and float, so that the config stays JSON-ready), for every type the configs use."""


def _check_field_types(config: Any) -> None:
    """Raise :class:`ConfigError` for the first field whose value is not of its declared type (a JSON config can
    hold a string, null or a boolean anywhere; booleans are not numbers here, infinities and NaN not numbers);
    numeric values are stored as plain int and float."""
    for f in dataclasses.fields(config):
        expected, check, plain = _FIELD_TYPES[str(f.type)]
        value = getattr(config, f.name)
        if not check(value):
            raise ConfigError(f"{type(config).__name__}.{f.name} must be {expected}, got {value!r:.80}")
        object.__setattr__(config, f.name, plain(value))


@dataclass(frozen=True)
class SysidConfig:
    """Settings of the neural state-space model and of its identification (``python -m training sysid``)."""

    latent_size: int = 24
    """nx, dimension of the latent state x."""
    past_window: int = 192
    """P, steps of the observer's window: the past P measured outputs and the inputs and disturbances over the P
    steps before them. Long enough for the slow states (walls, slabs) to show: 192 = 2 days at 15 min."""
    horizon: int = 192
    """N, prediction horizon of the multi-step loss, steps (the metrics add 1, 32, 96 and the free run)."""
    input_hidden: tuple[int, ...] = ()
    """Hidden layer widths of the input map f_u (nu -> nx); empty tuple = linear in the input features (the default:
    on the radiator products the plant is linear in the heat delivered, and the linear map extrapolates to the colder
    test month better than a (32, 32) MLP residual did; docs/experiments.md)."""
    disturbance_hidden: tuple[int, ...] = ()
    """Hidden layer widths of the disturbance map f_d (nd -> nx); empty tuple = linear (the default: it extrapolates
    to ambient temperatures outside the training range, where an MLP did worse on the dev split)."""
    input_products: bool = True
    """f_u sees the radiator products ``s_0 e_j(s_j)`` (j >= 1) of the inputs s scaled to [0, 1] on their actuator
    range: supply temperature times the effectiveness-NTU flow law ``e(s) = s (1 - exp(-k / s)) / (1 - exp(-k))``
    of each zone's flow (k > 0 learnt per zone, k = UA / (m_max c_p)), so there is no heat without both supply
    temperature and flow. Needs the hydronic inputs (supply temperature first, then one flow per zone,
    docs/contracts.md); False: f_u sees s itself, for other actuators (say heaters in W)."""
    lambda_min: float = 0.0
    """Lower end of the eigenvalue band of A (per step, 0 <= lambda_min < lambda_max). 0 admits every non-negative
    (non-oscillating) mode, down to those that settle within a step, as a zone's air does after its radiator's
    valve moves; against a band from 0.5 (time constants >= 1.4 steps) it gave lower errors at every horizon on
    every seed and the foreign building (docs/benchmarks.md, "System identification")."""
    lambda_max: float = 0.9995
    """Upper end of the eigenvalue band of A (per step, < 1: strictly stable, dissipative envelope)."""
    contribution_bound: float = 0.2
    """Bound on |f_u(u)| and |f_d(d)| per latent component and step (normalised units); exceeding it is penalised."""
    contribution_weight: float = 1.0
    """Weight of the hinge penalty on input/disturbance contributions beyond ``contribution_bound``."""
    smoothness_weight: float = 0.01
    """Weight of the penalty on the mean squared latent change |x_{t+1} - x_t|^2 (normalised units)."""
    gain_sign_weight: float = 10.0
    """Weight of the penalty on negative linearised step-response gains from the inputs to the outputs after N and
    4N steps and in steady state (heating must not cool a zone)."""
    gain_samples: int = 16
    """Input vectors per batch at which the gain-sign penalty linearises f_u."""
    observer_weight: float = 1.0
    """Weight of the observer loss: MSE of the observed state's output against the current output y_t."""
    epochs: int = 30
    """Maximum number of passes over the training windows."""
    batch_size: int = 64
    """Windows per Adam step."""
    learning_rate: float = 3e-3
    """Adam learning rate (cosine-decayed to 5 % over ``epochs``)."""
    weight_decay: float = 0.0
    """Adam (decoupled, AdamW) weight decay."""
    patience: int = 10
    """Early stopping: stop after this many epochs without a better dev loss; the best dev weights are kept."""
    window_stride: int = 1
    """Stride between the start times of consecutive training windows, steps."""
    arx_lags: int = 4
    """Number of past outputs (including now) the least-squares ARX baseline regresses on (capped at past_window)."""
    arx_ridge: float = 1e-6
    """Ridge regularisation of the ARX least squares, relative to the mean diagonal of the normal matrix."""
    seed: int = 0
    """Seed of torch and numpy (initialisation, batch order)."""
    threads: int = 1
    """torch.set_num_threads during training (1 is fastest for these small tensors, measured on 2 shared cores)."""
    max_minutes: float = 5.0
    """Wall-clock budget for the training loop, minutes; training stops early at the end of the epoch past it. 5 lets
    early stopping decide on the built-in house on a quiet 2-core machine (~10 s per epoch); a budget that cuts the
    training short leaves the slow modes unfitted (free run 1.22 K at 2.5 minutes under load against 0.59 K)."""

    def __post_init__(self) -> None:
        _check_field_types(self)
        positive_ints = ("latent_size", "past_window", "horizon", "epochs", "batch_size", "patience",
                         "window_stride", "arx_lags", "threads", "gain_samples")
        for name in positive_ints:
            if getattr(self, name) < 1:
                raise ConfigError(f"SysidConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("input_hidden", "disturbance_hidden"):
            if not all(v >= 1 for v in getattr(self, name)):
                raise ConfigError(f"SysidConfig.{name} must be a tuple of integers >= 1, got {getattr(self, name)!r}")
        if not 0.0 <= self.lambda_min < self.lambda_max < 1.0:
            raise ConfigError(f"SysidConfig.lambda_min/lambda_max must satisfy 0 <= lambda_min < lambda_max < 1, "
                              f"got {self.lambda_min}, {self.lambda_max}")
        for name in ("contribution_bound", "learning_rate", "max_minutes"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"SysidConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("contribution_weight", "smoothness_weight", "observer_weight", "weight_decay", "arx_ridge",
                     "gain_sign_weight"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"SysidConfig.{name} must be >= 0, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of all fields (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


_REMOVED_FIELDS: dict[str, dict[str, Any]] = {
    "SysidConfig": {"a_parametrization": "spectral", "monotone_inputs": False, "radiator_products": True,
                    "input_linear_terms": False},
    "PolicyConfig": {"output_stretch": 0.0, "final_learning_rate_share": 1.0, "sample_balance": "mean",
                     "log_floor": 0.01, "anchor_reference": "first_lower"},
}
"""Config class name -> fields removed from it (tried and off, docs/experiments.md) -> the value the code always
behaves as now, their former default. Every SSM artifact and config JSON written before the removal holds them;
:func:`config_from_mapping` accepts a removed field at that value (and drops it) and refuses any other."""


def _is_value(value: Any, kept: Any) -> bool:
    """``value`` is ``kept`` as JSON would hold it (1 and 1.0 alike, but a boolean is not a number)."""
    return isinstance(value, bool) == isinstance(kept, bool) and value == kept


def config_from_mapping(cls: type, values: Mapping[str, Any]) -> Any:
    """Build the frozen dataclass ``cls`` from a mapping (e.g. parsed JSON); lists become tuples.

    Raises :class:`ConfigError` naming an unknown field, or a removed one (:data:`_REMOVED_FIELDS`) at another value
    than the one the code now always behaves as.
    """
    removed = _REMOVED_FIELDS.get(cls.__name__, {})
    for name in sorted(set(values) & set(removed)):
        if not _is_value(values[name], removed[name]):
            raise ConfigError(f"{cls.__name__}.{name} was removed (tried and off, docs/experiments.md): only its "
                              f"former default {removed[name]!r} is accepted, got {values[name]!r:.80}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields - set(removed))
    if unknown:
        raise ConfigError(f"{cls.__name__} has no fields {unknown}; expected a subset of {sorted(fields)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k not in removed})


def load_config_json(cls: type, path: Path) -> Any:
    """Read a JSON object from ``path`` and build ``cls`` from it (see :func:`config_from_mapping`)."""
    try:
        values = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"config file {path}: cannot read a JSON object ({exc})") from None
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path}: expected a JSON object, got {type(values).__name__}")
    return config_from_mapping(cls, values)


@dataclass(frozen=True)
class PolicyConfig:
    """Settings of the DPC policy, of its synthetic training data D_ctrl and of its training (``python -m training
    policy``). Temperatures in degC, temperature differences in K, times in steps of the SSM's sampling time."""

    horizon: int = 32
    """N, control horizon: the policy outputs N x nu inputs; bounds and forecasts cover the next N steps."""
    hidden: tuple[int, ...] = (100, 100, 100, 100)
    """Hidden layer widths of the policy MLP (the paper: 4 x 100)."""
    activation: str = "gelu"
    """Hidden activation, one of ``training.policy.ACTIVATIONS``."""
    updates: int = 1000
    """Number of Adam updates (gradient steps)."""
    batch_size: int = 256
    """Samples of D_ctrl per update, drawn fresh from the train split each update."""
    learning_rate: float = 1e-3
    """Adam learning rate (constant)."""
    seed: int = 0
    """Seed of the policy initialisation and of every D_ctrl draw."""
    ensemble: int = 1
    """Policies trained alike with seeds ``seed``, ``seed + 1``, ...; the exported graph answers the mean of their
    trajectories (``training.ensemble``). 1 by default: 5 costs 5x the training and inference time; the five-policy
    mean was chosen against the seed lottery of the old law (past outputs only, client-side feedback) and is not
    measured against one policy for the served law with the observer (docs/experiments.md)."""
    threads: int = 1
    """torch.set_num_threads during training (1 is fastest for these small tensors, measured on 2 shared cores)."""
    eval_every: int = 50
    """Evaluate the loss on the dev set every this many updates; the best dev weights are kept."""
    dev_size: int = 512
    """Samples in the fixed dev set (drawn from the dataset's dev split)."""
    test_size: int = 512
    """Samples in the fixed test set (dataset's test split) of the nominal evaluation."""
    energy: str = "heat"
    """Energy term, one of ``training.losses.ENERGY_TERMS``: 'heat' (delivered heat proxy sum_i m_i c_p
    (T_supply - y_i)^+, relative to the largest deliverable heat; needs u = [T_supply, m_1..m_ny]) or 'input' (the
    paper's squared inputs, each scaled to its actuator range: for other actuators)."""
    energy_weight: float = 1.0
    """Q_umin, weight of the energy term."""
    rate_weight: float = 0.1
    """Q_du, weight of the squared input change between consecutive steps (inputs scaled to their range)."""
    output_weight: float = 20.0
    """Q_y, weight of the squared violation of the (tightened) comfort bounds, per K^2 and zone."""
    input_weight: float = 20.0
    """Q_u, weight of the squared violation of the input bounds (inputs scaled to their range)."""
    comfort_margin: float = 0.15
    """Constraint back-off, K: training and the refinement penalise leaving [lower + margin, upper - margin]
    (capped at a third of the band), so that plant-model mismatch does not take the real building out of [lower,
    upper]. Chosen on the validation fortnight as the smallest margin whose discomfort stays within half the
    0.5 K h per zone target (docs/experiments.md, "The warm start": the refinement's margin on one trained policy;
    the law trained and served at 0.15 K gave 741.5 kWh / 0.193 K h per zone there)."""
    past_noise: float = 0.1
    """Standard deviation of the white noise added to the past outputs of the sampled windows, K (it reaches the
    state through the observer)."""
    closed_loop_share: float = 0.5
    """Share of each training batch taken from on-policy states: the inputs the current policy meets in closed loop
    on the SSM (``training.closed_loop``), 0 = synthetic samples only (docs/experiments.md)."""
    closed_loop_steps: int = 96
    """Length of each closed-loop rollout on the SSM, steps (96 = one day at 15 min)."""
    closed_loop_pool: int = 2048
    """On-policy states generated per refresh (one per rollout)."""
    closed_loop_refresh: int = 50
    """Regenerate the pool with the current policy every this many updates."""
    closed_loop_start: int = 200
    """First update that uses on-policy states (the untrained policy's states teach little)."""
    anchor_range: tuple[float, float] = (0.0, 3.0)
    """Range of the current zone temperature of a sample relative to the lower comfort bound of its first predicted
    step, K."""
    occupied_lower: tuple[float, float] = (19.5, 22.5)
    """Range of the lower comfort bound while occupied, degC."""
    occupied_width: tuple[float, float] = (1.5, 5.0)
    """Range of the width of the occupied comfort band, K."""
    unoccupied_lower: tuple[float, float] = (15.0, 19.5)
    """Range of the lower comfort bound while unoccupied (setback), degC; capped at the occupied lower bound."""
    unoccupied_width: tuple[float, float] = (5.0, 12.0)
    """Range of the width of the unoccupied comfort band, K; its upper bound is at least the occupied upper bound."""
    schedule_shift_hours: float = 3.0
    """Half-width of the uniform shift of a schedule template's hours, h."""
    full_input_range_share: float = 0.5
    """Share of samples whose input bounds are the whole actuator range; the others are narrowed at random."""
    input_narrowing: float = 0.3
    """Largest fraction of the actuator range cut from each end of a narrowed input bound."""
    refine_iterations: int = 25
    """Adam steps of the served law's trajectory refinement per call (``training.refinement``): the exported graph
    refines a start trajectory on this same loss through the SSM, from the same request; 0 serves the policy's own
    answer (docs/experiments.md). Needs an SSM linear in its inputs and disturbances (the default)."""
    refine_step: float = 1.0
    """Adam's first step on the logits of the inputs when the refinement starts from the policy's trajectory."""
    refine_warm_step: float = 0.1
    """Adam's first step when it starts from the caller's previous answer (a request's ``previous_controls``)."""
    refine_cold_passes: int = 4
    """Calls of the refinement for a request without ``previous_controls``: the first from the policy's
    trajectory, each further one from the last one's answer (metadata ``cold_start_passes``)."""

    def __post_init__(self) -> None:
        _check_field_types(self)
        positive_ints = ("horizon", "updates", "batch_size", "threads", "eval_every", "dev_size", "test_size",
                         "closed_loop_steps", "closed_loop_pool", "closed_loop_refresh", "ensemble")
        for name in positive_ints:
            if getattr(self, name) < 1:
                raise ConfigError(f"PolicyConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not all(v >= 1 for v in self.hidden):
            raise ConfigError(f"PolicyConfig.hidden must be a tuple of integers >= 1, got {self.hidden!r}")
        for name, choices in (("activation", ACTIVATIONS), ("energy", ENERGY_TERMS)):
            if getattr(self, name) not in choices:
                raise ConfigError(f"PolicyConfig.{name} must be one of {list(choices)}, got {getattr(self, name)!r}")
        if not self.learning_rate > 0:
            raise ConfigError(f"PolicyConfig.learning_rate must be > 0, got {self.learning_rate!r}")
        if self.refine_iterations < 0 or self.refine_cold_passes < 1:
            raise ConfigError(f"PolicyConfig.refine_iterations must be an integer >= 0 and refine_cold_passes >= 1, "
                              f"got {self.refine_iterations!r} and {self.refine_cold_passes!r}")
        if not (self.refine_step > 0 and self.refine_warm_step > 0):
            raise ConfigError(f"PolicyConfig.refine_step and refine_warm_step must be > 0, got {self.refine_step!r} "
                              f"and {self.refine_warm_step!r}")
        nonnegative = ("energy_weight", "rate_weight", "output_weight", "input_weight", "comfort_margin",
                       "past_noise", "schedule_shift_hours")
        for name in nonnegative:
            if not getattr(self, name) >= 0:
                raise ConfigError(f"PolicyConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("occupied_lower", "occupied_width", "unoccupied_lower", "unoccupied_width", "anchor_range"):
            value = getattr(self, name)
            if not value[0] <= value[1]:
                raise ConfigError(f"PolicyConfig.{name} must be a (low, high) pair with low <= high, got {value!r}")
        for name in ("occupied_width", "unoccupied_width"):
            if not getattr(self, name)[0] > 0:
                raise ConfigError(f"PolicyConfig.{name} must be positive, got {getattr(self, name)!r}")
        if not 0.0 <= self.closed_loop_share <= 1.0:
            raise ConfigError(f"PolicyConfig.closed_loop_share must be in [0, 1], got {self.closed_loop_share!r}")
        if self.closed_loop_start < 0:
            raise ConfigError(f"PolicyConfig.closed_loop_start must be an integer >= 0, got {self.closed_loop_start!r}")
        if not 0.0 <= self.full_input_range_share <= 1.0:
            raise ConfigError(
                f"PolicyConfig.full_input_range_share must be in [0, 1], got {self.full_input_range_share}")
        if not 0.0 <= self.input_narrowing < 0.5:
            raise ConfigError(f"PolicyConfig.input_narrowing must be in [0, 0.5), got {self.input_narrowing}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of all fields (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
