"""D_ctrl: synthetic DPC training samples drawn from the identification dataset, as in the paper.

One sample at a time t of a split is:

* a state [x, w]: the model's observer (:class:`training.observer.StateObserver`) on the dataset's window before t
  (past outputs plus white noise, ``PolicyConfig.past_noise``, and the inputs and disturbances of those steps); its
  integrating disturbance w gets white noise of w's own spread over the train split (a building that departs from
  its model more than the data showed); then moved along the model's steady state
  (:meth:`~training.observer.StateObserver.shift_outputs`) zone by zone so that its zone temperature lies uniformly
  between ``lower + anchor_range[0]`` and ``lower + anchor_range[1]``, ``lower`` the comfort bound of the first
  predicted step: the states of the closed loop, in or near the band, so that the bounds are feasible and
  violations teach the policy something;
* disturbance forecast ``d[t..t+N-1]`` of the dataset (the real weather at those times);
* comfort bounds for steps t+1..t+N from a randomised occupancy schedule per zone: a template of ``SCHEDULES``
  (the occupants' local hours: UTC plus the dataset's ``utc_offset_h``), shifted by up to ``schedule_shift_hours``,
  read at the dataset's time stamps, with occupied and unoccupied bands drawn from ``occupied_lower``/
  ``occupied_width`` and ``unoccupied_lower``/``unoccupied_width``;
* input bounds: the actuator range for a share ``full_input_range_share`` of the samples, else each end moved
  inward by up to ``input_narrowing`` of the range (constant over the horizon).

Windows lie wholly inside the dataset's train, dev or test split, so the three sets of D_ctrl do not share data.
"""

from __future__ import annotations

import numpy as np
import torch

from training.config import PolicyConfig
from training.data import Dataset, window_starts
from training.observer import StateObserver
from training.policy import PolicyInputs

__all__ = ["SCHEDULES", "ControlSampler", "occupied_mask"]

SCHEDULES: dict[str, tuple[tuple[float, float], ...]] = {
    "home_day": ((6.0, 8.5), (17.0, 22.5)),
    "home_all_day": ((7.0, 23.0),),
    "evening": ((16.0, 23.0),),
    "night": ((21.5, 7.0),),
    "office": ((8.0, 18.0),),
    "always": ((0.0, 24.0),),
    "never": (),
}
"""Occupancy templates: [start, end) hours of the day; an interval with start > end wraps past midnight."""

_SECONDS_PER_DAY = 86_400


def occupied_mask(hours: np.ndarray, intervals: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Boolean mask of ``hours`` (any shape, in [0, 24)) falling inside any of ``intervals``."""
    inside = np.zeros(np.shape(hours), dtype=bool)
    for start, end in intervals:
        inside |= (hours >= start) & (hours < end) if start <= end else (hours >= start) | (hours < end)
    return inside


class ControlSampler:
    """Draws :class:`PolicyInputs` batches (float32, physical units) from one dataset; see the module docstring."""

    def __init__(self, dataset: Dataset, *, observer: StateObserver, horizon: int, config: PolicyConfig) -> None:
        self.dataset, self.observer = dataset, observer
        past_window = observer.past_window
        self.past_window, self.horizon, self.config = past_window, horizon, config
        self._starts = {split: window_starts(dataset, split, past_window=past_window, horizon=horizon)
                        for split in ("train", "dev", "test")}
        self._clean = self._observe_rows(np.concatenate(list(self._starts.values())))
        latent = observer.model.latent_size
        self._disturbance_spread = self._clean[torch.as_tensor(self._starts["train"]), latent:].std(dim=0)
        """(ny,) spread of the integrating disturbance over the train split's observed states."""
        seconds = dataset.times.astype("datetime64[s]").astype(np.int64)
        self._hours = ((seconds % _SECONDS_PER_DAY) / 3600.0 + dataset.utc_offset_h) % 24.0  # the occupants' hour

    def sample(self, split: str, size: int, *, rng: np.random.Generator) -> PolicyInputs:
        """``size`` samples from windows of ``split`` ('train', 'dev' or 'test'), drawn with ``rng``."""
        if split not in self._starts:
            raise ValueError(f"split {split!r} is unknown; expected one of {sorted(self._starts)}")
        if not isinstance(size, int) or size < 1:
            raise ValueError(f"sample size must be an integer >= 1, got {size!r}")
        t = rng.choice(self._starts[split], size=size)
        ahead = t[:, None] + np.arange(self.horizon)[None, :]
        disturbances = self.dataset.d[ahead]
        lower, upper = self.comfort_bounds(self.hours_of(ahead + 1), rng)
        state = self.states(t, lower, rng)
        input_lower, input_upper = self.input_bounds(size, rng)
        arrays = (lower, upper, input_lower, input_upper, disturbances)
        return PolicyInputs(state, *(torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32) for a in arrays))

    def hours_of(self, rows: np.ndarray) -> np.ndarray:
        """Hour of the day (UTC, [0, 24)) of dataset rows (any shape)."""
        return self._hours[rows]

    def states(self, t: np.ndarray, lower: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        """States (B, nx) now at rows ``t`` (B,), anchored against the lower comfort bound of the first predicted
        step, ``lower[:, 0]`` of the bounds ``lower`` (B, >= 1, ny) of the predictions, degC."""
        return self._states(t, lower[:, 0], rng)

    def _observe_rows(self, t: np.ndarray) -> torch.Tensor:
        """The observer's states of the dataset's windows now at rows ``t`` in the rows of a (T, nx) tensor
        (computed once: the observer is frozen)."""
        states = []
        for part in np.array_split(t, max(1, len(t) // 1024)):
            rows = part[:, None] + np.arange(-self.past_window + 1, 1)[None, :]
            window = (torch.as_tensor(a, dtype=torch.float32) for a in (self.dataset.y[rows],
                                                                        self.dataset.u[rows - 1],
                                                                        self.dataset.d[rows - 1]))
            with torch.no_grad():
                states.append(self.observer(*window))
        table = torch.zeros(len(self.dataset), self.observer.nx)
        table[torch.as_tensor(t)] = torch.cat(states)
        return table

    def observed(self, t: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        """The observer's states (B, nx) at rows ``t`` (B,) from the dataset's windows, the past outputs with white
        noise of ``past_noise`` K (the observer is linear in the outputs, so the noise adds its kernel's image)."""
        clean = self._clean[torch.as_tensor(t)]
        noise = rng.normal(0.0, self.config.past_noise, size=(len(t), self.past_window * self.dataset.ny))
        with torch.no_grad():
            return clean + self.observer.output_noise(torch.as_tensor(noise, dtype=torch.float32))

    def _states(self, t: np.ndarray, reference: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        """Observed states at rows ``t`` (B,) moved so that each zone lies between ``reference + anchor_range[0]``
        and ``reference + anchor_range[1]`` (B, ny), degC."""
        c = self.config
        state = self.observed(t, rng)
        # randomised integrating disturbance: the observed one plus as much again, so that the policy learns to
        # act on it (a building warmer or colder than its model, by more than the identification data showed)
        extra = rng.normal(size=(len(t), self.dataset.ny)) * self._disturbance_spread.numpy()
        state = torch.cat([state[:, :-self.dataset.ny],
                           state[:, -self.dataset.ny:] + torch.as_tensor(extra, dtype=torch.float32)], dim=1)
        low, high = reference + c.anchor_range[0], reference + c.anchor_range[1]
        target = torch.as_tensor(low + rng.random(size=low.shape) * (high - low), dtype=torch.float32)
        with torch.no_grad():
            return self.observer.shift_outputs(state, target - self.observer.output(state))

    def comfort_bounds(self, hours: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (B, T, ny) degC at ``hours`` (B, T) of the day, one schedule per sample and zone."""
        c, ny = self.config, self.dataset.ny
        batch = hours.shape[0]
        templates = list(SCHEDULES.values())
        choice = rng.integers(len(templates), size=(batch, 1, ny))
        shift = rng.uniform(-c.schedule_shift_hours, c.schedule_shift_hours, size=(batch, 1, ny))
        local = np.mod(hours[:, :, None] - shift, 24.0)
        occupied = np.zeros(local.shape, dtype=bool)
        for index, intervals in enumerate(templates):
            occupied |= (choice == index) & occupied_mask(local, intervals)
        occ_lo = rng.uniform(*c.occupied_lower, size=(batch, 1, ny))
        occ_hi = occ_lo + rng.uniform(*c.occupied_width, size=(batch, 1, ny))
        un_lo = np.minimum(rng.uniform(*c.unoccupied_lower, size=(batch, 1, ny)), occ_lo)
        un_hi = np.maximum(un_lo + rng.uniform(*c.unoccupied_width, size=(batch, 1, ny)), occ_hi)
        return np.where(occupied, occ_lo, un_lo), np.where(occupied, occ_hi, un_hi)

    def input_bounds(self, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper input bounds (B, N, nu) inside the actuator limits."""
        c = self.config
        u_min, u_max = self.dataset.input_min, self.dataset.input_max
        span = u_max - u_min
        narrowed = rng.random(size=(batch, 1, 1)) >= c.full_input_range_share
        cut_lo = rng.uniform(0.0, c.input_narrowing, size=(batch, 1, span.size)) * narrowed
        cut_hi = rng.uniform(0.0, c.input_narrowing, size=(batch, 1, span.size)) * narrowed
        lower = np.broadcast_to(u_min + cut_lo * span, (batch, self.horizon, span.size))
        upper = np.broadcast_to(u_max - cut_hi * span, (batch, self.horizon, span.size))
        return lower, upper
