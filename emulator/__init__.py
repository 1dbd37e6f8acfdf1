"""White-box emulator of a multi-zone hydronically heated house, its weather, and the closed-loop clients.

Sub-packages, each importing only those before it:

* ``plant``: envelope, built-in house, hydronics, weather, disturbances, and the ``Building`` they make;
* ``control``: what a controller sees (``Observation``), the rule-based and oracle MPC controllers, and the plain
  HTTP client of the served DPC law;
* ``loop``: the closed-loop harness, comfort bounds, KPIs and the report of a run;
* ``identification``: the system-identification dataset (``generate``);
* ``loadtest``: many virtual buildings against one service;
* ``cli``: the commands, ``python -m emulator <command> --help``.
"""
