"""Training configuration: frozen dataclasses, one per learning step, with a docstring per field."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ConfigError", "SysidConfig", "config_from_mapping", "load_config_json"]


class ConfigError(ValueError):
    """A configuration field has a value of the wrong type or outside its range; the message names the field."""


@dataclass(frozen=True)
class SysidConfig:
    """Settings of the neural state-space model and of its identification (``python -m training sysid``)."""

    latent_size: int = 24
    """nx, dimension of the latent state x."""
    past_window: int = 32
    """P, number of past output samples (oldest first, last = now) the observer reads."""
    horizon: int = 32
    """N, prediction horizon of the multi-step loss and of the open-loop metrics, steps."""
    observer_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the observer MLP f_o (P * ny -> nx)."""
    input_hidden: tuple[int, ...] = (32, 32)
    """Hidden layer widths of the input map f_u (nu -> nx); empty tuple = linear."""
    disturbance_hidden: tuple[int, ...] = (32, 32)
    """Hidden layer widths of the disturbance map f_d (nd -> nx); empty tuple = linear."""
    a_parametrization: str = "spectral"
    """How A is kept stable: 'spectral' (A = Q diag(s) Q^T, every eigenvalue in the band) or 'perron_frobenius'
    (non-negative A with row sums in the band, so the spectral radius is in the band)."""
    lambda_min: float = 0.5
    """Lower end of the eigenvalue band of A (per step, 0 <= lambda_min < lambda_max)."""
    lambda_max: float = 0.9995
    """Upper end of the eigenvalue band of A (per step, < 1: strictly stable, dissipative envelope)."""
    contribution_bound: float = 0.2
    """Bound on |f_u(u)| and |f_d(d)| per latent component and step (normalised units); exceeding it is penalised."""
    contribution_weight: float = 1.0
    """Weight of the hinge penalty on input/disturbance contributions beyond ``contribution_bound``."""
    smoothness_weight: float = 0.01
    """Weight of the penalty on the mean squared latent change |x_{t+1} - x_t|^2 (normalised units)."""
    observer_weight: float = 1.0
    """Weight of the observer loss: MSE of output(observe(y_past)) against the current output y_t."""
    epochs: int = 150
    """Maximum number of passes over the training windows."""
    batch_size: int = 64
    """Windows per Adam step."""
    learning_rate: float = 3e-3
    """Adam learning rate (cosine-decayed to 5 % over ``epochs``)."""
    weight_decay: float = 0.0
    """Adam (decoupled, AdamW) weight decay."""
    patience: int = 25
    """Early stopping: stop after this many epochs without a better dev loss; the best dev weights are kept."""
    window_stride: int = 1
    """Stride between the start times of consecutive training windows, steps."""
    arx_lags: int = 4
    """Number of past outputs (including now) the least-squares ARX baseline regresses on (<= past_window)."""
    arx_ridge: float = 1e-6
    """Ridge regularisation of the ARX least squares, relative to the mean diagonal of the normal matrix."""
    seed: int = 0
    """Seed of torch and numpy (initialisation, batch order)."""
    threads: int = 2
    """torch.set_num_threads during training."""
    max_minutes: float = 4.5
    """Wall-clock budget for the training loop, minutes; training stops early at the end of the epoch past it."""

    def __post_init__(self) -> None:
        positive_ints = ("latent_size", "past_window", "horizon", "epochs", "batch_size", "patience",
                         "window_stride", "arx_lags", "threads")
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"SysidConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("observer_hidden", "input_hidden", "disturbance_hidden"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or not all(isinstance(v, int) and v >= 1 for v in value):
                raise ConfigError(f"SysidConfig.{name} must be a tuple of integers >= 1, got {value!r}")
        if self.a_parametrization not in ("spectral", "perron_frobenius"):
            raise ConfigError(f"SysidConfig.a_parametrization must be one of ['perron_frobenius', 'spectral'], "
                              f"got {self.a_parametrization!r}")
        if not 0.0 <= self.lambda_min < self.lambda_max < 1.0:
            raise ConfigError(f"SysidConfig.lambda_min/lambda_max must satisfy 0 <= lambda_min < lambda_max < 1, "
                              f"got {self.lambda_min}, {self.lambda_max}")
        for name in ("contribution_bound", "learning_rate", "max_minutes"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"SysidConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("contribution_weight", "smoothness_weight", "observer_weight", "weight_decay", "arx_ridge"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"SysidConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.arx_lags > self.past_window:
            raise ConfigError(f"SysidConfig.arx_lags must be <= past_window={self.past_window}, got {self.arx_lags}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of all fields (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def config_from_mapping(cls: type, values: Mapping[str, Any]) -> Any:
    """Build the frozen dataclass ``cls`` from a mapping (e.g. parsed JSON); lists become tuples.

    Raises :class:`ConfigError` naming an unknown field.
    """
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ConfigError(f"{cls.__name__} has no fields {unknown}; expected a subset of {sorted(fields)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def load_config_json(cls: type, path: Path) -> Any:
    """Read a JSON object from ``path`` and build ``cls`` from it (see :func:`config_from_mapping`)."""
    try:
        values = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"config file {path}: cannot read a JSON object ({exc})") from None
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path}: expected a JSON object, got {type(values).__name__}")
    return config_from_mapping(cls, values)
