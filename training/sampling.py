"""D_ctrl: synthetic DPC training samples drawn from the identification dataset, as in the paper.

One sample at a time t of a split is:

* past outputs ``y[t-P+1..t]`` of the dataset plus white noise (``PolicyConfig.past_noise``), shifted: for a share
  ``anchored_share``, zone by zone so that the last value lies uniformly between ``reference + anchor_range[0]``
  and ``reference + anchor_range[1]``, the references being the first lower comfort bound, or the highest lower
  bound of the horizon, and the zone's occupied lower bound (``PolicyConfig.anchor_reference``): the states of the
  closed loop, in or near the band or coasting through a set-back, so that the bounds are feasible and violations
  teach the policy something; for the others by a uniform offset common to all zones plus one per zone (``past_offset``,
  ``zone_offset``), states the excitation did not visit;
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

    def __init__(self, dataset: Dataset, *, past_window: int, horizon: int, config: PolicyConfig) -> None:
        self.dataset = dataset
        self.past_window, self.horizon, self.config = past_window, horizon, config
        self._starts = {split: window_starts(dataset, split, past_window=past_window, horizon=horizon)
                        for split in ("train", "dev", "test")}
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
        lower, upper, occupied_lower = self.comfort_bounds(self.hours_of(ahead + 1), rng)
        past = self.past_outputs(t, lower, occupied_lower, rng)
        input_lower, input_upper = self.input_bounds(size, rng)
        arrays = (past, lower, upper, input_lower, input_upper, disturbances)
        return PolicyInputs(*(torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32) for a in arrays))

    def hours_of(self, rows: np.ndarray) -> np.ndarray:
        """Hour of the day (UTC, [0, 24)) of dataset rows (any shape)."""
        return self._hours[rows]

    def past_outputs(self, t: np.ndarray, lower: np.ndarray, occupied_lower: np.ndarray,
                     rng: np.random.Generator) -> np.ndarray:
        """Past windows (B, P, ny) ending at rows ``t`` (B,), anchored (``anchor_reference``) against the comfort
        bounds ``lower`` (B, >= N, ny) of the predictions and the occupied lower bound (B, ny), or offset; degC."""
        ahead = lower[:, :self.horizon]
        low_ref = ahead.max(axis=1) if self.config.anchor_reference == "horizon_lower" else ahead[:, 0]
        high_ref = low_ref if self.config.anchor_reference == "first_lower" else np.maximum(low_ref, occupied_lower)
        return self._past_outputs(t, low_ref, high_ref, rng)

    def _past_outputs(self, t: np.ndarray, low_ref: np.ndarray, high_ref: np.ndarray,
                      rng: np.random.Generator) -> np.ndarray:
        """Past windows (B, P, ny) ending at rows ``t`` (B,), anchored or offset, plus noise; ``low_ref`` and
        ``high_ref`` (B, ny) are the anchoring references (``PolicyConfig.anchor_reference``), degC."""
        c, ny = self.config, self.dataset.ny
        batch = len(t)
        rows = t[:, None] + np.arange(-self.past_window + 1, 1)[None, :]
        past = self.dataset.y[rows]
        offset = (rng.uniform(-c.past_offset, c.past_offset, size=(batch, 1, 1))
                  + rng.uniform(-c.zone_offset, c.zone_offset, size=(batch, 1, ny)))
        low, high = low_ref + c.anchor_range[0], high_ref + c.anchor_range[1]
        anchor = (low + rng.random(size=(batch, ny)) * (high - low))[:, None, :] - past[:, -1:, :]
        anchored = rng.random(size=(batch, 1, 1)) < c.anchored_share
        past = past + np.where(anchored, anchor, offset)
        return past + rng.normal(0.0, c.past_noise, size=past.shape)

    def comfort_bounds(self, hours: np.ndarray,
                        rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lower and upper bounds (B, T, ny) degC at ``hours`` (B, T) of the day, one schedule per sample and zone,
        and the occupied lower bound (B, ny) of each schedule, degC."""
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
        return np.where(occupied, occ_lo, un_lo), np.where(occupied, occ_hi, un_hi), occ_lo[:, 0, :]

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
