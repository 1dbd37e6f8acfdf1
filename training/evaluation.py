"""Evaluation of an identified model against the baselines on the test split.

Metrics (all in K): N-step open-loop MAE and RMSE per zone over every test window, MAE by prediction step, the
mean MAE over the first h steps for h in ``HORIZONS`` (1, 32, 96, 192: what a controller's horizon sees), the
MAE of one free simulation over the whole test split (one per gap-free run of it, if it has gaps), the eigenvalues
of A against their band, and the input gains (steady-state gain and the response after N steps to a step of a
quarter of each input's range) at the mean training operating point. A PNG shows predicted vs measured zone
temperatures.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from training.baselines import ArxModel, persistence  # noqa: E402
from training.data import Dataset, Windows, make_windows, valid_rows  # noqa: E402
from training.ssm import NeuralSSM  # noqa: E402
from training.sysid import HORIZONS  # noqa: E402

__all__ = ["Predictor", "evaluate", "format_report", "free_run", "open_loop_errors", "plot_predictions",
           "ssm_gains", "ssm_predictor"]

Predictor = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(y_past (B, P, ny), u_past (B, P, nu), d_past (B, P, nd), u (B, N, nu), d (B, N, nd)) -> y (B, N, ny) degC at
steps t+1..t+N; the past window as in :class:`training.data.Windows`."""



def ssm_predictor(model: NeuralSSM, *, chunk: int = 2048) -> Predictor:
    """Wrap a NeuralSSM as a numpy :data:`Predictor` (float32, no gradients, in chunks of ``chunk`` windows)."""
    def predict(y_past: np.ndarray, u_past: np.ndarray, d_past: np.ndarray, u: np.ndarray,
                d: np.ndarray) -> np.ndarray:
        parts = []
        with torch.no_grad():
            kernels = model.observer_kernels()
            for i in range(0, len(y_past), chunk):
                y_p, u_p, d_p, u_f, d_f = (torch.as_tensor(a[i:i + chunk], dtype=torch.float32)
                                           for a in (y_past, u_past, d_past, u, d))
                parts.append(model.simulate(model.observe(y_p, u_p, d_p, kernels=kernels), u_f, d_f).y.numpy())
        return np.concatenate(parts).astype(float)
    return predict


def open_loop_errors(predict: Predictor, windows: Windows) -> dict[str, Any]:
    """N-step open-loop errors over all windows: 'mae_k'/'rmse_k' per zone, their means, 'mae_by_step_k' (N,) and
    'mae_by_horizon_k' (the mean MAE over the first h steps, keyed by h of ``HORIZONS`` up to N)."""
    err = predict(windows.y_past, windows.u_past, windows.d_past, windows.u, windows.d) - windows.y_next
    mae, rmse = np.abs(err).mean(axis=(0, 1)), np.sqrt((err ** 2).mean(axis=(0, 1)))
    by_step = np.abs(err).mean(axis=(0, 2))
    return {"mae_k": mae.tolist(), "rmse_k": rmse.tolist(), "mae_mean_k": float(mae.mean()),
            "rmse_mean_k": float(np.sqrt((err ** 2).mean())), "mae_by_step_k": by_step.tolist(),
            "mae_by_horizon_k": {str(h): float(by_step[:h].mean()) for h in HORIZONS if h <= len(by_step)}}


def free_run(predict: Predictor, dataset: Dataset, split: str, *, past_window: int) -> tuple[np.ndarray, np.ndarray]:
    """One simulation over the whole split, observed from its first window (P outputs, and the inputs and
    disturbances of the P steps before them); with gaps, one per gap-free run of the split longer than the window,
    each observed from its own first window.

    Returns (rows (T',), predictions (T', ny)) for the rows ``start + P + 1 .. stop - 1`` (of each run).
    """
    start, stop = dataset.split[split]
    edges = np.flatnonzero(np.diff(np.r_[0, dataset.valid[start:stop].astype(np.int8), 0]))
    rows, preds = [], []
    for first, end in zip(start + edges[::2], start + edges[1::2], strict=True):  # runs [first, end)
        now = first + past_window
        if end - 1 <= now:
            continue
        past, before = slice(now - past_window + 1, now + 1), slice(now - past_window, now)
        preds.append(predict(dataset.y[None, past], dataset.u[None, before], dataset.d[None, before],
                             dataset.u[None, now:end - 1], dataset.d[None, now:end - 1])[0])
        rows.append(np.arange(now + 1, end))
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros((0, dataset.ny))
    return np.concatenate(rows), np.concatenate(preds)


def ssm_gains(model: NeuralSSM, u0: np.ndarray, d0: np.ndarray, *, step: np.ndarray, horizon: int) -> dict[str, Any]:
    """Input gains of the model at the operating point (u0 (nu,), d0 (nd,)).

    'steady_state_k_per_unit' (ny, nu): d y_ss / d u, K per input unit, y_ss = C (I - A)^-1 (f_u(u) + f_d(d)) + c.
    'step_response_k' (ny, nu): change of y after ``horizon`` steps, starting in steady state, when input j steps by
    ``step[j]`` (input units).
    """
    dtype = torch.float64
    m = copy.deepcopy(model).double()
    u_t, d_t = torch.as_tensor(u0, dtype=dtype), torch.as_tensor(d0, dtype=dtype)
    with torch.no_grad():
        inv = torch.linalg.inv(torch.eye(m.latent_size, dtype=dtype) - m.transition_matrix())
        x_ss = torch.cat([inv @ (m.input_contribution(u_t) + m.disturbance_contribution(d_t)),
                          torch.zeros(m.ny, dtype=dtype)])  # no integrating disturbance

    def y_ss(u: torch.Tensor) -> torch.Tensor:
        return m.output(inv @ (m.input_contribution(u) + m.disturbance_contribution(d_t)))  # C x: latent part only

    jac = torch.autograd.functional.jacobian(y_ss, u_t).numpy()
    responses = np.empty((m.ny, m.nu))
    with torch.no_grad():
        for j in range(m.nu):
            u_step = u_t.clone()
            u_step[j] += float(step[j])
            x = x_ss.clone()
            for _ in range(horizon):
                x = m.step(x[None], u_step[None], d_t[None])[0]
            responses[:, j] = (m.output(x) - m.output(x_ss)).numpy()
    return {"steady_state_k_per_unit": jac.tolist(), "step_response_k": responses.tolist()}


def _arx_gains(arx: ArxModel, u0: np.ndarray, d0: np.ndarray, *, step: np.ndarray, past_window: int,
               horizon: int) -> dict[str, Any]:
    gain = arx.steady_state_gain()
    y_ss = np.linalg.solve(np.eye(arx.ny) - sum(arx.theta[i * arx.ny:(i + 1) * arx.ny].T for i in range(arx.lags)),
                           arx.theta[arx.lags * arx.ny:].T @ np.concatenate([u0, d0, [1.0]]))
    responses = np.empty((arx.ny, arx.nu))
    for j in range(arx.nu):
        u = np.tile(u0, (1, horizon, 1))
        u[..., j] += step[j]
        y = arx(np.tile(y_ss, (1, past_window, 1)), np.tile(u0, (1, past_window, 1)),
                np.tile(d0, (1, past_window, 1)), u, np.tile(d0, (1, horizon, 1)))
        responses[:, j] = y[0, -1] - y_ss
    return {"steady_state_k_per_unit": gain.tolist(), "step_response_k": responses.tolist()}


def evaluate(model: NeuralSSM, dataset: Dataset, *, arx: ArxModel, split: str = "test") -> dict[str, Any]:
    """All metrics of ``model`` and both baselines on ``split`` (JSON-ready; see module docstring)."""
    past_window, horizon = model.past_window, model.horizon
    windows = make_windows(dataset, split, past_window=past_window, horizon=horizon)
    predictors: dict[str, Predictor] = {"neural_ssm": ssm_predictor(model), "persistence": persistence, "arx": arx}
    models: dict[str, Any] = {}
    for name, predict in predictors.items():
        models[name] = open_loop_errors(predict, windows)
        rows, pred = free_run(predict, dataset, split, past_window=past_window)
        models[name]["free_run_mae_k"] = float(np.abs(pred - dataset.y[rows]).mean())
    eig = model.eigenvalues()
    moduli = np.sort(np.abs(eig))
    dt_h = dataset.sampling_time_s / 3600.0
    train = valid_rows(dataset, "train")
    u0, d0 = dataset.u[train].mean(0), dataset.d[train].mean(0)
    step = 0.25 * (dataset.input_max - dataset.input_min)
    ssm = models["neural_ssm"]["mae_mean_k"]
    return {
        "split": split, "rows": list(dataset.split[split]), "windows": len(windows.starts),
        "horizon": horizon, "past_window": past_window, "sampling_time_s": dataset.sampling_time_s,
        "zones": list(dataset.output_names), "inputs": list(dataset.input_names),
        "models": models,
        "beats_baselines": bool(ssm < models["persistence"]["mae_mean_k"] and ssm < models["arx"]["mae_mean_k"]),
        "eigenvalues": {
            "band": [model.lambda_min, model.lambda_max],
            "max_modulus": float(moduli[-1]), "min_modulus": float(moduli[0]),
            "in_band": bool(model.lambda_min - 1e-5 <= moduli[-1] <= model.lambda_max + 1e-5),
            "moduli": moduli.tolist(),
            "slowest_time_constant_h": float(-dt_h / np.log(moduli[-1])) if moduli[-1] > 0 else 0.0,
        },
        "gains": {
            "operating_point": {"u": u0.tolist(), "d": d0.tolist()}, "step_size": step.tolist(),
            "neural_ssm": ssm_gains(model, u0, d0, step=step, horizon=horizon),
            "arx": _arx_gains(arx, u0, d0, step=step, past_window=past_window, horizon=horizon),
        },
        "parameter_count": model.parameter_count(),
    }


def plot_predictions(path: Path, model: NeuralSSM, dataset: Dataset, *, arx: ArxModel, split: str = "test") -> None:
    """PNG: measured zone temperatures on ``split`` vs N-step open-loop predictions restarted every N steps."""
    past_window, horizon = model.past_window, model.horizon
    windows = make_windows(dataset, split, past_window=past_window, horizon=horizon, stride=horizon)
    args = (windows.y_past, windows.u_past, windows.d_past, windows.u, windows.d)
    curves = {"neural SSM": ssm_predictor(model)(*args), "ARX": arx(*args)}
    rows = (windows.starts[:, None] + np.arange(1, horizon + 1)[None, :]).ravel()
    start, stop = dataset.split[split]
    fig, axes = plt.subplots(dataset.ny, 1, figsize=(12, 1.9 * dataset.ny + 0.6), sharex=True, squeeze=False)
    times = dataset.times.astype("datetime64[m]").astype(object)
    for j, ax in enumerate(axes[:, 0]):
        ax.plot(times[start:stop], dataset.y[start:stop, j], color="black", lw=1.0, label="measured")
        for (label, pred), color in zip(curves.items(), ("tab:red", "tab:blue"), strict=True):
            series = pred[:, :, j].ravel()
            for w in range(len(windows.starts)):  # one segment per window, restarted from the observer
                seg = slice(w * horizon, (w + 1) * horizon)
                ax.plot(times[rows[seg]], series[seg], color=color, lw=0.9, alpha=0.85,
                        label=label if w == 0 else None)
        ax.set_ylabel(f"{dataset.output_names[j]}\n[degC]", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[0, 0].set_title(f"{split} split: {horizon}-step open-loop predictions restarted every {horizon} steps")
    fig.autofmt_xdate()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_report(metrics: dict[str, Any]) -> str:
    """A plain-text table of the per-zone N-step MAE/RMSE of each model, the eigenvalue check and the gains."""
    zones, models = metrics["zones"], metrics["models"]
    horizon = metrics["horizon"]
    width = max(12, *(len(z) + 2 for z in zones))
    lines = [f"{horizon}-step open-loop MAE / RMSE on the {metrics['split']} split [K] ({metrics['windows']} windows)",
             "zone".ljust(width) + "".join(f"{name:>22}" for name in models)]
    for j, zone in enumerate(zones):
        lines.append(zone.ljust(width) + "".join(
            f"{m['mae_k'][j]:>12.3f} /{m['rmse_k'][j]:>7.3f}" for m in models.values()))
    lines.append("mean".ljust(width) + "".join(
        f"{m['mae_mean_k']:>12.3f} /{m['rmse_mean_k']:>7.3f}" for m in models.values()))
    for h in next(iter(models.values()))["mae_by_horizon_k"]:
        lines.append(f"{h}-step mean MAE".ljust(width) + "".join(
            f"{m['mae_by_horizon_k'][h]:>21.3f}" for m in models.values()))
    lines.append("free-run MAE".ljust(width) + "".join(f"{m['free_run_mae_k']:>21.3f}" for m in models.values()))
    eig = metrics["eigenvalues"]
    lines.append(f"max |eig(A)| = {eig['max_modulus']:.5f} (band {eig['band'][0]}..{eig['band'][1]}, in band: "
                 f"{eig['in_band']}; slowest time constant {eig['slowest_time_constant_h']:.1f} h)")
    steps = np.array(metrics["gains"]["neural_ssm"]["step_response_k"])
    lines.append(f"response after {horizon} steps to a step of 1/4 input range [K], rows = zones, columns = inputs "
                 f"{metrics['inputs']}:")
    lines += ["  " + " ".join(f"{v:+7.3f}" for v in row) for row in steps]
    return "\n".join(lines)
