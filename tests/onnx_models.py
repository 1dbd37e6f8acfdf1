"""Small ONNX policies of the exported interface, built with ``onnx.helper`` (no torch), for tests and benchmarks.

They follow ``service/model_contract.py`` exactly: the eight named float32 inputs ``(batch, time, dim)`` with a
dynamic batch dimension, the ``controls`` output ``(batch, N, nu)`` and complete ``metadata_props``.

    path = write_policy_onnx(tmp_path / "policy.onnx", ny=3, nu=2, nd=2)
    body = random_request(ny=3, nu=2, nd=2, seed=0)

Kinds (``KINDS``), all deterministic for a given ``seed``:

* ``affine``: ``controls = mid(input bounds) + (mid(output bounds) - mean_t(past_outputs)) @ K + d @ G
  + mean_t(past_inputs) @ Kp + mean_t(past_disturbances) @ Gp``, with ``K`` (ny, nu), ``G`` (nd, nu), ``Kp``
  (nu, nu) and ``Gp`` (nd, nu) drawn from ``N(0, gain^2)`` (:func:`affine_gains`): a proportional law, big enough
  to need clipping, that every input reaches.
* ``nan``: the affine law plus NaN: every output is NaN.
* ``nan_if_negative_past``: the affine law, but NaN in every batch row whose past outputs hold a negative value.
* ``wrong_shape``: the affine law with one control too many: ``(batch, N, nu + 1)``, what a broken export looks like.
* ``slow``: the affine law after ``delay_iterations`` passes of a tiny matrix loop (for in-flight reload tests).
* ``mlp``: a policy of the paper's form and size: the eight inputs flattened and concatenated, scaled, an MLP
  (``hidden`` widths, GELU), then ``input_lower + sigmoid(z) * (input_upper - input_lower)``; weights from
  :func:`mlp_parameters`, so a torch twin can be built for benchmarks.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR, SCHEMA_VERSION, encode_metadata

__all__ = ["KINDS", "affine_gains", "affine_law", "binary_infer_body", "contract_metadata", "mlp_parameters",
           "random_request", "write_policy_onnx"]

KINDS: tuple[str, ...] = ("affine", "nan", "nan_if_negative_past", "wrong_shape", "slow", "mlp")
OPSET = 17


def contract_metadata(
    *,
    ny: int,
    nu: int,
    nd: int,
    past_window: int = 32,
    horizon: int = 32,
    input_min: Sequence[float] | None = None,
    input_max: Sequence[float] | None = None,
    past_input_default: Sequence[float] | None = None,
    model_version: str = "test-1",
) -> dict[str, Any]:
    """Complete contract values for a model of these dimensions (inputs limited to [0, 1] unless given; the past
    input default is 0.3 of the way from the lower to the upper limit unless given)."""
    lo = list(input_min) if input_min is not None else [0.0] * nu
    hi = list(input_max) if input_max is not None else [1.0] * nu
    return {
        "dpc_schema_version": SCHEMA_VERSION,
        "model_version": model_version,
        "ssm_sha256": "0" * 64,
        "past_window": past_window,
        "horizon": horizon,
        "ny": ny,
        "nu": nu,
        "nd": nd,
        "sampling_time_s": 900.0,
        "output_names": [f"zone_{i}" for i in range(ny)],
        "output_units": ["degC"] * ny,
        "input_names": [f"input_{i}" for i in range(nu)],
        "input_units": ["1"] * nu,
        "input_min": lo,
        "input_max": hi,
        "past_input_default": (list(past_input_default) if past_input_default is not None
                               else [a + 0.3 * (b - a) for a, b in zip(lo, hi, strict=True)]),
        "disturbance_names": [f"disturbance_{i}" for i in range(nd)],
        "disturbance_units": ["1"] * nd,
        "training_settings": {"builder": "tests/onnx_models.py"},
    }


def affine_gains(ny: int, nu_out: int, nd: int, nu: int, *, gain: float,
                 seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The float32 gains (K (ny, nu_out), G (nd, nu_out), Kp (nu, nu_out), Gp (nd, nu_out)) of the affine law."""
    rng = np.random.default_rng(seed)
    k = (gain * rng.standard_normal((ny, nu_out))).astype(np.float32)
    g = (gain * rng.standard_normal((nd, nu_out))).astype(np.float32)
    kp = (gain * rng.standard_normal((nu, nu_out))).astype(np.float32)
    gp = (gain * rng.standard_normal((nd, nu_out))).astype(np.float32)
    return k, g, kp, gp


def affine_law(inputs: Mapping[str, np.ndarray], *, gain: float, seed: int) -> np.ndarray:
    """What the ``affine`` kind computes, in float64, for (B, time, dim) ``inputs`` of every name of
    ``INPUT_TENSORS`` (before the service's clip): (B, N, nu)."""
    x = {name: np.asarray(inputs[name], dtype=np.float64) for name in INPUT_TENSORS}
    ny, nu, nd = x["past_outputs"].shape[2], x["past_inputs"].shape[2], x["past_disturbances"].shape[2]
    k, g, kp, gp = (m.astype(np.float64) for m in affine_gains(ny, nu, nd, nu, gain=gain, seed=seed))
    mid_u = 0.5 * (x["input_lower"] + x["input_upper"])
    err = 0.5 * (x["output_lower"] + x["output_upper"]) - x["past_outputs"].mean(axis=1, keepdims=True)
    past = x["past_inputs"].mean(axis=1, keepdims=True) @ kp + x["past_disturbances"].mean(axis=1, keepdims=True) @ gp
    return mid_u + err @ k + x["disturbance_forecast"] @ g + past


def _affine_nodes(ny: int, nu_out: int, nd: int, nu: int, *, gain: float,
                  seed: int) -> tuple[list[Any], list[Any], str]:
    """Nodes and initializers of the affine law; returns (nodes, initializers, name of the result)."""
    k, g, kp, gp = affine_gains(ny, nu_out, nd, nu, gain=gain, seed=seed)
    inits = [
        numpy_helper.from_array(k, "K"),
        numpy_helper.from_array(g, "G"),
        numpy_helper.from_array(kp, "Kp"),
        numpy_helper.from_array(gp, "Gp"),
        numpy_helper.from_array(np.array(0.5, dtype=np.float32), "half"),
    ]
    nodes = [
        helper.make_node("ReduceMean", ["past_outputs"], ["mean_y"], axes=[1], keepdims=1),
        helper.make_node("Add", ["output_lower", "output_upper"], ["sum_y"]),
        helper.make_node("Mul", ["sum_y", "half"], ["mid_y"]),
        helper.make_node("Sub", ["mid_y", "mean_y"], ["err"]),
        helper.make_node("MatMul", ["err", "K"], ["feedback"]),
        helper.make_node("MatMul", ["disturbance_forecast", "G"], ["feedforward"]),
        helper.make_node("ReduceMean", ["past_inputs"], ["mean_u_past"], axes=[1], keepdims=1),
        helper.make_node("MatMul", ["mean_u_past", "Kp"], ["from_past_inputs"]),
        helper.make_node("ReduceMean", ["past_disturbances"], ["mean_d_past"], axes=[1], keepdims=1),
        helper.make_node("MatMul", ["mean_d_past", "Gp"], ["from_past_disturbances"]),
        helper.make_node("Add", ["feedback", "feedforward"], ["law_now"]),
        helper.make_node("Add", ["from_past_inputs", "from_past_disturbances"], ["law_past"]),
        helper.make_node("Add", ["law_now", "law_past"], ["law"]),
    ]
    return nodes, inits, "law"


def mlp_parameters(n_features: int, hidden: Sequence[int], n_out: int, *,
                   seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Seeded (weight (in, out), bias (out,)) float32 pairs of an MLP, He-scaled, last layer scaled by 0.1."""
    rng = np.random.default_rng(seed)
    widths = (n_features, *hidden, n_out)
    layers = []
    for k, (w_in, w_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        scale = np.sqrt(2.0 / w_in) * (0.1 if k == len(widths) - 2 else 1.0)
        layers.append(((scale * rng.standard_normal((w_in, w_out))).astype(np.float32),
                       (0.01 * rng.standard_normal(w_out)).astype(np.float32)))
    return layers


def _mlp_nodes(dims: Mapping[str, tuple[int, int]], *, nu: int, horizon: int, hidden: Sequence[int],
               seed: int) -> tuple[list[Any], list[Any]]:
    """Nodes and initializers of the ``mlp`` kind, ending in the ``controls`` output."""
    n_features = sum(t * d for t, d in dims.values())
    inits = [numpy_helper.from_array(np.array([0, -1], dtype=np.int64), "flat_shape"),
             numpy_helper.from_array(np.array([0, horizon, nu], dtype=np.int64), "out_shape"),
             numpy_helper.from_array(np.array(21.0, dtype=np.float32), "center"),
             numpy_helper.from_array(np.array(0.2, dtype=np.float32), "inv_scale"),
             numpy_helper.from_array(np.array(0.5, dtype=np.float32), "half"),
             numpy_helper.from_array(np.array(1.0, dtype=np.float32), "one"),
             numpy_helper.from_array(np.array(1.0 / np.sqrt(2.0), dtype=np.float32), "inv_sqrt2")]
    nodes = [helper.make_node("Reshape", [name, "flat_shape"], [f"{name}_flat"]) for name in INPUT_TENSORS]
    nodes += [helper.make_node("Concat", [f"{name}_flat" for name in INPUT_TENSORS], ["features_raw"], axis=1),
              helper.make_node("Sub", ["features_raw", "center"], ["features_centered"]),
              helper.make_node("Mul", ["features_centered", "inv_scale"], ["h0"])]
    layers = mlp_parameters(n_features, hidden, horizon * nu, seed=seed)
    for k, (weight, bias) in enumerate(layers):
        inits += [numpy_helper.from_array(weight, f"W{k}"), numpy_helper.from_array(bias, f"b{k}")]
        nodes.append(helper.make_node("Gemm", [f"h{k}", f"W{k}", f"b{k}"], [f"z{k}"]))
        if k < len(layers) - 1:  # GELU(z) = 0.5 z (1 + erf(z / sqrt 2))
            nodes += [helper.make_node("Mul", [f"z{k}", "inv_sqrt2"], [f"s{k}"]),
                      helper.make_node("Erf", [f"s{k}"], [f"e{k}"]),
                      helper.make_node("Add", [f"e{k}", "one"], [f"p{k}"]),
                      helper.make_node("Mul", [f"z{k}", f"p{k}"], [f"q{k}"]),
                      helper.make_node("Mul", [f"q{k}", "half"], [f"h{k + 1}"])]
    last = f"z{len(layers) - 1}"
    nodes += [helper.make_node("Reshape", [last, "out_shape"], ["z_traj"]),
              helper.make_node("Sigmoid", ["z_traj"], ["share"]),
              helper.make_node("Sub", ["input_upper", "input_lower"], ["span"]),
              helper.make_node("Mul", ["share", "span"], ["offset"]),
              helper.make_node("Add", ["input_lower", "offset"], [OUTPUT_TENSOR])]
    return nodes, inits


def write_policy_onnx(
    path: Path,
    *,
    ny: int,
    nu: int,
    nd: int,
    past_window: int = 32,
    horizon: int = 32,
    kind: str = "affine",
    gain: float = 1.0,
    seed: int = 0,
    input_min: Sequence[float] | None = None,
    input_max: Sequence[float] | None = None,
    past_input_default: Sequence[float] | None = None,
    model_version: str = "test-1",
    metadata_overrides: Mapping[str, str | None] | None = None,
    delay_iterations: int = 2000,
    hidden: Sequence[int] = (100, 100, 100, 100),
) -> Path:
    """Write a policy of the exported interface to ``path`` and return it.

    ``metadata_overrides`` replaces encoded ``metadata_props`` values (a value of None removes the key), to build
    models with broken metadata. Raises ValueError naming ``kind`` and the valid kinds.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    for name, value in (("ny", ny), ("nu", nu), ("nd", nd), ("past_window", past_window), ("horizon", horizon)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    nu_out = nu + 1 if kind == "wrong_shape" else nu
    dims = {"past_outputs": (past_window, ny), "past_inputs": (past_window, nu), "past_disturbances": (past_window, nd),
            "output_lower": (horizon, ny), "output_upper": (horizon, ny), "input_lower": (horizon, nu),
            "input_upper": (horizon, nu), "disturbance_forecast": (horizon, nd)}
    nodes, inits, law = _affine_nodes(ny, nu_out, nd, nu, gain=gain, seed=seed)
    if kind == "mlp":
        nodes, inits = _mlp_nodes(dims, nu=nu, horizon=horizon, hidden=hidden, seed=seed)
    elif kind == "wrong_shape":
        nodes.append(helper.make_node("Identity", [law], [OUTPUT_TENSOR]))
    else:
        nodes += [
            helper.make_node("Add", ["input_lower", "input_upper"], ["sum_u"]),
            helper.make_node("Mul", ["sum_u", "half"], ["mid_u"]),
            helper.make_node("Add", ["mid_u", law], ["affine"]),
        ]
        last = "affine"
        if kind == "nan":
            inits.append(numpy_helper.from_array(np.array(np.nan, dtype=np.float32), "nan"))
            nodes.append(helper.make_node("Add", [last, "nan"], ["with_nan"]))
            last = "with_nan"
        elif kind == "nan_if_negative_past":
            inits.append(numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero"))
            nodes += [
                helper.make_node("ReduceMin", ["past_outputs"], ["min_y"], axes=[1, 2], keepdims=1),
                helper.make_node("Sqrt", ["min_y"], ["root"]),  # NaN where min_y < 0
                helper.make_node("Mul", ["root", "zero"], ["poison"]),  # 0 or NaN, shape (B, 1, 1)
                helper.make_node("Add", [last, "poison"], ["poisoned"]),
            ]
            last = "poisoned"
        elif kind == "slow":
            eye = np.eye(64, dtype=np.float32) * np.float32(0.5)
            inits += [numpy_helper.from_array(eye, "eye"),
                      numpy_helper.from_array(np.ones((64, 64), dtype=np.float32), "start"),
                      numpy_helper.from_array(np.array(delay_iterations, dtype=np.int64), "trip"),
                      numpy_helper.from_array(np.array(True), "cond")]
            body = helper.make_graph(
                [helper.make_node("Identity", ["cond_in"], ["cond_out"]),
                 helper.make_node("MatMul", ["acc_in", "eye"], ["acc_out"])],
                "delay",
                [helper.make_tensor_value_info("i", TensorProto.INT64, []),
                 helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
                 helper.make_tensor_value_info("acc_in", TensorProto.FLOAT, [64, 64])],
                [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
                 helper.make_tensor_value_info("acc_out", TensorProto.FLOAT, [64, 64])],
            )
            nodes += [
                helper.make_node("Loop", ["trip", "cond", "start"], ["delayed"], body=body),
                helper.make_node("ReduceSum", ["delayed"], ["delay_sum"], keepdims=0),
                helper.make_node("Mul", ["delay_sum", "zero_f"], ["delay_zero"]),
                helper.make_node("Add", [last, "delay_zero"], ["delayed_law"]),
            ]
            inits.append(numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero_f"))
            last = "delayed_law"
        nodes.append(helper.make_node("Identity", [last], [OUTPUT_TENSOR]))

    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", *dims[name]]) for name in INPUT_TENSORS]
    outputs = [helper.make_tensor_value_info(OUTPUT_TENSOR, TensorProto.FLOAT, ["batch", horizon, nu_out])]
    graph = helper.make_graph(nodes, f"test_policy_{kind}", inputs, outputs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="tests")
    model.ir_version = 9
    props = encode_metadata(contract_metadata(ny=ny, nu=nu, nd=nd, past_window=past_window, horizon=horizon,
                                              input_min=input_min, input_max=input_max,
                                              past_input_default=past_input_default, model_version=model_version))
    for key, value in (metadata_overrides or {}).items():
        if value is None:
            props.pop(key, None)
        else:
            props[key] = value
    helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def random_request(
    *,
    ny: int,
    nu: int,
    nd: int,
    past_window: int = 32,
    horizon: int = 32,
    seed: int = 0,
    model: str | None = None,
    with_input_bounds: bool = True,
    with_past: bool = True,
    input_min: Sequence[float] | None = None,
    input_max: Sequence[float] | None = None,
) -> dict[str, Any]:
    """A valid ``POST /v1/control`` body as plain lists: temperatures near 21 degC, band [20, 23] degC.

    Input bounds default to a random sub-interval of ``[input_min, input_max]`` (default [0, 1]) per step;
    ``with_past``: past inputs uniform within ``[input_min, input_max]`` and past disturbances, else both left out.
    """
    rng = np.random.default_rng(seed)
    lo_phys = np.asarray(input_min if input_min is not None else [0.0] * nu, dtype=np.float64)
    hi_phys = np.asarray(input_max if input_max is not None else [1.0] * nu, dtype=np.float64)
    span = hi_phys - lo_phys
    a, b = rng.uniform(0.0, 0.3, (horizon, nu)), rng.uniform(0.7, 1.0, (horizon, nu))
    body: dict[str, Any] = {
        "past_outputs": (21.0 + rng.standard_normal((past_window, ny))).round(3).tolist(),
        "output_lower": np.full((horizon, ny), 20.0).tolist(),
        "output_upper": np.full((horizon, ny), 23.0).tolist(),
        "disturbance_forecast": rng.standard_normal((horizon, nd)).round(3).tolist(),
    }
    if with_input_bounds:
        body["input_lower"] = (lo_phys + a * span).round(4).tolist()
        body["input_upper"] = (lo_phys + b * span).round(4).tolist()
    if with_past:  # drawn last, so that the other fields are those of a body without them
        body["past_inputs"] = (lo_phys + rng.uniform(0.0, 1.0, (past_window, nu)) * span).round(4).tolist()
        body["past_disturbances"] = rng.standard_normal((past_window, nd)).round(3).tolist()
    if model is not None:
        body["model"] = model
    return body


def binary_infer_body(bodies: Sequence[Mapping[str, Any]], *,
                      binary_output: bool = True) -> tuple[bytes, dict[str, str]]:
    """``POST /v2/models/{name}/infer`` content and headers in the binary tensor data extension for a batch of
    control bodies (as from :func:`random_request`): the JSON header, then the raw little-endian float32 tensors."""
    import orjson

    inputs, blobs = [], []
    for name in INPUT_TENSORS:
        if name not in bodies[0]:
            continue
        array = np.asarray([b[name] for b in bodies], dtype="<f4")
        blobs.append(array.tobytes())
        inputs.append({"name": name, "datatype": "FP32", "shape": list(array.shape),
                       "parameters": {"binary_data_size": len(blobs[-1])}})
    head = orjson.dumps({"inputs": inputs, "outputs": [{"name": OUTPUT_TENSOR,
                                                        "parameters": {"binary_data": binary_output}}]})
    return head + b"".join(blobs), {"Inference-Header-Content-Length": str(len(head)),
                                    "Content-Type": "application/octet-stream"}
