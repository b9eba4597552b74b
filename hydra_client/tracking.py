"""Follow the plans' pose paths at the control rate, with odometry feedback.

An action chunk executed open loop realises its plan only as well as the robot's response matches
the unicycle model; a drifting robot falls off the path. :class:`PathTracker` keeps every live
plan's pose path in the odometry frame, ensembles them (ACT weights) at a lookahead point and
steers onto it with Eq. arc. Like the blender it answers None when no plan covers the time: the
caller must stop (:class:`hydra_client.Deadman`), never reuse an old command. Details:
docs/client.md §4. Pure numpy; never imports torch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np

from .blending import DEFAULT_M, DEFAULT_MAX_CHUNKS

__all__ = ["PathTracker", "arc_command", "DEFAULT_LOOKAHEAD_S"]

# 0.5 s = two plan steps at 4 Hz: far enough that a few cm of lateral error do not swing the
# heading, near enough that the arc stays on a 3 s plan's curve.
DEFAULT_LOOKAHEAD_S = 0.5
MIN_ARC_SPEED = 0.2  # m/s; the same rule as the server's hydra_server.planning.kinematics


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def arc_command(lx: float, ly: float, dyaw: float, duration: float,
                min_speed: float = MIN_ARC_SPEED) -> tuple[float, float]:
    """Eq. arc: (v, w) of the constant arc from the origin (heading +x) through (lx, ly) in
    ``duration`` s; a chord below ``min_speed * duration`` turns by ``dyaw`` instead."""
    chord = math.hypot(lx, ly)
    if chord < min_speed * duration:
        return max(lx, 0.0) / duration, _wrap(dyaw) / duration
    phi = max(-math.pi, min(math.pi, 2.0 * math.atan2(ly, lx)))
    half = phi / 2
    ratio = half / math.sin(half) if abs(half) > 1e-6 else 1.0
    return chord * ratio / duration, phi / duration


@dataclass(frozen=True, eq=False)
class _Path:
    stamp: float
    dt: float
    valid_until: float
    poses: np.ndarray  # (h + 1, 3) odometry frame; row 0 = the planned-from pose at ``stamp``

    def at(self, tau: float) -> np.ndarray:
        """The reference pose at robot-clock tau (clamped to the path's ends)."""
        s = min(max((tau - self.stamp) / self.dt, 0.0), self.poses.shape[0] - 1.0)
        k = min(int(s), self.poses.shape[0] - 2)
        f = s - k
        a, b = self.poses[k], self.poses[k + 1]
        return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * _wrap(b[2] - a[2])])

    def covers(self, tau: float) -> bool:
        return self.stamp - 1e-9 <= tau < self.valid_until


class PathTracker:
    """Ensemble of the newest plans' pose paths and an arc controller onto it (not thread-safe).

    Args:
        m: ACT weight exponent over the live paths (see :mod:`hydra_client.blending`).
        max_chunks: at most this many paths are kept (the oldest by stamp is evicted).
        lookahead: seconds ahead on the ensembled path the arc aims at.
        max_speed: optional cap on |v| (m/s); the robot's own limits apply anyway.
    """

    def __init__(self, m: float = DEFAULT_M, max_chunks: int = DEFAULT_MAX_CHUNKS,
                 lookahead: float = DEFAULT_LOOKAHEAD_S, max_speed: Optional[float] = None):
        if not math.isfinite(m):
            raise ValueError(f"m: must be finite, got {m}")
        if int(max_chunks) < 1:
            raise ValueError(f"max_chunks: must be >= 1, got {max_chunks}")
        if not (math.isfinite(lookahead) and lookahead > 0):
            raise ValueError(f"lookahead: must be > 0 seconds, got {lookahead}")
        if max_speed is not None and not (math.isfinite(max_speed) and max_speed > 0):
            raise ValueError(f"max_speed: must be > 0 m/s or None, got {max_speed}")
        self.m, self.max_chunks, self.lookahead, self.max_speed = float(m), int(max_chunks), float(lookahead), max_speed
        self._paths: list[_Path] = []

    def __len__(self) -> int:
        return len(self._paths)

    def add(self, plan: Any, origin: Sequence[float]) -> None:
        """Add a plan (anything with poses (h, 3) in its robot frame, observation_stamp, dt and
        valid_until) planned from the observation whose odometry pose was ``origin`` (x, y, yaw).
        A plan with the stamp of a kept one replaces it."""
        poses = np.asarray(plan.poses, np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 1:
            raise ValueError(f"poses: expected shape (h, 3) with h >= 1, got {list(poses.shape)}")
        o = np.asarray(origin, np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)) or not np.all(np.isfinite(poses)):
            raise ValueError("origin and poses: expected finite (x, y, yaw) values")
        dt, stamp = float(plan.dt), float(plan.observation_stamp)
        if not (math.isfinite(dt) and dt > 0) or not math.isfinite(stamp):
            raise ValueError(f"dt and observation_stamp: expected finite values and dt > 0, got {dt}, {stamp}")
        c, s = math.cos(o[2]), math.sin(o[2])
        odom = np.stack([o[0] + c * poses[:, 0] - s * poses[:, 1], o[1] + s * poses[:, 0] + c * poses[:, 1],
                         o[2] + poses[:, 2]], axis=-1)  # (h, 3) robot frame at the stamp -> odometry
        end = stamp + poses.shape[0] * dt
        vu = float(plan.valid_until) if math.isfinite(float(plan.valid_until)) else end
        path = _Path(stamp, dt, min(vu, end), np.concatenate([o[None], odom]))
        self._paths = sorted([p for p in self._paths if p.stamp != stamp] + [path], key=lambda p: p.stamp)
        del self._paths[:-self.max_chunks]

    def clear(self) -> None:
        self._paths = []

    def reference(self, tau: float, at: Optional[float] = None) -> Optional[np.ndarray]:
        """The ensembled reference pose (odometry frame) at time ``at`` (default tau) of the
        paths live at tau, or None when none is."""
        self._paths = [p for p in self._paths if p.valid_until > tau]
        live = [p for p in self._paths if p.covers(tau)]
        if not live:
            return None
        t = tau if at is None else at
        pts = np.stack([p.at(t) for p in live])  # (n, 3), oldest first
        e = -self.m * np.arange(len(live), dtype=np.float64)
        w = np.exp(e - e.max())
        w /= w.sum()
        yaw = math.atan2(float((w * np.sin(pts[:, 2])).sum()), float((w * np.cos(pts[:, 2])).sum()))
        return np.array([float((w * pts[:, 0]).sum()), float((w * pts[:, 1]).sum()), yaw])

    def command(self, tau: float, pose: Sequence[float]) -> Optional[np.ndarray]:
        """(v, w) at robot-clock tau from the robot's odometry pose (x, y, yaw), or None."""
        ref = self.reference(tau, tau + self.lookahead)
        if ref is None:
            return None
        x, y, yaw = (float(v) for v in pose)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = ref[0] - x, ref[1] - y
        v, w = arc_command(c * dx + s * dy, -s * dx + c * dy, ref[2] - yaw, self.lookahead)
        if self.max_speed is not None:
            v = min(v, self.max_speed)
        return np.array([v, w])
