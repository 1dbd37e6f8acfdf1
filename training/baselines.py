"""Baselines for the identification report, with the model's call signature (numpy, shapes (batch, time, dim)).

* :func:`persistence`: every future output equals the current one.
* :class:`ArxModel`: linear ARX ``y_{t+1} = sum_i A_i y_{t-i} + B u_t + E d_t + c`` (i < lags), fitted by ridge
  least squares on the training split's one-step transitions and simulated recursively over the horizon. It sees
  the same features as the neural SSM: past outputs, inputs and disturbances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from training.data import Dataset, DatasetError

__all__ = ["ArxModel", "fit_arx", "persistence"]


def persistence(y_past: np.ndarray, u_past: np.ndarray, d_past: np.ndarray, u: np.ndarray,
                d: np.ndarray) -> np.ndarray:
    """y_past (B, P, ny), u_past, d_past (unused), u (B, N, nu), d (B, N, nd) -> (B, N, ny): the last past output
    repeated N times."""
    return np.repeat(y_past[:, -1:, :], u.shape[1], axis=1)


@dataclass(frozen=True)
class ArxModel:
    """Linear ARX model; ``theta`` rows are [y_t, y_{t-1}, ..., y_{t-lags+1}, u_t, d_t, 1]."""

    theta: np.ndarray
    """(lags * ny + nu + nd + 1, ny) least-squares coefficients."""
    lags: int
    """Number of past outputs regressed on, including now."""
    ny: int
    nu: int
    nd: int

    def __call__(self, y_past: np.ndarray, u_past: np.ndarray, d_past: np.ndarray, u: np.ndarray,
                 d: np.ndarray) -> np.ndarray:
        """y_past (B, P >= lags, ny), u_past and d_past (unused: the ARX regresses on past outputs only), u (B, N, nu),
        d (B, N, nd) -> predictions (B, N, ny) at t+1..t+N."""
        history = [y_past[:, -1 - i] for i in range(self.lags)]  # newest first
        out = np.empty((u.shape[0], u.shape[1], self.ny))
        ones = np.ones((u.shape[0], 1))
        for k in range(u.shape[1]):
            features = np.concatenate(history + [u[:, k], d[:, k], ones], axis=1)
            nxt = features @ self.theta
            out[:, k] = nxt
            history = [nxt] + history[:-1]
        return out

    def steady_state_gain(self) -> np.ndarray:
        """(ny, nu) steady-state output change per unit input change, K per input unit."""
        ar = sum(self.theta[i * self.ny:(i + 1) * self.ny].T for i in range(self.lags))
        b = self.theta[self.lags * self.ny:self.lags * self.ny + self.nu].T
        return np.linalg.solve(np.eye(self.ny) - ar, b)


def fit_arx(dataset: Dataset, *, lags: int, ridge: float = 1e-6, split: str = "train") -> ArxModel:
    """Fit :class:`ArxModel` by ridge least squares on the one-step transitions inside ``split`` that read no gap
    row (rows t-lags+1..t+1 all :attr:`Dataset.valid`).

    ``ridge`` is relative to the mean diagonal of the normal matrix. Raises :class:`DatasetError` if the split has
    fewer transitions than coefficients per output.
    """
    start, stop = dataset.split[split]
    t = np.arange(start + lags - 1, stop - 1)
    invalid = np.concatenate([[0], np.cumsum(~dataset.valid)])  # gap rows before each row
    t = t[invalid[t + 2] == invalid[t - lags + 1]]
    n_coef = lags * dataset.ny + dataset.nu + dataset.nd + 1
    if len(t) < n_coef:
        raise DatasetError(f"dataset split {split!r} has {len(t)} one-step transitions for ARX with lags={lags}, "
                           f"expected at least {n_coef} (one per coefficient)")
    columns = [dataset.y[t - i] for i in range(lags)] + [dataset.u[t], dataset.d[t], np.ones((len(t), 1))]
    x = np.concatenate(columns, axis=1)
    # column scaling keeps the normal equations well conditioned (irradiance ~ 1e2, flows ~ 1e-2)
    col_scale = np.maximum(np.abs(x).max(axis=0), 1e-12)
    xs = x / col_scale
    gram = xs.T @ xs
    gram += ridge * np.trace(gram) / len(gram) * np.eye(len(gram))
    theta = np.linalg.solve(gram, xs.T @ dataset.y[t + 1]) / col_scale[:, None]
    return ArxModel(theta=theta, lags=lags, ny=dataset.ny, nu=dataset.nu, nd=dataset.nd)
