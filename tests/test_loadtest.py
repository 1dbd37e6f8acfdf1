"""The load-test client in-process: targets, settings, pacing, budgets, batching, error accounting, bound check,
per-building KPIs and the report. The service app runs in-process (httpx ``ASGITransport``), or an
``httpx.MockTransport`` plays a misbehaving service."""

from __future__ import annotations

import asyncio
import json
import re
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import orjson
import pytest

from emulator.__main__ import build_parser
from emulator.control.client import ControlClient
from emulator.control.rbc import RuleBasedController
from emulator.loadtest.engine import (
    BOUND_RTOL,
    Fleet,
    FleetConfig,
    LoadConfig,
    LoadResult,
    LoadTestError,
    check_loopback,
    make_fleet,
    open_client,
    outside_bounds,
    run_fleet,
)
from emulator.loadtest.report import format_table, summarize, write_report
from emulator.loop.comfort import ComfortConfig
from service.main import create_app
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.toy_plant import ZONES, toy_disturbances, toy_plant, write_toy_policy

N, P = 32, 8
@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[object, ControlClient]]:
    """The service app (lifespan running) and a request template connected to it."""
    models = tmp_path_factory.mktemp("models")
    write_toy_policy(models / "policy.onnx", past_window=P, horizon=N)
    app = create_app(Settings(model_dir=models, access_log=False))
    env, hyd, _ = toy_plant(ZONES)
    with serve_in_process(app) as http:
        template = ControlClient.connect(http, model="policy", fallback=RuleBasedController(hyd, ts=env.ts),
                                         zone_names=env.zone_names, measured_names=("ambient_temperature",),
                                         u_min=hyd.u_min, u_max=hyd.u_max, ts=env.ts)
        yield app, template


def fleet_of(template: ControlClient, buildings: int, *, days: float = 1.0, **kwargs: float) -> Fleet:
    env, hyd, _ = toy_plant(ZONES)
    dist = toy_disturbances(8 + int(days * 96) + N)
    config = FleetConfig(buildings=buildings, warmup_h=2.0, **kwargs)
    return make_fleet(template, env, hyd, dist, comfort=ComfortConfig(), config=config)


def run_in_process(app: object, fleet: Fleet, config: LoadConfig) -> LoadResult:
    async def go() -> LoadResult:
        transport = httpx.ASGITransport(app=app)  # type: ignore[arg-type]
        async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as http:
            return await run_fleet(fleet, http, config=config)

    return asyncio.run(go())


def run_mocked(fleet: Fleet, config: LoadConfig, handler: Callable[[httpx.Request], object]) -> LoadResult:
    async def go() -> LoadResult:
        async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://testserver") as http:
            return await run_fleet(fleet, http, config=config)

    return asyncio.run(go())


def test_public_surface() -> None:
    import emulator.cli.loadtest as cli
    import emulator.loadtest.engine as engine
    import emulator.loadtest.report as report

    for module in (engine, report, cli):
        defined = {name for name, value in vars(module).items() if not name.startswith("_")
                   and getattr(value, "__module__", module.__name__) == module.__name__ and callable(value)}
        assert defined <= set(module.__all__), module.__name__
        assert all(hasattr(module, name) for name in module.__all__)
    assert sorted(cli.__all__) == ["HELP", "add_arguments", "run", "verdict"]


# targets and settings -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("url", ["http://127.0.0.1:8000", "http://127.9.8.7", "http://localhost:1",
                                 "https://LOCALHOST.:443", "http://[::1]:8000"],
                         ids=["127.0.0.1", "127/8", "localhost", "localhost-fqdn", "ipv6"])
def test_loopback_targets_are_accepted(url: str) -> None:
    assert check_loopback(url) == url


@pytest.mark.parametrize("url", ["http://10.0.0.1:8000", "http://0.0.0.0:8000", "http://example.com",
                                 "http://192.0.2.7", "http://[2001:db8::1]:80", "http://localhost.example.org"],
                         ids=["private", "any", "name", "test-net", "ipv6", "lookalike"])
def test_non_loopback_targets_are_refused_unless_allowed(url: str) -> None:
    with pytest.raises(LoadTestError, match=r"is not a loopback address .*--allow-remote"):
        check_loopback(url)
    with pytest.raises(LoadTestError, match="not a loopback"):
        open_client(url)
    assert check_loopback(url, allow_remote=True) == url


def test_malformed_url_is_refused() -> None:
    with pytest.raises(LoadTestError, match=r"url must look like http://127.0.0.1:8000, got '127.0.0.1:8000'"):
        check_loopback("127.0.0.1:8000")


def test_the_command_refuses_a_remote_target_before_any_work(tmp_path: Path) -> None:
    args = build_parser().parse_args(["loadtest", "--url", "http://192.0.2.1:8000", "--out", str(tmp_path / "r")])
    with pytest.raises(LoadTestError, match="'192.0.2.1' is not a loopback address"):
        args._run(args)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(("cls", "kwargs", "message"), [
    (LoadConfig, {"duration_s": 0.0}, "duration_s must be a finite number > 0 s, got 0.0"),
    (LoadConfig, {"step_interval_s": float("nan")}, "step_interval_s must be a finite number > 0 s, got nan"),
    (LoadConfig, {"max_requests": 0}, "max_requests must be >= 1, got 0"),
    (LoadConfig, {"batch_size": 0}, "batch_size must be >= 1, got 0"),
    (LoadConfig, {"max_in_flight": 0}, "max_in_flight must be >= 1, got 0"),
    (LoadConfig, {"batch_wait_ms": -1.0}, "batch_wait_ms must be a finite number >= 0 ms, got -1.0"),
    (FleetConfig, {"buildings": 0}, "buildings must be >= 1, got 0"),
    (FleetConfig, {"schedule_shift_h": -2.0}, "schedule_shift_h must be a finite number >= 0, got -2.0"),
], ids=["duration", "interval", "max_requests", "batch_size", "in_flight", "batch_wait", "buildings", "shift"])
def test_bad_settings_name_the_field(cls: type, kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(LoadTestError, match=message.replace("(", r"\(")):
        cls(**kwargs)


def test_too_little_weather_is_refused(served: tuple[object, ControlClient]) -> None:
    _, template = served
    env, hyd, _ = toy_plant(ZONES)
    with pytest.raises(LoadTestError, match=r"more than warm-up \+ horizon = 40 rows, got 40"):
        make_fleet(template, env, hyd, toy_disturbances(40), comfort=ComfortConfig(),
                   config=FleetConfig(buildings=1, warmup_h=2.0))


# the bound check -------------------------------------------------------------------------------------------------


def test_outside_bounds_counts_entries_beyond_float32_rounding() -> None:
    lower = np.array([[20.0, 0.0], [20.0, 0.0]])
    upper = np.array([[80.0, 0.0134082501], [80.0, 0.0134082501]])
    at_bounds = np.array([[20.0, 0.0], [80.0, 0.0134082501]])
    float32 = np.asarray(upper, dtype=np.float32).astype(float)  # what the service answers after clipping
    assert outside_bounds(at_bounds, lower, upper) == 0
    assert outside_bounds(float32, lower, upper) == 0
    beyond = at_bounds + np.array([[-1e-3, 0.0], [0.0, 2 * BOUND_RTOL]])
    assert outside_bounds(beyond, lower, upper) == 2


# against the app in-process --------------------------------------------------------------------------------------


def test_fixed_rate_paces_each_building_and_logs_its_kpis(served: tuple[object, ControlClient]) -> None:
    app, template = served
    fleet = fleet_of(template, 4, schedule_shift_h=3.0, seed=3)
    interval, duration = 0.05, 0.6
    result = run_in_process(app, fleet, LoadConfig(duration_s=duration, step_interval_s=interval))
    per_building = np.bincount(result.building, minlength=4)
    # a building sends at offset + j * interval < duration: at most ceil(duration / interval) requests
    assert per_building.max() <= int(np.ceil(duration / interval)) and per_building.min() >= 2
    for i in range(4):  # the j-th request of a building never leaves before its tick: offset + j * interval
        sent = np.sort(result.sent_at_s[result.building == i])
        ticks = (fleet.start_offsets[i] + np.arange(len(sent))) * interval
        assert np.all(sent >= ticks - 1e-6)
    assert set(result.outcome) == {"ok"} and result.status_counts == {"200": result.requests}
    assert result.error_counts == {} and result.outside_bounds == 0 and result.http_calls == result.requests
    for vb, count in zip(fleet.buildings, per_building, strict=True):
        kpis = vb.kpis(fleet.ts)
        assert (kpis.steps, kpis.fallback_steps, kpis.input_violations) == (count, 0, 0)
        assert kpis.energy_kwh >= 0 and 0.0 <= kpis.comfort_fraction <= 1.0 and kpis.compute_ms_p50 > 0
    shifts = [vb.shift_h for vb in fleet.buildings]
    assert len(set(shifts)) == 4 and all(-3.0 <= s <= 3.0 for s in shifts)
    lowers = np.stack([vb.lower for vb in fleet.buildings])
    assert not np.array_equal(lowers[0], lowers[1]) or not np.array_equal(lowers[2], lowers[3])


def test_request_budget_stops_the_run_exactly(served: tuple[object, ControlClient]) -> None:
    app, template = served
    fleet = fleet_of(template, 3)
    result = run_in_process(app, fleet, LoadConfig(duration_s=30.0, max_requests=25, as_fast_as_possible=True))
    assert result.requests == 25 and sum(vb.steps for vb in fleet.buildings) == 25
    assert result.elapsed_s < 30.0 and set(result.outcome) == {"ok"}


def test_weather_running_out_stops_each_building(served: tuple[object, ControlClient]) -> None:
    app, template = served
    fleet = fleet_of(template, 2, days=0.25)  # 24 steps of weather after the warm-up
    result = run_in_process(app, fleet, LoadConfig(duration_s=30.0, as_fast_as_possible=True))
    assert [vb.steps for vb in fleet.buildings] == [24, 24] and result.requests == 48


def test_batch_route_groups_requests(served: tuple[object, ControlClient]) -> None:
    app, template = served
    fleet = fleet_of(template, 8)
    config = LoadConfig(duration_s=30.0, max_requests=40, as_fast_as_possible=True, batch=True, batch_size=4,
                        batch_wait_ms=20.0)
    result = run_in_process(app, fleet, config)
    assert result.requests == 40 and set(result.outcome) == {"ok"} and result.outside_bounds == 0
    assert 10 <= result.http_calls < 40  # at most 4 requests per call


def test_seeded_fleets_are_reproducible(served: tuple[object, ControlClient]) -> None:
    _, template = served
    a, b, c = fleet_of(template, 3, seed=5), fleet_of(template, 3, seed=5), fleet_of(template, 3, seed=6)
    assert [vb.shift_h for vb in a.buildings] == [vb.shift_h for vb in b.buildings]
    np.testing.assert_array_equal(a.buildings[2].y, b.buildings[2].y)
    assert [vb.shift_h for vb in a.buildings] != [vb.shift_h for vb in c.buildings]


# a misbehaving service -------------------------------------------------------------------------------------------


def _building_of(request: httpx.Request) -> int:
    return int(orjson.loads(request.content)["request_id"].split("-")[0][1:])


def _answer(body: dict, controls: np.ndarray) -> httpx.Response:
    return httpx.Response(200, content=orjson.dumps({
        "controls": controls.tolist(), "model": {"name": "policy", "version": "v", "sha256": "0" * 64},
        "clipped": 0, "fallback": None, "request_id": body["request_id"]}))


def _answering_after(seconds: float) -> Callable[[httpx.Request], Awaitable[httpx.Response]]:
    """A mock service that answers each request with its lower input bounds after ``seconds``."""
    async def handler(request: httpx.Request) -> httpx.Response:
        await asyncio.sleep(seconds)
        body = orjson.loads(request.content)
        return _answer(body, np.asarray(body["input_lower"]))
    return handler


def test_errors_are_counted_by_type_and_fall_back(served: tuple[object, ControlClient]) -> None:
    _, template = served
    fleet = fleet_of(template, 4)

    def handler(request: httpx.Request) -> httpx.Response:
        body = orjson.loads(request.content)
        building = _building_of(request)
        if building == 0:
            raise httpx.ReadTimeout("slow", request=request)
        if building == 1:
            return httpx.Response(503, json={"detail": "no model is loaded"})
        if building == 2:
            return httpx.Response(200, content=b"{not json")
        return _answer(body, np.asarray(body["input_lower"]))

    result = run_mocked(fleet, LoadConfig(duration_s=30.0, max_requests=40, as_fast_as_possible=True), handler)
    steps = [vb.steps for vb in fleet.buildings]
    assert sum(steps) == 40 and min(steps) >= 1
    assert result.error_counts == {"ReadTimeout": steps[0], "bad_response": steps[2], "http_503": steps[1]}
    assert result.status_counts == {"200": steps[2] + steps[3], "503": steps[1]}
    assert [vb.kpis(fleet.ts).fallback_steps for vb in fleet.buildings] == [steps[0], steps[1], steps[2], 0]
    assert result.outside_bounds == 0


def test_each_building_sends_back_its_own_last_answer(served: tuple[object, ControlClient]) -> None:
    """As the closed-loop client: a building's first request has no previous answer, each later one the answer
    to that building's request before, as it came; after a failed step none."""
    _, template = served
    fleet = fleet_of(template, 3)
    answered: dict[int, list] = {}
    sent: dict[int, list] = {}

    def handler(request: httpx.Request) -> httpx.Response:
        body = orjson.loads(request.content)
        building = _building_of(request)
        sent.setdefault(building, []).append(body.get("previous_controls"))
        if building == 2 and len(sent[2]) == 2:
            answered.setdefault(building, []).append(None)
            return httpx.Response(503, json={"detail": "no model is loaded"})
        controls = np.asarray(body["input_lower"]) + 0.001 * building + 1e-4 * len(sent[building])
        answered.setdefault(building, []).append(controls.tolist())
        return _answer(body, controls)

    run_mocked(fleet, LoadConfig(duration_s=30.0, max_requests=18, as_fast_as_possible=True), handler)
    for building, previous in sent.items():
        assert len(previous) >= 3
        assert previous == [None, *answered[building][:-1]]  # None after the failed step too
    assert sent[2][2] is None


def test_calls_in_flight_are_capped_in_the_client(served: tuple[object, ControlClient]) -> None:
    _, template = served
    fleet = fleet_of(template, 8)
    in_flight, peak = [0], [0]

    async def handler(request: httpx.Request) -> httpx.Response:
        in_flight[0] += 1
        peak[0] = max(peak[0], in_flight[0])
        await asyncio.sleep(0.005)
        in_flight[0] -= 1
        body = orjson.loads(request.content)
        return _answer(body, np.asarray(body["input_lower"]))

    config = LoadConfig(duration_s=30.0, max_requests=40, as_fast_as_possible=True, max_in_flight=3)
    result = run_mocked(fleet, config, handler)  # type: ignore[arg-type]
    assert result.requests == 40 and set(result.outcome) == {"ok"} and peak[0] == 3
    waited = result.latency_s - result.http_s  # 8 buildings on 3 slots: most wait for a slot in the client
    assert np.all(waited >= 0) and np.median(waited) > 0.004 and np.all(result.http_s >= 0.005)


def test_no_call_starts_after_the_duration(served: tuple[object, ControlClient]) -> None:
    _, template = served
    fleet = fleet_of(template, 8)

    config = LoadConfig(duration_s=0.3, as_fast_as_possible=True, max_in_flight=1)
    result = run_mocked(fleet, config, _answering_after(0.05))  # type: ignore[arg-type]
    call_started = result.sent_at_s + result.latency_s - result.http_s
    call_ended = result.sent_at_s + result.latency_s
    # one call of >= 50 ms at a time: at most 6 start within 0.3 s. The run keeps calling until about the duration (a
    # call that ended well before it is followed by another), however slow a loaded machine makes each call
    assert np.all(call_started < 0.3) and 1 <= result.requests <= 6 and call_ended.max() >= 0.2
    assert result.http_calls == result.requests == sum(vb.steps for vb in fleet.buildings)
    assert result.elapsed_s < 0.3 + 0.2  # the last call in flight, not the 7 buildings still waiting


def test_answers_outside_the_requested_bounds_are_counted(served: tuple[object, ControlClient]) -> None:
    _, template = served
    fleet = fleet_of(template, 2)

    def handler(request: httpx.Request) -> httpx.Response:
        body = orjson.loads(request.content)
        upper = np.asarray(body["input_upper"])
        return _answer(body, upper + 0.1 if _building_of(request) == 0 else upper)

    result = run_mocked(fleet, LoadConfig(duration_s=30.0, max_requests=10, as_fast_as_possible=True), handler)
    bad = fleet.buildings[0].steps
    assert bad >= 1 and result.outside_bounds == bad
    assert result.outside_bounds_entries == bad * N * template.info.nu
    # the service's answer is still applied: the actuators clip it, and the KPIs count the violation
    assert fleet.buildings[0].kpis(fleet.ts).input_violations == bad * template.info.nu
    assert fleet.buildings[1].kpis(fleet.ts).input_violations == 0


# the report ------------------------------------------------------------------------------------------------------


def test_report_matches_the_measurements(served: tuple[object, ControlClient], tmp_path: Path) -> None:
    app, template = served
    fleet = fleet_of(template, 3)
    result = run_in_process(app, fleet, LoadConfig(duration_s=30.0, max_requests=30, as_fast_as_possible=True))
    summary = write_report(tmp_path, result, ts=fleet.ts, buildings=3)
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["requests"] == summary["requests"] == {
        "sent": 30, "ok": 30, "answered_by_status": {"200": 30}, "errors_by_type": {}, "http_calls": 30,
        "late_steps": 0}
    ms = result.latency_s * 1000.0
    assert saved["latency_ms"]["p99"] == pytest.approx(np.percentile(ms, 99))
    assert saved["latency_ms"]["max"] == pytest.approx(ms.max()) and saved["outside_bounds"] == 0
    assert 0 < saved["http_call_ms"]["p50"] <= saved["latency_ms"]["p50"]
    assert np.all(result.http_s <= result.latency_s) and np.all(result.http_s > 0)
    assert saved["throughput_rps"] == pytest.approx(30 / result.elapsed_s)
    assert [b["requests"] for b in saved["buildings"]] == [vb.steps for vb in fleet.buildings]
    assert [b["steps"] for b in saved["buildings"]] == [vb.steps for vb in fleet.buildings]
    assert saved["settings"] == {"buildings": 3} and saved["machine"]["cpu_count"] >= 1
    assert saved["started_unix_s"] == result.started_unix_s > 1.7e9
    assert (tmp_path / "latency.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = format_table(summary)
    assert "requests sent                     30" in table and "200: 30" in table and "0 (must be 0)" in table


def test_summary_of_an_empty_run_is_defined(served: tuple[object, ControlClient]) -> None:
    _, template = served
    fleet = fleet_of(template, 1)
    empty = LoadResult(elapsed_s=0.0, sent_at_s=np.zeros(0), latency_s=np.zeros(0), http_s=np.zeros(0), outcome=(),
                       building=np.zeros(0, dtype=int), status_counts={}, error_counts={}, outside_bounds=0,
                       outside_bounds_entries=0, http_calls=0, late_steps=0, client_cpu_s=0.0, started_unix_s=0.0,
                       buildings=fleet.buildings)
    summary = summarize(empty, ts=fleet.ts)
    assert summary["latency_ms"]["p99"] == 0.0 and summary["throughput_rps"] == 0.0
    assert summary["fleet"]["simulated_steps"] == 0


def test_a_fixed_rate_run_ends_at_its_duration_not_at_the_next_tick(served: tuple[object, ControlClient]) -> None:
    app, template = served
    fleet = fleet_of(template, 4, seed=1)
    result = run_in_process(app, fleet, LoadConfig(duration_s=0.3, step_interval_s=30.0))
    assert result.elapsed_s < 0.3 + 0.5  # each building used to sleep to its next tick, 30 s later
    assert result.requests == sum(1 for offset in fleet.start_offsets if offset * 30.0 < 0.3)
    assert result.complete


def test_a_stopped_run_keeps_the_answers_so_far(served: tuple[object, ControlClient]) -> None:
    _, template = served
    fleet = fleet_of(template, 4)

    handler = _answering_after(0.01)

    async def go() -> tuple[LoadResult, float]:
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(0.3, stop.set)
        started = time.perf_counter()
        async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://testserver") as http:
            result = await run_fleet(fleet, http, config=LoadConfig(duration_s=30.0, as_fast_as_possible=True),
                                     stop=stop)
        return result, time.perf_counter() - started

    result, took = asyncio.run(go())
    assert not result.complete and took < 1.0 and result.requests >= 4
    assert set(result.outcome) == {"ok"} and sum(vb.steps for vb in fleet.buildings) == result.requests


def test_failed_requests_fail_the_run_and_lead_the_table(served: tuple[object, ControlClient]) -> None:
    from emulator.cli.loadtest import verdict

    _, template = served
    fleet = fleet_of(template, 2)

    def handler(request: httpx.Request) -> httpx.Response:
        body = orjson.loads(request.content)
        if _building_of(request) == 0:
            return httpx.Response(500, json={"detail": "internal error"})
        return _answer(body, np.asarray(body["input_lower"]))

    result = run_mocked(fleet, LoadConfig(duration_s=30.0, max_requests=20, as_fast_as_possible=True), handler)
    summary = summarize(result, ts=fleet.ts)
    failed = fleet.buildings[0].steps
    assert summary["error_share"] == pytest.approx(failed / 20) and failed >= 1
    assert verdict(summary, max_error_share=0.0) == [
        f"{failed / 20:.1%} of the requests failed (errors by type: {{'http_500': {failed}}}), more than "
        "--max-error-share 0.0%"]
    assert verdict(summary, max_error_share=1.0) == []
    table = format_table(summary)
    ok_ms = result.latency_s[np.asarray(result.outcome) == "ok"] * 1000.0
    assert f"{np.percentile(ok_ms, 50):.2f} / " in table.split("latency p50 / p95 / p99 / max", 1)[1].splitlines()[0]
    assert re.search(rf"\nfailed requests +{failed} \({failed / 20:.1%}\)\n", table)
    assert "... all requests, failed ones too" in table


def test_an_unwritable_out_is_refused_before_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from emulator.__main__ import main

    (tmp_path / "a-file").write_text("")
    code = main(["loadtest", "--url", "http://127.0.0.1:9", "--out", str(tmp_path / "a-file" / "report"),
                 "--no-progress"])
    assert code == 2
    assert f"--out {tmp_path / 'a-file' / 'report'}: cannot write there" in capsys.readouterr().err


def test_a_stopped_batch_run_makes_no_more_calls(served: tuple[object, ControlClient]) -> None:
    _, template = served
    fleet = fleet_of(template, 8)
    started: list[float] = []

    async def handler(request: httpx.Request) -> httpx.Response:
        started.append(time.perf_counter())
        await asyncio.sleep(2.0)
        body = orjson.loads(request.content)
        return httpx.Response(200, content=orjson.dumps({"responses": [orjson.loads(_answer(r, np.asarray(
            r["input_lower"])).content) for r in body["requests"]]}))

    async def go() -> tuple[LoadResult, float, float]:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        loop.call_later(0.5, stop.set)
        t0 = time.perf_counter()
        config = LoadConfig(duration_s=30.0, as_fast_as_possible=True, batch=True, batch_size=1, max_in_flight=1)
        async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://testserver") as http:
            result = await run_fleet(fleet, http, config=config, stop=stop)
        return result, t0, time.perf_counter() - t0

    result, t0, took = asyncio.run(go())
    assert not result.complete and took < 1.5  # the queued calls (one per building, one at a time) were dropped
    assert len(started) == 1 and started[0] - t0 < 0.5 and result.requests == 0
