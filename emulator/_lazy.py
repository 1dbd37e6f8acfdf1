"""Lazy package surfaces: a sub-package names its public API in ``__init__.py`` and imports each name on first use.

``from emulator.control import OracleMpc`` imports ``emulator.control.mpc`` (and cvxpy) then, not before: a module
that needs only the rule-based controller does not pay for the MPC's solver, and importing one module of a package
costs what it did when the modules sat side by side. Inside the emulator, modules import from the module that
defines a name (``from emulator.control.rbc import RuleBasedController``), so the packages import one way
(plant <- control <- loop <- identification, loadtest <- cli) and never through an ``__init__``.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping, Sequence

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, Sequence[str]]
                 ) -> tuple[list[str], Callable[[str], object], Callable[[], list[str]]]:
    """``(__all__, __getattr__, __dir__)`` of ``package`` (PEP 562), which exports, per submodule, the names
    ``exports[submodule]`` that it defines. An exported name must not be a submodule's name: importing the
    submodule would bind its name in the package to the module."""
    home = {name: f"{package}.{module}" for module, names in exports.items() for name in names}

    def __getattr__(name: str) -> object:
        if name not in home:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(home[name]), name)
        setattr(sys.modules[package], name, value)  # the next look-up finds it without this function
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(home))

    return sorted(home), __getattr__, __dir__
