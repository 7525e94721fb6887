"""Argument checks that raise an error naming the argument, its value and what was expected.

One set for the model's arguments, the datamodule's and the configs' keys: `error` is the
exception type the caller's users catch (ValueError, MotionDataError, ConfigError).
"""

from __future__ import annotations

import math

import numpy as np


def check_int(
    name: str, value: object, minimum: int, *, optional: bool = False, error: type[Exception] = ValueError
) -> int | None:
    """`value` if it is an integer >= minimum (or None when `optional`); else `error`."""
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise error(f"{name}={value!r}: expected an integer >= {minimum}{' or null' if optional else ''}")
    return value  # type: ignore[return-value]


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
