"""The data-quality report of ``python -m training ingest``: a text table and a PNG of each point's coverage."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.dates as mdates  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

__all__ = ["STATE_COLOURS", "format_quality", "plot_quality"]

STATE_COLOURS: dict[int, tuple[str, str]] = {0: ("missing (gap)", "#d62728"), 1: ("logged", "#2ca02c"),
                                             2: ("filled", "#ff7f0e"), 3: ("flat-lined", "#9467bd")}
"""Row state code of :attr:`training.ingest.IngestResult.states` -> (legend label, colour)."""


def format_quality(report: dict[str, Any], *, max_gaps: int = 10) -> str:
    """Plain text: the grid, one line per point (coverage, fills, bad values, flat lines), the longest gaps."""
    grid = report["grid"]
    lines = [f"{report['log']} ({report['format']} format) -> {grid['rows']} rows of {report['sampling_time_s']:g} s "
             f"from {grid['start']} to {grid['end']} ({grid['days']:.2f} days; cut {grid['cut_rows_start']} rows "
             f"before every point had started, {grid['cut_rows_end']} after one had ended)",
             f"rows without a gap: {grid['valid_rows']} ({grid['valid_days']:.2f} days); gap rows: {grid['gap_rows']} "
             f"in {len(report['gaps'])} gaps; cells filled (runs <= {report['fill_max_h']:g} h): "
             f"{grid['filled_cells']}",
             f"{'point':<22}{'column':<40}{'coverage':>9}{'filled':>8}{'missing':>8}{'not num':>8}{'range':>7}"
             f"{'flat h':>8}{'median dt':>10}"]
    for point, entry in report["points"].items():
        flat = sum(run["hours"] for run in entry.get("flatlines", []))
        median = entry["median_interval_s"]
        lines.append(f"{point[:21]:<22}{entry['column'][:39]:<40}{entry['coverage']:>9.1%}{entry['filled_rows']:>8}"
                     f"{entry['missing_rows']:>8}{entry['not_numeric']['count']:>8}"
                     f"{entry['out_of_range']['count']:>7}{flat:>8.1f}"
                     f"{'-' if median is None else f'{median:.0f} s':>10}")
    for point, entry in report["points"].items():
        bad = entry["out_of_range"]
        if bad["count"]:
            first = bad["first"]
            lines.append(f"  {point}: {bad['count']} values outside {bad['range']} {bad['range_unit']} dropped, first "
                         f"{first['value']:g} {first['unit']} at log row {first['row']} ({first['time']})")
    for run in report["flatlines"]:
        lines.append(f"  {run['point']}: flat at {run['value']:g} for {run['hours']:.1f} h from {run['start']} "
                     f"(reported, not removed)")
    gaps = sorted(report["gaps"], key=lambda g: -g["rows"])[:max_gaps]
    if gaps:
        lines.append(f"longest gaps (of {len(report['gaps'])}):")
        lines += [f"  rows {g['first_row']}-{g['last_row']} ({g['hours']:g} h from {g['start']}): "
                  f"{', '.join(g['points'])}" for g in gaps]
    split = report["split"]
    lines.append("split (a third of the rows without a gap each): " + ", ".join(
        f"{name} rows {a}-{b - 1}" for name, (a, b) in split.items()))
    return "\n".join(lines)


def plot_quality(path: Path, report: dict[str, Any], states: np.ndarray, times: pd.DatetimeIndex) -> Path:
    """PNG: per point, each row coloured by state (logged, filled, missing, flat-lined), and the coverage bars."""
    points = list(report["points"])
    fig, (timeline, bars) = plt.subplots(2, 1, figsize=(13, 2.0 + 0.45 * len(points) * 2),
                                         gridspec_kw={"height_ratios": [1.4, 1.0]})
    cmap = ListedColormap([STATE_COLOURS[k][1] for k in sorted(STATE_COLOURS)])
    x = mdates.date2num(times.tz_convert("UTC").tz_localize(None).to_pydatetime())
    step = x[1] - x[0] if len(x) > 1 else 1.0 / 96
    timeline.imshow(states, aspect="auto", interpolation="nearest", cmap=cmap, vmin=-0.5, vmax=3.5,
                    extent=(x[0], x[-1] + step, len(points) - 0.5, -0.5))
    timeline.set_yticks(range(len(points)), [f"{p}\n{report['points'][p]['column']}" for p in points], fontsize=7)
    timeline.xaxis_date()
    locator = mdates.AutoDateLocator()
    timeline.xaxis.set_major_locator(locator)
    timeline.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator))
    handles = [plt.Rectangle((0, 0), 1, 1, color=colour) for _, colour in STATE_COLOURS.values()]
    timeline.legend(handles, [label for label, _ in STATE_COLOURS.values()], loc="lower center", ncol=4,
                    bbox_to_anchor=(0.5, 1.0), fontsize=8, frameon=False)
    fig.suptitle(f"{report['log']}: {report['grid']['rows']} rows, {report['grid']['valid_days']:.1f} of "
                 f"{report['grid']['days']:.1f} days without a gap (UTC)")
    coverage = [report["points"][p]["coverage"] for p in points]
    after = [report["points"][p]["coverage_after_fill"] for p in points]
    index = np.arange(len(points))
    bars.barh(index - 0.2, coverage, height=0.4, color=STATE_COLOURS[1][1], label="from the log")
    bars.barh(index + 0.2, after, height=0.4, color=STATE_COLOURS[2][1], label="after filling")
    for i, p in enumerate(points):
        bad = report["points"][p]["out_of_range"]["count"]
        if bad:
            bars.text(1.01, i, f"{bad} out of range", va="center", fontsize=7)
    bars.set_yticks(index, points, fontsize=7)
    bars.invert_yaxis()
    bars.set_xlim(0, 1.25)
    bars.set_xlabel("share of rows with a value")
    bars.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
