"""``python -m training ingest``: a building's trend log -> dataset CSV + sidecar + data-quality report (JSON, PNG)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from training.config import SysidConfig
from training.data import DatasetError, load_dataset, meta_path_for, window_starts
from training.ingest import IngestError, ingest, load_points_map
from training.ingest_report import format_quality, plot_quality

__all__ = ["HELP", "add_arguments", "report_paths", "run"]

HELP = ("Turn a BMS trend log (long time,point,value or wide) into the dataset file by a points map; print and "
        "write a data-quality report.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the ingest command."""
    parser.add_argument("--log", type=Path, required=True,
                        help="trend log CSV: columns time,point,value (long) or time and one column per point (wide)")
    parser.add_argument("--map", type=Path, required=True,
                        help="points map JSON: zones, and per point kind (y/u/d), unit, rule (docs/training.md)")
    parser.add_argument("--out", type=Path, required=True,
                        help="dataset CSV to write; <stem>.meta.json, <stem>.quality.json and .quality.png beside it")
    parser.add_argument("--fill-max-h", type=float, default=1.0,
                        help="fill runs of empty rows up to this long by interpolation, h (default 1); longer = gap")
    parser.add_argument("--min-days", type=float, default=14.0,
                        help="refuse a log with fewer days of rows without a gap (default 14)")
    parser.add_argument("--flatline-h", type=float, default=6.0,
                        help="report a sensor whose logged value stays identical this long, h (default 6)")
    parser.add_argument("--sampling-time-s", type=float, default=900.0, help="grid step, s (default 900)")
    parser.add_argument("--no-plot", action="store_true", help="skip the quality PNG")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def report_paths(out: Path) -> tuple[Path, Path]:
    """The quality report's JSON and PNG paths beside the dataset CSV ``out``."""
    stem = Path(out).name.removesuffix(".csv")
    return out.with_name(stem + ".quality.json"), out.with_name(stem + ".quality.png")


def run(args: argparse.Namespace) -> int:
    """Ingest, write, check the written file against the contract, print the report; 0, or 2 with a message."""
    out = Path(args.out)
    if out.suffix.lower() != ".csv":
        sys.stderr.write(f"error: --out must be a .csv path, got {str(out)!r}\n")
        return 2
    json_path, png_path = report_paths(out)
    written = (out, meta_path_for(out), json_path, png_path)
    if any(path.resolve() == p.resolve() for path in (args.log, args.map) for p in written):
        sys.stderr.write(f"error: --out {out} would overwrite the input {args.log} or {args.map}; expected another "
                         f"path\n")
        return 2
    try:
        points_map = load_points_map(args.map)
        result = ingest(args.log, points_map, map_name=str(args.map), sampling_time_s=args.sampling_time_s,
                        fill_max_h=args.fill_max_h, min_days=args.min_days, flatline_h=args.flatline_h,
                        progress=not args.no_progress)
    except IngestError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    result.frame.to_csv(out, index=False, float_format="%.7g")
    meta_path_for(out).write_text(json.dumps(result.meta, indent=2) + "\n")
    json_path.write_text(json.dumps(result.report, indent=2) + "\n")
    print(format_quality(result.report))
    try:
        dataset = load_dataset(out)  # what training will read: the contract holds
    except DatasetError as exc:
        sys.stderr.write(f"error: the written dataset does not meet the contract: {exc}\n")
        return 2
    config = SysidConfig()
    counts = {}
    for split in dataset.split:
        try:
            counts[split] = len(window_starts(dataset, split, past_window=config.past_window,
                                              horizon=config.horizon))
        except DatasetError:
            counts[split] = 0
    print(f"windows of past_window {config.past_window} + horizon {config.horizon} rows without a gap: "
          + ", ".join(f"{split} {count}" for split, count in counts.items()))
    print(f"wrote {out}, {meta_path_for(out)}, {json_path}")
    if not args.no_plot:
        print(f"wrote {plot_quality(png_path, result.report, result.states, result.times)}")
    return 0
