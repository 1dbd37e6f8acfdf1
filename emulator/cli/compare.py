"""``python -m emulator compare reports/*``: the KPIs of several runs side by side, one table."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["COLUMNS", "HELP", "add_arguments", "format_table", "load_runs", "run"]

HELP = "Print the KPIs of several loop runs (directories holding kpis.json) side by side."

# kpis.json key -> (column header, format)
COLUMNS: dict[str, tuple[str, str]] = {
    "energy_kwh": ("energy kWh", "{:.1f}"),
    "discomfort_kh": ("discomf. Kh", "{:.2f}"),
    "discomfort_kh_per_zone": ("Kh/zone", "{:.3f}"),
    "max_violation_k": ("max viol K", "{:.2f}"),
    "comfort_fraction": ("in band", "{:.1%}"),
    "input_violations": ("u viol", "{:d}"),
    "fallback_steps": ("fallback", "{:d}"),
    "steps": ("steps", "{:d}"),
    "compute_ms_p50": ("ms p50", "{:.3g}"),
    "compute_ms_p99": ("ms p99", "{:.3g}"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``compare``."""
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (each with kpis.json)")
    parser.add_argument("--reference", default="mpc",
                        help="controller or run name the ratios refer to (default: mpc, if present)")
    parser.add_argument("--json", type=Path, default=None, help="also write the table as JSON here")
    parser.add_argument("--plot", type=Path, default=None,
                        help="also write a comparison PNG (KPI bars, cumulative energy, coldest-zone margins)")


def load_runs(paths: list[Path]) -> list[dict[str, Any]]:
    """``kpis.json`` of each run directory (or file), with ``run`` = the directory name."""
    runs = []
    for path in paths:
        file = path / "kpis.json" if path.is_dir() else path
        if not file.is_file():
            raise FileNotFoundError(f"no kpis.json in {path}; expected a run directory of 'python -m emulator loop'")
        try:
            data = json.loads(file.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ValueError(f"{file} is not readable JSON ({error}); expected the kpis.json of "
                             f"'python -m emulator loop'") from None
        if not isinstance(data, dict):
            raise ValueError(f"{file} must hold a JSON object of KPIs, got {type(data).__name__}")
        missing = [key for key in COLUMNS if key not in data]
        if missing:
            raise ValueError(f"{file} is missing KPIs {missing}")
        bad = [key for key in COLUMNS if isinstance(data[key], bool) or not isinstance(data[key], int | float)]
        if bad:
            raise ValueError(f"{file}: KPIs {bad} must be numbers, got {[data[key] for key in bad]}")
        runs.append({"run": file.parent.name, **data})
    return runs


def _reference(runs: list[dict[str, Any]], name: str) -> dict[str, Any] | None:
    for item in runs:
        if name in (item["run"], item.get("controller")):
            return item
    return None


def format_table(runs: list[dict[str, Any]], *, reference: str = "mpc") -> str:
    """The runs as an aligned text table; with a reference run, energy and compute-time ratios against it."""
    ref = _reference(runs, reference)
    headers = ["run", "controller", *(title for title, _ in COLUMNS.values())]
    if ref is not None:
        headers += [f"E/E_{ref['run']}", f"t_{ref['run']}/t"]
    rows = []
    for item in runs:
        row = [item["run"], str(item.get("controller", "?")) + ("" if item.get("complete", True) else " (partial)")]
        row += [fmt.format(item[key]) for key, (_, fmt) in COLUMNS.items()]
        if ref is not None:
            row.append(f"{item['energy_kwh'] / ref['energy_kwh']:.3f}" if ref["energy_kwh"] > 0 else "-")
            row.append(f"{ref['compute_ms_p50'] / item['compute_ms_p50']:.3g}" if item["compute_ms_p50"] > 0 else "-")
        rows.append(row)
    widths = [max(len(r[i]) for r in [headers, *rows]) for i in range(len(headers))]
    lines = ["  ".join(cell.rjust(w) if i > 1 else cell.ljust(w)
                       for i, (cell, w) in enumerate(zip(r, widths, strict=True)))
             for r in [headers, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    if ref is not None:
        lines.append(f"ratios against run {ref['run']!r}; compute times come from separate runs (same-run figures: "
                     "benchmarks/bench_controller_time.py)")
    return "\n".join(lines)


def _plot(runs: list[dict[str, Any]], dirs: list[Path], path: Path) -> None:
    """Bars of energy, discomfort and compute time; below, over time for every run with a trajectory: the
    cumulative gas energy and the coldest zone's margin above its lower bound (negative = too cold)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from emulator.loop.trajectory import read_trajectory

    names = [item["run"] for item in runs]
    fig = plt.figure(figsize=(13, 8))
    grid = fig.add_gridspec(2, 3, height_ratios=[1, 1.3])
    for col, (key, label) in enumerate((("energy_kwh", "boiler gas energy [kWh]"),
                                        ("discomfort_kh_per_zone", "discomfort [K h per zone]"),
                                        ("compute_ms_p50", "controller time p50 [ms]"))):
        ax = fig.add_subplot(grid[0, col])
        ax.bar(names, [item[key] for item in runs], color="tab:blue")
        ax.set_title(label, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="x", labelsize=8)
        if key == "compute_ms_p50":
            ax.set_yscale("log")
    energy_ax = fig.add_subplot(grid[1, :2])
    margin_ax = fig.add_subplot(grid[1, 2])
    for name, directory in zip(names, dirs, strict=True):
        file = (directory if directory.is_dir() else directory.parent) / "trajectory.csv"
        if not file.is_file():
            continue
        frame = read_trajectory(file)
        if frame.empty:  # a run stopped before its first logged step
            continue
        hours = (frame.index - frame.index[0]).total_seconds().to_numpy() / 3600.0
        step_h = hours[1] - hours[0] if len(hours) > 1 else 0.25
        energy_ax.plot(frame.index, frame["aux:boiler_gas_power[W]"].cumsum() * step_h / 1000.0, label=name)
        y = frame[[c for c in frame.columns if c.startswith("y_true:")]].to_numpy()
        lower = frame[[c for c in frame.columns if c.startswith("lower:")]].to_numpy()
        margin_ax.hist((y - lower).min(axis=1), bins=60, histtype="step", label=name)
    energy_ax.set_ylabel("cumulative gas energy [kWh]")
    energy_ax.grid(alpha=0.3)
    if energy_ax.lines:  # no run with a logged step: no legend (matplotlib warns on an empty one)
        energy_ax.legend(fontsize=8)
    margin_ax.axvline(0.0, color="k", lw=0.8)
    margin_ax.set_xlabel("coldest zone - its lower bound [K]\n(< 0: too cold)")
    margin_ax.set_ylabel("steps")
    if energy_ax.lines:
        margin_ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Print the table (and write the JSON and the plot if asked)."""
    runs = load_runs(args.runs)
    print(format_table(runs, reference=args.reference))
    if args.json is not None:
        args.json.write_text(json.dumps(runs, indent=2) + "\n", encoding="utf-8")
    if args.plot is not None:
        _plot(runs, args.runs, args.plot)
    return 0
