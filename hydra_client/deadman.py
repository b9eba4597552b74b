"""Deadman: the robot never keeps moving on a stale plan or a dead link (docs/DESIGN.md §6).

While the blended command is valid and the link alive, it passes through unchanged; otherwise
the deadman ramps linearly to zero from the last command it sent, both components on one ramp
(so the robot stops along the arc it was driving) and each within its own deceleration bound.
It never outputs a command from the expired plan, reaches exactly zero within a documented time,
and passes the first valid command through again. The ramp and its bounds: docs/client.md §5.
Times are seconds on the control loop's robot clock. Pure Python; never imports torch.
"""
from __future__ import annotations

import math
from typing import Any, Optional, Sequence

__all__ = ["Deadman"]


class Deadman:
    """Bounded-deceleration stop on plan expiry or link loss.

    Args:
        max_decel_v: linear deceleration bound while stopping, m/s^2 (> 0).
        max_decel_w: angular deceleration bound while stopping, rad/s^2 (> 0).
        link_timeout: seconds without any message from the server after which the link counts as
            down (> 0). See :meth:`link_alive`.
        metrics: optional :class:`hydra_client.ClientMetrics`: counts commands and stops.
    """

    def __init__(self, max_decel_v: float = 1.0, max_decel_w: float = 2.0, link_timeout: float = 0.5,
                 metrics: Any = None):
        for name, val in (("max_decel_v", max_decel_v), ("max_decel_w", max_decel_w), ("link_timeout", link_timeout)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {val!r}")
        self.max_decel_v = float(max_decel_v)
        self.max_decel_w = float(max_decel_w)
        self.link_timeout = float(link_timeout)
        self._last = (0.0, 0.0)             # last command sent
        self._last_time: Optional[float] = None
        self._ramp: Optional[tuple] = None  # (t0, v0, w0, T) while stopping
        self.stops = 0                      # ramps started from a moving command
        self.metrics = metrics

    # ----------------------------------------------------------------------------------------
    def link_alive(self, now: float, last_message_at: Optional[float]) -> bool:
        """True when a server message arrived within ``link_timeout`` seconds before ``now``."""
        return last_message_at is not None and (now - last_message_at) <= self.link_timeout

    def stop_time_bound(self, v: float, w: float = 0.0) -> float:
        """Seconds the ramp from (v, w) takes to reach zero: max(|v|/max_decel_v, |w|/max_decel_w)."""
        return max(abs(v) / self.max_decel_v, abs(w) / self.max_decel_w)

    @property
    def stopping(self) -> bool:
        """True while the deadman (not a plan) is in control: ramping or holding zero."""
        return self._ramp is not None

    @property
    def last_command(self) -> tuple:
        return self._last

    def reset(self) -> None:
        """Forget the last command (the robot is known to be at rest)."""
        self._last, self._last_time, self._ramp = (0.0, 0.0), None, None

    # ----------------------------------------------------------------------------------------
    def step(self, now: float, command: Optional[Sequence[float]], link_ok: bool = True) -> tuple:
        """The (v m/s, w rad/s) to send at robot-clock time ``now``.

        Args:
            now: control-loop time, seconds (robot clock).
            command: the blended (v, w) from valid chunks, or None when no valid chunk covers now
                (the newest plan has expired). A non-finite command counts as None.
            link_ok: False when the server link is down (no message for ``link_timeout``).
        """
        valid = command is not None and link_ok
        if valid:
            v, w = float(command[0]), float(command[1])
            valid = math.isfinite(v) and math.isfinite(w)
        if valid:
            self._ramp = None
            out = (v, w)
        else:
            if self._ramp is None:
                v0, w0 = self._last
                t0 = self._last_time if self._last_time is not None else now
                T = self.stop_time_bound(v0, w0)
                self._ramp = (t0, v0, w0, T)
                if T > 0:
                    self.stops += 1
                    if self.metrics is not None:
                        self.metrics.deadman_stops.labels(reason="stale" if link_ok else "link").inc()
            t0, v0, w0, T = self._ramp
            frac = 1.0 if T <= 0 else max(0.0, now - t0) / T
            s = 0.0 if frac >= 1.0 - 1e-9 else 1.0 - frac  # exactly zero at the bound despite rounding
            out = (v0 * s, w0 * s)
        self._last = out
        if self.metrics is not None:
            self.metrics.commands.inc()
        # Clock steps backwards are not elapsed time: keep the latest time seen.
        self._last_time = now if self._last_time is None else max(now, self._last_time)
        return out
