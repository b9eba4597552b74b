"""What the hydra-bench commands (:mod:`.cli`, :mod:`.capacity`) share: comma-separated integer
flags and strict JSON reports."""

from __future__ import annotations

import json
import math

__all__ = ["int_list", "write_json"]


def _finite_json(x):
    """NaN/inf -> None, so the JSON is strict."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_json(v) for v in x]
    return x


def write_json(path, rep: dict) -> None:
    """``rep`` as strict JSON (NaN/inf as null) to ``path``."""
    with open(path, "w") as f:
        json.dump(_finite_json(rep), f, indent=2)


def int_list(text: str) -> list[int] | None:
    """"1,2,4" -> [1, 2, 4]; None if any entry is not an integer >= 1 or there are none."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        return None
    return values if values and min(values) >= 1 else None

