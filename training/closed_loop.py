"""On-policy D_ctrl: the states the policy itself drives the SSM into, from receding-horizon rollouts on the model.

The synthetic samples of ``training.sampling`` place the state near the first comfort bound; in the real
closed loop the zones are where the policy put them (coasting through a set-back, pre-heated before occupancy,
held just above the band). :func:`closed_loop_states` runs the current policy in closed loop on the frozen SSM,
as the building will (apply row 0 of the trajectory, step the model, repeat), and returns the policy inputs met on
the way, which ``train_policy`` mixes into its batches (``PolicyConfig.closed_loop_share``).

One rollout per sample: a start row of the split, a comfort schedule drawn as in ``ControlSampler`` over the
whole run, the dataset's disturbances, input bounds as in ``ControlSampler``. Everything here is the model's own
world: no plant data beyond the identification dataset is used.
"""

from __future__ import annotations

import numpy as np
import torch

from training.data import DatasetError, window_starts
from training.policy import DPCPolicy, PolicyInputs
from training.rollout import StateSpaceModel
from training.sampling import ControlSampler

__all__ = ["closed_loop_states", "rollout_starts"]


def rollout_starts(sampler: ControlSampler, split: str, *, steps: int) -> np.ndarray:
    """Rows of ``split`` a rollout of ``steps`` steps can start at (its windows and bounds stay inside the split);
    raises ``ValueError`` naming the split's size when there are none."""
    if steps < 1:
        raise ValueError(f"closed-loop steps must be >= 1, got {steps}")
    try:
        return window_starts(sampler.dataset, split, past_window=sampler.past_window, horizon=sampler.horizon + steps)
    except DatasetError as error:
        raise ValueError(f"closed-loop rollouts of {steps} steps (PolicyConfig.closed_loop_steps; set "
                         f"closed_loop_share 0 to train without them): {error}") from None


@torch.no_grad()
def closed_loop_states(policy: DPCPolicy, model: StateSpaceModel, sampler: ControlSampler, split: str, size: int,
                       *, steps: int, rng: np.random.Generator) -> PolicyInputs:
    """``size`` policy inputs (float32) met by ``policy`` in closed loop on ``model``.

    ``size`` rollouts of ``steps`` receding-horizon steps each start from ``sampler``'s states of ``split`` (apply
    row 0, step the model, ask again); each contributes the inputs of one step drawn uniformly from 1..steps (so the
    pool covers the whole run).
    """
    horizon = sampler.horizon
    dataset = sampler.dataset
    t0 = rng.choice(rollout_starts(sampler, split, steps=steps), size=size)
    rows = t0[:, None] + np.arange(steps + horizon)[None, :]
    lower, upper = sampler.comfort_bounds(sampler.hours_of(rows + 1), rng)  # for y at rows + 1
    x = sampler.states(t0, lower, rng)
    input_lower, input_upper = sampler.input_bounds(size, rng)
    d = torch.as_tensor(dataset.d[rows], dtype=torch.float32)
    lower_t, upper_t = (torch.as_tensor(a, dtype=torch.float32) for a in (lower, upper))
    input_lower_t, input_upper_t = (torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)
                                    for a in (input_lower, input_upper))
    pick = rng.integers(1, steps + 1, size=size)
    picked: list[list[torch.Tensor]] = [[] for _ in range(6)]
    for k in range(steps + 1):
        inputs = PolicyInputs(x, lower_t[:, k:k + horizon], upper_t[:, k:k + horizon], input_lower_t,
                              input_upper_t, d[:, k:k + horizon])
        due = np.flatnonzero(pick == k)
        for field, tensor in zip(picked, inputs.as_tuple(), strict=True):
            if len(due):
                field.append(tensor[due])
        if k == steps:
            break
        x = model.step(x, policy.act(inputs)[:, 0], d[:, k])
    return PolicyInputs(*(torch.cat(field).contiguous() for field in picked))  # grouped by step; draws are random
