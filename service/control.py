"""From parsed control requests to the response payloads: parse the arrays, predict, shape the answer.

Shared by ``POST /v1/control`` (one request) and ``POST /v1/control/batch`` (many, one onnxruntime call per
model). The routes stay thin; this module knows the ControlRequest fields and the ControlResponse fields.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

from service.auth import Caller
from service.errors import InvalidInput
from service.metrics import Metrics
from service.model_contract import INPUT_TENSORS
from service.parsing import CONTROL_FIELDS, check_fields, stack_field, string_field
from service.policy import OnnxPolicy, PolicyOutputs
from service.registry import ModelRegistry

__all__ = ["answer_batch", "answer_one", "predict_items"]

logger = logging.getLogger("service.control")


def predict_items(policy: OnnxPolicy, items: Sequence[Mapping[str, Any]], *, prefixes: Sequence[str],
                  metrics: Metrics, strict: bool) -> PolicyOutputs:
    """Stack the items' arrays (checked against ``policy.shapes``; element by element if ``strict``) and run one
    batched prediction."""
    arrays = {field: stack_field(items, field, policy.shapes[field], prefixes=prefixes, strict=strict,
                                 default=policy.default_bounds.get(field)) for field in INPUT_TENSORS}
    start = time.perf_counter()
    out = policy.predict(arrays, row_prefix=lambda row: prefixes[row])
    fallbacks = int(out.fallback.sum())
    metrics.observe_inference(model=policy.name, seconds=time.perf_counter() - start, trajectories=len(items),
                              clipped=int(out.clipped.sum()), fallbacks=fallbacks)
    if fallbacks:
        logger.warning("network output not finite: answered with the fallback",
                       extra={"model": policy.name, "fallback": policy.fallback, "trajectories": fallbacks})
    return out


def _payload(policy: OnnxPolicy, out: PolicyOutputs, row: int, request_id: str) -> dict[str, Any]:
    return {
        "controls": out.controls[row],
        "model": policy.ref,
        "clipped": int(out.clipped[row]),
        "fallback": policy.fallback if out.fallback[row] else None,
        "request_id": request_id,
    }


def _item_model(item: Mapping[str, Any], prefix: str) -> str | None:
    return string_field(item, "model", prefix=prefix, max_length=256)


def answer_one(obj: Mapping[str, Any], *, registry: ModelRegistry, caller: Caller, metrics: Metrics,
               request_id: str, state: dict[str, Any], strict: bool) -> dict[str, Any]:
    """The ControlResponse payload (controls as a numpy array) for one ControlRequest object; ``strict``: check
    every element's type (see :func:`service.parsing.may_hold_booleans`)."""
    check_fields(obj, allowed=CONTROL_FIELDS)
    policy = registry.get(_item_model(obj, ""), visible=caller.models)
    state["model"] = policy.name
    caller.require_model(policy.name)
    own_id = string_field(obj, "request_id") or request_id
    out = predict_items(policy, [obj], prefixes=("",), metrics=metrics, strict=strict)
    return _payload(policy, out, 0, own_id)


def answer_batch(obj: Mapping[str, Any], *, registry: ModelRegistry, caller: Caller, metrics: Metrics,
                 request_id: str, max_batch: int, state: dict[str, Any], strict: bool) -> dict[str, Any]:
    """The BatchControlResponse payload for one BatchControlRequest object, in request order."""
    check_fields(obj, allowed=frozenset({"requests"}))
    items = obj.get("requests")
    if not isinstance(items, list) or not 1 <= len(items) <= max_batch:
        got = f"{len(items)} entries" if isinstance(items, list) else type(items).__name__
        raise InvalidInput(f"requests: expected a list of 1 to {max_batch} ControlRequest objects, got {got}")
    groups: dict[str, list[int]] = {}
    policies: dict[str, OnnxPolicy] = {}
    ids: list[str] = []
    for i, item in enumerate(items):
        prefix = f"requests[{i}]."
        if not isinstance(item, dict):
            raise InvalidInput(f"requests[{i}]: expected a ControlRequest object, got {type(item).__name__}")
        check_fields(item, allowed=CONTROL_FIELDS, prefix=prefix)
        policy = registry.get(_item_model(item, prefix), visible=caller.models)
        caller.require_model(policy.name)
        policies[policy.name] = policy
        groups.setdefault(policy.name, []).append(i)
        ids.append(string_field(item, "request_id", prefix=prefix) or f"{request_id}-{i}")
    state["model"] = ",".join(sorted(groups))
    responses: list[dict[str, Any] | None] = [None] * len(items)
    for name, rows in groups.items():
        policy = policies[name]
        out = predict_items(policy, [items[i] for i in rows], prefixes=[f"requests[{i}]." for i in rows],
                            metrics=metrics, strict=strict)
        for k, i in enumerate(rows):
            responses[i] = _payload(policy, out, k, ids[i])
    return {"responses": responses}
