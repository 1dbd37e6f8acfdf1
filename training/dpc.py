"""DPC policy training: Adam on the DPC loss of the policy's rollouts through the frozen SSM, and its nominal
evaluation (the paper's Fig. 2: closed loop on the learned model, on the test set of D_ctrl)."""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from training.closed_loop import closed_loop_states, rollout_starts
from training.config import PolicyConfig
from training.data import Dataset, hydronic_layout_problem, valid_rows, window_starts
from training.ensemble import PolicyEnsemble
from training.losses import LossTerms, dpc_loss, heat_delivered
from training.observer import StateObserver
from training.policy import DPCPolicy, FeatureScaling, PolicyInputs
from training.rollout import Rollout, StateSpaceModel, rollout
from training.sampling import ControlSampler

__all__ = ["PolicyTrainingResult", "build_policy", "evaluate_policy", "plot_evaluation", "policy_loss",
           "train_ensemble", "train_policy", "write_evaluation"]


@dataclass(frozen=True)
class PolicyTrainingResult:
    """A trained policy (eval mode, the weights of the best dev loss) with its training record."""

    policy: DPCPolicy | PolicyEnsemble
    history: list[dict[str, float | None]]
    """One entry per dev evaluation: 'update', 'train_loss' (mean since the last entry; None at update 0) and the
    dev loss terms ('dev_total', 'dev_energy', ...)."""
    evaluation: dict[str, Any]
    """Nominal evaluation on the test set, see :func:`evaluate_policy`."""
    best_update: int
    """Number of updates after which the kept weights were reached (0 = initial weights)."""
    seconds: float
    """Wall-clock time of the training loop, s."""
    test_inputs: PolicyInputs
    """The test set of D_ctrl the evaluation ran on."""
    observer: StateObserver
    """The model's observer the policy's states come from (the served law's first part)."""
    members: tuple[PolicyTrainingResult, ...] = ()
    """For an ensemble: each member's own training result (history, best update, evaluation), in seed order."""


def build_policy(dataset: Dataset, *, sampler: ControlSampler, config: PolicyConfig) -> DPCPolicy:
    """A fresh policy for the dimensions of ``dataset``, normalised with its train split's statistics (gap rows
    left out; the states: the observer's on every window of the train split)."""
    train = valid_rows(dataset, "train")
    observer = sampler.observer
    rows = window_starts(dataset, "train", past_window=observer.past_window, horizon=config.horizon)
    noise = np.random.default_rng(0)
    states = torch.cat([sampler.observed(part, noise) for part in np.array_split(rows, min(8, len(rows)))])
    m = observer.model
    with torch.no_grad():
        output_map = (m.output_matrix() * m.y_scale[:, None]).double().numpy()
        output_bias = (m.output_map.bias * m.y_scale + m.y_mean).double().numpy()
    scaling = FeatureScaling.from_data(dataset.y[train], dataset.d[train], states.numpy(),
                                       output_map=output_map, output_bias=output_bias,
                                       input_min=dataset.input_min, input_max=dataset.input_max)
    return DPCPolicy(state_size=observer.nx, horizon=config.horizon, ny=dataset.ny, nu=dataset.nu, nd=dataset.nd,
                     scaling=scaling, hidden=config.hidden, activation=config.activation)


def policy_loss(policy: DPCPolicy, model: StateSpaceModel, inputs: PolicyInputs, *, dataset: Dataset,
                config: PolicyConfig) -> tuple[LossTerms, Rollout]:
    """The DPC loss (weights from ``config``) of one rollout of ``policy`` through ``model`` on ``inputs``."""
    result = rollout(policy, model, inputs)
    terms = dpc_loss(result, inputs, input_min=dataset.input_min, input_max=dataset.input_max,
                     energy=config.energy, energy_weight=config.energy_weight, rate_weight=config.rate_weight,
                     output_weight=config.output_weight, input_weight=config.input_weight,
                     comfort_margin=config.comfort_margin)
    return terms, result


def train_policy(model: nn.Module, dataset: Dataset, *, config: PolicyConfig, progress: bool = True,
                 label: str = "DPC policy", observer: StateObserver | None = None) -> PolicyTrainingResult:
    """Train a DPC policy through ``model`` (an SSM with observe/step/output, physical units).

    The model's parameters are frozen here (``requires_grad_(False)``, eval mode): only the policy learns. Fresh
    train samples are drawn every update; the dev set (fixed) is evaluated every ``config.eval_every`` updates and
    the best dev weights are kept. ``label`` names the progress bar; ``observer`` defaults to the model's
    (:class:`training.observer.StateObserver`; pass one to share it between the members of an ensemble).
    """
    layout = hydronic_layout_problem(dataset) if config.energy == "heat" else None
    if layout is not None:
        raise ValueError(f"PolicyConfig.energy={config.energy!r} needs inputs [supply temperature, one flow per "
                         f"zone]: {layout}; use energy='input'")
    model.eval()
    model.requires_grad_(False)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    observer = StateObserver(model) if observer is None else observer
    sampler = ControlSampler(dataset, observer=observer, horizon=config.horizon, config=config)
    policy = build_policy(dataset, sampler=sampler, config=config)
    rng = np.random.default_rng(config.seed)
    dev = sampler.sample("dev", config.dev_size, rng=np.random.default_rng([config.seed, 1]))
    test = sampler.sample("test", config.test_size, rng=np.random.default_rng([config.seed, 2]))
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.learning_rate)

    def dev_terms() -> dict[str, float]:
        with torch.no_grad():
            return policy_loss(policy, model, dev, dataset=dataset, config=config)[0].as_floats()

    on_policy = round(config.closed_loop_share * config.batch_size)
    if on_policy and config.closed_loop_start < config.updates:  # fail before any work if the split is too short
        rollout_starts(sampler, "train", steps=config.closed_loop_steps)
    pool: list[PolicyInputs] = []

    def draw(update: int) -> PolicyInputs:
        """A training batch: synthetic samples, and on-policy states once ``closed_loop_start`` is reached."""
        if on_policy == 0 or update < config.closed_loop_start:
            return sampler.sample("train", config.batch_size, rng=rng)
        if not pool or ((update - config.closed_loop_start) % config.closed_loop_refresh == 0
                        and update < config.updates):
            pool[:] = [closed_loop_states(policy, model, sampler, "train", config.closed_loop_pool,
                                          steps=config.closed_loop_steps, rng=rng)]
        rows = torch.as_tensor(rng.integers(config.closed_loop_pool, size=on_policy))
        states = [t[rows] for t in pool[0].as_tuple()]
        synthetic = sampler.sample("train", config.batch_size - on_policy, rng=rng).as_tuple() \
            if on_policy < config.batch_size else None
        if synthetic is None:
            return PolicyInputs(*states)
        return PolicyInputs(*(torch.cat([a, b]) for a, b in zip(states, synthetic, strict=True)))

    best = dev_terms()["total"]
    best_state, best_update = copy.deepcopy(policy.state_dict()), 0
    history: list[dict[str, float | None]] = [{"update": 0, "train_loss": None,
                                        **{f"dev_{k}": v for k, v in dev_terms().items()}}]
    running: list[float] = []
    started = time.perf_counter()
    bar = tqdm(range(1, config.updates + 1), desc=label, unit="update", disable=not progress)
    for update in bar:
        terms, _ = policy_loss(policy, model, draw(update), dataset=dataset, config=config)
        objective = terms.total
        if not torch.isfinite(objective):
            raise FloatingPointError(f"DPC loss is not finite at update {update} ({terms.as_floats()}): the SSM's "
                                     f"predictions diverge for these inputs (check the artifact's metrics), or the "
                                     f"loss weights or learning_rate ({config.learning_rate:g}) are too large")
        optimizer.zero_grad(set_to_none=True)
        objective.backward()
        optimizer.step()
        running.append(float(objective.detach()))
        if update % config.eval_every == 0 or update == config.updates:
            dev_now = dev_terms()
            history.append({"update": update, "train_loss": float(np.mean(running)),
                            **{f"dev_{k}": v for k, v in dev_now.items()}})
            running = []
            if dev_now["total"] < best:
                best, best_state, best_update = dev_now["total"], copy.deepcopy(policy.state_dict()), update
            bar.set_postfix(train=f"{history[-1]['train_loss']:.4g}", dev=f"{dev_now['total']:.4g}")
    seconds = time.perf_counter() - started
    policy.load_state_dict(best_state)
    policy.eval()
    policy.requires_grad_(False)
    evaluation = evaluate_policy(policy, model, test, dataset=dataset, config=config)
    evaluation["training"] = {"updates": config.updates, "batch_size": config.batch_size, "seconds": seconds,
                              "best_update": best_update, "parameter_count": policy.parameter_count()}
    return PolicyTrainingResult(policy=policy, history=history, evaluation=evaluation, best_update=best_update,
                                seconds=seconds, test_inputs=test, observer=observer)


def train_ensemble(model: nn.Module, dataset: Dataset, *, config: PolicyConfig,
                   progress: bool = True) -> PolicyTrainingResult:
    """``config.ensemble`` policies trained by :func:`train_policy` with seeds ``config.seed``, ``config.seed + 1``,
    ...; their :class:`PolicyEnsemble` (the one policy when ``ensemble == 1``) and every member evaluated on the
    first member's test set, the members' figures under ``evaluation["training"]["members"]``. ``history`` and
    ``best_update`` are the first member's, ``seconds`` the sum."""
    count = config.ensemble
    observer = StateObserver(model)
    members = tuple(train_policy(model, dataset, config=dataclasses.replace(config, seed=config.seed + k),
                                 progress=progress, label=f"DPC policy {k + 1}/{count}" if count > 1 else "DPC policy",
                                 observer=observer)
                    for k in range(count))
    first = members[0]
    policy = first.policy if len(members) == 1 else PolicyEnsemble([m.policy for m in members]).eval()
    evaluation = evaluate_policy(policy, model, first.test_inputs, dataset=dataset, config=config)
    rows = []
    for k, member in enumerate(members):
        own = member.evaluation if k == 0 else evaluate_policy(member.policy, model, first.test_inputs,
                                                               dataset=dataset, config=config)
        rows.append({"seed": config.seed + k, **member.evaluation["training"],
                     "output_violation_k": own["output_violation_k"], "loss": own["loss"]})
    seconds = sum(member.seconds for member in members)
    evaluation["training"] = {"updates": config.updates, "batch_size": config.batch_size, "seconds": seconds,
                              "best_update": first.best_update, "parameter_count": policy.parameter_count(),
                              "members": rows}
    return PolicyTrainingResult(policy=policy, history=first.history, evaluation=evaluation,
                                best_update=first.best_update, seconds=seconds, test_inputs=first.test_inputs,
                                observer=observer, members=members if len(members) > 1 else ())


def evaluate_policy(policy: DPCPolicy | PolicyEnsemble, model: StateSpaceModel, inputs: PolicyInputs, *,
                    dataset: Dataset, config: PolicyConfig) -> dict[str, Any]:
    """Nominal closed-loop statistics on the learned model for ``inputs`` (B samples).

    Output violations are measured against the requested comfort bounds (not the tightened ones), K; input
    violations in input units; ``heat_w`` is the heat proxy of :func:`training.losses.heat_delivered` (W, summed
    over zones) when the inputs are [supply temperature, flows].
    """
    with torch.no_grad():
        terms, result = policy_loss(policy, model, inputs, dataset=dataset, config=config)
        y = result.outputs
        below = torch.relu(inputs.output_lower - y)
        above = torch.relu(y - inputs.output_upper)
        violation = below + above
        u = result.controls
        u_violation = torch.relu(inputs.input_lower - u) + torch.relu(u - inputs.input_upper)
        stats: dict[str, Any] = {
            "samples": inputs.batch_size,
            "loss": terms.as_floats(),
            "output_violation_k": {"mean": float(violation.mean()), "max": float(violation.max()),
                                   "share_violated": float((violation > 1e-3).float().mean()),
                                   "per_zone_mean": violation.mean(dim=(0, 1)).tolist()},
            "input_violation": {"mean": float(u_violation.mean()), "max": float(u_violation.max())},
            "margin_above_lower_k": float((y - inputs.output_lower).mean()),
            "mean_controls": dict(zip(dataset.input_names, u.mean(dim=(0, 1)).tolist(), strict=True)),
        }
        if dataset.nu == dataset.ny + 1:
            start = torch.cat([result.now[:, None], y[:, :-1]], dim=1)
            stats["heat_w"] = {"mean": float(heat_delivered(u, start).sum(dim=-1).mean())}
    return stats


def write_evaluation(result: PolicyTrainingResult, path: Path) -> None:
    """Write the evaluation and the training history as JSON to ``path``."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps({"evaluation": result.evaluation, "history": result.history}, indent=2) + "\n")


def plot_evaluation(policy: DPCPolicy | PolicyEnsemble, model: StateSpaceModel, inputs: PolicyInputs, path: Path, *,
                    dataset: Dataset, samples: int = 3) -> None:
    """PNG: for the first ``samples`` samples, predicted zone temperatures with their comfort bounds (left) and
    the input trajectory (right: flows, supply temperature on a second axis when present)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = min(samples, inputs.batch_size)
    with torch.no_grad():
        result = rollout(policy, model, inputs.select(slice(0, samples)))
    hours = np.arange(1, policy.horizon + 1) * dataset.sampling_time_s / 3600.0
    fig, axes = plt.subplots(samples, 2, figsize=(12, 3.2 * samples), squeeze=False)
    colors = plt.get_cmap("tab10")
    for row in range(samples):
        ax = axes[row, 0]
        for zone, name in enumerate(dataset.output_names):
            color = colors(zone % 10)
            ax.plot(hours, result.outputs[row, :, zone].numpy(), color=color, label=name)
            ax.plot(hours, inputs.output_lower[row, :, zone].numpy(), color=color, ls="--", lw=0.8)
            ax.plot(hours, inputs.output_upper[row, :, zone].numpy(), color=color, ls=":", lw=0.8)
        ax.set_ylabel("zone temperature [degC]")
        ax.set_title(f"test sample {row}: predicted (solid), lower (--) and upper (:) bounds")
        ax = axes[row, 1]
        flows = [j for j, unit in enumerate(dataset.input_units) if unit != "degC"]
        temps = [j for j, unit in enumerate(dataset.input_units) if unit == "degC"]
        for j in flows:
            ax.step(hours - hours[0], result.controls[row, :, j].numpy(), where="post", label=dataset.input_names[j])
        ax.set_ylabel("inputs [" + ", ".join(sorted({dataset.input_units[j] for j in flows})) + "]")
        if temps:
            twin = ax.twinx()
            for j in temps:
                twin.step(hours - hours[0], result.controls[row, :, j].numpy(), where="post", color="k", ls="--",
                          label=dataset.input_names[j])
            twin.set_ylabel("supply [degC] (black --)")
        ax.set_title("policy trajectory")
    axes[0, 0].legend(fontsize=7, ncol=2)
    axes[0, 1].legend(fontsize=7, ncol=2)
    for ax in axes[-1]:
        ax.set_xlabel("hours ahead")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
