"""System identification: fit a :class:`NeuralSSM` to a dataset with a multi-step loss.

Loss per batch of windows (all on normalised outputs, ``(y - mean) / scale``):

* prediction: the mean over the horizons h of ``HORIZONS`` (up to N) of the MSE over the first h steps of the
  open-loop rollout: the metric a controller's horizons see, so that the first steps (what the observer knows)
  weigh as much as the long ones (what the slow modes decide);
* observer (``observer_weight``): MSE of the output of the observed state against the current output;
* contribution (``contribution_weight``): mean squared excess of |f_u(u)| and |f_d(d)| over ``contribution_bound``;
* smoothness (``smoothness_weight``): mean squared latent change per step;
* gain sign (``gain_sign_weight``): mean squared negative part of the step-response gains C S_K J_u(u) after
  K = N and 4N steps and in steady state (S_K = sum_{k<K} A^k, J_u the Jacobian of f_u at inputs sampled from
  the batch, per full actuator range, normalised output units): heating must not cool any zone.

Adam(W) with a cosine learning-rate decay, early stopping on the dev prediction MSE (best weights kept), seeded.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from training.config import SysidConfig
from training.data import (
    Dataset,
    DatasetError,
    Windows,
    check_varies,
    check_windows,
    make_windows,
    valid_rows,
)
from training.ssm import NeuralSSM

__all__ = ["HORIZONS", "Batch", "TrainResult", "fit_normalization", "horizon_weights", "prediction_mse",
           "step_response_gains", "sysid_loss", "to_batch", "train_ssm"]


HORIZONS: tuple[int, ...] = (1, 32, 96, 192)
"""Prediction horizons, steps, of the loss and of the mean-MAE metrics (those beyond N are left out)."""


def horizon_weights(steps: int) -> Tensor:
    """(steps,) weights of the prediction steps whose weighted mean is the mean over ``HORIZONS`` (up to
    ``steps``, and ``steps`` itself) of the mean over the first h steps; they sum to 1."""
    horizons = sorted({h for h in HORIZONS if h <= steps} | {steps})
    weights = torch.zeros(steps)
    for h in horizons:
        weights[:h] += 1.0 / (h * len(horizons))
    return weights


@dataclass(frozen=True)
class Batch:
    """Windows as float32 tensors, shapes (batch, time, dim); see :class:`training.data.Windows`."""

    y_past: Tensor
    u_past: Tensor
    d_past: Tensor
    u: Tensor
    d: Tensor
    y_next: Tensor

    def __getitem__(self, index: Tensor) -> Batch:
        return Batch(*(getattr(self, name)[index] for name in _BATCH_FIELDS))

    @property
    def past(self) -> tuple[Tensor, Tensor, Tensor]:
        """(y_past, u_past, d_past): the observer's window."""
        return self.y_past, self.u_past, self.d_past

    def __len__(self) -> int:
        return int(self.y_past.shape[0])


@dataclass(frozen=True)
class TrainResult:
    """Outcome of :func:`train_ssm`."""

    model: NeuralSSM
    """The model with the best dev weights, in eval mode."""
    history: list[dict[str, float]]
    """Per epoch: 'epoch', 'train_loss' (total), 'train_prediction', 'dev_prediction' (normalised MSE)."""
    best_epoch: int
    """Epoch (1-based) whose weights were kept."""
    seconds: float
    """Wall-clock training time, s."""
    stop_reason: str
    """'epochs', 'patience' or 'time budget'."""


_BATCH_FIELDS = ("y_past", "u_past", "d_past", "u", "d", "y_next")


def to_batch(windows: Windows) -> Batch:
    """Tensors from numpy windows (shared memory, no copy)."""
    return Batch(*(torch.from_numpy(np.ascontiguousarray(getattr(windows, name))) for name in _BATCH_FIELDS))


def fit_normalization(model: NeuralSSM, dataset: Dataset) -> None:
    """Set the model's normalisation from the training split.

    Outputs: per-zone mean, one pooled scale for all zones (so the loss weighs every zone's kelvin equally).
    Inputs: the actuator range, u_mean = input_min and u_scale = input_max - input_min (1 if zero), so the model
    sees inputs in [0, 1] and f_u is zero with the heating off. Disturbances: per-column mean and standard deviation
    (1 for a constant column).
    """
    rows = valid_rows(dataset, "train")  # gap rows (NaN) left out
    y, d = dataset.y[rows], dataset.d[rows]
    y_scale = np.full(dataset.ny, max(float(np.sqrt(np.mean((y - y.mean(0)) ** 2))), 1e-3))
    u_range = dataset.input_max - dataset.input_min
    u_scale = np.where(u_range > 1e-12, u_range, 1.0)
    d_scale = np.where(d.std(0) > 1e-9, d.std(0), 1.0)
    model.set_normalization(y_mean=y.mean(0), y_scale=y_scale, u_mean=dataset.input_min, u_scale=u_scale,
                            d_mean=d.mean(0), d_scale=d_scale)


def sysid_loss(model: NeuralSSM, batch: Batch, config: SysidConfig) -> tuple[Tensor, dict[str, float]]:
    """Total training loss of a batch and its parts (floats: 'prediction', 'observer', 'contribution', 'smooth')."""
    out = model.rollout(*batch.past, batch.u, batch.d)
    scale = model.y_scale
    per_step = (((out.y - batch.y_next) / scale) ** 2).mean(dim=(0, 2))
    prediction = (per_step * horizon_weights(len(per_step)).to(per_step.dtype)).sum()
    observer = (((out.y_now - batch.y_past[:, -1]) / scale) ** 2).mean()
    bound = config.contribution_bound
    contribution = (torch.relu(out.input_part.abs() - bound) ** 2).mean() + \
        (torch.relu(out.disturbance_part.abs() - bound) ** 2).mean()
    smooth = ((out.x[:, 1:] - out.x[:, :-1]) ** 2).mean()
    if config.gain_sign_weight > 0:
        flat = batch.u.reshape(-1, batch.u.shape[-1])
        picks = torch.linspace(0, len(flat) - 1, config.gain_samples).long()
        gains = step_response_gains(model, flat[picks], horizons=(config.horizon, 4 * config.horizon, None))
        gain_sign = (torch.relu(-gains) ** 2).mean()
    else:
        gain_sign = torch.zeros(())
    total = (prediction + config.observer_weight * observer + config.contribution_weight * contribution
             + config.smoothness_weight * smooth + config.gain_sign_weight * gain_sign)
    parts = {name: float(value.detach()) for name, value in
             (("prediction", prediction), ("observer", observer), ("contribution", contribution), ("smooth", smooth),
              ("gain_sign", gain_sign))}
    return total, parts


def step_response_gains(model: NeuralSSM, u: Tensor, *, horizons: tuple[int | None, ...]) -> Tensor:
    """Linearised step-response gains at inputs u (M, nu): (M, len(horizons), ny, nu).

    Entry [m, h, i, j]: change of normalised output i after ``horizons[h]`` steps (None = steady state) of a step
    of input j by its full actuator range (u_scale), from steady state, linearised at u[m]: C S_K J_u(u[m]) u_scale_j.
    """
    a = model.transition_matrix()
    eye = torch.eye(model.latent_size, dtype=a.dtype)
    # S_K = sum_{k<K} A^k = (I - A)^-1 (I - A^K), S_inf = (I - A)^-1; invertible since |eig(A)| <= lambda_max < 1
    sums = torch.stack([torch.linalg.solve(eye - a, eye if k is None else eye - torch.linalg.matrix_power(a, k))
                        for k in horizons])
    response = model.output_map.weight @ sums  # (H, ny, nx)
    jac = torch.func.vmap(torch.func.jacrev(model.input_contribution))(u)  # (M, nx, nu) per input unit
    return torch.einsum("hyx,mxu->mhyu", response, jac) * model.u_scale


def prediction_mse(model: NeuralSSM, batch: Batch, *, chunk: int = 4096) -> float:
    """Normalised prediction MSE of ``model`` on ``batch`` (no gradients), the steps weighted as in the loss
    (:func:`horizon_weights`)."""
    steps = batch.y_next.shape[1]
    per_step = torch.zeros(steps, dtype=torch.float64)
    with torch.no_grad():
        for i in range(0, len(batch), chunk):
            part = batch[torch.arange(i, min(i + chunk, len(batch)))]
            error = ((model(*part.past, part.u, part.d) - part.y_next) / model.y_scale) ** 2
            per_step += error.double().sum(dim=(0, 2))
    per_step /= len(batch) * batch.y_next.shape[2]
    return float((per_step * horizon_weights(steps).double()).sum())


def check_input_layout(dataset: Dataset, config: SysidConfig) -> None:
    """Raise :class:`training.data.DatasetError` if ``config.input_products`` (heat ~ supply temperature x each
    other input, the radiator physics) is on and the first input is not a supply temperature with others after it.
    The products use inputs scaled to their ranges, so the other inputs' units (kg/s, kg/h, l/h) do not matter."""
    if not config.input_products:
        return
    if dataset.nu < 2:
        problem = f"a supply temperature and at least one flow expected, got nu = {dataset.nu} input"
    elif dataset.input_units[0] not in ("degC", "K"):
        problem = (f"the first input must be the supply temperature (unit degC), got {dataset.input_names[0]!r} in "
                   f"{dataset.input_units[0]!r}")
    else:
        return
    raise DatasetError(f"SysidConfig.input_products (radiator physics: heat ~ supply temperature x flow) needs the "
                       f"hydronic inputs of docs/contracts.md section 1: {problem}; for other actuators set "
                       f'"input_products": false in --config')


def train_ssm(dataset: Dataset, config: SysidConfig, *, progress: bool = True) -> TrainResult:
    """Build, normalise and train a :class:`NeuralSSM` on ``dataset`` (train split; early stopping on dev).

    Raises :class:`training.data.DatasetError` if a split is too short for ``past_window + horizon`` samples or a
    column is constant over the train split (:func:`training.data.check_varies`), and
    ``FloatingPointError`` if the loss stops being finite (training diverged; nothing is returned to be saved).
    """
    check_windows(dataset, past_window=config.past_window, horizon=config.horizon)
    check_varies(dataset)
    check_input_layout(dataset, config)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(dataset, config, progress=progress)
    finally:
        torch.set_num_threads(threads)


def _train(dataset: Dataset, config: SysidConfig, *, progress: bool) -> TrainResult:
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = NeuralSSM(ny=dataset.ny, nu=dataset.nu, nd=dataset.nd, config=config)
    fit_normalization(model, dataset)
    kw = {"past_window": config.past_window, "horizon": config.horizon}
    train = to_batch(make_windows(dataset, "train", stride=config.window_stride, **kw))
    dev = to_batch(make_windows(dataset, "dev", **kw))
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(len(train) / config.batch_size)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 0.05 + 0.95 * 0.5 * (
        1 + math.cos(math.pi * min(step / (config.epochs * steps_per_epoch), 1.0))))
    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    history: list[dict[str, float]] = []
    stop_reason = "epochs"
    started = time.perf_counter()
    bar = tqdm(range(1, config.epochs + 1), desc="sysid", unit="epoch", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        order = torch.from_numpy(rng.permutation(len(train)))
        totals = np.zeros(2)
        for i in range(0, len(train), config.batch_size):
            batch = train[order[i:i + config.batch_size]]
            loss, parts = sysid_loss(model, batch, config)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            schedule.step()
            totals += np.array([float(loss.detach()), parts["prediction"]]) * len(batch)
        model.eval()
        dev_mse = prediction_mse(model, dev)
        if not (np.isfinite(totals).all() and np.isfinite(dev_mse)):
            raise FloatingPointError(f"SSM training diverged at epoch {epoch}: train loss {totals[0] / len(train):g}, "
                                     f"dev prediction MSE {dev_mse:g} (not finite); lower learning_rate "
                                     f"({config.learning_rate:g}) or check the dataset's scales")
        record = {"epoch": epoch, "train_loss": totals[0] / len(train), "train_prediction": totals[1] / len(train),
                  "dev_prediction": dev_mse}
        history.append(record)
        if dev_mse < best[0]:
            best = (dev_mse, epoch, copy.deepcopy(model.state_dict()))
        bar.set_postfix(train=f"{record['train_loss']:.4f}", dev=f"{dev_mse:.4f}", best=best[1])
        if epoch - best[1] >= config.patience:
            stop_reason = "patience"
            break
        if time.perf_counter() - started > 60.0 * config.max_minutes:
            stop_reason = "time budget"
            break
    bar.close()
    model.load_state_dict(best[2])
    model.eval()
    return TrainResult(model=model, history=history, best_epoch=best[1], seconds=time.perf_counter() - started,
                       stop_reason=stop_reason)
