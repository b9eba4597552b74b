"""The Drive session: a robot streams observations and targets, and gets a plan on the newest
observation whenever the model worker is free for it (latest observation wins).

The session keeps the last K observations. An observation superseded before a plan started is
dropped (counted in every DriveResponse and in ``hydra_observations_dropped_total``) but stays in
the K-window as context; a plan never reuses an observation as its newest, so
``observation_stamp`` strictly increases along a session. FRAME_ROBOT goals and paths are
anchored at the pose of the newest observation held when they arrive (or the first one after)
and re-expressed for every later plan, so a goal stays put in the world as the robot drives;
without odometry poses they stay relative to the robot.
When the client half-closes, a pending observation is still planned on, then the stream ends
with OK; when the server drains, it ends with UNAVAILABLE after its current plan.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque

import numpy as np

from hydra_client._proto import hydra_pb2

from . import wire
from .limits import LimitExceeded, RateLimiter, ServingLimits
from .pipeline import PlanCall, PlanPipeline
from .planners import PlannerChoice
from .robots import RobotAuthorizer
from .status import Draining, decoded, robot_label, validation
from .wire import WireError

__all__ = ["DriveSession", "DriveSessions"]

log = logging.getLogger(__name__)

# A session's first plan waits for a quiet gap this long in the observation stream (a
# reconnect's replay arrives back to back, ~1 ms apart), at most _SETTLE_MAX_S: a new session
# pays 20 ms once, and a replaying one gets its first plan on the newest observation.
_SETTLE_QUIET_S, _SETTLE_MAX_S = 0.02, 0.1


class DriveSession:
    """State of one Drive stream, shared by its reader task and its planning loop (both on the
    event loop)."""

    def __init__(self, context_length: int, rate: RateLimiter, frame_cache=None):
        self.window: deque[wire.ObservationEntry] = deque(maxlen=context_length)
        self.frame_cache = frame_cache  # the session's own latents of its frames, dropped with it
        self.rate = rate
        self.received_at = 0.0  # perf_counter() when the newest observation arrived
        self.received_mono = 0.0  # the same instant on the monotonic clock (deadlines)
        self.has_new = False  # an observation newer than the last planned one is held
        self.received = 0
        self.dropped = 0
        self.options = hydra_pb2.PlanOptions()
        self.robot_id = ""
        self.spec: wire.TargetSpec | None = None  # the goal or path
        self.anchored = True  # False: a FRAME_ROBOT target still waiting for a pose to anchor at
        self.follow: tuple[int, float] | None = None  # (mode, omega) for a path; None = a goal
        self.choice: PlannerChoice | None = None
        self.closed = False
        self.error: BaseException | None = None
        self.wake = asyncio.Event()

    def newest_pose(self) -> np.ndarray | None:
        return self.window[-1].pose if self.window else None

    def set_target(self, spec: wire.TargetSpec, follow: tuple[int, float] | None) -> None:
        # Anchor a FRAME_ROBOT target at the newest pose held now, or at the next plan's.
        pose = self.newest_pose()
        self.spec = spec.anchored(pose)
        self.anchored = pose is not None or spec.frame != hydra_pb2.FRAME_ROBOT
        self.follow = follow


async def _settle(s: DriveSession) -> None:
    """Before a session's first plan, let a burst of observations land: a reconnecting client
    re-sends its last K observations back to back, and planning on the first (oldest) of them
    would produce a plan the client must discard as stale. Waits until the stream has been
    quiet for _SETTLE_QUIET_S, at most _SETTLE_MAX_S (once per session)."""
    t_end = time.monotonic() + _SETTLE_MAX_S
    while not s.closed and s.error is None:
        quiet = time.monotonic() - s.received_mono
        if quiet >= _SETTLE_QUIET_S or time.monotonic() >= t_end:
            return
        await asyncio.sleep(min(_SETTLE_QUIET_S - quiet, max(0.0, t_end - time.monotonic())) + 1e-3)


def _choice(pipeline: PlanPipeline, s: DriveSession) -> PlannerChoice:
    """The planner for the session's options and target kind (validates the options)."""
    if s.follow is not None:
        mode, omega = s.follow
        return pipeline.choose_follow(mode, omega, s.options, mode_field="path.mode", omega_field="path.omega",
                                      field="config.options")
    return pipeline.choose_plan(s.options, field="config.options")


class DriveSessions:
    """The server's open Drive sessions: each one's reader and planning loop, over the plan
    pipeline. ``begin_drain`` ends them after their current plan."""

    def __init__(self, pipeline: PlanPipeline, robots: RobotAuthorizer, limits: ServingLimits):
        self.pipeline, self.robots, self.limits = pipeline, robots, limits
        self.open: set[DriveSession] = set()
        self.draining = False

    def begin_drain(self) -> None:
        self.draining = True
        for session in self.open:
            session.wake.set()

    async def _read_updates(self, request_iterator, s: DriveSession, context) -> None:
        pipeline = self.pipeline
        c, metrics = pipeline.config, pipeline.metrics
        try:
            async for req in request_iterator:
                kind = decoded(req).WhichOneof("update")
                if kind == "observation":
                    if not s.rate.allow():  # before decoding: refusing must stay cheap
                        lim = self.limits
                        raise LimitExceeded(f"observation: more than {lim.max_observation_hz:g} observations/s "
                                            f"(burst {lim.observation_burst}) in this Drive session; send at "
                                            f"most that rate (the model plans at {1.0 / c.dt:g} Hz)")
                    entry = await pipeline.decode(wire.decode_observation, req.observation, c.image_size,
                                                  "observation")
                    if s.window and not entry.stamp > s.window[-1].stamp:
                        raise WireError("observation.stamp", f"stamps must strictly increase within a session: "
                                                             f"{entry.stamp} follows {s.window[-1].stamp}")
                    s.window.append(entry)
                    s.received += 1
                    metrics.observations_received.inc()
                    if s.has_new:  # the previous one was never planned on: superseded
                        s.dropped += 1
                        metrics.observations_dropped.inc()
                    s.has_new, s.received_at, s.received_mono = True, time.perf_counter(), time.monotonic()
                elif kind == "config":
                    s.options = req.config.options
                    s.robot_id = self.robots.authorize(req.config.robot_id, context, field="config.robot_id")
                    s.choice = _choice(pipeline, s)  # validates now, not at the next plan
                elif kind == "goal":
                    spec = await pipeline.decode(wire.goal_spec, req.goal, c.image_size)
                    s.set_target(spec, None)
                    s.choice = _choice(pipeline, s)
                elif kind == "path":
                    p = req.path
                    with validation():
                        spec = wire.path_spec(p.path, None, p.frame, field="path.path", frame_field="path.frame")
                    s.set_target(spec, (p.mode, p.omega))
                    s.choice = _choice(pipeline, s)
                else:
                    raise WireError("update", "expected an observation, goal, path or config")
                s.wake.set()
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 -- handed to the planning loop, which ends the call with it
            s.error = e
        finally:
            s.closed = True
            s.wake.set()

    async def _plan_newest(self, s: DriveSession, rid: str, deadline: float | None) -> hydra_pb2.PlanResponse:
        """A plan on the newest observation held, which is never planned on again."""
        entries = list(s.window)  # snapshot: later arrivals do not change this plan
        newest = entries[-1]
        s.has_new = False
        if not s.anchored and newest.pose is not None:
            s.spec, s.anchored = s.spec.anchored(newest.pose), True
        with validation():
            goal = s.spec.resolve(newest.pose)
        call = PlanCall("Drive", rid, s.received_at, s.received_mono, deadline,
                        omit_candidates=s.options.omit_candidates, robot_id=s.robot_id, frame_cache=s.frame_cache)
        return await self.pipeline.run(call, s.choice, entries, goal, newest.decode_seconds)

    async def run(self, request_iterator, context, rid: str, call_deadline: float | None):
        """The DriveResponses of one session."""
        lim = self.limits
        s = DriveSession(self.pipeline.config.context_length, RateLimiter(lim.max_observation_hz, lim.observation_burst),
                         self.pipeline.frame_caches.session())
        s.robot_id = self.robots.authorize("", context)
        reader = asyncio.create_task(self._read_updates(request_iterator, s, context))
        plans = 0
        self.open.add(s)
        log.info("Drive %s: session opened", rid)
        try:
            while True:
                await s.wake.wait()
                s.wake.clear()
                if s.error is not None:
                    raise s.error
                if self.draining:
                    raise Draining()
                if s.has_new and s.spec is not None:
                    if plans == 0:
                        await _settle(s)
                    plan = await self._plan_newest(s, f"{rid}-{plans}", call_deadline)
                    plans += 1
                    yield hydra_pb2.DriveResponse(plan=plan, observations_received=s.received,
                                                  observations_dropped=s.dropped)
                    s.wake.set()  # re-check at once: observations may have arrived meanwhile
                    continue
                if s.closed:
                    if s.error is not None:
                        raise s.error
                    break
        finally:
            self.open.discard(s)
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reader
            if s.frame_cache is not None:  # now, not when the last plan job lets go of it
                s.frame_cache.clear()
            log.info("Drive %s robot=%s: session closed after %d plans, %d observations (%d dropped)", rid,
                     robot_label(s.robot_id), plans, s.received, s.dropped)
