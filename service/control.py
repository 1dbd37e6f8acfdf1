"""From control request bodies to the response payloads: parse the arrays, predict, shape the answer.

Shared by ``POST /v1/control`` (one request) and ``POST /v1/control/batch`` (many, one onnxruntime call per
model). The routes stay thin; this module knows the ControlRequest fields and the ControlResponse fields.

Each body is first tried on the fast path of ``service.rawbody`` (msgspec structure, numeric fields parsed as
one flat text); a body it is not sure of goes the reference path of ``service.parsing`` (orjson objects, checked
field by field), which also gives every error message. Both paths answer the same for the bodies the fast path
accepts; the fast path declines before anything is predicted or counted.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from service.auth import Caller
from service.errors import InvalidInput
from service.metrics import Metrics
from service.model_contract import INPUT_TENSORS
from service.parsing import (
    CONTROL_FIELDS,
    check_fields,
    json_type,
    may_hold_booleans,
    parse_object,
    stack_field,
    string_field,
)
from service.policy import OnnxPolicy, PolicyOutputs
from service.rawbody import RawRequest, decode_batch, decode_request, stack_raw
from service.registry import ModelRegistry
from service.schemas import MODEL_NAME_MAX, REQUEST_ID_MAX

__all__ = ["answer_batch", "answer_one", "predict_arrays", "predict_items"]

logger = logging.getLogger("service.control")

_STACK_ORDER = (*(field for field in INPUT_TENSORS if field != "past_disturbances"), "past_disturbances")
"""``past_disturbances`` last: its default is each request's forecast row 0."""


def _no_prefix(row: int) -> str:
    return ""


def _batch_prefix(rows: Sequence[int]) -> Callable[[int], str]:
    """``requests[i].`` of the ``row``-th predicted item, built only for an error message."""
    return lambda row: f"requests[{rows[row]}]."


def predict_arrays(policy: OnnxPolicy, arrays: Mapping[str, np.ndarray | None], *,
                   row_prefix: Callable[[int], str], metrics: Metrics, known_finite: bool = False) -> PolicyOutputs:
    """One batched prediction on (B, time, dim) arrays of ``policy.shapes``, counted in ``metrics``; errors name
    ``row_prefix(row) + field``; ``known_finite``: see :meth:`OnnxPolicy.predict`."""
    start = time.perf_counter()
    out = policy.predict(arrays, row_prefix=row_prefix, known_finite=known_finite)
    fallbacks = int(np.count_nonzero(out.fallback))
    metrics.observe_inference(model=policy.name, seconds=time.perf_counter() - start,
                              trajectories=len(out.fallback), clipped=int(out.clipped.sum()), fallbacks=fallbacks)
    if fallbacks:
        logger.warning("network output not finite: answered with the fallback",
                       extra={"model": policy.name, "fallback": policy.fallback, "trajectories": fallbacks})
    return out


def predict_items(policy: OnnxPolicy, items: Sequence[Mapping[str, Any]], *, prefixes: Sequence[str],
                  metrics: Metrics, strict: bool) -> PolicyOutputs:
    """Stack the parsed items' arrays (checked against ``policy.shapes``; element by element if ``strict``) and
    run one batched prediction. Items that leave an optional field out get the policy's default for it (for
    ``past_disturbances``, row 0 of their own forecast), unless every item leaves it out (then the policy fills
    it in)."""
    arrays: dict[str, np.ndarray | None] = {}
    for field in _STACK_ORDER:
        default = policy.defaults.get(field)
        if field == "past_disturbances":
            default = policy.past_disturbances_default(arrays["disturbance_forecast"])  # type: ignore[arg-type]
        arrays[field] = stack_field(items, field, policy.shapes[field], prefixes=prefixes, strict=strict,
                                    default=default)
    return predict_arrays(policy, {field: arrays[field] for field in INPUT_TENSORS},
                          row_prefix=lambda row: prefixes[row], metrics=metrics)


def _payload(policy: OnnxPolicy, out: PolicyOutputs, row: int, request_id: str) -> dict[str, Any]:
    return {
        "controls": out.controls[row],
        "model": policy.ref,
        "clipped": int(out.clipped[row]),
        "fallback": policy.fallback if out.fallback[row] else None,
        "request_id": request_id,
    }


def _item_model(item: Mapping[str, Any], prefix: str) -> str | None:
    return string_field(item, "model", prefix=prefix, max_length=MODEL_NAME_MAX)


def _within_limits(item: RawRequest) -> bool:
    """Whether the string fields are within their length limits (else the reference path names the field)."""
    return ((item.model is None or len(item.model) <= MODEL_NAME_MAX)
            and (item.request_id is None or len(item.request_id) <= REQUEST_ID_MAX))


def answer_one(body: bytes, *, registry: ModelRegistry, caller: Caller, metrics: Metrics, request_id: str,
               state: dict[str, Any]) -> dict[str, Any]:
    """The ControlResponse payload (controls as a numpy array) for one ControlRequest body."""
    item = decode_request(body)
    if item is not None and _within_limits(item):
        policy = registry.get(item.model, visible=caller.models)
        state["model"] = policy.name
        caller.require_model(policy.name)
        arrays = stack_raw([item], policy.shapes, policy.defaults)
        if arrays is not None:
            out = predict_arrays(policy, arrays, row_prefix=_no_prefix, metrics=metrics, known_finite=True)
            return _payload(policy, out, 0, item.request_id or request_id)
    return _answer_one_parsed(parse_object(body), registry=registry, caller=caller, metrics=metrics,
                              request_id=request_id, state=state, strict=may_hold_booleans(body))


def _answer_one_parsed(obj: Mapping[str, Any], *, registry: ModelRegistry, caller: Caller, metrics: Metrics,
                       request_id: str, state: dict[str, Any], strict: bool) -> dict[str, Any]:
    """The reference path of :func:`answer_one`; ``strict``: check every element's type (see
    :func:`service.parsing.may_hold_booleans`)."""
    check_fields(obj, allowed=CONTROL_FIELDS)
    policy = registry.get(_item_model(obj, ""), visible=caller.models)
    state["model"] = policy.name
    caller.require_model(policy.name)
    own_id = string_field(obj, "request_id", max_length=REQUEST_ID_MAX) or request_id
    out = predict_items(policy, [obj], prefixes=("",), metrics=metrics, strict=strict)
    return _payload(policy, out, 0, own_id)


def answer_batch(body: bytes, *, registry: ModelRegistry, caller: Caller, metrics: Metrics, request_id: str,
                 max_batch: int, state: dict[str, Any]) -> dict[str, Any]:
    """The BatchControlResponse payload for one BatchControlRequest body, in request order."""
    batch = decode_batch(body)
    if batch is not None and 1 <= len(batch.requests) <= max_batch:
        payload = _answer_batch_raw(batch.requests, registry=registry, caller=caller, metrics=metrics,
                                    request_id=request_id, state=state)
        if payload is not None:
            return payload
    return _answer_batch_parsed(parse_object(body), registry=registry, caller=caller, metrics=metrics,
                                request_id=request_id, max_batch=max_batch, state=state,
                                strict=may_hold_booleans(body))


def _answer_batch_raw(items: Sequence[RawRequest], *, registry: ModelRegistry, caller: Caller, metrics: Metrics,
                      request_id: str, state: dict[str, Any]) -> dict[str, Any] | None:
    """The fast path of :func:`answer_batch`; None, before anything is predicted, if not sure of an item."""
    groups: dict[str, list[int]] = {}
    policies: dict[str, OnnxPolicy] = {}
    by_model: dict[str | None, OnnxPolicy] = {}  # each name looked up and authorised once per call
    ids: list[str] = []
    for i, item in enumerate(items):
        if not _within_limits(item):
            return None
        policy = by_model.get(item.model)
        if policy is None:
            policy = by_model[item.model] = registry.get(item.model, visible=caller.models,
                                                         field=f"requests[{i}].model")
            caller.require_model(policy.name)
            policies[policy.name] = policy
        groups.setdefault(policy.name, []).append(i)
        ids.append(item.request_id or f"{request_id}-{i}")
    state["model"] = ",".join(sorted(groups))
    stacked: list[tuple[OnnxPolicy, list[int], dict[str, np.ndarray | None]]] = []
    for name, rows in groups.items():
        policy = policies[name]
        arrays = stack_raw([items[i] for i in rows], policy.shapes, policy.defaults)
        if arrays is None:
            return None
        stacked.append((policy, rows, arrays))
    responses: list[dict[str, Any] | None] = [None] * len(items)
    for policy, rows, arrays in stacked:
        out = predict_arrays(policy, arrays, row_prefix=_batch_prefix(rows), metrics=metrics, known_finite=True)
        _fill_responses(responses, policy, out, rows, ids)
    return {"responses": responses}


def _fill_responses(responses: list[dict[str, Any] | None], policy: OnnxPolicy, out: PolicyOutputs,
                    rows: Sequence[int], ids: Sequence[str]) -> None:
    """The ControlResponse payloads of one model's rows, at their places in the batch."""
    fallback = [policy.fallback if row_fell_back else None for row_fell_back in out.fallback.tolist()]
    for i, controls, clipped, row_fallback in zip(rows, out.controls, out.clipped.tolist(), fallback, strict=True):
        responses[i] = {"controls": controls, "model": policy.ref, "clipped": clipped, "fallback": row_fallback,
                        "request_id": ids[i]}


def _answer_batch_parsed(obj: Mapping[str, Any], *, registry: ModelRegistry, caller: Caller, metrics: Metrics,
                         request_id: str, max_batch: int, state: dict[str, Any], strict: bool) -> dict[str, Any]:
    """The reference path of :func:`answer_batch`."""
    check_fields(obj, allowed=frozenset({"requests"}))
    items = obj.get("requests")
    if not isinstance(items, list) or not 1 <= len(items) <= max_batch:
        got = f"{len(items)} entries" if isinstance(items, list) else json_type(items)
        raise InvalidInput(f"requests: expected a list of 1 to {max_batch} ControlRequest objects, got {got}")
    groups: dict[str, list[int]] = {}
    policies: dict[str, OnnxPolicy] = {}
    ids: list[str] = []
    for i, item in enumerate(items):
        prefix = f"requests[{i}]."
        if not isinstance(item, dict):
            raise InvalidInput(f"requests[{i}]: expected a ControlRequest object, got {json_type(item)}")
        check_fields(item, allowed=CONTROL_FIELDS, prefix=prefix)
        policy = registry.get(_item_model(item, prefix), visible=caller.models, field=f"{prefix}model")
        caller.require_model(policy.name)
        policies[policy.name] = policy
        groups.setdefault(policy.name, []).append(i)
        ids.append(string_field(item, "request_id", prefix=prefix, max_length=REQUEST_ID_MAX) or f"{request_id}-{i}")
    state["model"] = ",".join(sorted(groups))
    responses: list[dict[str, Any] | None] = [None] * len(items)
    for name, rows in groups.items():
        policy = policies[name]
        out = predict_items(policy, [items[i] for i in rows], prefixes=[f"requests[{i}]." for i in rows],
                            metrics=metrics, strict=strict)
        _fill_responses(responses, policy, out, rows, ids)
    return {"responses": responses}
