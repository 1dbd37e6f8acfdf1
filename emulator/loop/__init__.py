"""The closed loop: the harness that steps any controller on the plant (``harness.py``), the occupants' comfort
bounds (``comfort.py``), the KPIs (``kpis.py``), the run's record (``trajectory.py``: trajectory.csv, kpis.json,
plot.png) and one reported run of a controller, what ``python -m emulator loop`` does (``run.py``).
"""

from emulator._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "harness": ("LoopError", "run_loop"),
    "run": ("LoopPlant", "RunReport", "run_and_report"),
    "comfort": ("ComfortConfig", "ComfortError", "comfort_bounds"),
    "kpis": ("KpiError", "Kpis", "compute_kpis"),
    "trajectory": ("ReportError", "read_trajectory"),
})
