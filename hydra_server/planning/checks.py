"""Validation helpers shared by the planner configs: errors name the field and the bad value."""

from __future__ import annotations

import math

__all__ = ["config_error", "is_int", "is_finite", "number_pair"]


def config_error(prefix: str, field: str, value, expected: str) -> ValueError:
    return ValueError(f"{prefix}.{field}={value!r} is invalid: expected {expected}")


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def number_pair(prefix: str, field: str, value, positive: bool) -> tuple[float, float]:
    """A pair (v, w) of finite numbers (> 0 when ``positive``)."""
    try:
        a, b = (float(x) for x in value)
    except (TypeError, ValueError):
        raise config_error(prefix, field, value, "a pair of numbers (v, w)") from None
    if not (math.isfinite(a) and math.isfinite(b)) or (positive and not (a > 0 and b > 0)):
        raise config_error(prefix, field, value, "a pair of finite numbers" + (" > 0" if positive else ""))
    return a, b
