"""Argument checks that raise `ValueError` naming the argument, its value and what was expected."""

from __future__ import annotations

import math


def check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}={value!r}: expected an integer >= {minimum}")
    return value


def check_power_of_two(name: str, value: object) -> int:
    check_int(name, value, 1)
    if value & (value - 1):  # type: ignore[operator]
        raise ValueError(f"{name}={value!r}: expected a power of two (1, 2, 4, 8, ...)")
    return value  # type: ignore[return-value]


def check_float(name: str, value: object, low: float, high: float, *, high_open: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = low <= value < high if high_open else low <= value <= high
    if not ok:
        bracket = ")" if high_open else "]"
        raise ValueError(f"{name}={value!r}: expected a number in [{low}, {high}{bracket}")
    return float(value)  # type: ignore[arg-type]
