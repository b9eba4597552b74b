"""A robot control loop on a DriveSession in a thread (:class:`Robot`), a tap on the session's Drive
replies (:class:`ReplyTap`) and a poll (:func:`wait_until`): what tests/test_link_faults.py and
benchmarks/link_faults.py drive a real server with."""
from __future__ import annotations

import threading
import time

__all__ = ["ReplyTap", "Robot", "wait_until"]


def wait_until(pred, timeout: float, poll: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


class Robot:
    """A robot control loop in a thread: ``command()`` at ``rate`` Hz, an observation every
    ``send_every`` ticks (40 Hz / 10 = the model's 4 Hz), all on ``time.monotonic`` (the session's
    clock). Records the commands, the stamps sent and the stamps of every chunk the blender held
    at a command (a plan that never shows up there was never executed)."""

    def __init__(self, session, size: int = 16, rate: float = 40.0, send_every: int = 10, seed: int = 1):
        import numpy as np

        self._np = np
        self.session, self.size, self.period, self.send_every = session, size, 1.0 / rate, send_every
        self.trace: list = []          # (t, v, w, stopping): stopping = the deadman, not a plan, gave it
        self.sent: list = []           # observation stamps, in order
        self.executed: set = set()     # stamps of chunks held by the blender at some command
        self.rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._loop, name="robot", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        from hydra_client import observation

        i, x, cmd = 0, 0.0, (0.0, 0.0)
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if i % self.send_every == 0:
                img = self.rng.integers(0, 255, (self.size, self.size, 3), dtype=self._np.uint8)
                self.session.send_observation(observation(now, img, (x, 0.0, 0.0), cmd))
                with self._lock:
                    self.sent.append(now)
            cmd = self.session.command(now)
            stopping = self.session.deadman.stopping  # only this thread calls command()
            held = {c.stamp for c in self.session.chunks}
            x += cmd[0] * self.period
            with self._lock:
                self.trace.append((now, cmd[0], cmd[1], stopping))
                self.executed |= held
            i += 1
            nxt += self.period
            time.sleep(max(0.0, nxt - time.monotonic()))

    def since(self, t: float) -> list:
        with self._lock:
            return [r for r in self.trace if r[0] >= t]

    def first_zero_after(self, t: float) -> float | None:
        """Time of the first command at or after ``t`` from which the command stays exactly zero
        (up to the newest record), or None."""
        rows = self.since(t)
        t0 = None
        for r in rows:
            if r[1] == 0.0 and r[2] == 0.0:
                t0 = r[0] if t0 is None else t0
            else:
                t0 = None
        return t0

    def first_moving_after(self, t: float) -> float | None:
        for r in self.since(t):
            if r[1] != 0.0 or r[2] != 0.0:
                return r[0]
        return None

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)


class ReplyTap:
    """Records every Drive reply a DriveSession handles: (arrival, observation_stamp, valid_until,
    outcome), outcome one of accepted / stale / late / invalid (from the session's counters).
    Install on a session created with ``start=False``, then call ``session.start()``."""

    OUTCOMES = (("plans_accepted", "accepted"), ("plans_ignored_stale", "stale"),
                ("plans_ignored_late", "late"), ("plans_invalid", "invalid"))

    def __init__(self, session):
        self.replies: list = []
        self._lock = threading.Lock()
        orig = session._on_response  # called only from the session's stream thread

        def tapped(resp, conn):
            before = session.stats()
            out = orig(resp, conn)
            t = session._clock()  # just after the session read its clock: late means t >= valid_until
            after = session.stats()
            kind = next((name for field, name in self.OUTCOMES
                         if getattr(after, field) > getattr(before, field)), "other")
            with self._lock:
                self.replies.append((t, resp.plan.observation_stamp, resp.plan.valid_until, kind))
            return out

        session._on_response = tapped

    def of(self, kind: str, since: float = float("-inf")) -> list:
        with self._lock:
            return [r for r in self.replies if r[3] == kind and r[0] >= since]
