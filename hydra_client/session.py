"""DriveSession: the robot's side of the bidirectional Drive stream.

The robot's control loop calls :meth:`DriveSession.send_observation` (never blocks on the network:
the newest observation replaces one not yet sent) and :meth:`DriveSession.command` at its own
rate; a background thread runs the gRPC stream and reconnects with backoff when it breaks. Each
``command`` is safe whatever the link does: plans are ensembled on their stamps, an older or
expired plan is never taken up, and the deadman stops the robot when the newest plan expires or
the server falls silent. Stamps are on the robot's clock; goals and paths default to the odometry
frame. The safety chain, reconnects and clocks: docs/client.md §2.
"""
from __future__ import annotations

import collections
import math
import random
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

import grpc

from hydra_client._proto import hydra_pb2 as pb
from hydra_client.blending import ChunkBlender
from hydra_client.deadman import Deadman
from hydra_client.drive_options import (
    BlendOptions,
    DriveOptions,
    DriveTarget,
    LinkOptions,
    RecordOptions,
    or_default,
)
from hydra_client.errors import from_rpc_error
from hydra_client.messages import Plan, _observation_like, plan_from_proto
from hydra_client.tracking import PathTracker
from hydra_client import requests as rq

__all__ = ["DriveSession", "SessionStats"]

_SENT_AT_MAX = 64  # send times kept for the round-trip metric (a plan older than this is stale anyway)


@dataclass(frozen=True)
class SessionStats:
    """Counters of a DriveSession (ages in seconds on the session clock; None = never)."""

    plans_received: int            # DriveResponses with a plan, all of them
    plans_accepted: int            # handed to the blender
    plans_ignored_stale: int       # observation_stamp older than an accepted plan's, or equal (a replay)
    plans_ignored_late: int        # arrived at or after valid_until
    plans_invalid: int             # malformed replies, or stamped after any observation sent (dropped)
    reconnects: int                # streams reopened after the first
    deadman_stops: int             # stop ramps started from a moving command
    observations_sent: int         # handed to the stream
    observations_superseded: int   # replaced in the latest-wins slot before being sent
    server_observations_received: int  # as reported by the server, current stream
    server_observations_dropped: int   # superseded on the server before being planned on
    last_plan_age: Optional[float]     # now - observation_stamp of the newest accepted plan
    last_message_age: Optional[float]  # now - arrival of the last server message
    connected: bool                # the current stream has delivered a reply
    last_error: Optional[str]      # why the last stream ended (or the last bad reply)


class _Conn:
    """Per-stream state."""

    def __init__(self):
        self.started = time.monotonic()
        self.done = threading.Event()
        self.call = None
        self.replied = False
        self.obs_sent = False
        self.last_reply_mono: Optional[float] = None
        self.stall_reason: Optional[str] = None  # set by the watchdog when it cancels the stream


class DriveSession:
    """A Drive stream with blending, deadman and reconnection. Created by :meth:`HydraClient.drive`.

    Args:
        stub: a ``HydraPlannerStub``.
        target: the first goal or reference path (:class:`DriveTarget`; default: none yet, see
            :meth:`set_goal` / :meth:`set_path`).
        options: PlanOptions of the session, sent in the DriveConfig (:class:`DriveOptions`).
            Candidates are omitted by default: a control loop does not need the branch tree.
        link: reconnect backoff, replayed observations, stall timeout (:class:`LinkOptions`).
        blend: temporal-ensembling exponent and chunk bound (:class:`BlendOptions`).
        record: an MCAP recording (:class:`RecordOptions`; None = none): the session's frames,
            odometry, goal, plans, commands and link events, Foxglove-ready
            (:mod:`hydra_client.recording`; needs the ``[record]`` extra). Never blocks the control
            loop; a writer failure ends the recording with one logged error, not the drive. See
            ``recorder``.
        robot_id: free text for the server's logs.
        deadman: a :class:`Deadman` (default: 1 m/s^2, 2 rad/s^2, 0.5 s link timeout).
        clock: robot clock, seconds; the clock of the stamps and of ``command(now)``.
        start: start the background thread now.
        metrics: optional :class:`hydra_client.ClientMetrics` (round trip, plan age, deadman
            stops, reconnects, observation bytes, commands).
    """

    def __init__(
        self,
        stub: Any,
        *,
        target: Optional[DriveTarget] = None,
        options: Optional[DriveOptions] = None,
        link: Optional[LinkOptions] = None,
        blend: Optional[BlendOptions] = None,
        record: Optional[RecordOptions] = None,
        robot_id: str = "",
        deadman: Optional[Deadman] = None,
        clock: Callable[[], float] = time.monotonic,
        start: bool = True,
        metrics: Any = None,
    ):
        target = or_default(target, DriveTarget, "target")
        options = or_default(options, DriveOptions, "options")
        link = or_default(link, LinkOptions, "link")
        blend = or_default(blend, BlendOptions, "blend")
        record = or_default(record, RecordOptions, "record")
        self._stub = stub
        self._config = pb.DriveConfig(options=options.proto(), robot_id=str(robot_id))
        self._clock = clock
        self.metrics = metrics
        self._blender = ChunkBlender(m=blend.m, max_chunks=blend.max_chunks, metrics=metrics)
        # The plans' pose paths, for command(now, pose=...): lifted into odometry with the pose
        # each plan was planned from (remembered per sent stamp, bounded like _sent_at).
        self._tracker = PathTracker(m=blend.m, max_chunks=blend.max_chunks)
        self._given_poses: "collections.OrderedDict[float, tuple]" = collections.OrderedDict()
        self.deadman = deadman if deadman is not None else Deadman(metrics=metrics)
        self._backoff_initial = float(link.backoff_initial)
        self._backoff_max = float(link.backoff_max)
        self._stall_timeout = link.stall_timeout
        self._rng = random.Random()

        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._closed = threading.Event()
        self._target: Optional[pb.DriveRequest] = target.request()  # the current goal or path, re-sent on reconnect
        self._target_anchor: Optional[tuple] = None  # odometry pose when a robot-frame target was set
        self._last_given_pose: Optional[tuple] = None
        self._pending_target = False
        self._pending_obs: Optional[pb.Observation] = None
        self._last_given_stamp: Optional[float] = None
        self._sent = collections.deque(maxlen=int(link.replay))  # replayed after a reconnect
        # stamp -> monotonic send time of the last few observations, for the Drive round trip.
        self._sent_at: "collections.OrderedDict[float, float]" = collections.OrderedDict()
        self._conn: Optional[_Conn] = None
        self._first_conn: Optional[_Conn] = None

        self._newest_stamp: Optional[float] = None
        self._latest_plan: Optional[Plan] = None
        self._last_message_at: Optional[float] = None
        self._n = collections.Counter()
        self._server_received = 0
        self._server_dropped = 0
        self._last_error: Optional[str] = None

        self.recorder = None  # a hydra_client.recording.SessionRecorder while recording
        if record.path is not None:  # last: every other argument is checked, no thread left behind
            from hydra_client.recording import SessionRecorder  # needs the [record] extra

            self.recorder = SessionRecorder(record.path, max_mb=record.max_mb, max_files=record.max_files,
                                            queue_size=record.queue)
            if self._target is not None:
                self.recorder.on_goal(self._target)

        self._thread = threading.Thread(target=self._run, name="hydra-drive", daemon=True)
        self._watchdog_thread = threading.Thread(target=self._watchdog, name="hydra-drive-watchdog", daemon=True)
        if start:
            self.start()

    # ---------------------------------------------------------------------------------------
    # Robot-facing API (any thread; never blocks on the network)

    def start(self) -> None:
        """Start the background threads (done by the constructor unless ``start=False``)."""
        if not self._thread.is_alive() and not self._closed.is_set():
            self._thread.start()
            if self._stall_timeout is not None:
                self._watchdog_thread.start()

    def send_observation(self, obs: Any) -> None:
        """Queue the newest observation (``observation()`` result or dict); returns at once.

        Latest wins: an observation not yet sent is replaced (counted as superseded), so a slow
        link never builds a backlog. Stamps must be strictly increasing (robot clock, seconds).
        """
        msg = _observation_like(obs, "obs")
        with self._cond:
            if self._last_given_stamp is not None and not msg.stamp > self._last_given_stamp:
                raise ValueError(f"obs.stamp: must be strictly increasing ({self._last_given_stamp} then {msg.stamp})")
            self._last_given_stamp = msg.stamp
            if msg.HasField("pose"):
                self._last_given_pose = (msg.pose.x, msg.pose.y, msg.pose.yaw)
                self._given_poses[msg.stamp] = self._last_given_pose
                while len(self._given_poses) > _SENT_AT_MAX:
                    self._given_poses.popitem(last=False)
            if self._pending_obs is not None:
                self._n["observations_superseded"] += 1
            self._pending_obs = msg
            self._cond.notify_all()
        if self.recorder is not None:
            self.recorder.on_observation(msg)

    def set_goal(self, goal_xy: Optional[Sequence[float]] = None, frame: str = "odom",
                 image: Optional[Any] = None, visible: bool = False, flush: bool = False) -> None:
        """Set/replace the goal: (x, y[, yaw]) metres/radians in ``frame`` and/or a goal image.

        ``flush=True`` drops the kept plans (toward the old goal) at once; the deadman then ramps
        down until a plan for the new goal arrives. Otherwise old plans fade out by blending.
        """
        req = pb.DriveRequest(goal=rq.goal_proto(goal_xy, image, visible, frame))
        self._set_target(req, flush)

    def set_path(self, path: Any, frame: str = "odom", mode: str = "sampling",
                 omega: Optional[float] = None, flush: bool = False) -> None:
        """Set/replace a reference path ((N, 2) metres, nearest first, in ``frame``): path
        following (a mode in :data:`hydra_client.planners.FOLLOW_MODES`) instead of a goal."""
        req = pb.DriveRequest(path=rq.path_update(path, frame, mode, omega))
        self._set_target(req, flush)

    def _set_target(self, req: pb.DriveRequest, flush: bool) -> None:
        with self._cond:
            self._target = req
            self._target_anchor = self._last_given_pose
            self._pending_target = True
            if flush:
                self._blender.clear()
                self._tracker.clear()
            self._cond.notify_all()
            if self.recorder is not None:
                self.recorder.on_goal(self._resend_target())  # in odometry where the pose is known

    def command(self, now: Optional[float] = None, pose: Optional[Sequence[float]] = None) -> tuple:
        """The (v m/s, w rad/s) to send at robot-clock time ``now`` (default ``clock()``).

        Without ``pose``: blended from the valid action chunks. With the robot's current odometry
        ``pose`` (x, y, yaw): steered onto the ensembled pose paths of the valid plans
        (:class:`hydra_client.PathTracker`, feedback against drift and slip), falling back to the
        chunks for plans whose observation carried no pose. Either only while the newest plan is
        valid and the link is alive; otherwise the deadman's bounded-deceleration ramp to zero.
        Cheap; call it at the control rate.
        """
        with self._lock:
            now = self._clock() if now is None else float(now)
            link_ok = not self._closed.is_set() and self.deadman.link_alive(now, self._last_message_at)
            newest = self._blender.newest
            blended = None
            source = "plan"
            # Only while the NEWEST plan is valid: an older chunk with a longer horizon must not
            # keep the robot going after the latest plan expired.
            if newest is not None and newest.valid_until > now:
                if pose is not None and len(self._tracker):
                    blended = self._tracker.command(now, pose)
                    source = "path"
                if blended is None:
                    blended = self._blender.command(now)
                    source = "plan"
            rec = self.recorder
            if rec is None:
                return self.deadman.step(now, blended, link_ok)
            was_stopping, stops = self.deadman.stopping, self.deadman.stops
            out = self.deadman.step(now, blended, link_ok)
            if self.deadman.stops != stops:
                rec.on_event("deadman_stop", "link" if not link_ok else "stale")
            elif was_stopping and not self.deadman.stopping:
                rec.on_event("deadman_recovered")
            rec.on_command(now, out, "deadman" if self.deadman.stopping else source, link_ok)
            return out

    @property
    def latest_plan(self) -> Optional[Plan]:
        """The newest accepted plan (for visualisation; do not execute it directly)."""
        with self._lock:
            return self._latest_plan

    @property
    def chunks(self) -> tuple:
        """The chunks the blender holds now, oldest first (for visualisation and checks)."""
        with self._lock:
            return self._blender.chunks

    @property
    def blender_m(self) -> float:
        """The temporal-ensembling exponent m in use."""
        return self._blender.m

    def wait_for_plan(self, timeout: float, after: Optional[float] = None) -> Optional[Plan]:
        """Block (not for the control loop) until a plan is accepted whose observation_stamp is
        greater than ``after`` (default: any); returns it, or None after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                p = self._latest_plan
                if p is not None and (after is None or p.observation_stamp > after):
                    return p
                left = deadline - time.monotonic()
                if left <= 0 or self._closed.is_set():
                    return None
                self._cond.wait(min(left, 0.05))

    def stats(self, now: Optional[float] = None) -> SessionStats:
        with self._lock:
            now = self._clock() if now is None else float(now)
            conn = self._conn
            return SessionStats(
                plans_received=self._n["plans_received"],
                plans_accepted=self._n["plans_accepted"],
                plans_ignored_stale=self._n["plans_ignored_stale"],
                plans_ignored_late=self._n["plans_ignored_late"],
                plans_invalid=self._n["plans_invalid"],
                reconnects=self._n["reconnects"],
                deadman_stops=self.deadman.stops,
                observations_sent=self._n["observations_sent"],
                observations_superseded=self._n["observations_superseded"],
                server_observations_received=self._server_received,
                server_observations_dropped=self._server_dropped,
                last_plan_age=None if self._latest_plan is None else now - self._latest_plan.observation_stamp,
                last_message_age=None if self._last_message_at is None else now - self._last_message_at,
                connected=bool(conn is not None and conn.replied and not conn.done.is_set()),
                last_error=self._last_error,
            )

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def close(self, timeout: float = 2.0) -> None:
        """Stop the stream and the thread. :meth:`command` then ramps to zero. Idempotent."""
        with self._cond:
            self._closed.set()
            conn = self._conn
            self._cond.notify_all()
        if conn is not None and conn.call is not None:
            conn.call.cancel()
        for t in (self._thread, self._watchdog_thread):
            if t.is_alive() and threading.current_thread() is not t:
                t.join(timeout)
        if self.recorder is not None:
            self.recorder.close(timeout)

    def __enter__(self) -> "DriveSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------
    # Background thread

    def _backoff(self, attempt: int) -> float:
        d = min(self._backoff_max, self._backoff_initial * (2.0 ** attempt))
        return d / 2 + self._rng.uniform(0, d / 2)  # jitter: reconnecting robots do not synchronise

    def _run(self) -> None:
        attempt = 0
        opened = 0
        while not self._closed.is_set():
            conn = _Conn()
            with self._lock:
                if self._first_conn is None:
                    self._first_conn = conn
                if opened:
                    self._n["reconnects"] += 1
                    if self.metrics is not None:
                        self.metrics.reconnects.inc()
                    if self.recorder is not None:
                        self.recorder.on_event("reconnect", self._last_error or "")
                opened += 1
                self._conn = conn
                self._server_received = self._server_dropped = 0
            error: Optional[str] = None
            try:
                conn.call = self._stub.Drive(self._requests(conn))
                if self._closed.is_set():
                    conn.call.cancel()
                for resp in conn.call:
                    if self._on_response(resp, conn):
                        attempt = 0  # this stream works: the next break starts the backoff afresh
                error = "stream ended by the server"
            except grpc.RpcError as e:
                error = str(from_rpc_error(e))
            except Exception as e:  # never let the thread die silently; the deadman stops the robot
                error = f"{type(e).__name__}: {e}"
                if conn.call is not None:
                    conn.call.cancel()
            finally:
                with self._cond:
                    conn.done.set()
                    self._cond.notify_all()
            if self._closed.is_set():
                break
            with self._lock:
                self._last_error = conn.stall_reason or error
            if self.recorder is not None:
                self.recorder.on_event("stream_ended", self._last_error)
            self._closed.wait(self._backoff(attempt))
            attempt += 1

    def _requests(self, conn: _Conn):
        """Request iterator of one stream (consumed by a gRPC thread)."""
        with self._lock:
            first = [pb.DriveRequest(config=self._config)]
            if self._target is not None:
                first.append(self._target if conn is self._first_conn else self._resend_target())
            self._pending_target = False  # the current target is in `first`
            first += [pb.DriveRequest(observation=o) for o in self._sent]
            conn.obs_sent = bool(self._sent)
        for r in first:
            yield r
        while True:
            item = None
            with self._cond:
                while True:
                    if self._closed.is_set() or conn.done.is_set():
                        return
                    if self._pending_target:
                        self._pending_target = False
                        item = self._target
                        break
                    if self._pending_obs is not None:
                        obs, self._pending_obs = self._pending_obs, None
                        self._sent.append(obs)
                        self._n["observations_sent"] += 1
                        if self.metrics is not None:
                            self.metrics.observation_bytes.observe(obs.ByteSize())
                            self._sent_at[obs.stamp] = time.monotonic()
                            while len(self._sent_at) > _SENT_AT_MAX:
                                self._sent_at.popitem(last=False)
                        conn.obs_sent = True
                        item = pb.DriveRequest(observation=obs)
                        break
                    self._cond.wait(0.1)  # bounded: notice conn.done even without a notify
            yield item

    def _resend_target(self) -> pb.DriveRequest:
        """The current target for a NEW stream. The server anchors a robot-frame target at the
        robot's pose when it receives it; re-sent after a reconnect it would be re-anchored at the
        robot's current pose, i.e. moved. So re-send it in the odometry frame, anchored at the pose
        of the newest observation when it was set (unchanged when that pose is unknown)."""
        req, anchor = self._target, self._target_anchor
        which = req.WhichOneof("update")
        inner = req.goal if which == "goal" else req.path
        if inner.frame != pb.FRAME_ROBOT or anchor is None:
            return req
        ax, ay, ayaw = anchor
        c, s = math.cos(ayaw), math.sin(ayaw)
        out = pb.DriveRequest()
        out.CopyFrom(req)
        if which == "goal":
            g = out.goal
            g.frame = pb.FRAME_ODOM
            if g.HasField("pose"):
                x, y = g.pose.x, g.pose.y
                g.pose.x, g.pose.y, g.pose.yaw = ax + c * x - s * y, ay + s * x + c * y, g.pose.yaw + ayaw
        else:
            out.path.frame = pb.FRAME_ODOM
            for p in out.path.path:
                p.x, p.y = ax + c * p.x - s * p.y, ay + s * p.x + c * p.y
        return out

    def _stalled(self, conn: _Conn) -> bool:
        # Called with the lock held. Measured in real time from the stream start or last reply.
        if self._stall_timeout is None or not conn.obs_sent or conn.done.is_set():
            return False
        since = conn.started if conn.last_reply_mono is None else conn.last_reply_mono
        return time.monotonic() - since > self._stall_timeout

    def _watchdog(self) -> None:
        """Reopen a stream that stays silent while observations flow. Its own thread, because a
        half-open link can leave both the response iterator and gRPC's request sender blocked."""
        while not self._closed.wait(0.1):
            with self._lock:
                conn = self._conn
                stalled = conn is not None and self._stalled(conn)
                if stalled:
                    conn.stall_reason = f"no reply for {self._stall_timeout} s; stream reopened"
            if stalled and conn.call is not None:
                conn.call.cancel()
                conn.done.wait(1.0)  # one cancel per stream

    def _on_response(self, resp: pb.DriveResponse, conn: _Conn) -> bool:
        """Handle one DriveResponse; returns True when it carried a well-formed plan."""
        now = self._clock()
        try:
            plan = plan_from_proto(resp.plan)
        except ValueError as e:
            plan, error = None, f"malformed plan: {e}"
        with self._cond:
            self._last_message_at = now
            conn.last_reply_mono = time.monotonic()
            if self.recorder is not None and not conn.replied:
                self.recorder.on_event("connected")
            conn.replied = True
            self._server_received = int(resp.observations_received)
            self._server_dropped = int(resp.observations_dropped)
            self._n["plans_received"] += 1
            if plan is not None and self.metrics is not None:
                sent = self._sent_at.pop(plan.observation_stamp, None)
                if sent is not None:
                    self.metrics.rtt.labels(rpc="Drive").observe(conn.last_reply_mono - sent)
            if plan is None:
                self._n["plans_invalid"] += 1
                self._last_error = error
                return False
            if self._last_given_stamp is None or plan.observation_stamp > self._last_given_stamp:
                # Not planned from any observation of ours (a server or clock bug). Accepting it
                # would make every genuine later plan look stale, so it is dropped as malformed.
                self._n["plans_invalid"] += 1
                self._last_error = (f"plan observation_stamp {plan.observation_stamp} is newer than any "
                                    f"observation sent ({self._last_given_stamp})")
                outcome = "invalid"
            elif self._newest_stamp is not None and plan.observation_stamp < self._newest_stamp:
                self._n["plans_ignored_stale"] += 1
                outcome = "stale"
            elif plan.valid_until <= now:
                self._n["plans_ignored_late"] += 1
                outcome = "late"
            elif plan.observation_stamp == self._newest_stamp:
                # An equal stamp is a replay, not a newer plan: the server plans each observation once
                # per stream, but after a reconnect the re-sent context observations are planned
                # again, and accepting that replan would swap the executing chunk for another plan
                # from the same old observation (tests/test_link_faults.py, drop + reconnect).
                self._n["plans_ignored_stale"] += 1
                outcome = "stale"
            else:
                outcome = "accepted"
                self._newest_stamp = plan.observation_stamp
                self._blender.add(plan)
                origin = self._given_poses.get(plan.observation_stamp)
                if origin is not None and plan.poses.shape[0] == plan.actions.shape[0]:
                    self._tracker.add(plan, origin)
                self._latest_plan = plan
                self._n["plans_accepted"] += 1
            if self.recorder is not None:
                self.recorder.on_plan(plan, self._given_poses.get(plan.observation_stamp), outcome)
            self._cond.notify_all()
            return True
