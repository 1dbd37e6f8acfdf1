#!/usr/bin/env python3
"""Policy inference latency: onnxruntime (what the service runs) vs torch eager, batch 1 and 64, one run.

    python benchmarks/bench_inference.py

Builds the served law of the default sizes for the built-in house's dimensions (6 zones, 7 inputs, 2 disturbances):
the observer of an untrained ``NeuralSSM`` (default ``SysidConfig``, past window P = 192) and the default policy
(4 x 100 GELU, N = 32), exports it with ``training.export`` and times one forward pass of the whole law (the
contract's 8 tensors to the controls) per call in both runtimes, interleaved round by round so that both see the
same machine load. The time does not depend on the weights' values. Both use one intra-op thread (the service's
default). Prints medians and p90 in microseconds and the ratio torch / onnxruntime as JSON lines.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_policy_training import synthetic_dataset  # noqa: E402

from service.model_contract import INPUT_TENSORS, OUTPUT_TENSOR  # noqa: E402
from training.config import PolicyConfig, SysidConfig  # noqa: E402
from training.dpc import build_policy  # noqa: E402
from training.export import ServedLaw, export_policy, policy_metadata, random_contract_inputs  # noqa: E402
from training.observer import StateObserver  # noqa: E402
from training.sampling import ControlSampler  # noqa: E402
from training.ssm import NeuralSSM  # noqa: E402


def _time_call(function, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        out.append(time.perf_counter() - started)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=20, help="interleaved rounds (default 20)")
    parser.add_argument("--repeats", type=int, default=50, help="calls per runtime and round (default 50)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64], help="batch sizes (default 1 64)")
    parser.add_argument("--past-window", type=int, default=SysidConfig().past_window,
                        help=f"observer window P, steps (default {SysidConfig().past_window})")
    args = parser.parse_args(argv)
    if min(args.rounds, args.repeats, *args.batches, args.past_window) < 1:
        parser.error("--rounds, --repeats, --batches and --past-window must be >= 1")
    torch.set_num_threads(1)
    dataset = synthetic_dataset()
    torch.manual_seed(0)
    config = PolicyConfig()
    model = NeuralSSM(ny=dataset.ny, nu=dataset.nu, nd=dataset.nd,
                      config=SysidConfig(past_window=args.past_window))
    observer = StateObserver(model)
    sampler = ControlSampler(dataset, observer=observer, horizon=config.horizon, config=config)
    policy = build_policy(dataset, sampler=sampler, config=config).eval()
    law = ServedLaw(observer, policy).eval()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "policy.onnx"
        export_policy(policy, path, observer=observer,
                      metadata=policy_metadata(policy, observer=observer, dataset=dataset, ssm_sha256="0" * 64,
                                               training_settings={"benchmark": True}))
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    print(json.dumps({"parameters": policy.parameter_count(), "torch": torch.__version__,
                      "onnxruntime": ort.__version__, "past_window": observer.past_window,
                      "horizon": policy.horizon, "threads": 1, "rounds": args.rounds,
                      "repeats": args.repeats}))
    for batch in args.batches:
        inputs = random_contract_inputs(policy, observer, batch, rng=np.random.default_rng(batch))
        feed = {name: tensor.numpy() for name, tensor in zip(INPUT_TENSORS, inputs, strict=True)}

        def run_onnx(feed=feed) -> None:
            session.run([OUTPUT_TENSOR], feed)

        def run_torch(inputs=inputs) -> None:
            with torch.inference_mode():
                law(*inputs)

        run_onnx(), run_torch()  # warm-up
        times: dict[str, list[float]] = {"onnxruntime": [], "torch": []}
        for _ in range(args.rounds):
            times["onnxruntime"] += _time_call(run_onnx, args.repeats)
            times["torch"] += _time_call(run_torch, args.repeats)
        stats = {name: {"median_us": round(1e6 * float(np.median(v)), 1),
                        "p90_us": round(1e6 * float(np.percentile(v, 90)), 1)} for name, v in times.items()}
        print(json.dumps({"batch": batch, **stats,
                          "torch_over_onnxruntime": round(stats["torch"]["median_us"]
                                                          / stats["onnxruntime"]["median_us"], 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
