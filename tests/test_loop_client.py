"""The HTTP control client: against the service app in-process, and its fallback when the service fails."""

from __future__ import annotations

import json
from collections.abc import Callable

import httpx
import numpy as np
import pytest

from emulator.client import ClientError, ControlClient
from emulator.comfort import ComfortConfig, comfort_bounds
from emulator.loop import run_loop
from emulator.rbc import RuleBasedController
from emulator.report import TrajectoryWriter, kpis_from_trajectory, read_trajectory, trajectory_columns
from service.main import create_app
from service.settings import Settings
from tests.onnx_models import contract_metadata, write_policy_onnx
from tests.test_loop_plant import toy_disturbances, toy_plant
from tests.test_service_inprocess import serve_in_process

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


def test_the_request_carries_the_past_window_and_the_forecast(tmp_path, plant) -> None:
    env, hyd, _ = plant
    with _served(tmp_path, plant) as http:
        client = _connect(http, plant)
    dist = toy_disturbances(40)
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=ComfortConfig())
    from emulator.loop import Observation

    history = np.arange(6.0).reshape(3, 2) + 20.0
    obs = Observation(k=0, time=dist.times[0], y=history[-1], history=history, lower=lower[:N], upper=upper[:N],
                      forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N])
    req = client.request(obs)
    past = np.array(req.past_outputs)
    assert past.shape == (P, 2)
    np.testing.assert_allclose(past[-3:], history)
    np.testing.assert_allclose(past[:P - 3], np.tile(history[0], (P - 3, 1)))  # oldest replicated
    np.testing.assert_allclose(np.array(req.disturbance_forecast)[:, 0], dist.measured[:N, 0])
    assert np.array(req.input_upper).shape == (N, hyd.nu)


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
            "disturbance_names", "disturbance_units")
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

    def flaky(request: httpx.Request) -> httpx.Response:
        status = next(answers)
        if status != 200:
            return httpx.Response(status, json={"detail": "internal error"})
        controls = np.tile((hyd.u_min + hyd.u_max) / 2, (N, 1)).tolist()
        return httpx.Response(200, json={"controls": controls, "model": {"name": "policy", "version": "1",
                                         "sha256": "0"}, "clipped": 0, "request_id": "x"})

    client, calls = _mock_client(plant, flaky, retries=1)
    frame = _run(tmp_path, plant, client, steps=3)
    assert frame["fallback"].tolist() == [1.0, 0.0, 0.0] and client.fallback_steps == 1 and len(calls) == 4


def test_client_refuses_bad_options(plant) -> None:
    with pytest.raises(ValueError, match="retries must be >= 0, got -1"):
        _mock_client(plant, _timeout, retries=-1)


def test_offset_feedback_integrates_the_violation() -> None:
    from emulator.client import OffsetFeedback

    fb = OffsetFeedback(gain_per_h=1.0, max_shift_k=1.5, leak_h=10.0)
    lower, upper = np.array([21.0, 21.0, 21.0]), np.array([24.0, 24.0, 24.0])
    y = np.array([20.0, 22.0, 25.0])  # 1 K too cold, inside, 1 K too warm
    shift = np.zeros(3)
    for _ in range(4):  # 1 h
        shift = fb.update(shift, y, lower, upper, hours=0.25)
    np.testing.assert_allclose(shift, [1.0, 0.0, -1.0])
    for _ in range(4):
        shift = fb.update(shift, y, lower, upper, hours=0.25)
    np.testing.assert_allclose(shift, [1.5, 0.0, -1.5])  # clipped
    inside = fb.update(shift, np.full(3, 22.0), lower, upper, hours=1.0)
    np.testing.assert_allclose(inside, shift * 0.9)  # leaks while inside the band
    with pytest.raises(ValueError, match="OffsetFeedback.leak_h must be a finite number > 0, got 0"):
        OffsetFeedback(leak_h=0)


def _recorder(u_min: np.ndarray, sent: list[dict]) -> Callable[[httpx.Request], httpx.Response]:
    """A service double: records each request body in ``sent`` and answers the lower input limits on every step."""

    def record(request: httpx.Request) -> httpx.Response:
        sent.append(json.loads(request.content))
        controls = np.tile(u_min, (N, 1)).tolist()
        return httpx.Response(200, json={"controls": controls, "model": {"name": "policy", "version": "1",
                                         "sha256": "0"}, "clipped": 0, "request_id": "x"})

    return record


def test_the_bounds_sent_are_those_of_the_steps_after_now(plant) -> None:
    from emulator.loop import Observation

    env, hyd, _ = plant
    sent: list[dict] = []
    client, _ = _mock_client(plant, _recorder(hyd.u_min, sent))
    dist = toy_disturbances(40)
    # the band rises from 18 to 21 degC after 2 steps; row 0 is now, rows 1..N the steps the predictions are for
    lower = np.vstack([np.full((2, 2), 18.0), np.full((N - 1, 2), 21.0)])
    upper = np.full((N + 1, 2), 24.0)
    y = np.array([20.0, 20.0])
    client.step(Observation(k=0, time=dist.times[0], y=y, history=y[None], lower=lower, upper=upper,
                            forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N]))
    np.testing.assert_allclose(np.array(sent[0]["output_lower"])[:, 0], [18.0] + [21.0] * (N - 1))
    # with only N rows the last one is repeated
    client.step(Observation(k=1, time=dist.times[1], y=y, history=y[None], lower=lower[:N], upper=upper[:N],
                            forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N]))
    np.testing.assert_allclose(np.array(sent[1]["output_lower"])[:, 0], [18.0] + [21.0] * (N - 2) + [21.0])


def test_offset_feedback_tracking_mode_steers_towards_lower_plus_target() -> None:
    from emulator.client import OffsetFeedback

    fb = OffsetFeedback(gain_per_h=2.0, max_shift_k=1.0, track_k=0.5, track_window_k=1.5)
    lower, upper = np.full(4, 21.0), np.full(4, 24.0)
    # 0.5 K below the target, 1 K above it, on the target, 3.5 K above it (a set-back: outside the window)
    y = np.array([21.0, 22.5, 21.5, 25.0])
    shift = fb.update(np.zeros(4), y, lower, upper, hours=0.25)
    np.testing.assert_allclose(shift, [0.25, -0.5, 0.0, 0.0])
    for _ in range(8):  # 2 h more: clipped at max_shift_k, the set-back zone never winds up
        shift = fb.update(shift, y, lower, upper, hours=0.25)
    np.testing.assert_allclose(shift, [1.0, -1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"OffsetFeedback.track_k must be a finite number >= 0 or None, got -0.1"):
        OffsetFeedback(track_k=-0.1)


def test_offset_feedback_lowers_the_band_at_its_warm_gain() -> None:
    from emulator.client import OffsetFeedback

    fb = OffsetFeedback(gain_per_h=2.0, max_shift_k=2.0, track_k=0.5, warm_gain_per_h=0.5)
    lower, upper = np.full(3, 21.0), np.full(3, 24.0)
    y = np.array([21.0, 22.5, 21.5])  # 0.5 K below the level, 1 K above it, on it
    shift = fb.update(np.zeros(3), y, lower, upper, hours=1.0)
    np.testing.assert_allclose(shift, [2.0 * 0.5, -0.5 * 1.0, 0.0])
    same = OffsetFeedback(gain_per_h=2.0, max_shift_k=2.0, track_k=0.5)  # no warm gain: symmetric
    np.testing.assert_allclose(same.update(np.zeros(3), y, lower, upper, hours=1.0), [1.0, -2.0, 0.0])
    with pytest.raises(ValueError, match=r"OffsetFeedback.warm_gain_per_h needs track_k"):
        OffsetFeedback(warm_gain_per_h=1.0)
    with pytest.raises(ValueError, match=r"OffsetFeedback.warm_gain_per_h must be a finite number > 0 or None, got 0"):
        OffsetFeedback(track_k=0.2, warm_gain_per_h=0.0)


def test_offset_feedback_shifts_the_band_sent(tmp_path, plant) -> None:
    from emulator.client import OffsetFeedback
    from emulator.loop import Observation

    env, hyd, _ = plant
    sent: list[dict] = []
    client, _ = _mock_client(plant, _recorder(hyd.u_min, sent), offset_feedback=OffsetFeedback(gain_per_h=2.0))
    dist = toy_disturbances(40)
    lower, upper = np.full((N, 2), 21.0), np.full((N, 2), 24.0)
    y = np.array([20.0, 22.0])
    for k in range(2):
        client.step(Observation(k=k, time=dist.times[k], y=y, history=y[None], lower=lower, upper=upper,
                                forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N]))
    # each step adds gain * violation * 0.25 h = 0.5 K to the cold zone's band, before the request is sent
    np.testing.assert_allclose(np.array(sent[0]["output_lower"])[0], [21.5, 21.0])
    np.testing.assert_allclose(np.array(sent[1]["output_lower"])[:, 0], 22.0)
    np.testing.assert_allclose(np.array(sent[1]["output_upper"])[:, 0], 25.0)


def test_offset_feedback_is_frozen_after_a_step_that_fell_back(plant) -> None:
    """While the rule-based fallback is in control the zones answer it, not the shifted band: the integral must
    not wind up on those errors and be handed back to the policy saturated."""
    from emulator.client import OffsetFeedback
    from emulator.loop import Observation

    env, hyd, _ = plant
    sent: list[dict] = []
    record = _recorder(hyd.u_min, sent)
    failing = {"steps": {1, 2, 3}}

    def handler(request: httpx.Request) -> httpx.Response:
        if json.loads(request.content)["request_id"].split("-")[0] in {f"k{k}" for k in failing["steps"]}:
            raise httpx.ConnectError("down", request=request)
        return record(request)

    client, _ = _mock_client(plant, handler, retries=0, offset_feedback=OffsetFeedback(gain_per_h=2.0))
    dist = toy_disturbances(40)
    lower, upper = np.full((N, 2), 21.0), np.full((N, 2), 24.0)
    y = np.array([20.0, 22.0])  # zone 0 one K too cold throughout: +0.5 K per integrated step
    shifts = []
    for k in range(6):
        client.step(Observation(k=k, time=dist.times[k], y=y, history=y[None], lower=lower, upper=upper,
                                forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N]))
        shifts.append(float(client.shift_k[0]))
    # steps 0 and 1 integrate (step 1 follows an answered step, then fails); 2-4 follow fallbacks: frozen
    assert shifts == [0.5, 1.0, 1.0, 1.0, 1.0, 1.5]
    assert client.fallback_steps == 3


def test_a_trickling_answer_cannot_hold_the_step_past_its_budget(plant) -> None:
    """httpx's read timeout counts between chunks: a service sending its answer byte by byte held a step for
    14 s with timeout 2 s. The step's budget, timeout_s x (retries + 1), bounds all attempts together."""
    import time

    from emulator.loop import Observation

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
    client.step(Observation(k=0, time=dist.times[0], y=y, history=y[None], lower=lower, upper=upper,
                            forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N]))
    took = time.monotonic() - started
    assert client.last_fallback and client.fallback_reasons == {"timeout": 1}
    assert client.step_budget_s == pytest.approx(0.4) and took < 0.4 + 0.2  # one chunk past the budget at most
    assert len(calls) == 1  # the budget was spent on the first attempt


def test_an_answer_outside_the_limits_sent_is_not_applied_and_models_are_counted(plant) -> None:
    """The service guarantees the input bounds it is sent; an answer outside them comes from a broken service and
    falls back. Every answered step records which model answered, so a reload during a run shows in kpis.json."""
    from emulator.loop import Observation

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
    rows = [client.step(Observation(k=k, time=dist.times[k], y=y, history=y[None], lower=lower, upper=upper,
                                    forecast=dist.measured[:N], state=np.zeros(env.nx),
                                    disturbances=dist.values[:N]))[0] for k in range(3)]
    np.testing.assert_allclose(rows[0], hyd.u_min)
    np.testing.assert_allclose(rows[2], hyd.u_max)
    assert client.fallback_reasons == {"outside_bounds": 1}
    assert "controls outside the actuator limits that were sent" in client.last_error
    assert client.answered_by == {"policy 1 " + "1" * 12: 1, "policy 2 " + "2" * 12: 1}


def test_float32_answer_text_just_past_a_bound_is_applied(plant) -> None:
    """float32(0.6999999999) = 0.69999998808 meets the bound, and travels as its shortest text "0.7", which a
    float64 reader finds 1e-10 above it: the service kept the bound, so the answer is applied."""
    from emulator.loop import Observation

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
    row = client.step(Observation(k=0, time=dist.times[0], y=y, history=y[None], lower=lower, upper=upper,
                                  forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N]))[0]
    assert not client.last_fallback and row[1] == 0.7


def orjson_float32_text(value: np.ndarray | np.float32) -> bytes:
    """What the service writes: orjson's shortest text of float32 values."""
    import orjson

    return orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY)


def test_the_coast_limit_cuts_row_0_of_an_answer_and_counts_the_zones(plant) -> None:
    from emulator.coast_limit import CoastLimit
    from emulator.loop import Observation

    env, hyd, _ = plant
    client, _ = _mock_client(plant, _full_heat(hyd), coast_limit=CoastLimit(lookahead_h=2.0, margin_k=0.2))
    dist = toy_disturbances(40)
    lower, upper = np.full((N + 1, 2), 21.0), np.full((N + 1, 2), 24.0)
    y = np.array([21.7, 21.0])  # living 0.5 K above lower + margin, bedroom below it
    u = client.step(Observation(k=0, time=dist.times[0], y=y, history=y[None], lower=lower, upper=upper,
                                forecast=dist.measured[:N], state=np.zeros(env.nx), disturbances=dist.values[:N]))
    flow_max = hyd.u_max[1:]
    np.testing.assert_allclose(u[0], [hyd.u_max[0], hyd.u_min[1] + 0.5 * (flow_max[0] - hyd.u_min[1]), flow_max[1]])
    np.testing.assert_allclose(u[1:], np.tile(hyd.u_max, (N - 1, 1)))  # only the control applied now
    assert client.coast_limited.tolist() == [1, 0]


def test_the_coast_limit_leaves_fallback_steps_alone(plant, monkeypatch) -> None:
    from emulator.coast_limit import CoastLimit
    from emulator.loop import Observation

    env, hyd, _ = plant
    client, _ = _mock_client(plant, _connect_error, retries=0, coast_limit=CoastLimit(lookahead_h=2.0))
    monkeypatch.setattr(client.fallback, "step", lambda obs: hyd.u_max[None, :].copy())  # a fallback at full heat
    dist = toy_disturbances(40)
    y = np.array([30.0, 30.0])  # far above the band: the limit would shut both valves of an answer
    u = client.step(Observation(k=0, time=dist.times[0], y=y, history=y[None], lower=np.full((N + 1, 2), 21.0),
                                upper=np.full((N + 1, 2), 24.0), forecast=dist.measured[:N], state=np.zeros(env.nx),
                                disturbances=dist.values[:N]))
    assert client.fallback_steps == 1 and client.coast_limited.tolist() == [0, 0]
    np.testing.assert_allclose(u, hyd.u_max[None, :])


@pytest.mark.parametrize(("change", "message"), [
    ({"input_names": ["mass_flow_living", "mass_flow_bedroom", "supply_temperature"]},
     r"the coasting limit needs the hydronic inputs \['supply_temperature', 'mass_flow_living', "
     r"'mass_flow_bedroom'\]; model 'policy' has \['mass_flow_living', 'mass_flow_bedroom', 'supply_temperature'\]"),
    ({}, r"the coasting look-ahead \(--coast-lookahead-h\) 8.5 h is 34 steps, past the 32 steps of bounds a request "
         r"carries; expected at most 8 h"),
], ids=["supply-last", "look-ahead-past-the-horizon"])
def test_the_coast_limit_needs_the_hydronic_inputs_and_a_look_ahead_within_the_bounds(plant, change, message) -> None:
    from emulator.client import ControlClient
    from emulator.coast_limit import CoastLimit
    from service.schemas import ModelInfo

    env, hyd, _ = plant
    info = {**_mock_info(plant), **change}
    with pytest.raises(ClientError, match=message):
        ControlClient(httpx.Client(), ModelInfo.model_validate(info), fallback=RuleBasedController(hyd, ts=env.ts),
                      measured_names=("ambient_temperature",), u_min=hyd.u_min, u_max=hyd.u_max,
                      coast_limit=CoastLimit(lookahead_h=8.5 if not change else 1.0))
    ControlClient(httpx.Client(), ModelInfo.model_validate(_mock_info(plant)), fallback=RuleBasedController(
        hyd, ts=env.ts), measured_names=("ambient_temperature",), u_min=hyd.u_min, u_max=hyd.u_max,
        coast_limit=CoastLimit(lookahead_h=8.0))  # 32 steps: the whole horizon is allowed


def _full_heat(hyd) -> Callable[[httpx.Request], httpx.Response]:
    def answer(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, json={"controls": np.tile(hyd.u_max, (N, 1)).tolist(), "clipped": 0,
                                         "model": {"name": "policy", "version": "1", "sha256": "0"},
                                         "request_id": "x"})
    return answer


@pytest.mark.parametrize(("failing", "adapted"), [(None, True), (6, False), (3, True)],
                         ids=["answered", "fallback-within-the-look-ahead", "fallback-before-it"])
def test_the_coast_look_ahead_adapts_at_a_band_rise_and_reaches_the_control(plant, failing, adapted) -> None:
    """The band rises at step 12; the look-ahead (8 steps) adapts then, unless the rule-based controller had one of
    the 8 steps before it (a fallback, or the warm-up before step 0). The next step reads the new look-aheads."""
    from emulator.coast_limit import CoastLimit
    from emulator.loop import Observation

    env, hyd, _ = plant
    answer = _full_heat(hyd)

    def handler(request: httpx.Request) -> httpx.Response:
        if json.loads(request.content)["request_id"].startswith(f"k{failing}-"):
            raise httpx.ConnectError("down", request=request)
        return answer(request)

    client, _ = _mock_client(plant, handler, retries=0,
                             coast_limit=CoastLimit(lookahead_h=2.0, margin_k=0.2, adapt_h_per_k=2.0))
    dist = toy_disturbances(40)

    def step(k: int, y: np.ndarray, lower: np.ndarray) -> np.ndarray:
        return client.step(Observation(k=k, time=dist.times[k % 40], y=y, history=y[None], lower=lower,
                                       upper=np.full((N + 1, 2), 26.0), forecast=dist.measured[:N],
                                       state=np.zeros(env.nx), disturbances=dist.values[:N]))

    for k in range(11):
        step(k, np.array([20.0, 20.0]), np.full((N + 1, 2), 17.0))
    # the step before: the rise is in rows 1.. (the bounds ahead), not yet in row 0, the bound now
    step(11, np.array([20.0, 20.0]), np.vstack([np.full((1, 2), 17.0), np.full((N, 2), 21.0)]))
    np.testing.assert_allclose(client.coast_lookahead, [8.0, 8.0])
    # at the rise: living 0.5 K below 21 + 0.2 (8 -> 12 steps), bedroom 0.25 K above (8 -> 6 steps)
    step(12, np.array([20.7, 21.45]), np.full((N + 1, 2), 21.0))
    expected = [12.0, 6.0] if adapted else [8.0, 8.0]
    np.testing.assert_allclose(client.coast_lookahead, expected)
    step(13, np.array([20.7, 21.45]), np.full((N + 1, 2), 21.0))  # no rise: unchanged
    np.testing.assert_allclose(client.coast_lookahead, expected)
    # both zones 1 K above a set-back that ends after 7 steps: only a look-ahead of 7 or more sees the end
    u = step(14, np.array([18.2, 18.2]), np.vstack([np.full((8, 2), 17.0), np.full((N - 7, 2), 21.0)]))
    flows = u[0, 1:]
    if adapted:  # living (12 steps) heats on; bedroom (6 steps) coasts: shut
        np.testing.assert_allclose(flows, [hyd.u_max[1], hyd.u_min[2]])
    else:
        np.testing.assert_allclose(flows, hyd.u_max[1:])


def test_the_coast_look_ahead_stops_at_the_requests_horizon(plant) -> None:
    from emulator.coast_limit import CoastLimit
    from emulator.loop import Observation

    env, hyd, _ = plant
    client, _ = _mock_client(plant, _full_heat(hyd), coast_limit=CoastLimit(lookahead_h=1.0, adapt_h_per_k=2.0))
    dist = toy_disturbances(40)
    for k, level in enumerate([17.0] * 6 + [21.0]):
        y = np.array([11.0, 21.0]) if k == 6 else np.array([20.0, 20.0])  # living 10 K below at the rise: +80
        client.step(Observation(k=k, time=dist.times[k], y=y, history=y[None], lower=np.full((N + 1, 2), level),
                                upper=np.full((N + 1, 2), 26.0), forecast=dist.measured[:N], state=np.zeros(env.nx),
                                disturbances=dist.values[:N]))
    np.testing.assert_allclose(client.coast_lookahead, [N, 4.0])
