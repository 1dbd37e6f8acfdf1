"""The HTTP control client: against the service app in-process, and its fallback when the service fails."""

from __future__ import annotations

import json
from collections.abc import Callable

import httpx
import numpy as np
import pytest

from emulator.control.client import ClientError, ControlClient
from emulator.control.rbc import RuleBasedController
from emulator.loop.comfort import ComfortConfig, comfort_bounds
from emulator.loop.harness import run_loop
from emulator.loop.trajectory import TrajectoryWriter, kpis_from_trajectory, read_trajectory, trajectory_columns
from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import contract_metadata, write_policy_onnx
from tests.fixtures.toy_plant import toy_disturbances, toy_plant

N, P = 32, 8


def _write_model(path, hyd, zone_names, *, gain: float = 0.0, disturbances=("ambient_temperature",), kind="affine"):
    names = {"output_names": json.dumps(list(zone_names)), "input_names": json.dumps(list(hyd.input_names)),
             "input_units": json.dumps(list(hyd.input_units)), "disturbance_names": json.dumps(list(disturbances)),
             "disturbance_units": json.dumps(["degC"] * len(disturbances))}
    return write_policy_onnx(path, ny=len(zone_names), nu=hyd.nu, nd=len(disturbances), past_window=P, horizon=N,
                             kind=kind, gain=gain, seed=1, input_min=hyd.u_min.tolist(),
                             input_max=hyd.u_max.tolist(), metadata_overrides=names)


@pytest.fixture()
def plant():
    return toy_plant(("living", "bedroom"))


def _served(tmp_path, plant, **kwargs):
    """An ``httpx.Client`` on the service app in-process, serving a test policy for the plant."""
    env, hyd, _ = plant
    _write_model(tmp_path / "models" / "policy.onnx", hyd, env.zone_names, **kwargs)
    return serve_in_process(create_app(Settings(model_dir=tmp_path / "models", access_log=False)))


def _connect(http: httpx.Client, plant, **kwargs) -> ControlClient:
    env, hyd, _ = plant
    return ControlClient.connect(http, model="policy", fallback=RuleBasedController(hyd, ts=env.ts),
                                 zone_names=env.zone_names, measured_names=("ambient_temperature",),
                                 u_min=hyd.u_min, u_max=hyd.u_max, ts=env.ts, **kwargs)


def _run(tmp_path, plant, controller, steps: int, *, warmup_steps: int = 0):
    env, hyd, building = plant
    dist = toy_disturbances(warmup_steps + steps + N)
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=ComfortConfig())
    cols = trajectory_columns(env.zone_names, hyd.input_names, hyd.input_units, dist.measured_names,
                              dist.measured_units)
    with TrajectoryWriter(tmp_path / "run" / "trajectory.csv", cols) as writer:
        run_loop(building, dist, controller, writer, lower=lower, upper=upper, steps=steps, horizon=N,
                 u_min=hyd.u_min, u_max=hyd.u_max, warmup=RuleBasedController(hyd, ts=env.ts),
                 warmup_steps=warmup_steps, progress=False)
    return read_trajectory(tmp_path / "run" / "trajectory.csv")


def test_closed_loop_against_the_app_in_process(tmp_path, plant) -> None:
    env, hyd, _ = plant
    with _served(tmp_path, plant, gain=0.0) as http:
        client = _connect(http, plant)
        assert (client.info.past_window, client.info.horizon) == (P, N)
        frame = _run(tmp_path, plant, client, steps=16, warmup_steps=4)  # 4 h of simulated time
    assert client.fallback_steps == 0 and len(frame) == 16
    # gain 0: the served law is the middle of the input bounds the client sent (the actuator limits)
    u_cmd = frame[[c for c in frame.columns if c.startswith("u_cmd:")]].to_numpy()
    np.testing.assert_allclose(u_cmd, np.tile((hyd.u_min + hyd.u_max) / 2, (16, 1)), rtol=1e-6)
    applied = frame[[c for c in frame.columns if c.startswith("u:")]].to_numpy()
    assert np.all(applied >= hyd.u_min) and np.all(applied <= hyd.u_max)
    assert np.all(np.isfinite(frame.to_numpy(float)))
    kpis = kpis_from_trajectory(frame, ts=env.ts)
    assert kpis.input_violations == 0 and kpis.fallback_steps == 0 and kpis.steps == 16 and kpis.energy_kwh > 0


def test_answers_are_32_steps_inside_the_bounds_even_when_clipped(tmp_path, plant) -> None:
    env, hyd, _ = plant
    with _served(tmp_path, plant, gain=50.0) as http:  # a law far outside the limits: the service must clip
        client = _connect(http, plant)
        frame = _run(tmp_path, plant, client, steps=6)
        assert client.service_clipped > 0 and client.fallback_steps == 0
    u_cmd = frame[[c for c in frame.columns if c.startswith("u_cmd:")]].to_numpy()
    assert np.all(u_cmd >= hyd.u_min - 1e-5) and np.all(u_cmd <= hyd.u_max + 1e-5)
    assert kpis_from_trajectory(frame, ts=env.ts).input_violations == 0


def _obs(plant, dist, k: int, y: np.ndarray, lower: np.ndarray, upper: np.ndarray):
    """An observation at step ``k`` with one row of history: ``y``, the minimum inputs and step k's disturbance."""
    from emulator.control.observation import Observation

    env, hyd, _ = plant
    return Observation(k=k, time=dist.times[k], y=y, history=y[None], input_history=hyd.u_min[None],
                       disturbance_history=dist.measured[k:k + 1], lower=lower, upper=upper,
                       forecast=dist.measured[k:k + N], state=np.zeros(env.nx), disturbances=dist.values[k:k + N])


def test_the_request_pads_a_short_history_with_its_oldest_rows(tmp_path, plant) -> None:
    from emulator.control.observation import Observation

    env, hyd, _ = plant
    with _served(tmp_path, plant) as http:
        client = _connect(http, plant)
    dist = toy_disturbances(40)
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=ComfortConfig())
    history = np.arange(6.0).reshape(3, 2) + 20.0
    inputs = np.array([[30.0, 0.01, 0.02], [40.0, 0.03, 0.04], [50.0, 0.05, 0.06]])
    measured = np.array([[-1.0], [-2.0], [-3.0]])
    obs = Observation(k=0, time=dist.times[0], y=history[-1], history=history, input_history=inputs,
                      disturbance_history=measured, lower=lower[:N], upper=upper[:N], forecast=dist.measured[:N],
                      state=np.zeros(env.nx), disturbances=dist.values[:N])
    req = client.request(obs)
    for sent, rows in ((req.past_outputs, history), (req.past_inputs, inputs), (req.past_disturbances, measured)):
        sent = np.array(sent)
        assert sent.shape == (P, rows.shape[1])
        np.testing.assert_array_equal(sent[-3:], rows)
        np.testing.assert_array_equal(sent[:P - 3], np.tile(rows[0], (P - 3, 1)))  # oldest replicated
    np.testing.assert_array_equal(np.array(req.disturbance_forecast)[:, 0], dist.measured[:N, 0])
    short = Observation(**{**obs.__dict__, "input_history": inputs[1:]})
    with pytest.raises(ValueError, match=r"the observation's histories must hold the same number \(>= 1\) of steps, "
                                         r"got \{'history': 3, 'input_history': 2, 'disturbance_history': 3\}"):
        client.request(short)


def test_the_client_sends_what_the_contract_names_and_applies_row_0_unchanged(tmp_path, plant) -> None:
    """Over a closed loop (3 warm-up steps, then 6 answered by a service double): each body holds exactly the
    contract's fields; the past rows are the measured outputs, the applied inputs and the measured disturbances of
    the steps before, aligned (the last past input is the one applied over the last step, which led to the current
    measurement); from the second step on, the previous answer as it came; the answer's row 0 is what the plant
    got, unchanged."""
    env, hyd, _ = plant
    sent: list[dict] = []
    answers: list[np.ndarray] = []
    rng = np.random.default_rng(5)

    def service(request: httpx.Request) -> httpx.Response:
        sent.append(json.loads(request.content))
        controls = hyd.u_min + rng.uniform(0.05, 0.95, (N, hyd.nu)) * (hyd.u_max - hyd.u_min)
        answers.append(controls)
        return httpx.Response(200, json={"controls": controls.tolist(), "clipped": 0, "request_id": "x",
                                         "model": {"name": "policy", "version": "1", "sha256": "0" * 64}})

    client, _ = _mock_client(plant, service)

    class Recorded:
        """The client, with what its step returned to the loop."""

        name, returned = "dpc", []

        @property
        def last_fallback(self) -> bool:
            return client.last_fallback

        def step(self, obs):
            self.returned.append(client.step(obs))
            return self.returned[-1]

    recorded = Recorded()
    warmup, steps = 3, 6
    frame = _run(tmp_path, plant, recorded, steps=steps, warmup_steps=warmup)
    dist = toy_disturbances(warmup + steps + N)
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=ComfortConfig())
    # the trajectory file holds 10 significant digits: compared to 1e-9 of the value
    y = frame.filter(regex=r"^y:").to_numpy()  # measured at the start of each logged step
    u = frame.filter(regex=r"^u:").to_numpy()  # applied by the actuators over each logged step
    d = frame.filter(regex=r"^d:").to_numpy()  # measured over each logged step
    assert client.fallback_steps == 0 and len(sent) == steps
    for returned, answer in zip(recorded.returned, answers, strict=True):
        np.testing.assert_array_equal(returned, answer)  # the service's trajectory, unchanged
    np.testing.assert_allclose(frame.filter(like="u_cmd:").to_numpy(), [a[0] for a in answers], rtol=1e-9)
    np.testing.assert_allclose(u, [a[0] for a in answers], rtol=1e-9)  # inside the limits: applied as is
    for k, body in enumerate(sent):
        fields = {"model", "request_id", "past_outputs", "past_inputs", "past_disturbances", "output_lower",
                  "output_upper", "input_lower", "input_upper", "disturbance_forecast"}
        assert set(body) == (fields | {"previous_controls"} if k else fields)
        if k:
            np.testing.assert_array_equal(body["previous_controls"], answers[k - 1])  # the last answer, unchanged
        assert body["model"] == "policy" and body["request_id"].startswith(f"k{k}-")
        past_y, past_u, past_d = (np.array(body[f]) for f in ("past_outputs", "past_inputs", "past_disturbances"))
        assert past_y.shape == (P, env.nz) and past_u.shape == (P, hyd.nu) and past_d.shape == (P, 1)
        np.testing.assert_allclose(past_y[P - 1 - k:], y[:k + 1], rtol=1e-9)  # ..., y at step k-1, y now
        if k:
            np.testing.assert_allclose(past_u[P - k:], u[:k], rtol=1e-9)  # last: applied over step k-1, led to y now
            np.testing.assert_allclose(past_d[P - k:], d[:k], rtol=1e-9)
        # before step 0: the warm-up's rows (measured disturbances of warm-up steps 0..2), then the padding
        np.testing.assert_array_equal(past_d[P - k - warmup:P - k, 0], dist.measured[:warmup, 0])
        # the plant's reset (no step before it: its inputs at reset, the first disturbance row), then repeated
        oldest = max(P - k - warmup, 0)
        np.testing.assert_array_equal(past_d[:oldest], np.tile(dist.measured[0], (oldest, 1)))
        np.testing.assert_array_equal(past_u[:oldest], np.tile(hyd.u_min, (oldest, 1)))
        np.testing.assert_array_equal(past_y[:oldest], np.tile(past_y[0], (oldest, 1)))
        np.testing.assert_array_equal(body["output_lower"], lower[warmup + k + 1:warmup + k + N + 1])
        np.testing.assert_array_equal(body["output_upper"], upper[warmup + k + 1:warmup + k + N + 1])
        np.testing.assert_array_equal(body["disturbance_forecast"], dist.measured[warmup + k:warmup + k + N])
        assert body["input_lower"] == [hyd.u_min.tolist()] * N and body["input_upper"] == [hyd.u_max.tolist()] * N


def test_a_model_with_other_disturbances_is_refused(tmp_path, plant) -> None:
    with (_served(tmp_path, plant, disturbances=("ambient_temperature", "global_horizontal_irradiance")) as http,
          pytest.raises(ClientError, match=r"expects disturbances \['ambient_temperature', "
                        r"'global_horizontal_irradiance'\] but the plant measures \['ambient_temperature'\]")):
        _connect(http, plant)


def test_an_unknown_model_is_refused(tmp_path, plant) -> None:
    env, hyd, _ = plant
    with _served(tmp_path, plant) as http, pytest.raises(ClientError, match="GET /v1/models/other answered 404"):
        ControlClient.connect(http, model="other", fallback=RuleBasedController(hyd, ts=env.ts),
                              zone_names=env.zone_names, measured_names=("ambient_temperature",),
                              u_min=hyd.u_min, u_max=hyd.u_max, ts=env.ts)


def _mock_info(plant) -> dict:
    env, hyd, _ = plant
    meta = contract_metadata(ny=env.nz, nu=hyd.nu, nd=1, past_window=P, horizon=N, input_min=hyd.u_min.tolist(),
                             input_max=hyd.u_max.tolist())
    meta.update(output_names=list(env.zone_names), input_names=list(hyd.input_names),
                disturbance_names=["ambient_temperature"], name="policy", version="test-1", sha256="0" * 64)
    keep = ("name", "version", "sha256", "past_window", "horizon", "sampling_time_s", "ny", "nu", "nd",
            "output_names", "output_units", "input_names", "input_units", "input_min", "input_max",
            "past_input_default", "cold_start_passes", "disturbance_names", "disturbance_units")
    return {key: meta[key] for key in keep}


def _mock_client(plant, control_handler, **kwargs) -> tuple[ControlClient, list[int]]:
    calls: list[int] = []
    info = _mock_info(plant)

    def handler(request: httpx.Request) -> httpx.Response:
        if request.method == "GET":
            return httpx.Response(200, json=info)
        calls.append(1)
        return control_handler(request)

    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://service")
    return _connect(http, plant, **kwargs), calls


def _timeout(request: httpx.Request) -> httpx.Response:
    raise httpx.ReadTimeout("timed out", request=request)


def _connect_error(request: httpx.Request) -> httpx.Response:
    raise httpx.ConnectError("connection refused", request=request)


def _nan_fallback(request: httpx.Request) -> httpx.Response:
    body = json.loads(request.content)
    return httpx.Response(200, json={"controls": body["input_lower"], "model": {"name": "policy", "version": "1",
                                     "sha256": "0"}, "clipped": 0, "fallback": "midpoint", "request_id": "x"})


@pytest.mark.parametrize(
    ("handler", "reason", "attempts"),
    [
        (lambda request: httpx.Response(500, json={"detail": "internal error"}), "http_500", 3),
        (lambda request: httpx.Response(503, json={"detail": "no model loaded"}), "http_503", 3),
        (lambda request: httpx.Response(422, json={"detail": "past_outputs: expected (8, 2)"}), "http_422", 1),
        (_timeout, "timeout", 3),
        (_connect_error, "transport:ConnectError", 3),
        (lambda request: httpx.Response(200, json={"controls": [[1.0]]}), "bad_response", 1),
        (_nan_fallback, "service_fallback_midpoint", 1),
    ],
    ids=["500", "503", "422", "timeout", "connect", "malformed", "service-fallback"],
)
def test_failed_steps_fall_back_to_the_rbc_and_are_counted(tmp_path, plant, handler, reason, attempts) -> None:
    env, hyd, _ = plant
    client, calls = _mock_client(plant, handler, retries=2, timeout_s=0.5)
    frame = _run(tmp_path, plant, client, steps=3)
    assert client.fallback_steps == 3 and client.fallback_reasons == {reason: 3}
    assert len(calls) == 3 * attempts  # bounded retry: retries only for timeouts, transport errors and 5xx
    assert frame["fallback"].tolist() == [1.0, 1.0, 1.0]
    kpis = kpis_from_trajectory(frame, ts=env.ts)
    assert kpis.fallback_steps == 3 and kpis.input_violations == 0
    # the steps were the rule-based controller's: the same as running it alone on an identical plant
    alone = _run(tmp_path / "alone", toy_plant(env.zone_names), RuleBasedController(hyd, ts=env.ts), steps=3)
    np.testing.assert_allclose(frame.filter(like="u_cmd:").to_numpy(), alone.filter(like="u_cmd:").to_numpy())


def test_recovery_after_one_failed_step(tmp_path, plant) -> None:
    env, hyd, _ = plant
    answers = iter([500, 500, 200, 200])
    sent: list[dict] = []

    def flaky(request: httpx.Request) -> httpx.Response:
        sent.append(json.loads(request.content))
        status = next(answers)
        if status != 200:
            return httpx.Response(status, json={"detail": "internal error"})
        controls = np.tile((hyd.u_min + hyd.u_max) / 2, (N, 1)).tolist()
        return httpx.Response(200, json={"controls": controls, "model": {"name": "policy", "version": "1",
                                         "sha256": "0"}, "clipped": 0, "request_id": "x"})

    client, calls = _mock_client(plant, flaky, retries=1)
    frame = _run(tmp_path, plant, client, steps=3)
    assert frame["fallback"].tolist() == [1.0, 0.0, 0.0] and client.fallback_steps == 1 and len(calls) == 4
    # no answer before the second step's, so no previous answer until the third
    assert ["previous_controls" in body for body in sent] == [False, False, False, True]


def test_client_refuses_bad_options(plant) -> None:
    with pytest.raises(ValueError, match="retries must be >= 0, got -1"):
        _mock_client(plant, _timeout, retries=-1)


def _recorder(u_min: np.ndarray, sent: list[dict]) -> Callable[[httpx.Request], httpx.Response]:
    """A service double: records each request body in ``sent`` and answers the lower input limits on every step."""

    def record(request: httpx.Request) -> httpx.Response:
        sent.append(json.loads(request.content))
        controls = np.tile(u_min, (N, 1)).tolist()
        return httpx.Response(200, json={"controls": controls, "model": {"name": "policy", "version": "1",
                                         "sha256": "0"}, "clipped": 0, "request_id": "x"})

    return record


def test_the_bounds_sent_are_those_of_the_steps_after_now(plant) -> None:
    env, hyd, _ = plant
    sent: list[dict] = []
    client, _ = _mock_client(plant, _recorder(hyd.u_min, sent))
    dist = toy_disturbances(40)
    # the band rises from 18 to 21 degC after 2 steps; row 0 is now, rows 1..N the steps the predictions are for
    lower = np.vstack([np.full((2, 2), 18.0), np.full((N - 1, 2), 21.0)])
    upper = np.full((N + 1, 2), 24.0)
    y = np.array([20.0, 20.0])
    client.step(_obs(plant, dist, 0, y, lower, upper))
    np.testing.assert_allclose(np.array(sent[0]["output_lower"])[:, 0], [18.0] + [21.0] * (N - 1))
    # with only N rows the last one is repeated
    client.step(_obs(plant, dist, 1, y, lower[:N], upper[:N]))
    np.testing.assert_allclose(np.array(sent[1]["output_lower"])[:, 0], [18.0] + [21.0] * (N - 2) + [21.0])


def test_a_trickling_answer_cannot_hold_the_step_past_its_budget(plant) -> None:
    """httpx's read timeout counts between chunks: a service sending its answer byte by byte held a step for
    14 s with timeout 2 s. The step's budget, timeout_s x (retries + 1), bounds all attempts together."""
    import time


    class Trickle(httpx.SyncByteStream):
        def __iter__(self):
            for _ in range(100):
                time.sleep(0.05)
                yield b" "

    client, calls = _mock_client(plant, lambda request: httpx.Response(200, stream=Trickle()), retries=1,
                                 timeout_s=0.2)
    env, _, _ = plant
    dist = toy_disturbances(40)
    lower, upper = np.full((N + 1, 2), 21.0), np.full((N + 1, 2), 24.0)
    y = np.array([21.5, 22.0])
    started = time.monotonic()
    client.step(_obs(plant, dist, 0, y, lower, upper))
    took = time.monotonic() - started
    assert client.last_fallback and client.fallback_reasons == {"timeout": 1}
    assert client.step_budget_s == pytest.approx(0.4) and took < 0.4 + 0.2  # one chunk past the budget at most
    assert len(calls) == 1  # the budget was spent on the first attempt


def test_an_answer_outside_the_limits_sent_is_not_applied_and_models_are_counted(plant) -> None:
    """The service guarantees the input bounds it is sent; an answer outside them comes from a broken service and
    falls back. Every answered step records which model answered, so a reload during a run shows in kpis.json."""
    env, hyd, _ = plant
    answers = iter([("1", hyd.u_min), ("1", hyd.u_max + 1.0), ("2", hyd.u_max)])

    def handler(request: httpx.Request) -> httpx.Response:
        version, row = next(answers)
        return httpx.Response(200, json={"controls": np.tile(row, (N, 1)).tolist(), "clipped": 0, "request_id": "x",
                                         "model": {"name": "policy", "version": version, "sha256": version * 64}})

    client, _ = _mock_client(plant, handler, retries=0)
    dist = toy_disturbances(40)
    lower, upper = np.full((N + 1, 2), 21.0), np.full((N + 1, 2), 24.0)
    y = np.array([21.5, 22.0])
    rows = [client.step(_obs(plant, dist, k, y, lower, upper))[0] for k in range(3)]
    np.testing.assert_allclose(rows[0], hyd.u_min)
    np.testing.assert_allclose(rows[2], hyd.u_max)
    assert client.fallback_reasons == {"outside_bounds": 1}
    assert "controls outside the actuator limits that were sent" in client.last_error
    assert client.answered_by == {"policy 1 " + "1" * 12: 1, "policy 2 " + "2" * 12: 1}


def test_float32_answer_text_just_past_a_bound_is_applied(plant) -> None:
    """float32(0.6999999999) = 0.69999998808 meets the bound, and travels as its shortest text "0.7", which a
    float64 reader finds 1e-10 above it: the service kept the bound, so the answer is applied."""
    env, hyd, _ = plant
    u_max = hyd.u_max.copy()
    u_max[1] = 0.6999999999
    text = orjson_float32_text(np.float32(u_max[1]))
    assert text == b"0.7" and float(text) > u_max[1]

    def handler(request: httpx.Request) -> httpx.Response:
        row = np.asarray(hyd.u_min, np.float32).copy()
        row[1] = np.float32(u_max[1])  # the bound as float32 holds it, below 0.6999999999
        controls = np.tile(row, (N, 1))
        body = b'{"controls":' + orjson_float32_text(controls) + (
            b',"clipped":0,"request_id":"x","model":{"name":"policy","version":"1","sha256":"' + b"0" * 64 + b'"}}')
        return httpx.Response(200, content=body, headers={"content-type": "application/json"})

    client, _ = _mock_client(plant, handler, retries=0)
    client._u_max = u_max
    dist = toy_disturbances(40)
    lower, upper = np.full((N + 1, 2), 21.0), np.full((N + 1, 2), 24.0)
    y = np.array([21.5, 22.0])
    row = client.step(_obs(plant, dist, 0, y, lower, upper))[0]
    assert not client.last_fallback and row[1] == 0.7


def orjson_float32_text(value: np.ndarray | np.float32) -> bytes:
    """What the service writes: orjson's shortest text of float32 values."""
    import orjson

    return orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY)
