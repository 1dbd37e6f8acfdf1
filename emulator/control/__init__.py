"""The controllers of the closed loop and what they see: the :class:`Observation` of a step and the
``Controller`` protocol ``step(obs) -> u_traj`` (``observation.py``), the rule-based baseline (``rbc.py``), the
oracle MPC on the true envelope (``mpc.py``) and the plain HTTP client of the served DPC law (``client.py``).
Imports the plant and ``service.schemas`` (the API, defined once).
"""

from emulator._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "observation": ("Controller", "Observation"),
    "rbc": ("RbcConfig", "RuleBasedController"),
    "mpc": ("MpcConfig", "OracleMpc"),
    "client": ("ClientError", "ControlClient"),
})
