"""The load test, ``python -m emulator loadtest``: many virtual buildings, each closing its own loop against one
service at once (``engine.py``), and its report: report.json, a table, latency.png (``report.py``).
"""

from emulator._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "engine": ("FleetConfig", "LoadConfig", "LoadResult", "LoadTestError", "make_fleet", "open_client", "run_fleet"),
    "report": ("format_table", "write_report"),
})
