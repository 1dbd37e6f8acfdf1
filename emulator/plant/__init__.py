"""The plant: the thermal envelope (``envelope.py``, and its ``.npz`` format), the built-in six-zone house
(``six_zone_house.py``), boiler and radiators (``hydronics.py``), typical-year weather (``weather.py``), the
disturbance trajectories (``disturbances.py``) and the building they make, stepped with sensor noise
(``simulator.py``: ``Building.step(u, d) -> y``). Imports nothing else of the emulator. docs/emulator.md.
"""

from emulator._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "simulator": ("Building", "BuildingError"),
    "envelope": ("Envelope", "EnvelopeError", "load_envelope", "save_envelope"),
    "six_zone_house": ("builtin_house",),
    "hydronics": ("Hydronics", "HydronicsError"),
    "weather": ("WeatherError",),
    "disturbances": ("DisturbanceError", "Disturbances", "builtin_disturbances", "load_disturbances"),
})
