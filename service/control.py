"""The v1 control routes' work: decode the body, stack each model's arrays, predict, shape the answer.

``POST /v1/control`` decodes a ControlRequest with :class:`ControlBody`, ``POST /v1/control/batch`` a
BatchControlRequest with :class:`BatchBody` (see ``service.decoding``). Then the models are looked up (one per
request), each request's numeric fields decoded at its model's shapes and stacked into one float64 array
(B, time, dim) per field and model, and each model answers its requests in one batched prediction. Everything is
decoded and checked before the first prediction.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache
from typing import Any

import msgspec
import numpy as np

from service.auth import Caller
from service.decoding import ABSENT, OPTIONAL_TENSORS, BodyDecoder, is_absent, matrix, within
from service.errors import InvalidInput
from service.metrics import Metrics
from service.model_contract import INPUT_TENSORS
from service.policy import OnnxPolicy, PolicyOutputs
from service.registry import ModelRegistry
from service.schemas import MODEL_NAME_MAX, REQUEST_ID_MAX

__all__ = ["BatchBody", "ControlBody", "answer_batch", "answer_one", "predict_arrays", "stack_fields"]

logger = logging.getLogger("service.control")


class ControlBody(msgspec.Struct, forbid_unknown_fields=True):
    """A ControlRequest as decoded: the numeric fields kept as JSON text until the model gives their shapes. Every
    field may be absent here, so that the model is known before a missing one is named with its shape."""

    model: str | None = None
    past_outputs: msgspec.Raw = ABSENT
    past_inputs: msgspec.Raw = ABSENT
    past_disturbances: msgspec.Raw = ABSENT
    output_lower: msgspec.Raw = ABSENT
    output_upper: msgspec.Raw = ABSENT
    input_lower: msgspec.Raw = ABSENT
    input_upper: msgspec.Raw = ABSENT
    disturbance_forecast: msgspec.Raw = ABSENT
    previous_controls: msgspec.Raw = ABSENT
    request_id: str | None = None


class BatchBody(msgspec.Struct, forbid_unknown_fields=True):
    """A BatchControlRequest as decoded (its length is checked against the service's ``max_batch``)."""

    requests: list[ControlBody] | None = None


_ONE = BodyDecoder(ControlBody, objects={"": ControlBody})
_BATCH = BodyDecoder(BatchBody, objects={"": BatchBody, "requests[]": ControlBody},
                     expected={"requests[]": "a ControlRequest object"})

_STACK_ORDER = (*(field for field in INPUT_TENSORS if field != "past_disturbances"), "past_disturbances")
"""``past_disturbances`` last: its default is each request's forecast row 0."""


@lru_cache(maxsize=16)  # one per shape of a loaded model's inputs
def _packer(count: int) -> struct.Struct:
    """``count`` float64 in native order, as numpy holds them: the stdlib's C loop writes a list of floats into an
    array two to three times as fast as numpy's assignment from the list (which checks each element)."""
    return struct.Struct(f"{count}d")


def stack_fields(policy: OnnxPolicy, items: Sequence[ControlBody],
                 labels: Sequence[str]) -> dict[str, np.ndarray | None]:
    """Every input field of ``items`` at ``policy``'s shapes, as (B, time, dim) float64 arrays; errors name
    ``labels[i] + field``. Items that leave an optional field out get the policy's default for it (for
    ``past_disturbances``, row 0 of their own forecast); a field every item leaves out is None (the policy fills
    it in)."""
    arrays: dict[str, np.ndarray | None] = {}
    for field in _STACK_ORDER:
        shape = policy.shapes[field]
        raws = [getattr(item, field) for item in items]
        absent = [i for i, raw in enumerate(raws) if is_absent(raw)]
        if absent and field not in OPTIONAL_TENSORS:
            raise InvalidInput(f"{labels[absent[0]]}{field}: required, expected shape {shape}, got nothing")
        if len(absent) == len(items):
            arrays[field] = None
            continue
        array = np.empty((len(items), *shape))
        packer = _packer(shape[0] * shape[1])
        for i, raw in enumerate(raws):
            if not is_absent(raw):  # each request's numbers into its place in the array at once, while in cache
                flat: list[float] = []
                for row in matrix(raw, shape, labels[i] + field):
                    flat += row
                packer.pack_into(array, i * packer.size, *flat)
        if absent:
            array[absent] = (policy.past_disturbances_default(arrays["disturbance_forecast"])[absent]  # type: ignore[arg-type]
                             if field == "past_disturbances" else policy.defaults[field])
        arrays[field] = array
    return {field: arrays[field] for field in INPUT_TENSORS}


def predict_arrays(policy: OnnxPolicy, arrays: Mapping[str, np.ndarray | None], *, metrics: Metrics,
                   row_prefix: Callable[[int], str] | None = None) -> PolicyOutputs:
    """One batched prediction on (B, time, dim) arrays of ``policy.shapes``, counted in ``metrics``; errors name
    ``row_prefix(row) + field`` (the field alone without ``row_prefix``)."""
    start = time.perf_counter()
    out = policy.predict(arrays) if row_prefix is None else policy.predict(arrays, row_prefix=row_prefix)
    fallbacks = int(np.count_nonzero(out.fallback))
    metrics.observe_inference(model=policy.name, seconds=time.perf_counter() - start,
                              trajectories=len(out.fallback), clipped=int(out.clipped.sum()), fallbacks=fallbacks)
    if fallbacks:
        logger.warning("network output not finite: answered with the fallback",
                       extra={"model": policy.name, "fallback": policy.fallback, "trajectories": fallbacks})
    return out


def answer_one(body: bytes, *, registry: ModelRegistry, caller: Caller, metrics: Metrics, request_id: str,
               state: dict[str, Any]) -> dict[str, Any]:
    """The ControlResponse payload (controls as a numpy array) for one ControlRequest body."""
    item = _ONE.decode(body)
    policy = registry.get(within(item.model, "model", MODEL_NAME_MAX), visible=caller.models)
    state["model"] = policy.name
    caller.require_model(policy.name)
    own_id = within(item.request_id, "request_id", REQUEST_ID_MAX) or request_id
    out = predict_arrays(policy, stack_fields(policy, [item], [""]), metrics=metrics)
    return {"controls": out.controls[0], "model": policy.ref, "clipped": int(out.clipped[0]),
            "fallback": policy.fallback if out.fallback[0] else None, "request_id": own_id}


def answer_batch(body: bytes, *, registry: ModelRegistry, caller: Caller, metrics: Metrics, request_id: str,
                 max_batch: int, state: dict[str, Any]) -> dict[str, Any]:
    """The BatchControlResponse payload for one BatchControlRequest body, in request order."""
    expected = f"a list of 1 to {max_batch} ControlRequest objects"
    items = _BATCH.decode(body, expected={"requests": expected}).requests
    if items is None or not 1 <= len(items) <= max_batch:
        got = "null" if items is None else f"{len(items)} entries"
        raise InvalidInput(f"requests: expected {expected}, got {got}")
    groups: dict[str, tuple[OnnxPolicy, list[int]]] = {}  # the rows of each model, in request order
    by_model: dict[str | None, OnnxPolicy] = {}  # each name looked up and authorised once per call
    ids: list[str] = []
    for i, item in enumerate(items):
        name = within(item.model, f"requests[{i}].model", MODEL_NAME_MAX)
        policy = by_model.get(name)
        if policy is None:
            policy = by_model[name] = registry.get(name, visible=caller.models, field=f"requests[{i}].model")
            caller.require_model(policy.name)
        groups.setdefault(policy.name, (policy, []))[1].append(i)
        ids.append(within(item.request_id, f"requests[{i}].request_id", REQUEST_ID_MAX) or f"{request_id}-{i}")
    state["model"] = ",".join(sorted(groups))
    stacked = []  # every group decoded before the first prediction, so a refused body counts no trajectory
    for policy, rows in groups.values():
        labels = [f"requests[{i}]." for i in rows]
        stacked.append((policy, rows, labels, stack_fields(policy, [items[i] for i in rows], labels)))
    responses: list[dict[str, Any] | None] = [None] * len(items)
    for policy, rows, labels, arrays in stacked:
        out = predict_arrays(policy, arrays, row_prefix=labels.__getitem__, metrics=metrics)
        fallback = [policy.fallback if fell_back else None for fell_back in out.fallback.tolist()]
        for i, controls, clipped, row_fallback in zip(rows, out.controls, out.clipped.tolist(), fallback, strict=True):
            responses[i] = {"controls": controls, "model": policy.ref, "clipped": clipped, "fallback": row_fallback,
                            "request_id": ids[i]}
    return {"responses": responses}
