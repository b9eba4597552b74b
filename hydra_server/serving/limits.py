"""Per-server limits on what clients control, beyond the per-message ones in :mod:`.wire` and
:mod:`.planners` (message size, history length, image size, path length, N, B, Imagine steps).

Every limit is refused with RESOURCE_EXHAUSTED and a message naming the limit and its value, so a
robot's log says what to change; none of them is reached by a robot using the paper's settings.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

__all__ = ["ServingLimits", "LimitExceeded", "RateLimiter", "StreamSlots"]


class LimitExceeded(Exception):
    """A client went past a serving limit (RESOURCE_EXHAUSTED on the wire)."""


@dataclass(frozen=True)
class ServingLimits:
    # Open Imagine + Drive streams per client (its token's robot, or its address without tokens):
    # a robot needs one Drive session and the odd Imagine; 8 leaves room for reconnect overlap.
    max_streams_per_client: int = 8
    # Open streams over all clients: each holds K decoded observations (~K x 150 KB at 224^2).
    max_streams: int = 64
    # Drive observations per second per session: 5x the model's 4 Hz. More cannot be planned on
    # (latest wins) and only costs decoding.
    max_observation_hz: float = 20.0
    # Burst allowance of that rate: a reconnect replays up to K observations at once.
    observation_burst: int = 16

    def __post_init__(self):
        for name in ("max_streams_per_client", "max_streams", "observation_burst"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}={v!r} is invalid: expected an integer >= 1")
        v = self.max_observation_hz
        if not isinstance(v, (int, float)) or not v > 0 or v == float("inf"):
            raise ValueError(f"max_observation_hz={v!r} is invalid: expected a finite rate > 0 Hz")


class RateLimiter:
    """Token bucket: ``rate`` events per second on average, ``burst`` at once."""

    def __init__(self, rate: float, burst: int, clock=time.monotonic):
        self.rate, self.burst, self.clock = float(rate), float(burst), clock
        self.level = float(burst)
        self.last = clock()

    def allow(self) -> bool:
        now = self.clock()
        self.level = min(self.burst, self.level + (now - self.last) * self.rate)
        self.last = now
        if self.level >= 1.0:
            self.level -= 1.0
            return True
        return False


class StreamSlots:
    """Counts open streams per client and in total (event loop only: no locking)."""

    def __init__(self, limits: ServingLimits):
        self.limits = limits
        self.per_client: dict[str, int] = {}
        self.total = 0

    def acquire(self, client: str) -> None:
        lim = self.limits
        n = self.per_client.get(client, 0)
        if n >= lim.max_streams_per_client:
            raise LimitExceeded(f"streams: this client already has {n} open Imagine/Drive streams, the limit "
                                f"is {lim.max_streams_per_client}; close one first")
        if self.total >= lim.max_streams:
            raise LimitExceeded(f"streams: the server has {self.total} open streams, its limit; retry later")
        self.per_client[client] = n + 1
        self.total += 1

    def release(self, client: str) -> None:
        n = self.per_client.get(client, 0) - 1
        if n > 0:
            self.per_client[client] = n
        else:
            self.per_client.pop(client, None)
        self.total = max(0, self.total - 1)
