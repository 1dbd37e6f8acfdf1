"""The served law's time per request, two or more exported models side by side: before and after a change to it.

    .venv/bin/python benchmarks/bench_law_time.py --models OLD/policy.onnx NEW/policy.onnx

Each model answers the same plausible request (``service.policy.probe_inputs``: what ``GET /v1/models/{name}/example``
shows) through ``OnnxPolicy.predict``, the service's own processing around the graph, one onnxruntime thread as the
service runs it: warm (with ``previous_controls``, the model's own answer to the request) and cold (without, so
``cold_start_passes`` runs of the graph); ``--batch B`` sends B copies of it in one call (the batch route's work).
The models take turns round by round, so a busy machine slows them alike.
Prints each model's median over the rounds of the per-round median, ms, and every model's ratio to the first.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from service.policy import OnnxPolicy, probe_inputs

KINDS = ("warm", "cold")
"""A request with the previous answer, and one without."""


def time_rounds(policies: list[OnnxPolicy], *, rounds: int, repeats: int, batch: int = 1) -> np.ndarray:
    """(models, kinds, rounds) per-round median time of ``predict`` on ``batch`` copies of the request, s; the
    models take turns each round."""
    times = np.zeros((len(policies), len(KINDS), rounds))
    for r in range(rounds):
        for i, policy in enumerate(policies):
            request = {name: np.repeat(value, batch, axis=0) for name, value in probe_inputs(policy).items()}
            previous = policy.predict(request).controls
            for k, kind in enumerate(KINDS):
                feed = {**request, "previous_controls": previous if kind == "warm" else None}
                samples = []
                for _ in range(repeats):
                    started = time.perf_counter()
                    policy.predict(feed)
                    samples.append(time.perf_counter() - started)
                times[i, k, r] = np.median(samples)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, nargs="+", required=True, help="exported policies (.onnx), 1 or more")
    parser.add_argument("--rounds", type=int, default=5, help="rounds, the models taking turns (default 5)")
    parser.add_argument("--repeats", type=int, default=30, help="calls per model, kind and round (default 30)")
    parser.add_argument("--batch", type=int, default=1, help="copies of the request per call (default 1)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.repeats < 1 or args.batch < 1:
        parser.error(f"--rounds, --repeats and --batch must be >= 1, got {args.rounds}, {args.repeats} and "
                     f"{args.batch}")
    policies = [OnnxPolicy.load(path) for path in args.models]
    times = time_rounds(policies, rounds=args.rounds, repeats=args.repeats, batch=args.batch) * 1e3
    medians = np.median(times, axis=2)
    print(f"OnnxPolicy.predict, batch {args.batch}, ms per call (median of {args.rounds} rounds of {args.repeats} "
          f"calls); load average "
          f"{os.getloadavg()[0]:.2f}")
    print(f"{'model':<50} {'warm':>8} {'cold':>8} {'warm / first':>13} {'cold / first':>13}")
    for path, row in zip(args.models, medians, strict=True):
        ratio = row / medians[0]
        print(f"{str(path)[-50:]:<50} {row[0]:>8.2f} {row[1]:>8.2f} {ratio[0]:>13.2f} {ratio[1]:>13.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
