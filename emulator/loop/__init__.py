"""The closed loop: the harness, comfort bounds, KPIs, and the report of a run."""
