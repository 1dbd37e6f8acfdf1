"""The HTTP control client: the DPC policy served by ``service``, called like a building controller would.

``ControlClient.connect(http, ...)`` reads the model's contract (``GET /v1/models/{name}``: P, N, names, limits)
and refuses a plant whose zones, inputs or measured disturbances do not match it. ``step(obs) -> u_traj`` (N, nu)
then builds the request (past P measured outputs, the comfort bounds and the measured-disturbance forecast of the
next N steps in the model's disturbance order, the actuator limits as input bounds), POSTs it with a timeout and a
bounded retry within one time budget per step, and returns the controls. When the service cannot answer in time,
answers an error or controls outside the limits it was sent, or answers with its own safe fallback, that step is
controlled by the rule-based controller instead and counted in ``fallback_steps`` (by reason in
``fallback_reasons``); ``answered_by`` counts the answered steps per model (a reload during a run shows there).
Two optional feedbacks work against plant-model mismatch: :class:`OffsetFeedback` shifts the band sent, and
:class:`~emulator.coast_limit.CoastLimit` cuts the answered flows for now of zones warmer than their band needs
soon. The wire format is ``service.schemas`` (defined once).
"""

from __future__ import annotations

import collections
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass

import httpx
import numpy as np
import pydantic

from emulator.coast_limit import CoastLimit
from emulator.fields import require_nonnegative, require_positive
from emulator.loop import Observation, bounds_ahead
from emulator.rbc import RuleBasedController
from service.schemas import ControlRequest, ControlResponse, ModelInfo, ModelList

__all__ = ["ClientError", "ControlClient", "OffsetFeedback"]

RETRY_STATUS = frozenset({429, 500, 502, 503, 504})


class ClientError(ValueError):
    """The served model does not fit the plant (names, dimensions, sampling time), or it cannot be found."""


@dataclass(frozen=True)
class OffsetFeedback:
    """Offset-free feedback around the policy: a per-zone integral shifts the comfort band sent to the service
    (a zone that stays too cold is asked for a higher band, one that stays too warm for a lower one). It corrects a
    steady plant-model mismatch without retraining.

    Two error signals: with ``track_k`` unset, the measured violation of the band (zero inside it; the shift
    leaks away while the zone is inside). With ``track_k`` set, the distance of the zone from ``lower + track_k``
    (integral action towards that level, which also takes back the heat a zone gets too much), integrated only
    while the zone is within ``track_window_k`` of that level, so that a set-back, where the zone floats well above
    its lower bound on purpose, does not wind the integral up; above the level at ``warm_gain_per_h`` if set."""

    gain_per_h: float = 1.0
    """Shift per K of violation per hour, K/(K h)."""
    max_shift_k: float = 2.0
    """Largest shift of a zone's band, K."""
    leak_h: float = 24.0
    """While a zone is inside its band its shift decays with this time constant, h (violation mode only)."""
    track_k: float | None = None
    """Tracking mode: the level above the lower bound each zone is steered to, K; None = violation mode."""
    track_window_k: float = 1.5
    """Tracking mode: integrate only while |lower + track_k - y| is at most this, K."""
    warm_gain_per_h: float | None = None
    """Tracking mode: the gain while a zone is above its level (the band is being lowered), K/(K h); None = the
    same as ``gain_per_h``. A smaller one lowers the band more gently than it raises it, so that a zone the band
    took down fast does not undershoot into the next occupied period."""

    def __post_init__(self) -> None:
        require_positive(self, "gain_per_h", "max_shift_k", "leak_h", "track_window_k")
        require_nonnegative(self, "track_k", optional=True)
        if self.warm_gain_per_h is not None and self.track_k is None:
            raise ValueError("OffsetFeedback.warm_gain_per_h needs track_k (it is the tracking mode's gain above the "
                             "level)")
        require_positive(self, "warm_gain_per_h", optional=True)

    def update(self, shift: np.ndarray, y: np.ndarray, lower: np.ndarray, upper: np.ndarray, *,
               hours: float) -> np.ndarray:
        """The next shift (nz,) K from the current one, measured ``y`` (nz,) and the bounds now (nz,), degC."""
        if self.track_k is not None:
            error = lower + self.track_k - y
            error = np.where(np.abs(error) <= self.track_window_k, error, 0.0)
            warm_gain = self.gain_per_h if self.warm_gain_per_h is None else self.warm_gain_per_h
            gain = np.where(error < 0.0, warm_gain, self.gain_per_h)
            return np.clip(shift + gain * hours * error, -self.max_shift_k, self.max_shift_k)
        error = np.maximum(lower - y, 0.0) - np.maximum(y - upper, 0.0)
        leak = np.where(error == 0.0, shift * hours / self.leak_h, 0.0)
        return np.clip(shift + self.gain_per_h * hours * error - leak, -self.max_shift_k, self.max_shift_k)


def _get_json(http: httpx.Client, url: str, headers: dict[str, str]) -> bytes:
    try:
        response = http.get(url, headers=headers)
    except httpx.HTTPError as exc:
        raise ClientError(f"GET {url} failed: {type(exc).__name__}: {exc}") from exc
    if response.status_code != 200:
        raise ClientError(f"GET {url} answered {response.status_code}: {response.text[:300]}")
    return response.content


class ControlClient:
    """DPC over HTTP with a rule-based fallback; build it with :meth:`connect`."""

    name = "dpc"

    def __init__(
        self,
        http: httpx.Client,
        info: ModelInfo,
        *,
        fallback: RuleBasedController,
        measured_names: Sequence[str],
        u_min: np.ndarray,
        u_max: np.ndarray,
        timeout_s: float = 2.0,
        retries: int = 1,
        api_key: str | None = None,
        offset_feedback: OffsetFeedback | None = None,
        coast_limit: CoastLimit | None = None,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0 s, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        missing = sorted(set(info.disturbance_names) - set(measured_names))
        extra = sorted(set(measured_names) - set(info.disturbance_names))
        if missing or extra:
            raise ClientError(
                f"model {info.name!r} expects disturbances {info.disturbance_names} but the plant measures "
                f"{list(measured_names)} (missing: {missing}, not used by the model: {extra})"
            )
        self.http, self.info, self.fallback = http, info, fallback
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.step_budget_s = self.timeout_s * (self.retries + 1)
        """The time a step gives the service, all attempts together, s: no attempt starts after it and an answer
        still arriving is dropped at the next chunk (so a step can run up to one read timeout past it); then the
        step falls back."""
        self.headers = {"X-API-Key": api_key} if api_key else {}
        self._columns = [list(measured_names).index(name) for name in info.disturbance_names]
        n = info.horizon
        self._u_min, self._u_max = np.asarray(u_min, float), np.asarray(u_max, float)
        self._input_lower = np.tile(self._u_min, (n, 1)).tolist()
        self._input_upper = np.tile(self._u_max, (n, 1)).tolist()
        self.last_fallback = False
        self.last_error = ""
        self.fallback_steps = 0
        self.fallback_reasons: collections.Counter[str] = collections.Counter()
        self.service_clipped = 0
        self.answered_by: collections.Counter[str] = collections.Counter()
        """Answered steps per model ("name version sha256[:12]"): more than one key means the model was reloaded
        during the run."""
        self.offset_feedback = offset_feedback
        self.shift_k = np.zeros(info.ny)
        self.coast_limit = coast_limit
        self.coast_limited = np.zeros(info.ny, dtype=int)
        """Answered steps per zone whose flow the coasting limit cut."""
        self.coast_lookahead = np.zeros(info.ny)
        """The coasting limit's look-ahead per zone now, steps."""
        self._coast_before: np.ndarray | None = None
        self._coast_fallback_k = -1
        """The last step index the rule-based controller had (the warm-up before the run counts as step -1)."""
        if coast_limit is not None:
            expected = ["supply_temperature", *(f"mass_flow_{zone}" for zone in info.output_names)]
            if list(info.input_names) != expected:
                raise ClientError(f"the coasting limit needs the hydronic inputs {expected}; model {info.name!r} has "
                                  f"{list(info.input_names)}")
            steps = coast_limit.lookahead_steps(info.sampling_time_s)
            if steps > info.horizon:
                raise ClientError(f"the coasting look-ahead (--coast-lookahead-h) {coast_limit.lookahead_h:g} h is "
                                  f"{steps} steps, past the {info.horizon} steps of bounds a request carries; "
                                  f"expected at most {info.horizon * info.sampling_time_s / 3600.0:g} h")
            self.coast_lookahead[:] = steps
        self._last_k: int | None = None

    @classmethod
    def connect(
        cls,
        http: httpx.Client,
        *,
        model: str | None,
        fallback: RuleBasedController,
        zone_names: Sequence[str],
        measured_names: Sequence[str],
        u_min: np.ndarray,
        u_max: np.ndarray,
        ts: float,
        timeout_s: float = 2.0,
        retries: int = 1,
        api_key: str | None = None,
        offset_feedback: OffsetFeedback | None = None,
        coast_limit: CoastLimit | None = None,
    ) -> ControlClient:
        """Read the served model's contract and check it against the plant: ``zone_names`` (nz,), measured
        disturbance names, actuator limits ``u_min``/``u_max`` (nu,) and step ``ts``, s."""
        headers = {"X-API-Key": api_key} if api_key else {}
        try:
            if model is None:
                listed = ModelList.model_validate_json(_get_json(http, "/v1/models", headers)).models
                if len(listed) != 1:
                    raise ClientError(f"the service serves {[m.name for m in listed]}; name one with --model")
                info = listed[0]
            else:
                info = ModelInfo.model_validate_json(_get_json(http, f"/v1/models/{model}", headers))
        except pydantic.ValidationError as exc:
            raise ClientError(f"the service's model description does not match service.schemas: {exc}") from exc
        nu = len(u_min)
        if info.ny != len(zone_names):
            raise ClientError(f"model {info.name!r} has ny={info.ny} outputs, the plant has {len(zone_names)} zones")
        if info.nu != nu:
            raise ClientError(f"model {info.name!r} has nu={info.nu} inputs, the plant has {nu} actuators")
        if abs(info.sampling_time_s - ts) > 1e-6:
            raise ClientError(f"model {info.name!r} has sampling_time_s={info.sampling_time_s}, the loop steps {ts} s")
        return cls(http, info, fallback=fallback, measured_names=measured_names, u_min=u_min, u_max=u_max,
                   timeout_s=timeout_s, retries=retries, api_key=api_key, offset_feedback=offset_feedback,
                   coast_limit=coast_limit)

    def request(self, obs: Observation) -> ControlRequest:
        """The request for this step: the last P rows of ``obs.history`` as past outputs, the comfort band for the
        steps t+1..t+N that the policy's predictions are judged at (shifted by the offset feedback, if any: updated
        once per step index, not after a step that fell back), the disturbance forecast for the steps t..t+N-1 that
        the inputs act over."""
        n = self.info.horizon
        if len(obs.lower) < n or len(obs.forecast) < n:
            raise ValueError(f"the observation needs {n} rows of bounds and forecast, got {len(obs.lower)} "
                             f"and {len(obs.forecast)}")
        lower, upper = bounds_ahead(obs.lower, n), bounds_ahead(obs.upper, n)
        if self.offset_feedback is not None:
            # frozen after a fallback step: the zones then answered the rule-based controller, not the shifted band
            if obs.k != self._last_k and not self.last_fallback:
                self.shift_k = self.offset_feedback.update(
                    self.shift_k, np.asarray(obs.y, float), np.asarray(obs.lower[0], float),
                    np.asarray(obs.upper[0], float), hours=self.info.sampling_time_s / 3600.0)
            self._last_k = obs.k
            lower, upper = lower + self.shift_k, upper + self.shift_k
        past = np.asarray(obs.history, float)[-self.info.past_window:]
        if len(past) < self.info.past_window:  # not enough history yet: replicate the oldest measurement
            past = np.vstack([np.repeat(past[:1], self.info.past_window - len(past), axis=0), past])
        return ControlRequest(
            model=self.info.name,
            past_outputs=past.tolist(),
            output_lower=lower.tolist(),
            output_upper=upper.tolist(),
            input_lower=self._input_lower,
            input_upper=self._input_upper,
            disturbance_forecast=np.asarray(obs.forecast[:n], float)[:, self._columns].tolist(),
            request_id=f"k{obs.k}-{uuid.uuid4().hex[:8]}",
        )

    def _post(self, body: bytes) -> tuple[np.ndarray | None, str]:
        """POST with bounded retry within :attr:`step_budget_s`; returns (controls or None, reason of failure).

        Each attempt gets ``timeout_s`` or what is left of the budget; the answer is read as a stream and dropped
        once the budget is spent, so a server that trickles its answer cannot hold the step (httpx's read timeout
        alone counts between chunks)."""
        deadline = time.monotonic() + self.step_budget_s
        reason = ""
        for _ in range(self.retries + 1):
            left = deadline - time.monotonic()
            if left <= 0:
                return None, reason or "timeout"
            try:
                status, content = self._attempt(body, timeout_s=min(self.timeout_s, left), deadline=deadline)
            except httpx.TimeoutException as exc:
                reason, self.last_error = "timeout", f"{type(exc).__name__}: {exc}"[:300]
                continue
            except httpx.HTTPError as exc:
                reason, self.last_error = f"transport:{type(exc).__name__}", f"{exc}"[:300]
                continue
            if status != 200:
                reason = f"http_{status}"
                self.last_error = content[:300].decode("utf-8", "replace")
                if status in RETRY_STATUS:
                    continue
                return None, reason
            try:
                answer = ControlResponse.model_validate_json(content)
            except pydantic.ValidationError as exc:
                self.last_error = str(exc)[:300]
                return None, "bad_response"
            if answer.fallback is not None:
                return None, f"service_fallback_{answer.fallback}"
            controls = np.asarray(answer.controls, dtype=float)
            if controls.shape != (self.info.horizon, self.info.nu) or not np.all(np.isfinite(controls)):
                self.last_error = f"controls of shape {controls.shape}, expected ({self.info.horizon}, {self.info.nu})"
                return None, "bad_response"
            # the service guarantees the bounds sent: a broken one is not applied. Its float32 answers travel as
            # their shortest decimal text, which can lie up to half a float32 step beyond a bound the float32
            # value meets: the loop's own tolerance for input violations covers that
            slack = 1e-6 * np.maximum(1.0, np.abs(self._u_max))
            outside = (controls < self._u_min - slack) | (controls > self._u_max + slack)
            if outside.any():
                self.last_error = f"{int(outside.sum())} controls outside the actuator limits that were sent"
                return None, "outside_bounds"
            self.service_clipped += answer.clipped
            self.answered_by[f"{answer.model.name} {answer.model.version} {answer.model.sha256[:12]}"] += 1
            return controls, ""
        return None, reason

    def _attempt(self, body: bytes, *, timeout_s: float, deadline: float) -> tuple[int, bytes]:
        """One POST: (status, body); raises ``httpx.ReadTimeout`` when ``deadline`` passes while reading."""
        headers = {**self.headers, "Content-Type": "application/json"}
        with self.http.stream("POST", "/v1/control", content=body, timeout=httpx.Timeout(timeout_s),
                              headers=headers) as response:
            chunks = []
            for chunk in response.iter_bytes():
                chunks.append(chunk)
                if time.monotonic() > deadline:
                    raise httpx.ReadTimeout("the step's time budget ran out while the answer was arriving")
            return response.status_code, b"".join(chunks)

    def _adapt_coast_lookahead(self, obs: Observation) -> None:
        """Adapt the coasting look-ahead of the zones whose lower bound rose since the last step (a step seen again
        finds no rise), unless a step within that zone's look-ahead before now fell back or is the warm-up before
        the run (the zone then answered the rule-based controller's pre-heat, not the limit's)."""
        if self.coast_limit is None:
            return
        now = np.asarray(obs.lower[0], float)
        if self._coast_before is not None and np.all(np.isfinite(obs.y)) and np.all(np.isfinite(now)):
            adapted = self.coast_limit.adapt(self.coast_lookahead, obs.y, now, self._coast_before,
                                             ts=self.info.sampling_time_s, max_steps=self.info.horizon)
            own = self._coast_fallback_k < obs.k - CoastLimit.effective_steps(self.coast_lookahead)
            self.coast_lookahead = np.where(own, adapted, self.coast_lookahead)
        self._coast_before = now

    def step(self, obs: Observation) -> np.ndarray:
        """The control trajectory u_traj (N, nu) from the service (row 0 limited by the coasting limit, if any), or
        (1, nu) from the fallback; row 0 applies now."""
        self._adapt_coast_lookahead(obs)
        body = self.request(obs).model_dump_json(exclude_none=True).encode()
        controls, reason = self._post(body)
        if controls is not None:
            self.last_fallback = False
            if self.coast_limit is not None:
                controls[0], cut = self.coast_limit.apply(controls[0], obs.y, obs.lower, u_min=self._u_min,
                                                          ts=self.info.sampling_time_s, lookahead=self.coast_lookahead)
                self.coast_limited += cut
            return controls
        if not self.last_fallback:
            self.fallback.reset()  # a fresh PI start rather than an integrator that was not in the loop
        self.last_fallback = True
        self._coast_fallback_k = obs.k
        self.fallback_steps += 1
        self.fallback_reasons[reason] += 1
        return self.fallback.step(obs)
