"""Prometheus metrics in the text exposition format (version 0.0.4), without a client library.

Names are in base units with ``_total`` for counters and ``_seconds`` for durations:

    dpc_http_requests_total{route,method,status,model}     requests answered
    dpc_http_request_duration_seconds{route,model}         histogram: request handling time, s
    dpc_http_errors_total{route,status}                    requests answered with status >= 400
    dpc_inference_duration_seconds{model}                  histogram: pre-process + onnxruntime + post-process, s
    dpc_trajectories_total{model}                          control trajectories computed
    dpc_clipped_entries_total{model}                       entries of the network's output clipped into the bounds
    dpc_fallback_trajectories_total{model}                 trajectories answered with the fallback (non-finite output)
    dpc_models_loaded                                      gauge: models being served

The Open Inference Protocol's statistics (``GET /v2/models/{name}/stats``) are read from the same records with
:meth:`Metrics.model_statistics`: the inference histogram and the trajectory counter, plus three per-model
records kept beside them (not exported): the inference requests' outcomes with their handling time, the time of
the last inference, and the inference calls per batch size.

All updates happen on the event loop thread (the routes are ``async``), so no lock is needed.
"""

from __future__ import annotations

import time
from bisect import bisect_left
from collections.abc import Callable
from dataclasses import dataclass, field, replace

__all__ = ["BUCKETS_S", "Counter", "Histogram", "Metrics", "ModelStatistics", "Totals"]

BUCKETS_S: tuple[float, ...] = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5,
)
"""Upper bounds of the latency histograms' buckets, s (+Inf is added)."""


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(value: float) -> str:
    """A sample value in full: whole counts as integers (``1234567``, where ``:g`` wrote ``1.23457e+06`` and
    lost every increment below 5), other values as Python's shortest round-trip text."""
    return str(int(value)) if value.is_integer() and abs(value) < 2.0**53 else repr(value)


def _labels(names: tuple[str, ...], values: tuple[str, ...], extra: str = "") -> str:
    parts = [f'{name}="{_escape(value)}"' for name, value in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


class Counter:
    """A monotonically increasing count per label set."""

    def __init__(self, name: str, help_text: str, labels: tuple[str, ...]) -> None:
        self.name, self.help, self.label_names = name, help_text, labels
        self.values: dict[tuple[str, ...], float] = {}

    def inc(self, labels: tuple[str, ...], amount: float = 1.0) -> None:
        """Add ``amount`` (>= 0) to the series of ``labels`` (values in the order of the label names)."""
        self.values[labels] = self.values.get(labels, 0.0) + amount

    def render(self) -> list[str]:
        lines = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} counter"]
        for key, value in sorted(self.values.items()):
            lines.append(f"{self.name}{_labels(self.label_names, key)} {_number(value)}")
        return lines


class Histogram:
    """Observations counted into fixed buckets per label set, with their sum and count."""

    def __init__(self, name: str, help_text: str, labels: tuple[str, ...],
                 buckets: tuple[float, ...] = BUCKETS_S) -> None:
        self.name, self.help, self.label_names, self.buckets = name, help_text, labels, buckets
        self.values: dict[tuple[str, ...], list[float]] = {}  # per bucket (+Inf last), then sum

    def observe(self, labels: tuple[str, ...], value: float) -> None:
        """Count ``value`` (s) into its bucket for ``labels``."""
        series = self.values.get(labels)
        if series is None:
            series = self.values[labels] = [0.0] * (len(self.buckets) + 2)
        series[bisect_left(self.buckets, value)] += 1
        series[-1] += value

    def count(self, labels: tuple[str, ...]) -> int:
        """Number of observations for ``labels``."""
        series = self.values.get(labels)
        return int(sum(series[:-1])) if series else 0

    def render(self) -> list[str]:
        lines = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} histogram"]
        for key, series in sorted(self.values.items()):
            cumulative = 0.0
            for bound, count in zip((*self.buckets, float("inf")), series[:-1], strict=True):
                cumulative += count
                le = "+Inf" if bound == float("inf") else f"{bound:g}"
                bucket_labels = _labels(self.label_names, key, f'le="{le}"')
                lines.append(f"{self.name}_bucket{bucket_labels} {_number(cumulative)}")
            lines.append(f"{self.name}_sum{_labels(self.label_names, key)} {_number(series[-1])}")
            lines.append(f"{self.name}_count{_labels(self.label_names, key)} {_number(cumulative)}")
        return lines


@dataclass
class Totals:
    """A count and the seconds it took, added up."""

    count: int = 0
    seconds: float = 0.0

    def add(self, seconds: float) -> None:
        """Count one more, which took ``seconds``."""
        self.count += 1
        self.seconds += seconds


@dataclass(frozen=True)
class ModelStatistics:
    """One model's inference statistics since the process started."""

    success: Totals
    """Inference requests answered with a status < 400, and their handling time (request in to answer out)."""
    failure: Totals
    """Inference requests for this model answered with an error (once the model was known), and their time."""
    executions: Totals
    """Predict calls (one per request and model: pre-process, onnxruntime, post-process) and their time."""
    trajectories: int
    """Control trajectories computed (batch rows)."""
    last_inference_ms: int
    """When the last predict call ended, ms since the Unix epoch; 0 if none yet."""
    batches: dict[int, Totals] = field(default_factory=dict)
    """Predict calls and their time per batch size."""


class Metrics:
    """The service's metrics; ``models_loaded`` is read when rendering."""

    def __init__(self, models_loaded: Callable[[], int] = lambda: 0) -> None:
        self.models_loaded = models_loaded
        self.requests = Counter("dpc_http_requests_total", "HTTP requests answered.",
                                ("route", "method", "status", "model"))
        self.request_seconds = Histogram("dpc_http_request_duration_seconds", "HTTP request handling time, seconds.",
                                         ("route", "model"))
        self.errors = Counter("dpc_http_errors_total", "HTTP requests answered with a status >= 400.",
                              ("route", "status"))
        self.inference_seconds = Histogram("dpc_inference_duration_seconds",
                                           "Policy pre-process, onnxruntime call and post-process, seconds.",
                                           ("model",))
        self.trajectories = Counter("dpc_trajectories_total", "Control trajectories computed.", ("model",))
        self.clipped = Counter("dpc_clipped_entries_total",
                               "Entries of the network's output clipped into the input bounds.", ("model",))
        self.fallbacks = Counter("dpc_fallback_trajectories_total",
                                 "Trajectories answered with the fallback because the output was not finite.",
                                 ("model",))
        self._outcomes: dict[tuple[str, bool], Totals] = {}  # (model, succeeded): inference requests
        self._last_inference_ms: dict[str, int] = {}
        self._batches: dict[str, dict[int, Totals]] = {}  # model: batch size: predict calls

    def observe_request(self, *, route: str, method: str, status: int, model: str, seconds: float,
                        inference: bool = False) -> None:
        """Record one answered HTTP request; ``inference``: it was an inference request (for the statistics of
        each model in ``model``, comma-separated for a batch that spans several)."""
        code = str(status)
        self.requests.inc((route, method, code, model))
        self.request_seconds.observe((route, model), seconds)
        if status >= 400:
            self.errors.inc((route, code))
        if inference and model:
            for name in model.split(","):
                self._outcomes.setdefault((name, status < 400), Totals()).add(seconds)

    def observe_inference(self, *, model: str, seconds: float, trajectories: int, clipped: int,
                          fallbacks: int) -> None:
        """Record one ``OnnxPolicy.predict`` call."""
        self.inference_seconds.observe((model,), seconds)
        self.trajectories.inc((model,), trajectories)
        self.clipped.inc((model,), clipped)
        self.fallbacks.inc((model,), fallbacks)
        self._last_inference_ms[model] = int(time.time() * 1e3)
        self._batches.setdefault(model, {}).setdefault(trajectories, Totals()).add(seconds)

    def model_statistics(self, model: str) -> ModelStatistics:
        """The inference statistics of ``model`` (all zero for a model not used yet)."""
        series = self.inference_seconds.values.get((model,))
        executions = Totals(self.inference_seconds.count((model,)), series[-1] if series else 0.0)
        batches = self._batches.get(model, {})
        return ModelStatistics(
            success=replace(self._outcomes.get((model, True), Totals())),
            failure=replace(self._outcomes.get((model, False), Totals())),
            executions=executions, trajectories=int(self.trajectories.values.get((model,), 0)),
            last_inference_ms=self._last_inference_ms.get(model, 0),
            batches={size: replace(t) for size, t in sorted(batches.items())})

    def render(self) -> str:
        """The exposition text."""
        lines: list[str] = []
        for metric in (self.requests, self.request_seconds, self.errors, self.inference_seconds, self.trajectories,
                       self.clipped, self.fallbacks):
            lines += metric.render()
        lines += ["# HELP dpc_models_loaded Models being served.", "# TYPE dpc_models_loaded gauge",
                  f"dpc_models_loaded {self.models_loaded()}"]
        return "\n".join(lines) + "\n"
