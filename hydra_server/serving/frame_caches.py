"""Whose frame cache a plan uses (planning.frame_cache): a Drive session's own, made with the
session and dropped with it, or, for unary Plan and FollowPath calls, its robot id's, kept for at
most ``max_robots`` robots (the least recently planned one's dropped first). A call without a
robot id has none: nothing ties its frames to a robot's next call.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from ..planning.frame_cache import FrameCache, FrameCacheConfig

__all__ = ["FrameCaches"]


class FrameCaches:
    """The server's frame caches, within ``config``'s bounds (0 frames: none at all)."""

    def __init__(self, config: FrameCacheConfig | None = None):
        self.config = config if config is not None else FrameCacheConfig()
        self._robots: OrderedDict[str, FrameCache] = OrderedDict()
        self._lock = threading.Lock()  # the event loop asks; the model worker only uses a cache

    def session(self) -> FrameCache | None:
        """A fresh cache for one Drive session (None when caching is off)."""
        return FrameCache(self.config) if self.config.enabled else None

    def for_robot(self, robot_id: str) -> FrameCache | None:
        """The unary calls' cache of ``robot_id`` (made on its first plan), None without an id."""
        c = self.config
        if not (c.enabled and c.max_robots > 0 and robot_id):
            return None
        with self._lock:
            cache = self._robots.get(robot_id)
            if cache is None:
                cache = self._robots[robot_id] = FrameCache(c)
                while len(self._robots) > c.max_robots:
                    self._robots.popitem(last=False)
            else:
                self._robots.move_to_end(robot_id)
            return cache

    @property
    def robots(self) -> int:
        """Robots whose unary calls hold a cache now."""
        return len(self._robots)
