"""Where an identified SSM's 1-step error comes from: the steps at which a zone's flow changes, against the rest.

    .venv/bin/python benchmarks/bench_sysid_steps.py --ssm artifacts/ssm

For every window of the artifact's dataset's ``--split`` (or ``--data``'s, a dataset of the same building), the
model's 1-step prediction of each zone (observed from the window's past, as ``python -m training sysid`` scores it)
is binned by how much that zone's own flow changes at the step, as a share of its actuator range: ``u_t - u_{t-1}``
of the zone's flow input, by its size (below 0.02, to 0.2, to 0.5, from 0.5) and sign. Per bin: the number of
(window, zone) pairs, the signed and absolute 1-step error, the zone's measured change ``y_{t+1} - y_t`` and the
model's ``y_hat_{t+1} - y_hat_t`` (from its own nowcast), and the signed error after 2 and 4 steps. A model that
follows the plant's first response to a valve has its change close to the measured one in every bin. Also printed:
per split, the share of (step, zone) pairs whose flow changes by at least a fifth of its range, and the share with
the flow above its lower limit (what each split shows the model of the radiators), over the rows outside gaps.

Needs the hydronic inputs of docs/contracts.md (supply temperature, then one mass flow per zone).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sysid_transfer import other_building_problem  # noqa: E402

from training.artifact import load_ssm  # noqa: E402
from training.data import Dataset, hydronic_layout_problem, load_dataset, make_windows  # noqa: E402

SIZES: tuple[float, ...] = (0.02, 0.2, 0.5)
"""Edges of the flow-change sizes, share of the flow's range: below 0.02 (no change), to 0.2, to 0.5, from 0.5."""


def flow_span(dataset: Dataset) -> np.ndarray:
    """(ny,) each flow input's actuator range (1 where it has none)."""
    span = dataset.input_max[1:] - dataset.input_min[1:]
    return np.where(span > 0, span, 1.0)


def split_activity(dataset: Dataset) -> dict[str, tuple[float, float]]:
    """Per split: (share of (step, zone) pairs whose flow changes by at least 0.2 of its range, share with the flow
    above its lower limit), over the rows outside gaps (a change only between two such rows)."""
    out = {}
    for split, (start, stop) in dataset.split.items():
        flows, valid = dataset.u[start:stop, 1:], dataset.valid[start:stop]
        both = valid[1:] & valid[:-1]
        change = np.abs(np.diff(flows, axis=0))[both] / flow_span(dataset)
        open_ = flows[valid] > dataset.input_min[1:] + 1e-9
        out[split] = (float((change >= SIZES[1]).mean()) if len(change) else float("nan"),
                      float(open_.mean()) if len(open_) else float("nan"))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ssm", type=Path, required=True, help="SSM artifact directory (python -m training sysid)")
    parser.add_argument("--data", type=Path, help="dataset CSV of the same building (default: the artifact's)")
    parser.add_argument("--split", choices=("train", "dev", "test"), default="test", help="split (default test)")
    args = parser.parse_args(argv)
    artifact = load_ssm(args.ssm)
    model = artifact.model
    dataset = artifact.dataset if args.data is None else load_dataset(args.data)
    problem = None if args.data is None else other_building_problem(artifact.dataset, dataset)
    if problem is not None:
        sys.stderr.write(f"error: --data {args.data}: {problem}\n")
        return 2
    problem = hydronic_layout_problem(dataset)
    if problem is not None:
        sys.stderr.write(f"error: the flow bins need the hydronic inputs of docs/contracts.md: {problem}\n")
        return 2
    windows = make_windows(dataset, args.split, past_window=model.past_window, horizon=4)
    tensors = [torch.as_tensor(getattr(windows, name)) for name in ("y_past", "u_past", "d_past", "u", "d")]
    with torch.no_grad():
        state = model.observe(*tensors[:3])
        now = model.output(state).numpy()
        predicted = model.simulate(state, *tensors[3:]).y.numpy()
    error = predicted - windows.y_next  # (B, 4, ny)
    change = (windows.u[:, 0, 1:] - windows.u_past[:, -1, 1:]) / flow_span(dataset)  # (B, ny) own flow's, at the step
    measured = windows.y_next[:, 0] - windows.y_past[:, -1]
    modelled = predicted[:, 0] - now
    print(f"{args.ssm}, {args.split} split: {len(windows.starts)} windows x {dataset.ny} zones; 1-step MAE "
          f"{np.abs(error[:, 0]).mean():.3f} K")
    print(f"{'own flow change':>18} {'pairs':>6} {'error':>7} {'|error|':>7} {'plant dy':>8} {'model dy':>8} "
          f"{'err 2':>6} {'err 4':>6}   (K; change as a share of the flow's range)")
    size = np.digitize(np.abs(change), SIZES)  # 0: below 0.02, ... 3: from 0.5
    edges = (0.0, *SIZES, np.inf)
    bins = [(-1, k) for k in (3, 2, 1)] + [(0, 0)] + [(1, k) for k in (1, 2, 3)]
    for sign, k in bins:
        inside = (size == k) & ((np.sign(change) == sign) if k else True)
        if not inside.any():
            continue
        label = f"|dm| < {SIZES[0]:g}" if not k else (f"{'+' if sign > 0 else '-'}[{edges[k]:g}, {edges[k + 1]:g})")
        print(f"{label:>18} {int(inside.sum()):>6} "
              f"{error[:, 0][inside].mean():>+7.3f} {np.abs(error[:, 0][inside]).mean():>7.3f} "
              f"{measured[inside].mean():>+8.3f} {modelled[inside].mean():>+8.3f} "
              f"{error[:, 1][inside].mean():>+6.3f} {error[:, 3][inside].mean():>+6.3f}")
    print("flow activity per split (share of step-zone pairs): changing by >= 0.2 of the range / open")
    for split, (changing, open_) in split_activity(dataset).items():
        print(f"  {split:<5} {changing:.3f} / {open_:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
