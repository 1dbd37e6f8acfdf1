"""The ONNX policy contract, defined once: tensor names, shapes and ``metadata_props`` keys.

``training.export`` writes it, ``service`` reads it. Standard library only, so that both sides can import it.

Graph inputs (float32, batch dimension dynamic, physical units, shapes ``(batch, time, dim)``):

=====================  ==============  =================================================
name                   shape           meaning
=====================  ==============  =================================================
past_outputs           (B, P, ny)      measured zone temperatures, degC, oldest first, last row = now
past_inputs            (B, P, nu)      inputs applied over the past P steps, input units, oldest first
past_disturbances      (B, P, nd)      measured disturbances over the same P steps, their units
output_lower           (B, N, ny)      lower comfort bound for the next N steps, degC
output_upper           (B, N, ny)      upper comfort bound for the next N steps, degC
input_lower            (B, N, nu)      lower input bound for the next N steps (input units)
input_upper            (B, N, nu)      upper input bound for the next N steps (input units)
disturbance_forecast   (B, N, nd)      forecast of the measured disturbances (their units)
previous_controls      (B, N, nu)      a start trajectory for this call's N steps, input units; NaN: none
=====================  ==============  =================================================

The past rows are aligned step by step: ``past_inputs`` row i is the input that acted from the time of
``past_outputs`` row i-1 up to the time of ``past_outputs`` row i, so its last row is the input applied over the
last step, which led to the current measurement (``past_outputs`` row P-1); ``past_disturbances`` row i is the
measured disturbance over the step of ``past_inputs`` row i. The graph's state observer runs the identified model
over them. A request may leave both out: the service then fills ``past_inputs`` with the metadata's
``past_input_default`` on every row and ``past_disturbances`` with row 0 of ``disturbance_forecast`` on every row.

``previous_controls`` is a second start of the graph's refinement beside the policy's trajectory; the graph answers
the refinement from it where that ends with a loss no higher (a sample with a NaN anywhere in it has none). The
service feeds it the request's ``previous_controls`` (the answer to the caller's previous call) advanced one step:
row k is the answer's row k + 1, the last row repeated. A request without one is answered by
``cold_start_passes`` runs of the graph: the first without a start, each further one started from the last run's
``controls``. A graph without a refinement does not use the input.

``metadata_props`` (all required): ``dpc_schema_version`` (:data:`SCHEMA_VERSION`; a model of another version is
refused), ``model_version``, ``ssm_sha256``, the dimensions ``past_window`` (P), ``horizon`` (N), ``ny``, ``nu``,
``nd``, ``sampling_time_s``, the names and units of outputs, inputs and disturbances, the physical input limits
``input_min``/``input_max`` and ``past_input_default`` (nu numbers, input units: what the service fills in for a
request without ``past_inputs``; the exporter writes the mean applied input of the identification data),
``cold_start_passes`` (>= 1: runs of the graph for a request without ``previous_controls``) and
``training_settings`` (a JSON object).

Graph output: ``controls`` (B, N, nu), physical input units, row 0 = the action to apply now. The graph does
not clip: the service clips into the request's input bounds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

__all__ = [
    "INPUT_TENSORS",
    "LIST_KEYS",
    "METADATA_KEYS",
    "OUTPUT_TENSOR",
    "SCHEMA_VERSION",
    "MetadataError",
    "decode_metadata",
    "encode_metadata",
]

SCHEMA_VERSION = "3"

INPUT_TENSORS: tuple[str, ...] = (
    "past_outputs",
    "past_inputs",
    "past_disturbances",
    "output_lower",
    "output_upper",
    "input_lower",
    "input_upper",
    "disturbance_forecast",
    "previous_controls",
)
OUTPUT_TENSOR = "controls"

INT_KEYS: tuple[str, ...] = ("past_window", "horizon", "ny", "nu", "nd", "cold_start_passes")
FLOAT_KEYS: tuple[str, ...] = ("sampling_time_s",)
STRING_KEYS: tuple[str, ...] = ("dpc_schema_version", "model_version", "ssm_sha256")
LIST_KEYS: tuple[str, ...] = (
    "output_names",
    "output_units",
    "input_names",
    "input_units",
    "input_min",
    "input_max",
    "past_input_default",
    "disturbance_names",
    "disturbance_units",
)
JSON_OBJECT_KEYS: tuple[str, ...] = ("training_settings",)
METADATA_KEYS: tuple[str, ...] = STRING_KEYS + INT_KEYS + FLOAT_KEYS + LIST_KEYS + JSON_OBJECT_KEYS

_LIST_LENGTH = {
    "output_names": "ny",
    "output_units": "ny",
    "input_names": "nu",
    "input_units": "nu",
    "input_min": "nu",
    "input_max": "nu",
    "past_input_default": "nu",
    "disturbance_names": "nd",
    "disturbance_units": "nd",
}


_NUMBER_LISTS = ("input_min", "input_max", "past_input_default")
"""List keys that hold numbers (the others hold strings)."""


class MetadataError(ValueError):
    """The ONNX metadata is missing a key or holds a value of the wrong form; the message names the key."""


def encode_metadata(values: Mapping[str, Any]) -> dict[str, str]:
    """Encode contract values as the ``metadata_props`` string map (lists and objects as JSON).

    Raises :class:`MetadataError` naming the first missing or inconsistent key.
    """
    encoded = {key: (json.dumps(values[key]) if key in LIST_KEYS + JSON_OBJECT_KEYS else str(values[key]))
               for key in METADATA_KEYS if key in values}
    decode_metadata(encoded)  # validates completeness and consistency
    return encoded


def decode_metadata(props: Mapping[str, str]) -> dict[str, Any]:
    """Decode and validate a ``metadata_props`` string map into typed values.

    Returns a dict with ints for ``INT_KEYS``, a float for ``sampling_time_s``, lists for ``LIST_KEYS`` and a
    dict for ``training_settings``. Raises :class:`MetadataError` naming the key and what was expected.
    """
    version = props.get("dpc_schema_version")
    if version is not None and version != SCHEMA_VERSION:  # first: an older model also lacks the newer keys
        raise MetadataError(f"metadata 'dpc_schema_version' is {version!r}, expected {SCHEMA_VERSION!r} (graph "
                            f"inputs {list(INPUT_TENSORS)}); export the policy again with this version")
    missing = [key for key in METADATA_KEYS if key not in props]
    if missing:
        raise MetadataError(f"ONNX metadata is missing keys {missing}; expected all of {list(METADATA_KEYS)}")
    out: dict[str, Any] = {key: props[key] for key in STRING_KEYS}
    for key in INT_KEYS:
        try:
            out[key] = int(props[key])
        except ValueError:
            raise MetadataError(f"metadata {key!r} must be an integer, got {props[key]!r}") from None
        if out[key] < 1:
            raise MetadataError(f"metadata {key!r} must be >= 1, got {out[key]}")
    for key in FLOAT_KEYS:
        try:
            out[key] = float(props[key])
        except ValueError:
            raise MetadataError(f"metadata {key!r} must be a number, got {props[key]!r}") from None
        if not (math.isfinite(out[key]) and out[key] > 0):
            raise MetadataError(f"metadata {key!r} must be a finite number > 0, got {props[key]!r}")
    for key in LIST_KEYS + JSON_OBJECT_KEYS:
        try:
            out[key] = json.loads(props[key])
        except json.JSONDecodeError:
            raise MetadataError(f"metadata {key!r} must be JSON, got {props[key][:80]!r}") from None
    for key, dim in _LIST_LENGTH.items():
        value = out[key]
        if not isinstance(value, list) or len(value) != out[dim]:
            raise MetadataError(f"metadata {key!r} must be a list of {dim}={out[dim]} entries, got {value!r}")
    for key in _LIST_LENGTH:
        if key not in _NUMBER_LISTS and not all(isinstance(v, str) for v in out[key]):
            raise MetadataError(f"metadata {key!r} must be a list of strings, got {out[key]!r}")
    if not isinstance(out["training_settings"], dict):
        raise MetadataError("metadata 'training_settings' must be a JSON object")
    for lo, hi, name in zip(out["input_min"], out["input_max"], out["input_names"], strict=True):
        if not (_is_number(lo) and _is_number(hi) and math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise MetadataError(f"metadata input limits for {name!r} must be finite numbers with min <= max, "
                                f"got {lo}, {hi}")
    for value, name in zip(out["past_input_default"], out["input_names"], strict=True):
        if not (_is_number(value) and math.isfinite(value)):
            raise MetadataError(f"metadata 'past_input_default' for {name!r} must be a finite number, got {value!r}")
    return out


def _is_number(value: Any) -> bool:
    """A JSON number (not a boolean, which Python counts as an int)."""
    return isinstance(value, int | float) and not isinstance(value, bool)
