"""``python -m emulator generate``: write a system-identification dataset (CSV + .meta.json + PNG)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from emulator.cli.option_types import nonnegative_float, nonnegative_int, positive_float, utc_offset_hours
from emulator.identification.dataset import (
    EXCITATIONS,
    DatasetError,
    ExcitationConfig,
    excitation_settings,
    generate_dataset,
    write_dataset,
)
from emulator.identification.plot import plot_dataset
from emulator.plant.disturbances import DisturbanceError, builtin_disturbances, load_disturbances
from emulator.plant.envelope import EnvelopeError, load_envelope
from emulator.plant.hydronics import Hydronics, HydronicsError
from emulator.plant.simulator import Building, BuildingError
from emulator.plant.six_zone_house import builtin_house
from emulator.plant.weather import WeatherError

__all__ = ["DEFAULT_START", "HELP", "add_arguments", "run"]

HELP = ("generate a system-identification dataset (excitation + thermostat + heating off, or routine operation) "
        "with plot and sidecar")
# Default: 90 days from Oct 11 end on Jan 8, so the closed-loop test weeks from Jan 10 are weather never seen here.
DEFAULT_START = "2026-10-11T00:00:00+00:00"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the generate command."""
    parser.add_argument("--days", type=positive_float, default=90.0, help="days to simulate (default 90 = 8640 rows)")
    parser.add_argument("--seed", type=nonnegative_int, default=0,
                        help="seed of excitation, gains and sensor noise (default 0)")
    parser.add_argument("--out", type=Path, default=Path("data/sysid.csv"),
                        help="dataset CSV to write, with .meta.json and .png beside it (default data/sysid.csv)")
    parser.add_argument("--start", default=None,
                        help=f"first timestamp, UTC (default {DEFAULT_START}; typical-year weather is mapped onto it; "
                        "with a --disturbances CSV: its row at this time, default its first row)")
    parser.add_argument("--envelope", type=Path, default=None, help="own envelope .npz (default: the built-in house)")
    parser.add_argument("--disturbances", type=Path, default=None,
                        help="disturbance .npz (key D) or CSV for --envelope (default: built-in weather and gains)")
    parser.add_argument("--weather", type=Path, default=None,
                        help="TMY3 .csv or EPW .epw file (default: pvlib's 723170TYA.CSV, Greensboro NC)")
    parser.add_argument("--excitation", default="mixed", choices=sorted(EXCITATIONS),
                        help="how the plant is driven: mixed = random thermostat, "
                        "excitation and heating-off segments (default); none = routine operation, the rule-based "
                        "controller on the occupancy schedule only")
    parser.add_argument("--noise", type=nonnegative_float, default=0.05,
                        help="sensor noise standard deviation, K (default 0.05)")
    parser.add_argument("--utc-offset-h", type=utc_offset_hours, default=None,
                        help="local time minus UTC, h, of the excitation's night set-back or the occupancy schedule "
                             "(default: the weather "
                             "station's; 0 for a --disturbances file, which carries no offset)")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNG")


def run(args: argparse.Namespace) -> int:
    """Generate, write and plot; returns 0, or 2 with the reason on stderr for a bad file or option."""
    try:
        start = pd.Timestamp(args.start if args.start is not None else DEFAULT_START)
    except ValueError:
        print(f"error: --start must be an ISO 8601 timestamp, got {args.start!r}", file=sys.stderr)
        return 2
    if args.disturbances is not None and args.weather is not None:
        print("error: --weather feeds the built-in disturbances; --disturbances brings its own: give one of them",
              file=sys.stderr)
        return 2
    inputs = [path for path in (args.envelope, args.disturbances, args.weather) if path is not None]
    written = [args.out, args.out.with_suffix(".png"), args.out.with_name(args.out.stem + ".meta.json")]
    clash = [str(path) for path in inputs if any(path.resolve() == out.resolve() for out in written)]
    if clash:
        print(f"error: --out {args.out} would overwrite the input {clash[0]}; expected another path",
              file=sys.stderr)
        return 2
    try:
        envelope = builtin_house() if args.envelope is None else load_envelope(args.envelope)
        steps = int(round(args.days * 86400.0 / envelope.ts))
        if steps < 1:
            raise DatasetError(f"--days must give at least one step, got {args.days}")
        if args.disturbances is None:
            disturbances = builtin_disturbances(envelope, start=start, steps=steps, weather=args.weather,
                                                seed=args.seed)  # the dataset needs no forecast rows
        else:
            # a CSV carries its own times: from its first row unless --start picks one; an .npz is placed at start
            from_file = args.start is None and args.disturbances.suffix.lower() != ".npz"
            disturbances = load_disturbances(args.disturbances, envelope, steps=steps,  # no forecast rows either
                                             start=None if from_file else start)
        hydronics = Hydronics.for_envelope(envelope)
        building = Building(envelope, hydronics, noise_sigma_k=args.noise, seed=args.seed)
        config = ExcitationConfig()
        offset = (args.utc_offset_h if args.utc_offset_h is not None
                  else float(disturbances.source.get("weather_station", {}).get("utc_offset_h", 0.0)))
        frame = generate_dataset(building, disturbances, steps=steps, config=config, excitation=args.excitation,
                                 seed=args.seed, utc_offset_h=offset)
        source = {
            "generator": "python -m emulator generate",
            "envelope": "builtin_house" if args.envelope is None else args.envelope.name,
            "n_states": envelope.nx,
            "zone_names": list(envelope.zone_names),
            "days": args.days,
            "start": disturbances.times[0].isoformat(),
            "disturbances": dict(disturbances.source),
            "excitation_mode": args.excitation,
            "excitation": excitation_settings(config, args.excitation),
            "clipped_entries": building.clipped_entries,
            "row_semantics": "y at time t_k; u applied over [t_k, t_k + ts); d at t_k",
        }
        sidecar = write_dataset(frame, args.out, building=building, seed=args.seed, source=source,
                                utc_offset_h=offset)
    except (EnvelopeError, DisturbanceError, WeatherError, DatasetError, HydronicsError, BuildingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({len(frame)} rows, {envelope.nx} states) and {sidecar}")
    if not args.no_plot:
        png = plot_dataset(frame, args.out.with_suffix(".png"),
                           title=f"{args.out.name}: {len(frame)} rows from {frame['time'].iloc[0]}")
        print(f"wrote {png}")
    return 0
