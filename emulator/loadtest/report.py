"""The load test's report: a summary dict (``report.json``), a printed table, and ``latency.png``.

Latencies are per building request as the building sees it (waiting for a free connection, or for the batch to
fill, included), in ms, and of the HTTP call alone;
throughput counts the building requests that completed (answered or failed) per second of wall-clock time.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from emulator.loadtest.engine import LoadResult

__all__ = ["PERCENTILES", "format_table", "machine_info", "plot_latency", "summarize", "write_report"]

PERCENTILES: tuple[int, ...] = (50, 95, 99)


def machine_info() -> dict[str, Any]:
    """Where the figures were measured: CPU count, processor, Python, OS."""
    return {"cpu_count": os.cpu_count(), "machine": platform.machine(), "processor": platform.processor(),
            "python": platform.python_version(), "system": f"{platform.system()} {platform.release()}"}


def _latency_ms(values_s: np.ndarray) -> dict[str, float]:
    if values_s.size == 0:
        return {**{f"p{q}": 0.0 for q in PERCENTILES}, "max": 0.0, "mean": 0.0}
    ms = values_s * 1000.0
    return {**{f"p{q}": float(np.percentile(ms, q)) for q in PERCENTILES}, "max": float(ms.max()),
            "mean": float(ms.mean())}


def summarize(result: LoadResult, *, ts: float, **extra: Any) -> dict[str, Any]:
    """The report as a JSON-ready dict: counts, throughput, latency, bound check, per-building KPIs; ``extra``
    (settings of the run) is stored under ``"settings"``."""
    ok = np.asarray([o == "ok" for o in result.outcome], dtype=bool)
    elapsed = max(result.elapsed_s, 1e-9)
    buildings = []
    for vb in result.buildings:
        kpis = vb.kpis(ts)
        buildings.append({"index": vb.index, "schedule_shift_h": round(vb.shift_h, 4), "requests": vb.steps,
                          **kpis.to_dict()})
    energy = np.asarray([b["energy_kwh"] for b in buildings])
    discomfort = np.asarray([b["discomfort_kh_per_zone"] for b in buildings])
    return {
        "settings": extra,
        "machine": machine_info(),
        "started_unix_s": result.started_unix_s,
        "complete": result.complete,
        "elapsed_s": result.elapsed_s,
        "requests": {
            "sent": result.requests,
            "ok": int(ok.sum()),
            "answered_by_status": result.status_counts,
            "errors_by_type": result.error_counts,
            "http_calls": result.http_calls,
            "late_steps": result.late_steps,
        },
        "throughput_rps": result.requests / elapsed,
        "ok_rps": float(ok.sum()) / elapsed,
        "error_share": float((~ok).sum()) / max(result.requests, 1),
        "latency_ms": _latency_ms(result.latency_s),
        "latency_ok_ms": _latency_ms(result.latency_s[ok]),
        "http_call_ms": _latency_ms(result.http_s),
        "outside_bounds": result.outside_bounds,
        "outside_bounds_entries": result.outside_bounds_entries,
        "client_cpu_s": result.client_cpu_s,
        "client_cpu_share": result.client_cpu_s / elapsed,
        "fleet": {
            "buildings": len(buildings),
            "simulated_steps": int(sum(b["steps"] for b in buildings)),
            "fallback_steps": int(sum(b["fallback_steps"] for b in buildings)),
            "input_violations": int(sum(b["input_violations"] for b in buildings)),
            "energy_kwh_mean": float(energy.mean()) if energy.size else 0.0,
            "discomfort_kh_per_zone_mean": float(discomfort.mean()) if discomfort.size else 0.0,
            "discomfort_kh_per_zone_max": float(discomfort.max()) if discomfort.size else 0.0,
        },
        "buildings": buildings,
    }


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table of the summary (the per-building KPIs are in the JSON)."""
    req, lat, fleet = summary["requests"], summary["latency_ok_ms"], summary["fleet"]
    failed = req["sent"] - req["ok"]
    rows = [
        *([("run", "STOPPED before its budget: the requests answered so far")] if not summary["complete"] else []),
        ("requests sent", f"{req['sent']}"),
        ("answered, by status", ", ".join(f"{k}: {v}" for k, v in req["answered_by_status"].items()) or "-"),
        ("errors, by type", ", ".join(f"{k}: {v}" for k, v in req["errors_by_type"].items()) or "0"),
        ("http calls", f"{req['http_calls']}"),
        ("late steps (fixed rate)", f"{req['late_steps']}"),
        ("elapsed", f"{summary['elapsed_s']:.2f} s"),
        ("throughput", f"{summary['throughput_rps']:.1f} req/s ({summary['ok_rps']:.1f} ok/s)"),
        ("latency p50 / p95 / p99 / max", f"{lat['p50']:.2f} / {lat['p95']:.2f} / {lat['p99']:.2f} / "
                                          f"{lat['max']:.2f} ms (answered requests)"),
        *([("... all requests, failed ones too", "{p50:.2f} / {p95:.2f} / {p99:.2f} / {max:.2f} ms".format(
            **summary["latency_ms"]))] if failed else []),
        ("failed requests", f"{failed} ({summary['error_share']:.1%})"),
        ("HTTP call alone p50 / p99", f"{summary['http_call_ms']['p50']:.2f} / {summary['http_call_ms']['p99']:.2f} ms "
                                      "(without the wait for a connection or a batch)"),
        ("answers outside input bounds", f"{summary['outside_bounds']} (must be 0)"),
        ("client CPU", f"{summary['client_cpu_s']:.2f} s ({summary['client_cpu_share']:.0%} of one core)"),
        ("buildings / simulated steps", f"{fleet['buildings']} / {fleet['simulated_steps']}"),
        ("fallback steps", f"{fleet['fallback_steps']}"),
        ("energy per building (mean)", f"{fleet['energy_kwh_mean']:.2f} kWh"),
        ("discomfort per zone (mean / max)", f"{fleet['discomfort_kh_per_zone_mean']:.3f} / "
                                             f"{fleet['discomfort_kh_per_zone_max']:.3f} K h"),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def plot_latency(result: LoadResult, path: Path, *, title: str = "") -> None:
    """``latency.png``: latency of every request over time (failed ones marked), and the latency histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = result.latency_s * 1000.0
    ok = np.asarray([o == "ok" for o in result.outcome], dtype=bool)
    fig, (ax_t, ax_h) = plt.subplots(1, 2, figsize=(13, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    ax_t.plot(result.sent_at_s[ok], ms[ok], ".", ms=2, alpha=0.4, label="answered (as the building sees it)")
    ax_t.plot(result.sent_at_s, result.http_s * 1000.0, ".", ms=1.5, alpha=0.3, color="tab:orange",
              label="the HTTP call alone")
    if (~ok).any():
        ax_t.plot(result.sent_at_s[~ok], ms[~ok], "rx", ms=4, label="error / fallback")
    if ms.size:
        for q, style in zip(PERCENTILES, (":", "--", "-"), strict=True):
            ax_t.axhline(np.percentile(ms, q), color="k", lw=0.8, ls=style, label=f"p{q}")
        bins = np.geomspace(max(ms.min(), 1e-3), max(ms.max(), 1e-3) * 1.01, 60)
        ax_h.hist(ms, bins=bins, color="tab:blue")
        ax_h.set_xscale("log")
    ax_t.set_yscale("log")
    ax_t.set_xlabel("time since start [s]")
    ax_t.set_ylabel("latency [ms]")
    ax_t.legend(fontsize=8, loc="upper right")
    ax_h.set_xlabel("latency [ms]")
    ax_h.set_ylabel("requests")
    for ax in (ax_t, ax_h):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out: Path, result: LoadResult, *, ts: float, **extra: Any) -> dict[str, Any]:
    """Write ``report.json`` and ``latency.png`` into ``out``; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(result, ts=ts, **extra)
    (out / "report.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    plot_latency(result, out / "latency.png", title=f"{summary['requests']['sent']} requests, "
                 f"{summary['throughput_rps']:.0f} req/s, p99 {summary['latency_ms']['p99']:.1f} ms")
    return summary
