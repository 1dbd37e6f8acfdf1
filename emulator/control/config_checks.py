"""Checks of a settings dataclass's number fields, with the error naming ``Class.field`` and what was expected."""

from __future__ import annotations

import math
from collections.abc import Callable

__all__ = ["require_nonnegative", "require_positive"]


def require_positive(settings: object, *names: str) -> None:
    """Raise ValueError unless every field ``names`` of ``settings`` is a finite number > 0."""
    _require(settings, names, bound="> 0", ok=lambda value: value > 0)


def require_nonnegative(settings: object, *names: str) -> None:
    """Raise ValueError unless every field ``names`` of ``settings`` is a finite number >= 0."""
    _require(settings, names, bound=">= 0", ok=lambda value: value >= 0)


def _require(settings: object, names: tuple[str, ...], *, bound: str, ok: Callable[[float], bool]) -> None:
    for name in names:
        value = getattr(settings, name)
        if not (math.isfinite(value) and ok(value)):
            raise ValueError(f"{type(settings).__name__}.{name} must be a finite number {bound}, got {value}")
