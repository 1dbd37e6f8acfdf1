"""argparse ``type=`` checks for the commands' numeric options: an option outside its range is refused by argparse
with the option's name ("argument --days: expected a finite number > 0, got 'inf'"), before any work."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["finite_float", "nonnegative_float", "nonnegative_int", "positive_float", "positive_int", "utc_offset_hours"]


def _number(kind: type, test: Callable[[float], bool], expected: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not (math.isfinite(value) and test(value)):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    parse.__name__ = expected  # argparse names the type in its own messages
    return parse


finite_float = _number(float, lambda v: True, "a finite number")
positive_float = _number(float, lambda v: v > 0, "a finite number > 0")
nonnegative_float = _number(float, lambda v: v >= 0, "a finite number >= 0")
positive_int = _number(int, lambda v: v >= 1, "an integer >= 1")
nonnegative_int = _number(int, lambda v: v >= 0, "an integer >= 0")
utc_offset_hours = _number(float, lambda v: -14.0 <= v <= 14.0, "a number of hours from -14 to 14")
