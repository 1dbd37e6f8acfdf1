"""The emulator's public surface: ``__all__`` lists exactly the public definitions; envelopes validate themselves."""

from __future__ import annotations

import importlib
import inspect

import numpy as np
import pytest

from emulator.plant.envelope import Envelope, EnvelopeError

MODULES = ["emulator.plant.envelope", "emulator.plant.six_zone_house", "emulator.plant.hydronics",
           "emulator.plant.weather", "emulator.plant.disturbances", "emulator.plant.simulator",
           "emulator.identification.dataset", "emulator.identification.plot", "emulator.cli.generate",
           "emulator.loop.run", "emulator.cli.loop", "emulator.cli.option_types", "emulator.control.client",
           "emulator.control.config_checks"]


@pytest.mark.parametrize("name", MODULES, ids=MODULES)
def test_all_lists_the_public_definitions(name: str) -> None:
    module = importlib.import_module(name)
    defined = {key for key, value in vars(module).items() if not key.startswith("_")
               and (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == name}
    assert defined <= set(module.__all__)
    assert all(hasattr(module, key) for key in module.__all__)


def _small(**override: object) -> Envelope:
    fields: dict[str, object] = dict(A=np.diag([0.9, 0.8]), B=np.array([[1e-3], [0.0]]), E=np.array([[0.1], [0.2]]),
                                     C=np.array([[1.0, 0.0]]), ts=900.0, zone_names=("room",),
                                     disturbance_names=("ambient_temperature",), ambient_index=0,
                                     q_max=np.array([1000.0]), x0=np.full(2, 20.0))
    fields.update(override)
    return Envelope(**fields)  # type: ignore[arg-type]


@pytest.mark.parametrize(("override", "message"), [
    (dict(A=np.diag([1.01, 0.5])), r"A must be stable \(spectral radius < 1 in discrete time\), got 1.01"),
    (dict(C=np.ones((2, 2))), r"C must have shape \(nz, nx\) = \(1, 2\), got \(2, 2\)"),
    (dict(q_max=np.array([0.0])), r"q_max must be > 0 W for every zone, got \[0.0\]"),
    (dict(ambient_index=3), r"ambient_index must be in \[0, 1\), got 3"),
    (dict(zone_names=("a", "b")), r"zone_names must be 1 distinct names"),
    (dict(x0=np.array([np.nan, 1.0])), "x0 must be finite"),
], ids=["unstable", "C_shape", "q_max", "ambient_index", "zone_names", "x0_nan"])
def test_envelope_validates_its_fields(override: dict, message: str) -> None:
    with pytest.raises(EnvelopeError, match=message):
        _small(**override)
    assert _small().nx == 2 and _small().temperature_disturbances == (0,)
