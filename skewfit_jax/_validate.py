"""The range and choice checks every config uses, with one message style:

    <Owner>.<field>=<value> must be <what is allowed>

Each raises `ValueError`; call them from a frozen dataclass's `__post_init__` so a bad
value is refused when the config is built, before anything compiles.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_int(owner: str, name: str, value, low: int = 1, high: int | None = None) -> None:
    """An int (not a bool) in [low, high]."""
    if not _is_int(value) or value < low or (high is not None and value > high):
        allowed = f"an int >= {low}" if high is None else f"an int in [{low}, {high}]"
        raise ValueError(f"{owner}.{name}={value!r} must be {allowed}")


def check_float(owner: str, name: str, value, low: float = -math.inf, high: float = math.inf,
                low_open: bool = False, high_open: bool = False) -> None:
    """A finite int or float in the interval; bounds open or closed."""
    ok = (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
          and (value > low if low_open else value >= low) and (value < high if high_open else value <= high))
    if not ok:
        if math.isinf(low) and math.isinf(high):
            allowed = "a finite float"
        elif math.isinf(high):
            allowed = f"a finite float {'>' if low_open else '>='} {low:g}"
        elif math.isinf(low):
            allowed = f"a finite float {'<' if high_open else '<='} {high:g}"
        else:
            allowed = f"a finite float in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ValueError(f"{owner}.{name}={value!r} must be {allowed}")


def check_choice(owner: str, name: str, value, allowed: Iterable[Any]) -> None:
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(f"{owner}.{name}={value!r} must be one of {allowed}")


def check_bool(owner: str, name: str, value) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{owner}.{name}={value!r} must be a bool")


def check_sizes(owner: str, name: str, value) -> None:
    """A non-empty tuple of ints >= 1 (a tuple, so the config stays hashable for jit)."""
    if not isinstance(value, tuple) or not value or not all(_is_int(v) and v >= 1 for v in value):
        raise ValueError(f"{owner}.{name}={value!r} must be a non-empty tuple of ints >= 1")
