"""Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023, Sec. 3.3).

Replanning at the model rate means several chunks cover the same instant; the command is their
weighted mean, w_i = exp(-m * i) with i = 0 the oldest chunk. The default m = -0.5 favours newer
chunks: a fresh plan that sees an obstacle must not be out-voted by stale ones, while a few plans'
jitter is still averaged. Chunks are aligned by their own observation stamps on the robot's
clock, so no clock synchronisation with the server is needed. The weights and the choice of m:
docs/client.md §3. Pure numpy; never imports torch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Optional

import numpy as np

__all__ = ["Chunk", "ensemble", "ChunkBlender", "DEFAULT_M", "DEFAULT_MAX_CHUNKS"]

DEFAULT_M = -0.5
DEFAULT_MAX_CHUNKS = 8
# Step boundaries within 1 ns count as the next step, so floor((tau - stamp) / dt) is not thrown
# off by float rounding exactly at a boundary (e.g. (0.35 - 0.1) / 0.25 = 0.999...).
_EPS = 1e-9


@dataclass(frozen=True, eq=False)
class Chunk:
    """An action chunk.

    Attributes:
        actions: float (h, 2): (v m/s, w rad/s) per step.
        stamp: robot-clock seconds of the observation the chunk was planned from.
        dt: seconds per step (> 0).
        valid_until: robot clock; the chunk never contributes at or after it. At most
            stamp + h*dt (a larger value is clamped to it).
    """

    actions: np.ndarray
    stamp: float
    dt: float
    valid_until: float

    def __post_init__(self):
        a = np.asarray(self.actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
            raise ValueError(f"actions: expected shape (h, 2) with h >= 1, got {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            raise ValueError("actions: values must be finite")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt: must be > 0 seconds, got {self.dt}")
        if not math.isfinite(self.stamp):
            raise ValueError(f"stamp: must be finite, got {self.stamp}")
        end = self.stamp + a.shape[0] * self.dt
        vu = self.valid_until if self.valid_until is not None and math.isfinite(self.valid_until) else end
        object.__setattr__(self, "actions", a)
        object.__setattr__(self, "valid_until", float(min(vu, end)))

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    @classmethod
    def from_plan(cls, plan: Any) -> "Chunk":
        """From a :class:`hydra_client.Plan` (or anything with actions/observation_stamp/dt/valid_until)."""
        return cls(actions=plan.actions, stamp=float(plan.observation_stamp), dt=float(plan.dt),
                   valid_until=float(plan.valid_until))

    def step_at(self, tau: float) -> Optional[int]:
        """The step index covering robot-clock time ``tau``, or None when the chunk does not cover it."""
        if tau >= self.valid_until or tau < self.stamp - _EPS:
            return None
        k = int(math.floor((tau - self.stamp) / self.dt + _EPS))
        return k if 0 <= k < self.horizon else None


def _as_chunk(c: Any) -> Chunk:
    return c if isinstance(c, Chunk) else Chunk.from_plan(c)


def ensemble(chunks: Iterable[Any], tau: float, m: float = DEFAULT_M) -> Optional[np.ndarray]:
    """Temporal ensemble at robot-clock time ``tau``.

    Args:
        chunks: :class:`Chunk` or :class:`hydra_client.Plan` objects, in any order.
        tau: query time, seconds on the robot clock (the clock of the chunks' stamps).
        m: ACT weight exponent; w_i = exp(-m * i) with i = 0 the oldest contributing chunk.

    Returns:
        float64 (2,) = (v m/s, w rad/s), or None when no chunk covers ``tau`` (all expired or not
        yet started): the caller must then stop, never reuse an old command.
    """
    if not math.isfinite(m):
        raise ValueError(f"m: must be finite, got {m}")
    live = []
    for c in chunks:
        c = _as_chunk(c)
        k = c.step_at(tau)
        if k is not None:
            live.append((c.stamp, c.actions[k]))
    if not live:
        return None
    live.sort(key=lambda sa: sa[0])  # stable: equal stamps keep the given order
    acts = np.stack([a for _, a in live])
    i = np.arange(len(live), dtype=np.float64)
    # Shift the exponent so the largest weight is exp(0): no overflow for large |m| * n.
    e = -m * i
    w = np.exp(e - e.max())
    return (w[:, None] * acts).sum(axis=0) / w.sum()


class ChunkBlender:
    """Keeps the most recent chunks and blends them (not thread-safe; DriveSession locks around it).

    Args:
        m: ACT weight exponent (docs/client.md §3; default favours newer chunks).
        max_chunks: at most this many chunks are kept; adding one more evicts the oldest (by stamp).
            8 covers 2 s of replanning at 4 Hz, where newer-favouring weights make older chunks
            negligible anyway, and bounds the per-tick cost.
        metrics: optional :class:`hydra_client.ClientMetrics`; records each chunk's age when it
            first contributes to a command.
    """

    def __init__(self, m: float = DEFAULT_M, max_chunks: int = DEFAULT_MAX_CHUNKS, metrics: Any = None):
        if not math.isfinite(m):
            raise ValueError(f"m: must be finite, got {m}")
        if int(max_chunks) < 1:
            raise ValueError(f"max_chunks: must be >= 1, got {max_chunks}")
        self.m = float(m)
        self.max_chunks = int(max_chunks)
        self._chunks: list[Chunk] = []  # sorted by stamp, oldest first
        self.metrics = metrics
        self._executed: set = set()  # stamps of kept chunks already executed (bounded by max_chunks)

    def __len__(self) -> int:
        return len(self._chunks)

    @property
    def chunks(self) -> tuple:
        """The kept chunks, oldest first."""
        return tuple(self._chunks)

    @property
    def newest(self) -> Optional[Chunk]:
        return self._chunks[-1] if self._chunks else None

    def add(self, chunk: Any) -> Chunk:
        """Add a chunk (or Plan). A chunk with the same stamp as a kept one replaces it (a replan
        from the same observation, e.g. after a goal change, supersedes the earlier one)."""
        c = _as_chunk(chunk)
        self._chunks = [k for k in self._chunks if k.stamp != c.stamp]
        self._executed.discard(c.stamp)  # a replacement is a new plan: its first use counts again
        self._chunks.append(c)
        self._chunks.sort(key=lambda k: k.stamp)
        del self._chunks[:-self.max_chunks]  # evict the oldest beyond the bound
        self._forget_gone()
        return c

    def _forget_gone(self) -> None:
        if self._executed:
            self._executed &= {k.stamp for k in self._chunks}

    def prune(self, tau: float) -> None:
        """Drop chunks that have expired at robot-clock time ``tau``."""
        self._chunks = [k for k in self._chunks if k.valid_until > tau]
        self._forget_gone()

    def clear(self) -> None:
        self._chunks = []
        self._executed = set()

    def command(self, tau: float) -> Optional[np.ndarray]:
        """Blended (v, w) at robot-clock time ``tau``, or None when no kept chunk covers it."""
        self.prune(tau)
        out = ensemble(self._chunks, tau, self.m)
        if self.metrics is not None and out is not None:
            for k in self._chunks:
                if k.stamp not in self._executed and k.step_at(tau) is not None:
                    self._executed.add(k.stamp)
                    self.metrics.plan_age.observe(max(0.0, tau - k.stamp))
        return out
