"""Load test: N virtual buildings, each closing its own loop against one service, all at once.

Every virtual building has its own plant (:class:`~emulator.plant.simulator.Building`, seeded sensor noise), its own
comfort schedule (the occupancy profiles of :mod:`emulator.loop.comfort` shifted by a seeded number of hours) and its
own rule-based fallback. All of them run in one asyncio loop and share one ``httpx.AsyncClient`` (one connection
pool). Per step a building builds its request exactly as the closed-loop client does (``ControlClient.request``,
with its own last answer), POSTs it (``/v1/control``, or queued into ``/v1/control/batch`` calls with
``batch=True``), checks the answer (shape, finite, every entry inside the requested input bounds), applies row 0
and advances its plant. An error,
a timeout or the service's own fallback makes that step run on the building's rule-based controller; it is
counted.

Pacing: one simulated step (``ts`` s) maps to ``step_interval_s`` wall-clock seconds per building, buildings start
at seeded offsets inside the first interval; or, with ``as_fast_as_possible``, a building sends its next request
as soon as its answer arrived (closed-loop concurrency = number of buildings). The run stops by itself at
``duration_s``, after ``max_requests``, or when a building's weather runs out: no HTTP call starts after
``duration_s`` (a request still waiting for a connection then is dropped), the calls in flight finish (each within
``timeout_s``).

Targets: :func:`open_client` refuses anything but a loopback address unless ``allow_remote=True``.

Errors: :class:`LoadTestError` (a ``ValueError``) naming the field, with the expected and the actual value.
"""

from __future__ import annotations

import asyncio
import collections
import ipaddress
import math
import time
import urllib.parse
from dataclasses import dataclass, field

import httpx
import numpy as np
import pandas as pd
import pydantic
from tqdm import tqdm

from emulator.control.client import ControlClient
from emulator.control.observation import HISTORY_STEPS, Observation
from emulator.control.rbc import RuleBasedController
from emulator.loop.comfort import ComfortConfig, comfort_bounds
from emulator.loop.kpis import Kpis, compute_kpis
from emulator.plant.disturbances import Disturbances
from emulator.plant.envelope import Envelope
from emulator.plant.hydronics import Hydronics
from emulator.plant.simulator import Building
from service.schemas import BatchControlResponse, ControlResponse

__all__ = [
    "BOUND_RTOL",
    "Fleet",
    "FleetConfig",
    "LoadConfig",
    "LoadResult",
    "LoadTestError",
    "VirtualBuilding",
    "check_loopback",
    "make_fleet",
    "open_client",
    "outside_bounds",
    "run_fleet",
]

NOT_SENT = "not_sent"
"""Outcome of a request whose turn for a connection (or batch call) came after the deadline: dropped, not logged."""

BOUND_RTOL = 1e-6
"""Relative tolerance of the input-bound check: the service computes in float32, so a bound is met up to its
float32 rounding (relative 6e-8); anything beyond 1e-6 of the bound's magnitude counts as outside."""


class LoadTestError(ValueError):
    """A load-test setting or target is invalid; the message names the field, expected and actual values."""


def check_loopback(url: str, *, allow_remote: bool = False) -> str:
    """Return ``url`` if its host is a loopback address (127.0.0.0/8, ::1, ``localhost``), or if ``allow_remote``.

    Raises :class:`LoadTestError` otherwise, and for a URL that is not ``http(s)://host[:port]``.
    """
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise LoadTestError(f"url must look like http://127.0.0.1:8000, got {url!r}")
    if allow_remote:
        return url
    host = parts.hostname
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host.lower().rstrip(".") == "localhost"
    if not loopback:
        raise LoadTestError(f"url host {host!r} is not a loopback address (expected 127.0.0.0/8, ::1 or localhost); "
                            "load-testing another machine needs allow_remote=True (--allow-remote)")
    return url


def open_client(url: str, *, allow_remote: bool = False, max_connections: int = 64,
                timeout_s: float = 5.0) -> httpx.AsyncClient:
    """The shared ``httpx.AsyncClient`` of a load test: connection pooling with at most ``max_connections``
    connections to ``url``, which must be loopback unless ``allow_remote`` (see :func:`check_loopback`)."""
    check_loopback(url, allow_remote=allow_remote)
    if max_connections < 1:
        raise LoadTestError(f"max_connections must be >= 1, got {max_connections}")
    limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
    return httpx.AsyncClient(base_url=url, limits=limits, timeout=httpx.Timeout(timeout_s))


@dataclass(frozen=True)
class FleetConfig:
    """How the virtual buildings differ from each other."""

    buildings: int = 10
    """Number of virtual buildings."""
    seed: int = 0
    """Seed of every building's sensor noise, schedule shift and start offset."""
    schedule_shift_h: float = 2.0
    """Each building's occupancy schedule is shifted by a uniform draw in [-x, +x] h."""
    noise_sigma_k: float = 0.05
    """Sensor noise standard deviation of every building, K."""
    warmup_h: float = 24.0
    """Simulated hours each building runs on its rule-based controller before the load starts (settled state and
    a real measured history)."""

    def __post_init__(self) -> None:
        if self.buildings < 1:
            raise LoadTestError(f"buildings must be >= 1, got {self.buildings}")
        for name in ("schedule_shift_h", "noise_sigma_k", "warmup_h"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise LoadTestError(f"{name} must be a finite number >= 0, got {value}")


@dataclass(frozen=True)
class LoadConfig:
    """How hard and how long the fleet calls the service."""

    duration_s: float = 60.0
    """Wall-clock budget, s: no request is sent after it."""
    max_requests: int = 1_000_000
    """Budget of building requests over the whole fleet."""
    step_interval_s: float = 1.0
    """Wall-clock seconds per simulated step of each building (fixed rate; ignored if ``as_fast_as_possible``)."""
    as_fast_as_possible: bool = False
    """Send a building's next request as soon as its answer arrived."""
    batch: bool = False
    """Send the requests through ``POST /v1/control/batch``, grouped by a batcher."""
    batch_size: int = 64
    """Most requests per batch call."""
    batch_wait_ms: float = 2.0
    """Longest wait after a batch's first request for more requests to join it, ms."""
    timeout_s: float = 5.0
    """Timeout of one HTTP call, s."""
    max_in_flight: int = 64
    """Most HTTP calls in flight at once; the others wait in the client, so that httpx's pool never queues (its
    queue costs CPU that grows with its length). Give the client at least this many connections."""
    api_key: str | None = None
    """X-API-Key sent with every request; None: no key (an open service)."""

    def __post_init__(self) -> None:
        for name in ("duration_s", "step_interval_s", "timeout_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise LoadTestError(f"{name} must be a finite number > 0 s, got {value}")
        if not (np.isfinite(self.batch_wait_ms) and self.batch_wait_ms >= 0):
            raise LoadTestError(f"batch_wait_ms must be a finite number >= 0 ms, got {self.batch_wait_ms}")
        for name in ("max_requests", "batch_size", "max_in_flight"):
            if getattr(self, name) < 1:
                raise LoadTestError(f"{name} must be >= 1, got {getattr(self, name)}")


def outside_bounds(controls: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> int:
    """Entries of ``controls`` (N, nu) outside [lower, upper] (N, nu), beyond :data:`BOUND_RTOL` of the bound."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    tol_lo = BOUND_RTOL * np.maximum(1.0, np.abs(lower))
    tol_hi = BOUND_RTOL * np.maximum(1.0, np.abs(upper))
    return int(np.count_nonzero((controls < lower - tol_lo) | (controls > upper + tol_hi)))


class VirtualBuilding:
    """One building's closed loop: its plant, its comfort schedule, its fallback and its log.

    ``lower``/``upper`` (T, nz) are its comfort bounds on the fleet's disturbance time grid; the loop starts at row
    ``start`` (after the warm-up) and may log at most ``capacity`` steps.
    """

    def __init__(self, index: int, building: Building, fallback: RuleBasedController, *, lower: np.ndarray,
                 upper: np.ndarray, shift_h: float, start: int, capacity: int) -> None:
        self.index, self.building, self.fallback = index, building, fallback
        self.lower, self.upper, self.shift_h = lower, upper, float(shift_h)
        self.k = int(start)
        self.capacity = int(capacity)
        nz = building.envelope.nz
        self.y = np.asarray(building.reset(), dtype=float)
        self.history: collections.deque[np.ndarray] = collections.deque([self.y.copy()], maxlen=HISTORY_STEPS)
        self.input_history: collections.deque[np.ndarray] = collections.deque(
            [np.array(building.last_u_applied, dtype=float)], maxlen=HISTORY_STEPS)
        self.disturbance_history: collections.deque[np.ndarray] = collections.deque(maxlen=HISTORY_STEPS)
        """Measured disturbances, rows as ``input_history``; its first row, the first step's (as in
        emulator.loop.harness), is added at the first observation, which knows the disturbances."""
        self.steps = 0
        self.last_fallback = False
        self.previous_controls: list[list[float]] | None = None
        """The service's last answer to this building (N x nu), sent back with its next request; None after a step
        the service did not answer, as the closed-loop client does."""
        self.input_violations = 0
        self._y_true = np.empty((capacity, nz))
        self._lower = np.empty((capacity, nz))
        self._upper = np.empty((capacity, nz))
        self._gas_w = np.empty(capacity)
        self._latency_ms = np.empty(capacity)
        self._fallback = np.zeros(capacity, dtype=bool)
        self._clipped_at_start = 0

    @property
    def done(self) -> bool:
        """True when the building's weather is used up."""
        return self.steps >= self.capacity

    def observation(self, disturbances: Disturbances, horizon: int) -> Observation:
        """What the controller gets now: bounds and forecast for the next ``horizon`` steps, the history."""
        window = slice(self.k, self.k + horizon)
        bounds = slice(self.k, self.k + horizon + 1)  # as emulator.loop.harness: row 0 = now, rows 1..N after each step
        if not self.disturbance_history:
            self.disturbance_history.append(np.array(disturbances.measured[self.k], dtype=float))
        return Observation(k=self.k, time=disturbances.times[self.k], y=self.y.copy(), history=np.array(self.history),
                           input_history=np.array(self.input_history),
                           disturbance_history=np.array(self.disturbance_history), lower=self.lower[bounds],
                           upper=self.upper[bounds], forecast=disturbances.measured[window],
                           state=self.building.state, disturbances=disturbances.values[window])

    def advance(self, u_cmd: np.ndarray, disturbances: Disturbances) -> None:
        """Apply ``u_cmd`` (nu,) for one step with the disturbances' row now, without logging (warm-up)."""
        self.y = np.asarray(self.building.step(u_cmd, disturbances.values[self.k]), dtype=float)
        self.history.append(self.y.copy())
        self.input_history.append(np.array(self.building.last_u_applied, dtype=float))
        self.disturbance_history.append(np.array(disturbances.measured[self.k], dtype=float))
        self.k += 1

    def warm_up(self, disturbances: Disturbances, steps: int, *, horizon: int) -> None:
        """Run ``steps`` unlogged steps on the rule-based controller; the load starts from there."""
        for _ in range(steps):
            obs = self.observation(disturbances, horizon)
            self.advance(self.fallback.step(obs)[0], disturbances)
        self.fallback.reset()
        self._clipped_at_start = int(self.building.clipped_entries)

    def apply(self, u_cmd: np.ndarray, disturbances: Disturbances, *, latency_ms: float, fallback: bool,
              u_min: np.ndarray, u_max: np.ndarray) -> None:
        """Apply ``u_cmd`` (nu,) now, log the step (true zone temperatures at its start, bounds, gas, latency)."""
        row = self.steps
        tol = 1e-6 * np.maximum(1.0, np.abs(u_max))
        self.input_violations += int(np.count_nonzero((u_cmd < u_min - tol) | (u_cmd > u_max + tol)))
        self._y_true[row] = self.building.true_outputs
        self._lower[row], self._upper[row] = self.lower[self.k], self.upper[self.k]
        self.advance(u_cmd, disturbances)
        self._gas_w[row] = self.building.last_gas_w
        self._latency_ms[row] = latency_ms
        self._fallback[row] = fallback
        self.steps += 1

    def kpis(self, ts: float) -> Kpis:
        """The building's KPIs over the logged steps (compute time = the request's round trip, ms)."""
        n = self.steps
        return compute_kpis(self._y_true[:n], self._lower[:n], self._upper[:n], self._gas_w[:n],
                            self._latency_ms[:n], ts=ts, input_violations=self.input_violations,
                            clipped_entries=int(self.building.clipped_entries) - self._clipped_at_start,
                            fallback_steps=int(self._fallback[:n].sum()))


@dataclass(frozen=True)
class Fleet:
    """The virtual buildings and what they share: the request template, the weather, the actuator limits."""

    template: ControlClient
    """Builds every request (``ControlClient.request``), from the served model's checked contract."""
    buildings: tuple[VirtualBuilding, ...]
    """The buildings, by index."""
    disturbances: Disturbances
    """The weather all buildings see, (T, nd) rows from the start of the warm-up."""
    u_min: np.ndarray
    """Actuator lower limits (nu,)."""
    u_max: np.ndarray
    """Actuator upper limits (nu,)."""
    ts: float
    """Simulated step, s."""
    start_offsets: np.ndarray
    """(buildings,) share of a step interval at which each building sends its first request, 0..1."""


def make_fleet(template: ControlClient, envelope: Envelope, hydronics: Hydronics, disturbances: Disturbances, *,
               comfort: ComfortConfig, config: FleetConfig, progress: bool = False) -> Fleet:
    """Build ``config.buildings`` virtual buildings of ``envelope`` heated by ``hydronics`` and warm them up.

    ``template`` is a :class:`ControlClient` already connected to (and checked against) the served model; only its
    ``request`` is used. ``disturbances`` must hold warm-up + at least one step + the model's horizon rows.
    """
    horizon = template.info.horizon
    warmup = int(round(config.warmup_h * 3600.0 / envelope.ts))
    capacity = disturbances.steps - warmup - horizon
    if capacity < 1:
        raise LoadTestError(f"disturbances must have more than warm-up + horizon = {warmup + horizon} rows, "
                            f"got {disturbances.steps}")
    seeds = np.random.SeedSequence(config.seed).spawn(config.buildings + 1)
    draws = np.random.default_rng(seeds[-1])
    shifts = draws.uniform(-config.schedule_shift_h, config.schedule_shift_h, config.buildings)
    offsets = draws.uniform(0.0, 1.0, config.buildings)
    buildings = []
    for i in tqdm(range(config.buildings), desc="warm-up", unit="building", disable=not progress):
        times = disturbances.times - pd.Timedelta(hours=float(shifts[i]))
        lower, upper = comfort_bounds(envelope.zone_names, pd.DatetimeIndex(times), config=comfort)
        seed = int(seeds[i].generate_state(1)[0])
        plant = Building(envelope, hydronics, noise_sigma_k=config.noise_sigma_k, seed=seed)
        vb = VirtualBuilding(i, plant, RuleBasedController(hydronics, ts=envelope.ts, ambient_column=0),
                             lower=lower, upper=upper, shift_h=float(shifts[i]), start=0, capacity=capacity)
        vb.warm_up(disturbances, warmup, horizon=horizon)
        buildings.append(vb)
    return Fleet(template=template, buildings=tuple(buildings), disturbances=disturbances,
                 u_min=np.asarray(hydronics.u_min, float), u_max=np.asarray(hydronics.u_max, float),
                 ts=float(envelope.ts), start_offsets=offsets)


@dataclass(frozen=True)
class LoadResult:
    """What a load test measured; one entry per building request in the (R,) arrays, in completion order."""

    elapsed_s: float
    """Wall-clock time from the start to the last answer, s."""
    sent_at_s: np.ndarray
    """(R,) when each request was sent, s since the start."""
    latency_s: np.ndarray
    """(R,) round trip of each building request as the building sees it (waiting for a free connection included;
    for batch: from joining the batch queue to the answer), s."""
    http_s: np.ndarray
    """(R,) duration of the HTTP call that carried each request, s: the latency without the wait in the client."""
    outcome: tuple[str, ...]
    """(R,) ``"ok"`` or why the answer could not be used (``http_503``, ``ReadTimeout``, ``bad_response``...)."""
    building: np.ndarray
    """(R,) index of the building that sent each request."""
    status_counts: dict[str, int]
    """Building requests answered, by HTTP status (a batch call's status counts for each of its requests)."""
    error_counts: dict[str, int]
    """Building requests without a usable answer, by error type."""
    outside_bounds: int
    """Answers with at least one control outside the requested input bounds (must be 0)."""
    outside_bounds_entries: int
    """Control entries outside the requested input bounds over all answers (must be 0)."""
    http_calls: int
    """HTTP calls made (equal to the requests unless batching)."""
    late_steps: int
    """Fixed rate only: steps whose answer came after the building's next tick (the building then sends at once)."""
    client_cpu_s: float
    """CPU time of this (client) process during the run, s."""
    started_unix_s: float
    """Wall-clock time of the start, s since the epoch (to line the run up with other measurements)."""
    buildings: tuple[VirtualBuilding, ...] = field(repr=False)
    """The buildings, for their KPIs."""
    complete: bool = True
    """False when the run was stopped before its budget was used up (the requests answered so far are kept;
    the ones in flight at the stop are not counted)."""

    @property
    def requests(self) -> int:
        """Building requests sent."""
        return len(self.outcome)


@dataclass
class _Answer:
    outcome: str
    status: int | None = None
    controls: np.ndarray | None = None
    http_s: float = 0.0


@dataclass
class _Tally:
    sent: int = 0
    http_calls: int = 0
    late: int = 0
    outside: int = 0
    outside_entries: int = 0
    status: collections.Counter[str] = field(default_factory=collections.Counter)
    errors: collections.Counter[str] = field(default_factory=collections.Counter)
    sent_at: list[float] = field(default_factory=list)
    latency: list[float] = field(default_factory=list)
    http: list[float] = field(default_factory=list)
    outcome: list[str] = field(default_factory=list)
    building: list[int] = field(default_factory=list)


def _controls(response: ControlResponse, shape: tuple[int, int]) -> _Answer:
    if response.fallback is not None:
        return _Answer(f"service_fallback_{response.fallback}", 200)
    controls = np.asarray(response.controls, dtype=float)
    if controls.shape != shape or not np.all(np.isfinite(controls)):
        return _Answer("bad_response", 200)
    return _Answer("ok", 200, controls)


class _Sender:
    """POSTs one request per call to ``/v1/control``."""

    def __init__(self, http: httpx.AsyncClient, *, headers: dict[str, str], timeout_s: float,
                 shape: tuple[int, int], tally: _Tally, max_in_flight: int, deadline: float) -> None:
        self.http, self.headers, self.timeout, self.shape, self.tally = http, headers, timeout_s, shape, tally
        self.slots = asyncio.Semaphore(max_in_flight)
        self.deadline = deadline

    async def _post(self, path: str, body: bytes) -> tuple[httpx.Response | _Answer, float]:
        """The response (or why there is none) and the duration of the HTTP call itself, s. A call whose turn
        comes after the deadline is not made (outcome ``NOT_SENT``)."""
        async with self.slots:
            started = time.perf_counter()
            if started >= self.deadline:
                return _Answer(NOT_SENT), 0.0
            self.tally.http_calls += 1
            try:
                response = await self.http.post(path, content=body, headers=self.headers, timeout=self.timeout)
            except httpx.HTTPError as exc:  # timeouts, refused connections, broken pipes: by type
                return _Answer(type(exc).__name__), time.perf_counter() - started
        elapsed = time.perf_counter() - started
        if response.status_code != 200:
            return _Answer(f"http_{response.status_code}", response.status_code), elapsed
        return response, elapsed

    async def send(self, body: bytes) -> _Answer:
        response, http_s = await self._post("/v1/control", body)
        if isinstance(response, _Answer):
            answer = response
        else:
            try:
                answer = _controls(ControlResponse.model_validate_json(response.content), self.shape)
            except pydantic.ValidationError:
                answer = _Answer("bad_response", 200)
        answer.http_s = http_s
        return answer

    def halt(self) -> None:
        """Start no call from now on (a stopped run)."""
        self.deadline = -math.inf

    async def close(self) -> None:
        """Nothing is pending outside the callers' own awaits."""


class _BatchSender(_Sender):
    """Queues requests and POSTs them in groups of up to ``size`` to ``/v1/control/batch``."""

    def __init__(self, http: httpx.AsyncClient, *, headers: dict[str, str], timeout_s: float,
                 shape: tuple[int, int], tally: _Tally, max_in_flight: int, deadline: float, size: int,
                 wait_s: float) -> None:
        super().__init__(http, headers=headers, timeout_s=timeout_s, shape=shape, tally=tally,
                         max_in_flight=max_in_flight, deadline=deadline)
        self.size, self.wait_s = size, wait_s
        self.queue: asyncio.Queue[tuple[bytes, asyncio.Future[_Answer]]] = asyncio.Queue()
        self.calls: set[asyncio.Task[None]] = set()
        self.runner = asyncio.create_task(self._collect())

    async def send(self, body: bytes) -> _Answer:
        future: asyncio.Future[_Answer] = asyncio.get_running_loop().create_future()
        self.queue.put_nowait((body, future))
        return await future

    async def _collect(self) -> None:
        while True:
            items = [await self.queue.get()]
            deadline = time.perf_counter() + self.wait_s
            while len(items) < self.size:
                if not self.queue.empty():
                    items.append(self.queue.get_nowait())
                    continue
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    items.append(await asyncio.wait_for(self.queue.get(), remaining))
                except TimeoutError:
                    break
            task = asyncio.create_task(self._call(items))
            self.calls.add(task)
            task.add_done_callback(self.calls.discard)

    async def _call(self, items: list[tuple[bytes, asyncio.Future[_Answer]]]) -> None:
        body = b'{"requests":[' + b",".join(item[0] for item in items) + b"]}"
        response, http_s = await self._post("/v1/control/batch", body)
        if isinstance(response, _Answer):
            answers = [response] * len(items)
        else:
            try:
                parsed = BatchControlResponse.model_validate_json(response.content).responses
            except pydantic.ValidationError:
                parsed = []
            if len(parsed) == len(items):
                answers = [_controls(one, self.shape) for one in parsed]
            else:
                answers = [_Answer("bad_response", 200)] * len(items)
        for (_, future), answer in zip(items, answers, strict=True):
            answer.http_s = http_s
            if not future.done():
                future.set_result(answer)

    def halt(self) -> None:
        """Start no call from now on and drop the calls queued or in flight (a stopped run)."""
        super().halt()
        for call in self.calls:
            call.cancel()

    async def close(self) -> None:
        self.runner.cancel()
        await asyncio.gather(self.runner, *self.calls, return_exceptions=True)


async def _building_loop(vb: VirtualBuilding, fleet: Fleet, sender: _Sender, *, config: LoadConfig, tally: _Tally,
                         t0: float, deadline: float) -> None:
    template = fleet.template
    interval = config.step_interval_s
    next_tick = t0 + (0.0 if config.as_fast_as_possible else float(fleet.start_offsets[vb.index]) * interval)
    while True:
        if not config.as_fast_as_possible:
            if next_tick >= deadline:  # no turn left in the budget: end now rather than sleep past it
                return
            wait = next_tick - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
        now = time.perf_counter()
        if now >= deadline or tally.sent >= config.max_requests or vb.done:
            return
        tally.sent += 1
        obs = vb.observation(fleet.disturbances, template.info.horizon)
        request = template.request(obs)
        request.request_id = f"b{vb.index}-k{vb.steps}"
        request.previous_controls = vb.previous_controls
        body = request.model_dump_json(exclude_none=True).encode()
        started = time.perf_counter()
        answer = await sender.send(body)
        latency = time.perf_counter() - started
        if answer.outcome == NOT_SENT:  # its turn for a connection came after the deadline: the run is over
            tally.sent -= 1
            return
        tally.sent_at.append(started - t0)
        tally.latency.append(latency)
        tally.http.append(answer.http_s)
        tally.outcome.append(answer.outcome)
        tally.building.append(vb.index)
        if answer.status is not None:
            tally.status[str(answer.status)] += 1
        if answer.controls is not None:
            bad = outside_bounds(answer.controls, np.asarray(request.input_lower), np.asarray(request.input_upper))
            tally.outside += bad > 0
            tally.outside_entries += bad
        use_service = answer.controls is not None
        vb.previous_controls = answer.controls.tolist() if use_service else None
        if use_service:
            u_cmd = answer.controls[0]
        else:
            tally.errors[answer.outcome] += 1
            if not vb.last_fallback:
                vb.fallback.reset()  # a fresh PI start rather than an integrator that was not in the loop
            u_cmd = vb.fallback.step(obs)[0]
        vb.last_fallback = not use_service
        vb.apply(u_cmd, fleet.disturbances, latency_ms=latency * 1000.0, fallback=not use_service,
                 u_min=fleet.u_min, u_max=fleet.u_max)
        if config.as_fast_as_possible:
            await asyncio.sleep(0)  # let the other buildings run even if the answers never had to wait
        else:
            done_at = time.perf_counter()
            next_tick += interval
            if done_at > next_tick:
                tally.late += 1
                next_tick = done_at


async def _ticker(bar: tqdm, tally: _Tally, t0: float, duration_s: float) -> None:
    while True:
        await asyncio.sleep(0.5)
        elapsed = time.perf_counter() - t0
        bar.n = min(int(elapsed), int(duration_s))
        bar.set_postfix(sent=tally.sent, rps=f"{len(tally.outcome) / max(elapsed, 1e-9):.0f}",
                        errors=sum(tally.errors.values()), refresh=True)


async def run_fleet(fleet: Fleet, http: httpx.AsyncClient, *, config: LoadConfig, progress: bool = False,
                    stop: asyncio.Event | None = None) -> LoadResult:
    """Run every building's loop concurrently against the service behind ``http`` until a budget is used up, or
    until ``stop`` is set (then the result holds the requests answered so far, ``complete`` False)."""
    tally = _Tally()
    headers = {"Content-Type": "application/json"}
    if config.api_key:
        headers["X-API-Key"] = config.api_key
    shape = (fleet.template.info.horizon, fleet.template.info.nu)
    sender: _Sender
    t0 = time.perf_counter()
    deadline = t0 + config.duration_s
    if config.batch:
        sender = _BatchSender(http, headers=headers, timeout_s=config.timeout_s, shape=shape, tally=tally,
                              max_in_flight=config.max_in_flight, deadline=deadline, size=config.batch_size,
                              wait_s=config.batch_wait_ms / 1000.0)
    else:
        sender = _Sender(http, headers=headers, timeout_s=config.timeout_s, shape=shape, tally=tally,
                         max_in_flight=config.max_in_flight, deadline=deadline)
    cpu0 = time.process_time()
    started_unix = time.time() - (time.perf_counter() - t0)
    bar = tqdm(total=int(config.duration_s), desc="load", unit="s", disable=not progress)
    ticker = asyncio.create_task(_ticker(bar, tally, t0, config.duration_s)) if progress else None
    loops = asyncio.gather(*(_building_loop(vb, fleet, sender, config=config, tally=tally, t0=t0,
                                            deadline=deadline) for vb in fleet.buildings))
    stopped = asyncio.ensure_future(stop.wait()) if stop is not None else None
    complete = True
    try:
        if stopped is None:
            await loops
        else:
            await asyncio.wait({loops, stopped}, return_when=asyncio.FIRST_COMPLETED)
            if not loops.done():  # stopped: the requests in flight are dropped, the answered ones kept
                complete = False
                sender.halt()
                loops.cancel()
                await asyncio.gather(loops, return_exceptions=True)
            else:
                loops.result()  # a building's exception, if any
    finally:
        if stopped is not None:
            stopped.cancel()
        elapsed = time.perf_counter() - t0
        if ticker is not None:
            ticker.cancel()
            await asyncio.gather(ticker, return_exceptions=True)
        bar.close()
        await sender.close()
    return LoadResult(
        elapsed_s=elapsed, sent_at_s=np.asarray(tally.sent_at), latency_s=np.asarray(tally.latency),
        http_s=np.asarray(tally.http),
        outcome=tuple(tally.outcome), building=np.asarray(tally.building, dtype=int),
        status_counts=dict(sorted(tally.status.items())), error_counts=dict(sorted(tally.errors.items())),
        outside_bounds=int(tally.outside), outside_bounds_entries=int(tally.outside_entries),
        http_calls=tally.http_calls, late_steps=tally.late, client_cpu_s=time.process_time() - cpu0,
        started_unix_s=started_unix, buildings=fleet.buildings, complete=complete,
    )
