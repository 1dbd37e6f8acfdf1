"""In-process cost of the service's control routes, measured side by side in one run (prints medians).

    .venv/bin/python benchmarks/bench_service_inprocess.py            # paper-size policy: 6 zones, P = N = 32
    .venv/bin/python benchmarks/bench_service_inprocess.py --ny 2 --nu 3 --nd 1

The policy (``--policy``) is either ``exported`` (default): the served law of ``training.export`` (the state
observer of an untrained ``NeuralSSM`` over the past window, then ``training.policy.DPCPolicy``, 4 x 100 GELU,
the paper's form and size, random weights) written by ``training.export.export_policy``, served against that same
torch module in eager mode; or ``synthetic``: the ``mlp`` kind of tests/fixtures/onnx_models.py against a torch twin
with the same weights (no training package needed). Each figure is the median over ``--repeats`` calls of the whole
ASGI app (routing, middleware, JSON access log to /dev/null, metrics), called directly without a socket:

* ``route``: POST /v1/control (msgspec decoding, one float64 array per field, numpy checks, onnxruntime, clip,
  orjson);
* ``replayed``: the same route with onnxruntime's answer replayed instead of computed: route - replayed is what
  the onnxruntime call costs inside the running app (more than in a tight loop: its 650 kB of weights and its
  code are evicted between requests);
* ``fastapi-default``: the same work behind FastAPI's default path (pydantic body, ``response_model``);
* ``torch-eager-route``: the route with the torch twin in place of onnxruntime;
* ``constant``: a route that reads the same body and answers a constant, routed at the control route's cost
  (benchmarks/constant_route.py): the framework's own cost; route - constant is the route's own work (decode,
  validate, infer, clip, encode);
* ``batch64``: POST /v1/control/batch with 64 requests, as trajectories per second (floor: 10,000/s);
* ``v2-binary64``: the same 64 through POST /v2/models/policy/infer with the binary tensor data extension;
* the parts on their own: the body's msgspec Struct, its numeric fields to arrays at the model's shapes, the same
  body through pydantic's ``model_validate_json`` (for comparison), onnxruntime call, torch call, response
  encoding.

``--baseline DIR`` runs, after each round, one round of a second work tree's copy of this script (its own
``service``) and prints the route, constant, batch and binary figures of both trees side by side, with the
ratios:

    git worktree add --detach /tmp/base <commit>
    .venv/bin/python benchmarks/bench_service_inprocess.py --baseline /tmp/base

This script imports torch (for the comparison); the service never does.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import orjson
from fastapi import APIRouter, Request

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.constant_route import add_constant_route, include_before_v1  # noqa: E402
from service.control import ControlBody, predict_arrays, stack_fields  # noqa: E402
from service.main import create_app  # noqa: E402
from service.model_contract import INPUT_TENSORS  # noqa: E402
from service.policy import OnnxPolicy  # noqa: E402
from service.schemas import ControlRequest, ControlResponse  # noqa: E402
from service.settings import Settings  # noqa: E402
from tests.fixtures.onnx_models import binary_infer_body, mlp_parameters, random_request, write_policy_onnx  # noqa: E402

CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.thread_time, "wall": time.perf_counter}
"""cpu: this thread's CPU time (robust to other processes taking the cores; onnxruntime and torch run in this
thread with 1 intra-op thread); wall: elapsed time."""
CLOCK: list[Callable[[], float]] = [time.thread_time]
FLOOR_BATCH_PER_S = 10_000.0
"""Trajectories per second the batch route must answer in-process (issue 24)."""


def _scope(path: str, body: bytes, headers: dict[str, str]) -> dict[str, Any]:
    extra = [(k.lower().encode(), v.encode()) for k, v in headers.items()]
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
            "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                        *extra],
            "client": ("127.0.0.1", 50000), "server": ("127.0.0.1", 8000), "state": {}}


async def call_asgi(app: Any, path: str, body: bytes, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    """One POST through the whole ASGI app; returns (status, body)."""
    messages = [{"type": "http.request", "body": body, "more_body": False}]
    status, chunks = [0], []

    async def receive() -> dict[str, Any]:
        return messages.pop() if messages else {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        if message["type"] == "http.response.start":
            status[0] = message["status"]
        elif message["type"] == "http.response.body":
            chunks.append(message.get("body", b""))

    await app(_scope(path, body, headers or {}), receive, send)
    return status[0], b"".join(chunks)


async def time_route(app: Any, path: str, body: bytes, repeats: int,
                     headers: dict[str, str] | None = None) -> list[float]:
    """Seconds per call, ``repeats`` calls after a warm-up; raises if a call does not answer 200."""
    for _ in range(20):
        status, answer = await call_asgi(app, path, body, headers)
        if status != 200:
            raise RuntimeError(f"{path} answered {status}: {answer[:300]!r}")
    times = []
    for _ in range(repeats):
        start = CLOCK[0]()
        await call_asgi(app, path, body, headers)
        times.append(CLOCK[0]() - start)
    return times


def time_call(fn: Callable[[], object], repeats: int) -> list[float]:
    """Seconds per call of ``fn``."""
    for _ in range(20):
        fn()
    times = []
    for _ in range(repeats):
        start = CLOCK[0]()
        fn()
        times.append(CLOCK[0]() - start)
    return times


def exported_policy(path: Path, dims: dict[str, int], hidden: tuple[int, ...], seed: int) -> Any:
    """The served law of an untrained ``NeuralSSM`` (default ``SysidConfig`` but the window P) and a ``DPCPolicy``
    with random weights, exported to ``path`` by ``training.export``; returns it as the torch module
    (``training.export.ServedLaw``) that takes the contract's nine tensors positionally (imports torch and
    training)."""
    import torch

    from tests.fixtures.onnx_models import contract_metadata
    from training.config import SysidConfig
    from training.export import ServedLaw, export_policy
    from training.observer import StateObserver
    from training.policy import DPCPolicy, FeatureScaling
    from training.ssm import NeuralSSM

    torch.manual_seed(seed)
    ny, nu, nd = dims["ny"], dims["nu"], dims["nd"]
    model = NeuralSSM(ny=ny, nu=nu, nd=nd, config=SysidConfig(past_window=dims["past_window"]))
    model.set_normalization(y_mean=np.full(ny, 21.0), y_scale=np.full(ny, 1.5), u_mean=np.zeros(nu),
                            u_scale=np.ones(nu), d_mean=np.zeros(nd), d_scale=np.ones(nd))
    observer = StateObserver(model)
    with torch.no_grad():
        output_map = (model.output_matrix() * model.y_scale[:, None]).double().numpy()
        output_bias = (model.output_map.bias * model.y_scale + model.y_mean).double().numpy()
    scaling = FeatureScaling(output_center=np.full(ny, 21.0), output_scale=np.full(ny, 1.5),
                             disturbance_center=np.zeros(nd), disturbance_scale=np.ones(nd),
                             input_min=np.zeros(nu), input_max=np.ones(nu), state_center=np.zeros(observer.nx),
                             state_scale=np.ones(observer.nx), output_map=output_map, output_bias=output_bias)
    module = DPCPolicy(state_size=observer.nx, horizon=dims["horizon"], ny=ny, nu=nu, nd=nd, scaling=scaling,
                       hidden=hidden).eval()
    export_policy(module, path, observer=observer,
                  metadata=contract_metadata(**dims, input_min=[0.0] * nu, input_max=[1.0] * nu))
    return ServedLaw(observer, module).eval()


def torch_twin(policy: OnnxPolicy, hidden: tuple[int, ...], seed: int) -> Any:
    """The ``mlp`` policy in torch eager, same weights (imports torch)."""
    import torch

    n_features = sum(t * d for name, (t, d) in policy.shapes.items() if name != "previous_controls")  # as the graph
    layers = mlp_parameters(n_features, hidden, policy.horizon * policy.nu, seed=seed)
    modules: list[torch.nn.Module] = []
    for k, (weight, bias) in enumerate(layers):
        linear = torch.nn.Linear(*weight.shape)
        with torch.no_grad():
            linear.weight.copy_(torch.from_numpy(weight.T.copy()))
            linear.bias.copy_(torch.from_numpy(bias))
        modules.append(linear)
        if k < len(layers) - 1:
            modules.append(torch.nn.GELU())
    network = torch.nn.Sequential(*modules).eval()
    horizon, nu = policy.horizon, policy.nu

    class Twin(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.network = network

        def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
            features = torch.cat([x.flatten(1) for name, x in zip(INPUT_TENSORS, inputs, strict=True)
                                  if name != "previous_controls"], dim=1)  # as the fixture's graph: unused
            z = self.network((features - 21.0) * 0.2).reshape(-1, horizon, nu)
            lower, upper = inputs[INPUT_TENSORS.index("input_lower")], inputs[INPUT_TENSORS.index("input_upper")]
            return lower + torch.sigmoid(z) * (upper - lower)

    return Twin().eval()


class ReplayPolicy(OnnxPolicy):
    """The OnnxPolicy pipeline answering a stored network output instead of running onnxruntime."""

    answer: np.ndarray | None = None

    def _run(self, feed: Any) -> np.ndarray:
        assert self.answer is not None
        return self.answer.copy()


class TorchPolicy(OnnxPolicy):
    """The OnnxPolicy pipeline with torch eager in place of onnxruntime."""

    twin: Any = None

    def _run(self, feed: Any) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return self.twin(*(torch.from_numpy(feed[name]) for name in INPUT_TENSORS)).numpy()


def add_fastapi_default_route(app: Any) -> None:
    """POST /bench/default: the same answer through FastAPI's default body and response handling, routed like
    the control route (:func:`benchmarks.constant_route.include_before_v1`)."""
    router = APIRouter()

    @router.post("/bench/default", response_model=ControlResponse)
    def default(body: ControlRequest, request: Request) -> ControlResponse:
        policy = app.state.registry.get(body.model)
        arrays = {field: None if value is None else np.asarray([value])
                  for field, value in body.model_dump(include=set(INPUT_TENSORS)).items()}
        out = predict_arrays(policy, arrays, row_prefix=lambda row: "", metrics=app.state.metrics)
        return ControlResponse(controls=out.controls[0].tolist(), model=policy.ref, clipped=int(out.clipped[0]),
                               request_id=request.scope["state"]["request_id"])

    include_before_v1(app, router)


def _us(times: list[float]) -> float:
    return statistics.median(times) * 1e6


COMPARED = {"route": "POST /v1/control, whole app", "constant": "constant route", "batch64": "POST /v1/control/batch",
            "v2-binary64": "POST /v2/.../infer, binary"}
"""The figures ``--baseline`` compares, with their labels."""
_BASELINE_LINES = {
    "route": re.compile(r"POST /v1/control \(.*?\)\s+([\d.]+) us"),
    "constant": re.compile(r"constant route reading the same body\s+([\d.]+) us"),
    "batch64": re.compile(r"POST /v1/control/batch, \d+ requests\s+([\d.]+) us"),
    "v2-binary64": re.compile(r"POST /v2/\.\.\./infer, binary tensors, B=\d+\s+([\d.]+) us"),
}
"""The lines of this script's output that hold the compared figures (the same in the trees compared)."""


def baseline_round(args: argparse.Namespace) -> dict[str, float]:
    """One round of the baseline tree's copy of this script (its own ``service``), as its medians, us."""
    root = args.baseline.resolve()
    command = [sys.executable, str(root / "benchmarks" / "bench_service_inprocess.py"), "--rounds", "1",
               "--repeats", str(args.repeats), "--ny", str(args.ny), "--nu", str(args.nu), "--nd", str(args.nd),
               "--past-window", str(args.past_window), "--horizon", str(args.horizon), "--batch", str(args.batch),
               "--seed", str(args.seed), "--clock", args.clock, "--policy", args.policy,
               "--hidden", *map(str, args.hidden)]
    output = subprocess.run(command, cwd=root, capture_output=True, text=True, check=True).stdout
    figures = {}
    for k, pattern in _BASELINE_LINES.items():
        match = pattern.search(output)
        if match is None:
            raise RuntimeError(f"baseline output has no {k!r} line:\n{output}")
        figures[k] = float(match[1])
    return figures


async def run(args: argparse.Namespace) -> int:
    dims = {"ny": args.ny, "nu": args.nu, "nd": args.nd, "past_window": args.past_window, "horizon": args.horizon}
    hidden = tuple(args.hidden)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "policy.onnx"
        if args.policy == "exported":
            twin = exported_policy(path, dims, hidden, args.seed)
        else:
            write_policy_onnx(path, **dims, kind="mlp", hidden=hidden, seed=args.seed,
                              input_min=[0.0] * args.nu, input_max=[1.0] * args.nu)
        app = create_app(Settings(model_dir=Path(tmp)))
        for handler in logging.getLogger("service").handlers:
            if isinstance(handler, logging.StreamHandler):
                handler.setStream(open(os.devnull, "w"))  # noqa: SIM115 - keeps the JSON formatting cost
        add_fastapi_default_route(app)
        async with app.router.lifespan_context(app):
            policy = app.state.registry.get("policy")
            body_dict = random_request(**dims, seed=args.seed)
            body = orjson.dumps(body_dict)
            batch_bodies = [random_request(**dims, seed=s) for s in range(args.batch)]
            batch = orjson.dumps({"requests": batch_bodies})
            binary, binary_headers = binary_infer_body(batch_bodies)
            constant_answer = (await call_asgi(app, "/v1/control", body))[1]
            add_constant_route(app, lambda request: constant_answer)
            feed = {k: np.asarray([body_dict[k]], dtype=np.float32) for k in INPUT_TENSORS if k in body_dict}
            feed["previous_controls"] = np.full_like(feed["input_lower"], np.nan)  # none

            if args.policy == "synthetic":
                twin = torch_twin(policy, hidden, args.seed)
            torch_policy = TorchPolicy(name="policy", session=policy.session, metadata=policy.metadata,
                                       sha256=policy.sha256, path=path)
            torch_policy.twin = twin
            replay_policy = ReplayPolicy(name="policy", session=policy.session, metadata=policy.metadata,
                                         sha256=policy.sha256, path=path)
            replay_policy.answer = policy._run(feed)
            onnx_out, torch_out = policy._run(feed), torch_policy._run(feed)
            parity = float(np.abs(onnx_out - torch_out).max())

            import torch

            torch.set_num_threads(1)
            results: dict[str, float] = {}
            rounds: dict[str, list[float]] = {k: [] for k in ("route", "constant", "replayed", "fastapi-default",
                                                              "torch-eager-route", "batch64", "v2-binary64")}
            per_round: dict[str, list[float]] = {k: [] for k in COMPARED}
            baseline: dict[str, list[float]] = {k: [] for k in COMPARED}
            for _ in range(args.rounds):  # interleaved, so that the machine's load hits every figure alike
                start = {k: len(rounds[k]) for k in COMPARED}
                rounds["route"] += await time_route(app, "/v1/control", body, args.repeats)
                rounds["constant"] += await time_route(app, "/bench/constant", body, args.repeats)
                app.state.registry._models["policy"] = replay_policy
                rounds["replayed"] += await time_route(app, "/v1/control", body, args.repeats)
                app.state.registry._models["policy"] = policy
                rounds["fastapi-default"] += await time_route(app, "/bench/default", body, args.repeats)
                app.state.registry._models["policy"] = torch_policy
                rounds["torch-eager-route"] += await time_route(app, "/v1/control", body, args.repeats)
                app.state.registry._models["policy"] = policy
                rounds["batch64"] += await time_route(app, "/v1/control/batch", batch, max(args.repeats // 20, 10))
                rounds["v2-binary64"] += await time_route(app, "/v2/models/policy/infer", binary,
                                                          max(args.repeats // 4, 10), binary_headers)
                for k in COMPARED:
                    per_round[k].append(_us(rounds[k][start[k]:]))
                if args.baseline is not None:  # the other tree's round right after this one's
                    for k, value in baseline_round(args).items():
                        baseline[k].append(value)
            results = {k: _us(v) for k, v in rounds.items()}

            decoder = msgspec.json.Decoder(ControlBody)
            item = decoder.decode(body)

            parts = {
                "msgspec ControlBody": _us(time_call(lambda: decoder.decode(body), args.repeats)),
                "numbers to arrays": _us(time_call(lambda: stack_fields(policy, [item], [""]), args.repeats)),
                "pydantic, for comparison": _us(time_call(lambda: ControlRequest.model_validate_json(body),
                                                          args.repeats)),
                "onnxruntime-call": _us(time_call(lambda: policy._run(feed), args.repeats)),
                "torch-eager-call": _us(time_call(lambda: torch_policy._run(feed), args.repeats)),
                "predict (pre+ort+post)": _us(time_call(lambda: policy.predict(feed), args.repeats)),
                "encode-response": _us(time_call(lambda: orjson.dumps(
                    {"controls": onnx_out[0], "model": policy.ref, "clipped": 0, "fallback": None,
                     "request_id": "x" * 32}, option=orjson.OPT_SERIALIZE_NUMPY), args.repeats)),
            }

    batch_per_s = args.batch / (results["batch64"] * 1e-6)
    print(f"service in-process benchmark ({args.policy} policy): ny={args.ny} nu={args.nu} nd={args.nd} "
          f"P={args.past_window} N={args.horizon} hidden={list(hidden)} body={len(body)} B, batch body={len(batch)} B; "
          f"medians of {args.rounds} x {args.repeats} calls, {args.clock} clock; onnx/torch max |diff| = {parity:.1e}")
    own = results["route"] - results["constant"]
    print(f"  POST /v1/control (whole app)               {results['route']:8.1f} us")
    print(f"  constant route reading the same body       {results['constant']:8.1f} us   "
          f"the route's own work (decode, validate, infer, clip, encode) = {own:.1f} us")
    print(f"  same route, onnxruntime's answer replayed  {results['replayed']:8.1f} us   "
          f"the onnxruntime call inside the app = {results['route'] - results['replayed']:.1f} us")
    print(f"  same work, FastAPI default path            {results['fastapi-default']:8.1f} us   "
          f"the route is {results['fastapi-default'] / results['route']:.2f}x faster")
    print(f"  the route with torch eager inference       {results['torch-eager-route']:8.1f} us   "
          f"onnxruntime route is {results['torch-eager-route'] / results['route']:.2f}x faster")
    print(f"  POST /v1/control/batch, {args.batch} requests        {results['batch64']:8.1f} us   "
          f"= {batch_per_s:,.0f} trajectories/s, floor >= {FLOOR_BATCH_PER_S:,.0f}  "
          f"{'OK' if batch_per_s >= FLOOR_BATCH_PER_S else 'MISSED'}")
    binary_per_s = args.batch / (results["v2-binary64"] * 1e-6)
    print(f"  POST /v2/.../infer, binary tensors, B={args.batch} {results['v2-binary64']:8.1f} us   "
          f"= {binary_per_s:,.0f} trajectories/s")
    for name, value in parts.items():
        print(f"    part: {name:<24} {value:8.1f} us")
    print(f"  torch eager / onnxruntime, one call: {parts['torch-eager-call'] / parts['onnxruntime-call']:.2f}x")
    if args.baseline is not None:
        print(f"  baseline {args.baseline} -> this tree, medians of the {args.rounds} rounds' medians "
              f"(load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}):")
        for k, label in COMPARED.items():
            old, new = statistics.median(baseline[k]), statistics.median(per_round[k])
            if k in ("batch64", "v2-binary64"):
                print(f"    {label:<34} {args.batch / old * 1e6:9,.0f} -> {args.batch / new * 1e6:9,.0f} "
                      f"trajectories/s   ratio {old / new:5.2f}")
            else:
                print(f"    {label:<34} {old:9.1f} -> {new:9.1f} us             ratio {old / new:5.2f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ny", type=int, default=6, help="zones (outputs), default 6")
    parser.add_argument("--nu", type=int, default=7, help="inputs, default 7 (supply temperature + 6 flows)")
    parser.add_argument("--nd", type=int, default=3, help="disturbances, default 3")
    parser.add_argument("--past-window", type=int, default=32, help="P, default 32")
    parser.add_argument("--horizon", type=int, default=32, help="N, default 32")
    parser.add_argument("--hidden", type=int, nargs="+", default=[100, 100, 100, 100], help="MLP widths")
    parser.add_argument("--batch", type=int, default=64, help="requests per batch call, default 64")
    parser.add_argument("--repeats", type=int, default=400, help="calls per figure and round, default 400")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds, default 3")
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights and the request")
    parser.add_argument("--clock", choices=list(CLOCKS), default="cpu",
                        help="cpu: the thread's CPU time per call (default; robust on a shared machine); wall")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="a second work tree (e.g. `git worktree add --detach /tmp/base <commit>`): each round, "
                             "its copy of this script runs one round in a subprocess, and the figures are compared")
    parser.add_argument("--policy", choices=["exported", "synthetic"], default="exported",
                        help="exported: training.policy.DPCPolicy via training.export (default); synthetic: the "
                             "onnx.helper MLP of tests/fixtures/onnx_models.py")
    args = parser.parse_args(argv)
    CLOCK[0] = CLOCKS[args.clock]
    return asyncio.run(run(args))


if __name__ == "__main__":
    sys.exit(main())
