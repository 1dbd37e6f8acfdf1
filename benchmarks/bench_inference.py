#!/usr/bin/env python3
"""Policy inference latency: onnxruntime (what the service runs) vs torch eager, batch 1 and 64, one run.

    python benchmarks/bench_inference.py

Builds the default policy (4 x 100 GELU) for the built-in house's dimensions (P = N = 32, 6 zones, 7 inputs,
2 disturbances), exports it with ``training.export`` and times one forward pass per call in both runtimes,
interleaved round by round so that both see the same machine load. Both use one intra-op thread (the service's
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

from service.model_contract import OUTPUT_TENSOR  # noqa: E402
from training.config import PolicyConfig  # noqa: E402
from training.dpc import build_policy  # noqa: E402
from training.export import export_policy, graph_feed, policy_metadata, random_policy_inputs  # noqa: E402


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
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    dataset = synthetic_dataset()
    torch.manual_seed(0)
    policy = build_policy(dataset, past_window=32, config=PolicyConfig()).eval()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "policy.onnx"
        export_policy(policy, path, metadata=policy_metadata(policy, dataset=dataset, ssm_sha256="0" * 64,
                                                             training_settings={"benchmark": True}))
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    print(json.dumps({"parameters": policy.parameter_count(), "torch": torch.__version__,
                      "onnxruntime": ort.__version__, "threads": 1, "rounds": args.rounds,
                      "repeats": args.repeats}))
    for batch in args.batches:
        inputs = random_policy_inputs(policy, batch, rng=np.random.default_rng(batch))
        feed = graph_feed(policy, inputs, rng=np.random.default_rng(batch))

        def run_onnx(feed=feed) -> None:
            session.run([OUTPUT_TENSOR], feed)

        def run_torch(inputs=inputs) -> None:
            with torch.inference_mode():
                policy.act(inputs)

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
