"""Plans timed between matmul probes, so a ratio to the hardware holds on a shared machine.

A plan's roofline ratio divides its time by the time its FLOPs take at the matmul rate. Probed once,
apart from the plans, that rate and the plans' times drift apart with whatever else the machine runs
(docs/benchmarking.md §3), so the ratio moved from run to run. Here the probe runs before the first
plan and after each one (probe, plan, probe, plan, ..., probe): each plan is set against the mean
rate of the two probes around it, and the report is the median of those paired values with their
spread (interquartile range and extremes).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..timing import sync
from .flops import MatmulProbe

__all__ = ["Paired", "interleaved", "spread"]


@dataclass
class Paired:
    """One timed plan and the matmul rate around it."""

    value: Any  # what the plan function returned
    ms: float  # the plan's wall-clock time
    gflops: float  # the mean rate of the probes just before and just after it
    t0: float  # perf_counter() at the plan's start and end
    t1: float


def interleaved(plan: Callable[[], Any], probe: MatmulProbe, repeats: int, warmup: int = 0) -> list[Paired]:
    """``warmup`` untimed plans, then ``repeats`` plans each between two probes (a probe is shared
    by the plans on either side of it)."""
    for _ in range(warmup):
        plan()
    dev = probe.device
    before = probe.gflops()
    out = []
    for _ in range(repeats):
        sync(dev)
        t0 = time.perf_counter()
        value = plan()
        sync(dev)
        t1 = time.perf_counter()
        after = probe.gflops()
        out.append(Paired(value, (t1 - t0) * 1e3, (before + after) / 2, t0, t1))
        before = after
    return out


def spread(values) -> dict:
    """Median, quartiles and extremes of paired values: ``{"median", "q25", "q75", "min", "max", "n"}``."""
    a = np.asarray(list(values), dtype=float)
    q25, median, q75 = np.percentile(a, [25, 50, 75])
    return {"median": float(median), "q25": float(q25), "q75": float(q75), "min": float(a.min()),
            "max": float(a.max()), "n": int(a.size)}
