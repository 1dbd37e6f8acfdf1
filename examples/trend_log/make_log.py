"""Write a messy BMS trend log (long format) and its points map from a dataset of ``python -m emulator generate``.

What a building management system exports: zone temperatures in degF every 5 minutes with jitter and a drifting
clock, the outdoor temperature in degF every 10 minutes, irradiance every 15 minutes, the supply temperature in
degC every 5 minutes, the valves in % logged on change; a 3-hour controller reboot without any row, a 30-minute
drop-out of one sensor, a sensor stuck for 8 hours, a glitch and a text value. The log in this folder was made by

    python -m emulator generate --excitation none --days 8 --start 2026-12-01T00:00:00+00:00 --out /tmp/routine.csv
    python examples/trend_log/make_log.py --data /tmp/routine.csv --days 4 --out examples/trend_log/log.csv

and is read by

    python -m training ingest --log examples/trend_log/log.csv --map examples/trend_log/points.json \\
        --out data/building.csv --min-days 3
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="dataset CSV of python -m emulator generate")
    parser.add_argument("--days", type=float, default=4.0, help="days of the log, from the dataset's day 2")
    parser.add_argument("--zones", nargs="+", default=["living", "bedroom_1"], help="zones to log")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="log CSV to write; points.json beside it")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    data = pd.read_csv(args.data)
    meta = json.loads(args.data.with_name(args.data.stem + ".meta.json").read_text())
    times = pd.to_datetime(data["time"], utc=True)
    first = times.iloc[0] + pd.Timedelta(days=1)  # after the first day: the house has settled
    end = first + pd.Timedelta(days=args.days)
    seconds = np.asarray((times - first).dt.total_seconds())
    inputs = [c for c in data.columns if c.startswith("u:")]
    reboot = (first + pd.Timedelta(hours=34), first + pd.Timedelta(hours=37))
    rows: list[tuple[pd.Timestamp, str, str]] = []

    def sample(column: str, every_min: float, *, jitter_s: int = 0, drift_s_per_h: float = 0.0) -> tuple:
        stamps = pd.date_range(first, end, freq=f"{every_min}min", inclusive="left")
        offsets = np.asarray((stamps - first).total_seconds())
        values = np.interp(offsets, seconds, data[column].to_numpy())  # the dataset's 15-minute values, interpolated
        shift = rng.integers(0, jitter_s + 1, len(stamps)) + (offsets / 3600.0 * drift_s_per_h).astype(int)
        return stamps + pd.to_timedelta(shift, unit="s"), values

    def add(point: str, stamps: pd.DatetimeIndex, texts: list[str]) -> None:
        for stamp, text in zip(stamps, texts, strict=True):
            if not reboot[0] <= stamp < reboot[1]:
                rows.append((stamp, point, text))

    for i, zone in enumerate(args.zones):
        stamps, values = sample(f"y:{zone}[degC]", 5, jitter_s=25, drift_s_per_h=1.5)
        texts = [f"{v * 9 / 5 + 32:.1f}" for v in values]
        if i == 0:  # a 30-minute drop-out and a glitch
            dropout = (stamps >= first + pd.Timedelta(hours=15)) & (stamps < first + pd.Timedelta(hours=15.5))
            stamps, texts = stamps[~dropout], [t for t, drop in zip(texts, dropout, strict=True) if not drop]
            texts[400] = "185.0"
        if i == 1:  # stuck for 8 hours
            stuck = (stamps >= first + pd.Timedelta(hours=60)) & (stamps < first + pd.Timedelta(hours=68))
            texts = [texts[int(np.flatnonzero(stuck)[0])] if s else t for t, s in zip(texts, stuck, strict=True)]
        add(f"AHU1.ZN{i + 1}.ZNT", stamps, texts)
    stamps, values = sample("d:ambient_temperature[degC]", 10, jitter_s=5)
    texts = [f"{v * 9 / 5 + 32:.1f}" for v in values]
    texts[123] = "---"
    add("SITE.OAT", stamps, texts)
    stamps, values = sample("d:global_horizontal_irradiance[W/m2]", 15)
    add("SITE.GHI", stamps, [f"{max(v, 0.0):.0f}" for v in values])
    stamps, values = sample("u:supply_temperature[degC]", 5, jitter_s=10)
    add("BLR1.HWST", stamps, [f"{v:.1f}" for v in values])
    for i, zone in enumerate(args.zones):  # valves logged on a change of 5 % or more
        column = f"u:mass_flow_{zone}[kg/s]"
        m_max = float(meta["input_max"][inputs.index(column)])
        inside = (times >= first) & (times < end)
        opening = np.round(100.0 * data.loc[inside, column].to_numpy() / m_max)
        logged, last = [], None
        for stamp, value in zip(times[inside], opening, strict=True):
            if last is None or abs(value - last) >= 5:
                logged.append((stamp + pd.Timedelta(seconds=int(rng.integers(0, 60))), f"{value:.0f}"))
                last = value
        add(f"AHU1.ZN{i + 1}.VLV", pd.DatetimeIndex([s for s, _ in logged]), [t for _, t in logged])

    frame = pd.DataFrame(rows, columns=["time", "point", "value"]).sort_values("time", kind="stable")
    frame["time"] = [t.isoformat() for t in frame["time"]]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(args.out, index=False)
    points = {
        "zones": args.zones,
        "utc_offset_h": meta.get("utc_offset_h", 0.0),
        "points": {
            **{f"AHU1.ZN{i + 1}.ZNT": {"kind": "y", "zone": zone, "unit": "degF"} for i, zone in enumerate(args.zones)},
            "BLR1.HWST": {"kind": "u", "name": "supply_temperature", "unit": "degC", "limits": [20, 80]},
            **{f"AHU1.ZN{i + 1}.VLV": {"kind": "u", "name": f"mass_flow_{zone}", "unit": "%", "rule": "last",
                                       "zone": zone,
                                       "nominal_flow": round(float(meta["input_max"][inputs.index(
                                           f"u:mass_flow_{zone}[kg/s]")]) * 3600.0, 3), "nominal_unit": "kg/h"}
               for i, zone in enumerate(args.zones)},
            "SITE.OAT": {"kind": "d", "name": "ambient_temperature", "unit": "degF"},
            "SITE.GHI": {"kind": "d", "name": "global_horizontal_irradiance", "unit": "W/m2"},
        },
    }
    args.out.with_name("points.json").write_text(json.dumps(points, indent=2) + "\n")
    print(f"wrote {args.out} ({len(frame)} rows) and {args.out.with_name('points.json')}")


if __name__ == "__main__":
    main()
