"""The emulator's public surface: each package exports a few names, lazily; ``__all__`` lists exactly the public
definitions of each module; envelopes validate themselves."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import emulator
from emulator.plant.envelope import Envelope, EnvelopeError

MODULES = sorted(m.name for m in pkgutil.walk_packages(emulator.__path__, "emulator.")
                 if not m.ispkg and m.name != "emulator.__main__")

PACKAGES: dict[str, set[str]] = {
    "emulator.plant": {"Building", "BuildingError", "DisturbanceError", "Disturbances", "Envelope", "EnvelopeError",
                       "Hydronics", "HydronicsError", "WeatherError", "builtin_disturbances", "builtin_house",
                       "load_disturbances", "load_envelope", "save_envelope"},
    "emulator.control": {"ClientError", "ControlClient", "Controller", "MpcConfig", "Observation", "OracleMpc",
                         "RbcConfig", "RuleBasedController"},
    "emulator.identification": {"EXCITATIONS", "DatasetError", "ExcitationConfig", "generate_dataset",
                                "plot_dataset", "write_dataset"},
    "emulator.loop": {"ComfortConfig", "ComfortError", "KpiError", "Kpis", "LoopError", "LoopPlant", "ReportError",
                      "RunReport", "compute_kpis", "comfort_bounds", "read_trajectory", "run_and_report", "run_loop"},
    "emulator.loadtest": {"FleetConfig", "LoadConfig", "LoadResult", "LoadTestError", "format_table", "make_fleet",
                          "open_client", "run_fleet", "write_report"},
    "emulator.cli": set(),
}


@pytest.mark.parametrize("name", MODULES, ids=MODULES)
def test_all_lists_the_public_definitions(name: str) -> None:
    module = importlib.import_module(name)
    defined = {key for key, value in vars(module).items() if not key.startswith("_")
               and (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == name}
    assert defined <= set(module.__all__)
    assert all(hasattr(module, key) for key in module.__all__)


@pytest.mark.parametrize("name", sorted(PACKAGES), ids=sorted(PACKAGES))
def test_each_package_exports_a_few_names_of_its_own_modules(name: str) -> None:
    package = importlib.import_module(name)
    assert set(package.__all__) == PACKAGES[name]
    submodules = {m.name for m in pkgutil.iter_modules(package.__path__)}
    assert not submodules & PACKAGES[name]  # importing such a submodule would bind its name to the module
    for key in package.__all__:
        homes = [importlib.import_module(f"{name}.{sub}") for sub in sorted(submodules)]
        homes = [module for module in homes if key in module.__all__]
        assert len(homes) == 1 and getattr(package, key) is getattr(homes[0], key), key
    assert set(package.__all__) <= set(dir(package))
    with pytest.raises(AttributeError, match=f"module '{name}' has no attribute 'nothing'"):
        package.nothing  # noqa: B018


def test_a_package_imports_a_module_when_one_of_its_names_is_used() -> None:
    script = ("import sys\n"
              "from emulator.control import RuleBasedController\n"
              "from emulator.loop import run_loop\n"
              "print(sorted(m for m in sys.modules if m in ('cvxpy', 'httpx', 'emulator.control.mpc', "
              "'emulator.control.client', 'emulator.loop.run', 'emulator.plant.weather')))\n"
              "from emulator.control import OracleMpc\n"
              "print('cvxpy' in sys.modules)\n")
    result = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1],
                            capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.split("\n")[:2] == ["[]", "True"]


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
