"""``OnnxPolicy``: one exported policy behind ``predict(inputs) -> outputs``, with the service's hard guarantees.

``predict`` runs ``_pre_process`` (fill in the optional inputs a request left out, check finiteness and
lower <= upper, intersect the input bounds with the model's physical limits, advance ``previous_controls`` one
step), ``_answer`` (one onnxruntime call for the whole batch, then ``cold_start_passes - 1`` more for the
requests without ``previous_controls``, each started from the last call's answer) and ``_post_process`` (replace
a non-finite row by the fallback, clip into the bounds, count the clipped entries). Whatever the network does,
every returned control is finite and inside the request's input bounds and the model's physical limits.

Shapes are (batch, time, dim) everywhere: P = past_window, N = horizon.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import onnxruntime as ort
from pydantic import ValidationError

from service.errors import InvalidInput, ModelLoadError
from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR, MetadataError, decode_metadata
from service.schemas import ControlRequest, ModelInfo

__all__ = ["FALLBACKS", "OnnxPolicy", "PolicyOutputs", "example_request", "float32_inside", "probe_inputs"]

_FLOAT32 = np.dtype(np.float32)
_BOUND_PAIRS: tuple[tuple[str, str], ...] = (("output_lower", "output_upper"), ("input_lower", "input_upper"))
_BOUND_NAMES = tuple(name for pair in _BOUND_PAIRS for name in pair)
_START = "previous_controls"
"""The optional input that is not a number where a request leaves it out: NaN, none (service.model_contract)."""
_NUMERIC = tuple(name for name in INPUT_TENSORS if name != _START)
_CHECK_ORDER = (*(name for name in _NUMERIC if name != "past_disturbances"), "past_disturbances")
"""The order in which inputs are checked for finiteness: ``past_disturbances`` last, since its default is
``disturbance_forecast``'s row 0 (a fault there is reported as the forecast's)."""

FALLBACKS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "midpoint": lambda lower, upper: 0.5 * (lower + upper),
    "lower": lambda lower, upper: lower.copy(),
    "upper": lambda lower, upper: upper.copy(),
}
"""Safe trajectory (N, nu) from the effective input bounds, used for a batch row whose network output is not finite."""


@dataclass(frozen=True)
class PolicyOutputs:
    """The answer for a batch of B requests."""

    controls: np.ndarray
    """(B, N, nu) float32, input units: finite, inside the effective input bounds."""
    clipped: np.ndarray
    """(B,) int64: entries of the network's output moved into the bounds, per row (0 for a fallback row)."""
    fallback: np.ndarray
    """(B,) bool: True where the network's output was not finite and the fallback trajectory was answered."""


def _no_prefix(row: int) -> str:
    return ""


def _shown(value: np.generic) -> str:
    """A number for a message, as short as it can be and still read back as itself: ``30``, ``0.50000001``."""
    short = f"{value:g}"
    return short if float(short) == float(value) else str(value)  # numpy's shortest text for its own precision


def float32_inside(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 bounds as float32 bounds that lie inside them, elementwise, same shape: the smallest float32 >=
    ``lower`` and the largest float32 <= ``upper``, so that a control clipped into them in float32 (the graph's
    precision and the answer's) is inside the bounds as given. Where no float32 lies between them (``lower`` <=
    ``upper`` less than a float32 step apart) both are the float32 nearest to ``lower``. Non-finite values, values
    beyond float32's range and ``lower > upper`` pass through (as inf or unchanged) to be refused by the caller."""
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float32: inf, refused by the caller
        nearest_lower, hi = lower.astype(np.float32), upper.astype(np.float32)
    up, down = np.float32(np.inf), np.float32(-np.inf)
    finite_lower = np.isfinite(nearest_lower)
    lo = np.where(finite_lower & (nearest_lower < lower), np.nextafter(nearest_lower, up), nearest_lower)
    hi = np.where(np.isfinite(hi) & (hi > upper), np.nextafter(hi, down), hi)
    crossed = (lo > hi) & (lower <= upper) & finite_lower
    if crossed.any():
        lo, hi = np.where(crossed, nearest_lower, lo), np.where(crossed, nearest_lower, hi)
    return lo, hi


def _refuse_entry(field: str, bad: np.ndarray, fed: np.ndarray, given: np.ndarray | None, *,
                  row_prefix: Callable[[int], str]) -> NoReturn:
    """Raise :class:`InvalidInput` for the first True of ``bad`` (B, time, dim) in ``field``: the value as ``given``
    (or as ``fed``, float32, where the field was filled in), a number beyond float32's range or not finite."""
    row, t, j = np.argwhere(bad)[0]
    value = fed[row, t, j] if given is None else given[row, t, j]
    expected = "a number within float32's range (|x| <= 3.4e38)" if np.isfinite(value) else "a finite number"
    raise InvalidInput(f"{row_prefix(int(row))}{field}[{t}][{j}]: expected {expected}, got {value}")


def _inside_as_given(controls: np.ndarray, feed: Mapping[str, np.ndarray]) -> np.ndarray:
    """``controls`` (B, N, nu) float32 clipped into the float32 bounds, each moved one float32 step inwards where
    that bound (the float32 nearest to the request's number) lies outside the number as given
    (``feed["_input_lower_as_given"]``/``["_input_upper_as_given"]``, present when the bounds came in float64):
    two comparisons in the usual case. Where no float32 lies between the two bounds the control ends at the
    float32 nearest to the lower one, as in :func:`float32_inside`. Modifies and returns ``controls``."""
    lower, upper = feed.get("_input_lower_as_given"), feed.get("_input_upper_as_given")
    if lower is not None:
        below = controls < lower
        if below.any():
            controls[below] = np.nextafter(controls[below], np.float32(np.inf))
    if upper is not None:
        above = controls > upper
        if above.any():
            controls[above] = np.nextafter(controls[above], np.float32(-np.inf))
            if lower is not None:  # pushed below the lower bound: no float32 between the two
                narrow = above & (controls < lower)
                if narrow.any():
                    controls[narrow] = np.broadcast_to(lower, controls.shape)[narrow].astype(np.float32)
    return controls


class OnnxPolicy:
    """A loaded ``policy.onnx``: its session (reused, thread-safe), its decoded metadata and file identity.

    Build it with :meth:`load`; the constructor only stores what it is given.
    """

    def __init__(self, *, name: str, session: ort.InferenceSession, metadata: Mapping[str, Any], sha256: str,
                 path: Path, fallback: str = "midpoint") -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {list(FALLBACKS)}, got {fallback!r}")
        self.name = name
        self.session = session
        self.metadata = dict(metadata)
        self.sha256 = sha256
        self.path = path
        self.fallback = fallback
        self.version = str(metadata["model_version"])
        self.past_window: int = metadata["past_window"]
        self.horizon: int = metadata["horizon"]
        self.ny: int = metadata["ny"]
        self.nu: int = metadata["nu"]
        self.nd: int = metadata["nd"]
        self.input_min, self.input_max = float32_inside(np.asarray(metadata["input_min"], dtype=np.float64),
                                                        np.asarray(metadata["input_max"], dtype=np.float64))
        """(nu,) float32 physical limits, rounded inwards (:func:`float32_inside`)."""
        self.shapes: dict[str, tuple[int, int]] = {
            "past_outputs": (self.past_window, self.ny),
            "past_inputs": (self.past_window, self.nu),
            "past_disturbances": (self.past_window, self.nd),
            "output_lower": (self.horizon, self.ny),
            "output_upper": (self.horizon, self.ny),
            "input_lower": (self.horizon, self.nu),
            "input_upper": (self.horizon, self.nu),
            "disturbance_forecast": (self.horizon, self.nd),
            "previous_controls": (self.horizon, self.nu),
        }
        """(time, dim) of each graph input, without the batch dimension."""
        self.cold_start_passes: int = metadata["cold_start_passes"]
        """Runs of the graph for a request without ``previous_controls`` (service.model_contract)."""
        self.past_input_default = np.asarray(metadata["past_input_default"], dtype=np.float32)
        """(nu,) float32: the input assumed on every past step of a request without ``past_inputs``."""
        self.defaults: dict[str, np.ndarray] = {
            "past_inputs": np.broadcast_to(self.past_input_default, (self.past_window, self.nu)),
            "input_lower": np.broadcast_to(self.input_min, (self.horizon, self.nu)),
            "input_upper": np.broadcast_to(self.input_max, (self.horizon, self.nu)),
            "previous_controls": np.full((self.horizon, self.nu), np.nan, dtype=np.float32),
        }
        """(time, dim) of the optional inputs whose default is the same for every request: ``past_inputs``
        (``past_input_default`` on every row), the input bounds (the physical limits on every step) and
        ``previous_controls`` (NaN: none). The default of ``past_disturbances`` is each request's own
        (:meth:`past_disturbances_default`)."""
        self.info = ModelInfo(
            name=name, version=self.version, sha256=sha256, past_window=self.past_window, horizon=self.horizon,
            sampling_time_s=metadata["sampling_time_s"], ny=self.ny, nu=self.nu, nd=self.nd,
            output_names=metadata["output_names"], output_units=metadata["output_units"],
            input_names=metadata["input_names"], input_units=metadata["input_units"],
            input_min=metadata["input_min"], input_max=metadata["input_max"],
            past_input_default=metadata["past_input_default"], cold_start_passes=self.cold_start_passes,
            disturbance_names=metadata["disturbance_names"],
            disturbance_units=metadata["disturbance_units"],
        )
        self.ref = {"name": name, "version": self.version, "sha256": sha256}
        """The ``model`` object of a ControlResponse, prebuilt."""

    @classmethod
    def load(cls, path: Path, *, name: str | None = None, intra_op_threads: int = 1,
             fallback: str = "midpoint") -> OnnxPolicy:
        """Read, check and probe ``path``; raises :class:`ModelLoadError` saying what is wrong with the file."""
        path = Path(path)
        name = name or path.stem
        try:
            raw = path.read_bytes()
        except OSError as error:
            raise ModelLoadError(f"model {name!r}: cannot read {path}: {error.strerror}") from None
        options = ort.SessionOptions()
        options.intra_op_num_threads = intra_op_threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            session = ort.InferenceSession(raw, sess_options=options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own untyped errors for unreadable graphs
            raise ModelLoadError(f"model {name!r}: {path} is not a loadable ONNX graph: {str(error)[:200]}") from None
        try:
            metadata = decode_metadata(session.get_modelmeta().custom_metadata_map)
        except MetadataError as error:
            raise ModelLoadError(f"model {name!r}: {error}") from None
        try:
            policy = cls(name=name, session=session, metadata=metadata, sha256=hashlib.sha256(raw).hexdigest(),
                         path=path, fallback=fallback)
        except ValidationError as error:  # metadata that decode_metadata let through and ModelInfo refuses
            raise ModelLoadError(f"model {name!r}: metadata does not describe a model: {str(error)[:300]}") from None
        policy._check_graph()
        policy.probe()
        return policy

    def _check_graph(self) -> None:
        """The graph's inputs and output are the contract's names, float32, with the metadata's shapes."""
        inputs = {node.name: node for node in self.session.get_inputs()}
        if set(inputs) != set(INPUT_TENSORS):
            raise ModelLoadError(f"model {self.name!r}: graph inputs are {sorted(inputs)}, "
                                 f"expected {sorted(INPUT_TENSORS)}")
        outputs = [node.name for node in self.session.get_outputs()]
        if OUTPUT_TENSOR not in outputs:
            raise ModelLoadError(f"model {self.name!r}: graph outputs are {outputs}, expected {OUTPUT_TENSOR!r}")
        expected = {**self.shapes, OUTPUT_TENSOR: (self.horizon, self.nu)}
        nodes = [*inputs.values(), *(n for n in self.session.get_outputs() if n.name == OUTPUT_TENSOR)]
        for node in nodes:
            if node.type != "tensor(float)":
                raise ModelLoadError(f"model {self.name!r}: {node.name} has type {node.type}, expected tensor(float)")
            dims = tuple(node.shape[1:])
            if len(node.shape) != 3 or dims != expected[node.name]:
                raise ModelLoadError(f"model {self.name!r}: {node.name} has shape {node.shape}, expected "
                                     f"[batch, {expected[node.name][0]}, {expected[node.name][1]}] from the metadata")

    def probe(self) -> None:
        """One inference on :func:`probe_inputs`; raises :class:`ModelLoadError` unless it is finite, of shape."""
        feed = probe_inputs(self)
        try:
            out = self._answer(feed)
        except Exception as error:  # onnxruntime errors are untyped
            raise ModelLoadError(f"model {self.name!r}: probe inference failed: {str(error)[:200]}") from None
        expected = (1, self.horizon, self.nu)
        if out.shape != expected:
            raise ModelLoadError(f"model {self.name!r}: probe output {OUTPUT_TENSOR} has shape {out.shape}, "
                                 f"expected {expected}")
        if not np.isfinite(out).all():
            raise ModelLoadError(f"model {self.name!r}: probe output is not finite "
                                 f"({int((~np.isfinite(out)).sum())} of {out.size} entries)")

    def predict(self, inputs: Mapping[str, np.ndarray | None], *,
                row_prefix: Callable[[int], str] = _no_prefix) -> PolicyOutputs:
        """Controls for a batch.

        ``inputs`` maps each name of ``INPUT_TENSORS`` to an array (B, time, dim) already of the shapes in
        :attr:`shapes`; the optional ones may be None: ``input_lower``/``input_upper`` (the physical limits),
        ``past_inputs`` (``past_input_default`` on every row), ``past_disturbances`` (row 0 of
        ``disturbance_forecast`` on every row), ``previous_controls`` (none: NaN). Raises :class:`InvalidInput`
        naming the field (prefixed by ``row_prefix(row)``) for non-finite values (in ``previous_controls``:
        infinite ones; a NaN there means none) or lower > upper.
        """
        feed = self._pre_process(inputs, row_prefix=row_prefix)
        return self._post_process(self._answer(feed), feed)

    def past_disturbances_default(self, forecast: np.ndarray) -> np.ndarray:
        """``past_disturbances`` (B, P, nd) of requests that leave them out: row 0 of each request's
        ``disturbance_forecast`` (B, N, nd) on every past row (the measured disturbances now, held)."""
        return np.broadcast_to(forecast[:, :1], (forecast.shape[0], self.past_window, self.nd))

    def _pre_process(self, inputs: Mapping[str, np.ndarray | None], *,
                     row_prefix: Callable[[int], str]) -> dict[str, np.ndarray]:
        batch = inputs["past_outputs"].shape[0]  # type: ignore[union-attr]
        feed: dict[str, np.ndarray] = {}
        for field in INPUT_TENSORS:
            value = inputs.get(field)
            if value is None:
                if field in self.defaults:
                    value = np.broadcast_to(self.defaults[field], (batch, *self.shapes[field]))
                elif field == "past_disturbances" and inputs.get("disturbance_forecast") is not None:
                    value = self.past_disturbances_default(inputs["disturbance_forecast"])  # type: ignore[arg-type]
                else:
                    raise InvalidInput(f"{row_prefix(0)}{field}: required, got nothing")
            if value.dtype is not _FLOAT32:  # the native float32 dtype is a singleton
                with np.errstate(over="ignore"):  # numbers too big for float32 become inf, refused below
                    value = value.astype(np.float32)
            feed[field] = np.ascontiguousarray(value)
        feed[_START] = self._advanced_start(feed[_START], inputs.get(_START), row_prefix=row_prefix)
        if not self._all_finite(feed):
            for field in _CHECK_ORDER:  # a default taken from another input blames that input
                finite = np.isfinite(feed[field])
                if not finite.all():
                    _refuse_entry(field, ~finite, feed[field], inputs.get(field), row_prefix=row_prefix)
        lower = np.maximum(feed["input_lower"], self.input_min)
        upper = np.minimum(feed["input_upper"], self.input_max)
        as_sent = {name: feed[name] if inputs.get(name) is None else inputs[name] for name in _BOUND_NAMES}
        # lower <= upper as sent (float32 rounds 0.50000001 and 0.5 alike); then within the physical limits
        if (np.count_nonzero(as_sent["output_lower"] > as_sent["output_upper"])
                or np.count_nonzero(as_sent["input_lower"] > as_sent["input_upper"])
                or np.count_nonzero(lower > upper)):
            self._refuse_bounds(as_sent, feed, lower, upper, row_prefix=row_prefix)
        feed["_lower"], feed["_upper"] = lower, upper
        for field in ("input_lower", "input_upper"):  # bounds float32 may not hold: checked again after the clip
            given = inputs.get(field)
            if given is not None and given.dtype is not _FLOAT32:
                feed[f"_{field}_as_given"] = given
        return feed

    @staticmethod
    def _advanced_start(start: np.ndarray, given: np.ndarray | None, *,
                        row_prefix: Callable[[int], str]) -> np.ndarray:
        """The graph's ``previous_controls`` (B, N, nu) float32 from the request's ``start`` (the same, float32,
        NaN where a request has none; ``given`` as sent): advanced one step, its row k + 1 this call's row k and its
        last row held. A NaN anywhere in a request's (a binary tensor's) makes all of it none, the row the advance
        drops too. Raises :class:`InvalidInput` for an infinite entry."""
        infinite = np.isinf(start)
        if infinite.any():
            _refuse_entry(_START, infinite, start, given, row_prefix=row_prefix)
        advanced = np.concatenate([start[:, 1:], start[:, -1:]], axis=1)
        none = np.isnan(start).any(axis=(1, 2))
        if none.any():
            advanced[none] = np.nan
        return advanced

    @staticmethod
    def _all_finite(feed: Mapping[str, np.ndarray]) -> bool:
        values = np.concatenate([feed[field].ravel() for field in _NUMERIC])
        return np.count_nonzero(np.isfinite(values)) == values.size  # one pass over every input

    def _refuse_bounds(self, as_sent: Mapping[str, np.ndarray], feed: Mapping[str, np.ndarray], lower: np.ndarray,
                       upper: np.ndarray, *, row_prefix: Callable[[int], str]) -> None:
        """Raise :class:`InvalidInput` for the first of: lower > upper ``as_sent`` (output, then input bounds),
        bounds that do not meet the physical limits."""
        for lower_name, upper_name in _BOUND_PAIRS:
            bad = as_sent[lower_name] > as_sent[upper_name]
            if bad.any():
                row, t, j = np.argwhere(bad)[0]
                raise InvalidInput(f"{row_prefix(int(row))}{lower_name}[{t}][{j}] = "
                                   f"{_shown(as_sent[lower_name][row, t, j])} is above {upper_name}[{t}][{j}] = "
                                   f"{_shown(as_sent[upper_name][row, t, j])}; expected lower <= upper")
        row, t, j = np.argwhere(lower > upper)[0]
        raise InvalidInput(
            f"{row_prefix(int(row))}input_lower/input_upper[{t}][{j}] = [{feed['input_lower'][row, t, j]:g}, "
            f"{feed['input_upper'][row, t, j]:g}] does not meet the model's physical limits "
            f"[{self.input_min[j]:g}, {self.input_max[j]:g}] of {self.info.input_names[j]!r}")

    def _run(self, feed: Mapping[str, np.ndarray]) -> np.ndarray:
        """One onnxruntime call: (B, N, nu) float32, exactly as the network computes it."""
        return self.session.run([OUTPUT_TENSOR], {name: feed[name] for name in INPUT_TENSORS})[0]

    def _answer(self, feed: Mapping[str, np.ndarray]) -> np.ndarray:
        """The network's answer (B, N, nu): one run, then ``cold_start_passes - 1`` runs for the rows without a
        start (a NaN in their ``previous_controls``), each started from the last run's answer."""
        raw = self._run(feed)
        if self.cold_start_passes == 1:
            return raw
        cold = np.flatnonzero(np.isnan(feed[_START]).any(axis=(1, 2)))
        if len(cold) == 0:
            return raw
        rows = {name: feed[name][cold] for name in INPUT_TENSORS}
        for _ in range(self.cold_start_passes - 1):
            rows[_START] = raw[cold]
            raw[cold] = self._run(rows)
        return raw

    def _post_process(self, raw: np.ndarray, feed: Mapping[str, np.ndarray]) -> PolicyOutputs:
        lower, upper = feed["_lower"], feed["_upper"]
        batch = raw.shape[0]
        if np.isfinite(np.add.reduce(raw, axis=None)):  # a NaN or an inf anywhere makes the sum non-finite
            controls = _inside_as_given(raw.clip(lower, upper), feed)  # np.clip without its dispatch layers
            moved = controls != raw
            clipped = (np.array([np.count_nonzero(moved)]) if batch == 1
                       else np.count_nonzero(moved.reshape(batch, -1), axis=1))
            return PolicyOutputs(controls=controls, clipped=clipped, fallback=np.zeros(batch, dtype=bool))
        finite = np.isfinite(raw).all(axis=(1, 2))  # here too when finite entries only overflowed the sum
        safe = FALLBACKS[self.fallback](lower, upper).astype(np.float32)
        raw_or_safe = np.where(finite[:, None, None], raw, safe)
        controls = _inside_as_given(raw_or_safe.clip(lower, upper), feed)
        clipped = np.where(finite, np.count_nonzero(controls != raw_or_safe, axis=(1, 2)), 0)
        return PolicyOutputs(controls=controls, clipped=clipped, fallback=~finite)


def probe_inputs(policy: OnnxPolicy) -> dict[str, np.ndarray]:
    """A batch of one plausible request: past outputs 21 degC, past inputs the model's ``past_input_default``,
    band [20, 23] degC, the physical input limits, zero disturbances, past and forecast, no previous answer (NaN;
    shapes from the policy's metadata)."""
    n, p = policy.horizon, policy.past_window
    return {
        "past_outputs": np.full((1, p, policy.ny), 21.0, dtype=np.float32),
        "past_inputs": np.broadcast_to(policy.past_input_default, (1, p, policy.nu)).astype(np.float32),
        "past_disturbances": np.zeros((1, p, policy.nd), dtype=np.float32),
        "output_lower": np.full((1, n, policy.ny), 20.0, dtype=np.float32),
        "output_upper": np.full((1, n, policy.ny), 23.0, dtype=np.float32),
        "input_lower": np.broadcast_to(policy.input_min, (1, n, policy.nu)).astype(np.float32),
        "input_upper": np.broadcast_to(policy.input_max, (1, n, policy.nu)).astype(np.float32),
        "disturbance_forecast": np.zeros((1, n, policy.nd), dtype=np.float32),
        "previous_controls": np.full((1, n, policy.nu), np.nan, dtype=np.float32),
    }


def example_request(policy: OnnxPolicy) -> ControlRequest:
    """:func:`probe_inputs` as a ControlRequest for ``policy``: valid as it stands (``GET /v1/models/{name}/example``
    and the API docs' example)."""
    arrays = {field: value[0].tolist() for field, value in probe_inputs(policy).items() if field != _START}
    return ControlRequest(model=policy.name, **arrays)
