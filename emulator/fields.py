"""Checks of a settings dataclass's number fields, with the error naming ``Class.field`` and what was expected."""

from __future__ import annotations

import math

__all__ = ["require_nonnegative", "require_positive"]


def require_positive(settings: object, *names: str) -> None:
    """Raise ValueError unless every field ``names`` of ``settings`` is a finite number > 0."""
    for name in names:
        value = getattr(settings, name)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{type(settings).__name__}.{name} must be a finite number > 0, got {value}")


def require_nonnegative(settings: object, *names: str) -> None:
    """Raise ValueError unless every field ``names`` of ``settings`` is a finite number >= 0."""
    for name in names:
        value = getattr(settings, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{type(settings).__name__}.{name} must be a finite number >= 0, got {value}")
