"""The HTTP control client: the DPC policy served by ``service``, called like a building controller would.

``ControlClient.connect(http, ...)`` reads the model's contract (``GET /v1/models/{name}``: P, N, names, limits)
and refuses a plant whose zones, inputs or measured disturbances do not match it. ``step(obs) -> u_traj`` (N, nu)
then builds the request (the last P measured outputs, the last P applied inputs and the last P measured
disturbances, the comfort bounds and the measured-disturbance forecast of the next N steps, disturbances in the
model's order, the actuator limits as input bounds, and the service's answer to the previous step as it came, if
that step had one), POSTs it with a timeout and a bounded retry within one time
budget per step, and returns the controls unchanged: a plain caller of the service, with no control logic of its
own (the law, its state estimate included, is the served one). When the service cannot answer in time,
answers an error or controls outside the limits it was sent, or answers with its own safe fallback, that step is
controlled by the rule-based controller instead and counted in ``fallback_steps`` (by reason in
``fallback_reasons``); ``answered_by`` counts the answered steps per model (a reload during a run shows there).
The wire format is ``service.schemas`` (defined once).
"""

from __future__ import annotations

import collections
import time
import uuid
from collections.abc import Sequence

import httpx
import numpy as np
import pydantic

from emulator.control.observation import Observation, bounds_ahead
from emulator.control.rbc import RuleBasedController
from service.schemas import ControlRequest, ControlResponse, ModelInfo, ModelList

__all__ = ["ClientError", "ControlClient"]

RETRY_STATUS = frozenset({429, 500, 502, 503, 504})


class ClientError(ValueError):
    """The served model does not fit the plant (names, dimensions, sampling time), or it cannot be found."""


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
        self.previous_controls: list[list[float]] | None = None
        """The service's answer to the last step, as answered (N x nu); None after a step it did not answer."""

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
                   timeout_s=timeout_s, retries=retries, api_key=api_key)

    def request(self, obs: Observation) -> ControlRequest:
        """The request for this step: the last P rows of ``obs.history`` as past outputs, of ``obs.input_history``
        as past inputs and of ``obs.disturbance_history`` as past disturbances (fewer rows at the start of a run:
        the oldest repeated), the comfort band for the steps t+1..t+N that the policy's predictions are judged at,
        the disturbance forecast for the steps t..t+N-1 that the inputs act over, the actuator limits as input
        bounds, and :attr:`previous_controls`."""
        n, p = self.info.horizon, self.info.past_window
        if len(obs.lower) < n or len(obs.forecast) < n:
            raise ValueError(f"the observation needs {n} rows of bounds and forecast, got {len(obs.lower)} "
                             f"and {len(obs.forecast)}")
        rows = {"history": len(obs.history), "input_history": len(obs.input_history),
                "disturbance_history": len(obs.disturbance_history)}
        if len(set(rows.values())) != 1 or rows["history"] < 1:
            raise ValueError(f"the observation's histories must hold the same number (>= 1) of steps, got {rows}")
        return ControlRequest(
            model=self.info.name,
            past_outputs=_last_rows(obs.history, p).tolist(),
            past_inputs=_last_rows(obs.input_history, p).tolist(),
            past_disturbances=_last_rows(obs.disturbance_history, p)[:, self._columns].tolist(),
            output_lower=bounds_ahead(obs.lower, n).tolist(),
            output_upper=bounds_ahead(obs.upper, n).tolist(),
            input_lower=self._input_lower,
            input_upper=self._input_upper,
            disturbance_forecast=np.asarray(obs.forecast[:n], float)[:, self._columns].tolist(),
            previous_controls=self.previous_controls,
            request_id=f"k{obs.k}-{uuid.uuid4().hex[:8]}",
        )

    def _post(self, body: bytes) -> tuple[ControlResponse | None, str]:
        """POST with bounded retry within :attr:`step_budget_s`; returns (the answer or None, reason of failure).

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
            return answer, ""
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

    def step(self, obs: Observation) -> np.ndarray:
        """The control trajectory u_traj (N, nu) as the service answered it, or (1, nu) from the fallback; row 0
        applies now."""
        body = self.request(obs).model_dump_json(exclude_none=True).encode()
        answer, reason = self._post(body)
        if answer is not None:
            self.last_fallback = False
            self.previous_controls = answer.controls
            return np.asarray(answer.controls, dtype=float)
        self.previous_controls = None
        if not self.last_fallback:
            self.fallback.reset()  # a fresh PI start rather than an integrator that was not in the loop
        self.last_fallback = True
        self.fallback_steps += 1
        self.fallback_reasons[reason] += 1
        return self.fallback.step(obs)


def _last_rows(history: np.ndarray, rows: int) -> np.ndarray:
    """The last ``rows`` rows of a (H, dim) history, oldest first; with H < ``rows`` the oldest row repeated in
    front."""
    past = np.asarray(history, float)[-rows:]
    if len(past) < rows:
        past = np.vstack([np.repeat(past[:1], rows - len(past), axis=0), past])
    return past
