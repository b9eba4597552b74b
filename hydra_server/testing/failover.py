"""A Drive session losing its server in a fleet (:class:`~.fleet.Fleet`): the robot loop of
:mod:`.robot_loop` drives, the server holding the stream is killed, and the episode records when
the deadman took over, when the command reached zero and when a fresh plan of another server
drove the robot again. What tests/test_fleet.py asserts and benchmarks/failover.py times.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from .robot_loop import ReplyTap, Robot, wait_until

__all__ = ["DriveFailover", "FailoverTimes"]


@dataclass(frozen=True)
class FailoverTimes:
    """One failover, in seconds from the kill (None: did not happen)."""

    last_message: float             # the dead server's last reply (<= 0)
    bound: float                    # the deadman's bound: zero from here on unless a fresh plan came first
    deadman: float | None        # the first command the deadman gave
    zero: float | None           # the first command at exactly zero
    fresh_plan: float | None     # the first plan accepted from the new stream arrived
    fresh_command: float | None  # the first command blended with it
    before: int                     # index of the server that held the stream
    after: int | None            # the one holding it afterwards
    trace: tuple                    # the robot's (t, v, w, deadman in control) from the kill on


class DriveFailover:
    """A client over every server of ``fleet`` and a Drive session on it with a robot loop
    (``session`` keywords: deadman, backoff_*, ...). :meth:`kill` kills the server holding the
    stream, :meth:`times` waits for the new stream's first plan and returns the
    :class:`FailoverTimes`; :meth:`close` ends it all."""

    def __init__(self, fleet, wait: float = 15.0, **session):
        from hydra_client import HydraClient

        self.fleet, self.wait = fleet, wait
        self.client = HydraClient(fleet.target, timeout=wait)
        self.session = self.client.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4,
                                         start=False, **session)
        self.dm = self.session.deadman
        self.tap = ReplyTap(self.session)
        self.session.start()
        self.robot = Robot(self.session)
        self.before: int | None = None
        self.t_kill = float("nan")

    def holder(self) -> int | None:
        """Index of the live server with the session's stream open."""
        for i, s in enumerate(self.fleet):
            if s.alive and s.value("hydra_drive_sessions_active") >= 1:
                return i
        return None

    def moving(self, n: int = 3) -> bool:
        """Until ``n`` plans were accepted and the deadman is not in control."""
        return wait_until(lambda: self.session.stats().plans_accepted >= n and not self.dm.stopping, self.wait)

    def kill(self) -> None:
        """Kill the server holding the stream (:meth:`times` measures from here)."""
        self.before = self.holder()
        if self.before is None:
            raise RuntimeError(f"no server holds the stream: {self.session.stats()}")
        self.t_kill = time.monotonic()
        self.fleet[self.before].kill()  # cuts at once; returns once the server's threads are joined

    def fresh(self) -> list:
        """Replies accepted from a stream opened after the kill."""
        return self.tap.of("accepted", since=self.t_kill)

    def times(self, settle: float = 0.3) -> FailoverTimes:
        """Wait for a fresh plan (up to ``wait``) and ``settle`` seconds more, then read the episode."""
        wait_until(lambda: self.fresh(), self.wait)
        time.sleep(settle)
        t_kill = self.t_kill
        last = max(r[0] for r in self.tap.replies if r[0] <= t_kill)
        fresh = self.fresh()
        fresh_at = fresh[0][0] if fresh else None
        # The deadman ramps from the last command it passed through, at the latest when the link
        # counts as down: bound its ramp by the fastest command of the second before.
        link_down = min(last + self.dm.link_timeout, fresh_at if fresh_at is not None else float("inf"))
        recent = [r for r in self.robot.since(t_kill - 1.0) if r[0] <= link_down]
        v = max((abs(r[1]) for r in recent), default=0.0)
        w = max((abs(r[2]) for r in recent), default=0.0)
        rows = self.robot.since(t_kill)
        deadman = next((r[0] for r in rows if r[3]), None)
        zero = next((r[0] for r in rows if r[1] == 0.0 and r[2] == 0.0), None)
        fresh_cmd = None if fresh_at is None else next((r[0] for r in rows if r[0] >= fresh_at and not r[3]), None)

        def rel(t):
            return None if t is None else t - t_kill
        return FailoverTimes(last_message=last - t_kill,
                             bound=last + self.dm.link_timeout + self.dm.stop_time_bound(v, w) - t_kill,
                             deadman=rel(deadman), zero=rel(zero), fresh_plan=rel(fresh_at),
                             fresh_command=rel(fresh_cmd), before=self.before, after=self.holder(),
                             trace=tuple((t - t_kill, v, w, s) for t, v, w, s in rows))

    def close(self) -> None:
        self.robot.stop()
        self.session.close()
        self.client.close()
