"""GET /metrics: Prometheus text whose counters and histograms move with the traffic."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from service.main import create_app
from service.metrics import BUCKETS_S, Histogram, Metrics
from service.settings import Settings
from tests.fixtures.in_process import serve_in_process
from tests.fixtures.onnx_models import random_request, write_policy_onnx


def _samples(text: str) -> dict[str, float]:
    """``name{labels}`` -> value for every sample line."""
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, value = line.rsplit(" ", 1)
            out[key] = float(value)
    return out


def test_counters_and_histograms_move_with_the_traffic(tmp_path: Path) -> None:
    write_policy_onnx(tmp_path / "policy.onnx", ny=2, nu=2, nd=1, gain=3.0)
    bodies = [random_request(ny=2, nu=2, nd=1, seed=s) for s in range(3)]
    with serve_in_process(create_app(Settings(model_dir=tmp_path))) as client:
        clipped = sum(client.post("/v1/control", json=b).json()["clipped"] for b in bodies)
        client.post("/v1/control/batch", json={"requests": bodies})
        client.post("/v1/control", content=b"{")
        client.post("/v1/control", json={**bodies[0], "model": "nope"})
        response = client.get("/metrics")
    assert response.headers["content-type"] == "text/plain; version=0.0.4; charset=utf-8"
    samples = _samples(response.text)
    assert samples['dpc_http_requests_total{route="/v1/control",method="POST",status="200",model="policy"}'] == 3
    assert samples['dpc_http_requests_total{route="/v1/control/batch",method="POST",status="200",model="policy"}'] == 1
    assert samples['dpc_http_requests_total{route="/v1/control",method="POST",status="400",model=""}'] == 1
    assert samples['dpc_http_errors_total{route="/v1/control",status="400"}'] == 1
    assert samples['dpc_http_errors_total{route="/v1/control",status="404"}'] == 1
    assert samples['dpc_trajectories_total{model="policy"}'] == 6
    assert samples['dpc_clipped_entries_total{model="policy"}'] == 2 * clipped > 0
    assert samples['dpc_inference_duration_seconds_count{model="policy"}'] == 4  # 3 single calls, 1 batch call
    assert samples['dpc_inference_duration_seconds_bucket{model="policy",le="+Inf"}'] == 4
    assert 0 < samples['dpc_inference_duration_seconds_sum{model="policy"}'] < 4.0
    assert samples['dpc_http_request_duration_seconds_count{route="/v1/control",model="policy"}'] == 3
    assert samples["dpc_models_loaded"] == 1
    assert re.search(r"# TYPE dpc_http_request_duration_seconds histogram", response.text)


def test_histogram_buckets_are_cumulative_and_end_at_the_count() -> None:
    histogram = Histogram("x_seconds", "test", ("route",))
    values = [0.00005, 0.0003, 0.0003, 0.02, 7.0]
    for value in values:
        histogram.observe(("/a",), value)
    lines = histogram.render()
    buckets = [float(line.rsplit(" ", 1)[1]) for line in lines if "_bucket" in line]
    assert len(buckets) == len(BUCKETS_S) + 1
    assert buckets == sorted(buckets) and buckets[-1] == len(values) == histogram.count(("/a",))
    expected = [sum(v <= bound for v in values) for bound in BUCKETS_S]
    assert buckets[:-1] == expected
    (total,) = [float(line.rsplit(" ", 1)[1]) for line in lines if "_sum" in line]
    assert np.isclose(total, sum(values))


def test_label_values_are_escaped() -> None:
    metrics = Metrics()
    metrics.requests.inc(('/a"b', "GET", "200", "m\\n"))
    assert 'route="/a\\"b"' in metrics.render() and 'model="m\\\\n"' in metrics.render()


def test_large_counts_and_sums_are_written_in_full() -> None:
    metrics = Metrics()
    metrics.observe_inference(model="m", seconds=0.000123456789, trajectories=1_234_567, clipped=0, fallbacks=0)
    metrics.observe_inference(model="m", seconds=1.0, trajectories=7, clipped=2**60, fallbacks=0)
    samples = dict(line.rsplit(" ", 1) for line in metrics.render().splitlines() if not line.startswith("#"))
    assert samples['dpc_trajectories_total{model="m"}'] == "1234574"  # ':g' wrote 1.23457e+06 for both calls
    assert float(samples['dpc_clipped_entries_total{model="m"}']) == 2.0**60
    assert samples['dpc_inference_duration_seconds_sum{model="m"}'] == repr(1.000123456789)
    assert samples['dpc_inference_duration_seconds_count{model="m"}'] == "2"
