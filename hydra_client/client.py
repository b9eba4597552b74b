"""HydraClient: the robot's handle on a hydra-server (unary calls, Imagine stream, Drive sessions).

Mirrors a local planner's interface (openpi-client style): numpy in, numpy out; the wire format
stays inside. Every unary/streaming call carries a gRPC deadline (``timeout`` seconds, default
from the constructor); for Plan/FollowPath that deadline is also the planner's time budget (near
it the server returns its best plan so far). Failures raise :class:`HydraError` with the status
code, details and request id.

Frames: history poses are (x, y, yaw) in the robot's odometry frame; plan poses and actions come
back in the robot frame of the newest observation. Stamps are robot-clock seconds.

Several servers: any gRPC target (``dns:///name:port``, ``ipv4:a:p,b:p``, ...) or a list of
addresses; calls are spread and failed over as docs/client.md §6 describes.
"""
from __future__ import annotations

import threading
import time
import weakref
from typing import Any, Callable, Iterator, Mapping, Optional, Sequence

import grpc

from hydra_client._proto import hydra_pb2 as pb
from hydra_client._proto import hydra_pb2_grpc as pb_grpc
from hydra_client.auth import with_token
from hydra_client.drive_options import drive_settings
from hydra_client.errors import HydraError, from_rpc_error
from hydra_client.messages import (
    ImaginedFrame,
    ModelInfo,
    Plan,
    history_to_proto,
    imagined_frame_from_proto,
    model_info_from_proto,
    plan_from_proto,
)
from hydra_client.service_config import ServiceConfig
from hydra_client.session import DriveSession
from hydra_client.targets import grpc_target
from hydra_client import requests as rq

__all__ = ["HydraClient", "DEFAULT_CHANNEL_OPTIONS"]

_MAX_MESSAGE = 32 * 1024 * 1024

# gRPC's own reconnect backoff defaults to 1 s growing to 120 s: after a server restart the channel
# could sit in TRANSIENT_FAILURE for minutes. Keep it short; DriveSession adds its own jittered
# backoff on top, so a dead server is still not hammered.
DEFAULT_CHANNEL_OPTIONS = (
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.min_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 2000),
    # HTTP/2 keepalive: on a half-open link (Wi-Fi roam, NAT timeout) TCP never reports the loss,
    # and a Drive stream reopened by the stall watchdog would go over the same dead connection
    # forever. A ping unanswered for 2 s closes it, so the reopen dials anew; 2 s, not less, so a
    # merely slow link (RTT up to 2 s, where the deadman already holds the robot) is not torn
    # down. The server allows pings this frequent (hydra_server.serving.server).
    ("grpc.keepalive_time_ms", 1000),
    ("grpc.http2.ping_timeout_ms", 2000),
    ("grpc.keepalive_timeout_ms", 2000),
    # Room for raw images and candidate sets (the default 4 MiB is tight for raw 224^2 histories).
    ("grpc.max_receive_message_length", _MAX_MESSAGE),
    ("grpc.max_send_message_length", _MAX_MESSAGE),
    # round_robin over every address of the target, health-checked, idempotent calls retried on
    # UNAVAILABLE (hydra_client.service_config). A "grpc.service_config" in `options` replaces it.
    ("grpc.service_config", ServiceConfig().json()),
    ("grpc.enable_retries", 1),  # the C core's default too; the retry policy above needs it
    # A request is retried only while it fits gRPC's retry buffer (256 KiB by default): a raw-image
    # history is larger, and would fail on the first dead server instead of going to the next.
    ("grpc.per_rpc_retry_buffer_size", _MAX_MESSAGE),
)


def _merge_options(user: Optional[Sequence[tuple]]) -> list:
    merged = dict(DEFAULT_CHANNEL_OPTIONS)
    for key, value in user or ():
        merged[key] = value  # the caller's value wins
    return list(merged.items())


def _check_timeout(timeout: Any, name: str = "timeout") -> float:
    try:
        t = float(timeout)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected seconds > 0, got {timeout!r}") from None
    if not t > 0 or t != t or t == float("inf"):
        raise ValueError(f"{name}: expected finite seconds > 0, got {timeout!r}")
    return t


class HydraClient:
    """Client for ``hydra.v1.HydraPlanner``.

    Args:
        target: where the servers are: a gRPC target ("host:port", "dns:///name:port" for every
            address a name resolves to, "ipv4:a.b.c.d:port,...", "ipv6:[addr]:port,...",
            "unix:/path") or a list of "ip:port" addresses (made one "ipv4:"/"ipv6:" target). See
            :func:`hydra_client.targets.grpc_target`; docs/client.md §6.
        timeout: default deadline of every call, seconds.
        credentials: ``grpc.ChannelCredentials`` for a TLS channel (see
            :func:`hydra_client.tls_credentials`, mutual TLS included); None = insecure channel (a
            trusted robot network, or loopback).
        token: this robot's bearer token when the server checks tokens (``--tokens``); sent as
            ``authorization: Bearer`` metadata on every call. Never logged.
        options: extra gRPC channel options ``[(key, value), ...]``; they override
            :data:`DEFAULT_CHANNEL_OPTIONS`.
        robot_id: sent with each request: the server's logs, and its ``robot`` metric label when
            the server lists it in ``--robot-ids``.
        metrics: optional :class:`hydra_client.ClientMetrics` (round-trip times, observation
            bytes); Drive sessions started here report into it too.

    Usable as a context manager; :meth:`close` also closes Drive sessions it started.
    """

    def __init__(self, target: str | Sequence[str], timeout: float = 2.0,
                 credentials: Optional[grpc.ChannelCredentials] = None, options: Optional[Sequence[tuple]] = None,
                 robot_id: str = "", metrics: Any = None, token: Optional[str] = None):
        self.target = target = grpc_target(target)
        self.timeout = _check_timeout(timeout)
        self.robot_id = str(robot_id)
        self.metrics = metrics
        opts = _merge_options(options)
        if credentials is None:
            self._channel = grpc.insecure_channel(target, options=opts)
        else:
            self._channel = grpc.secure_channel(target, credentials, options=opts)
        # The interceptor wraps the stub's channel only; readiness and close use the raw channel.
        self._stub = pb_grpc.HydraPlannerStub(with_token(self._channel, token))
        self._sessions: "weakref.WeakSet" = weakref.WeakSet()
        self._lock = threading.Lock()
        self._closed = False

    # ----------------------------------------------------------------------------------------
    def _deadline(self, timeout: Optional[float]) -> float:
        if self._closed:
            raise HydraError(grpc.StatusCode.CANCELLED, "client is closed")
        return self.timeout if timeout is None else _check_timeout(timeout)

    def _unary(self, method: Callable, request: Any, timeout: Optional[float], rpc: str) -> Any:
        t = self._deadline(timeout)
        t0 = time.perf_counter()
        try:
            return method(request, timeout=t)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        finally:
            if self.metrics is not None:
                self.metrics.rtt.labels(rpc=rpc).observe(time.perf_counter() - t0)

    def _count_observations(self, history: Any) -> None:
        if self.metrics is not None:
            for h in history:
                self.metrics.observation_bytes.observe(h.ByteSize())

    # ----------------------------------------------------------------------------------------
    def plan(
        self,
        history: Sequence[Any],
        goal_xy: Optional[Sequence[float]] = None,
        goal_image: Optional[Any] = None,
        goal_visible: bool = False,
        planner: str = "dlp",
        iterations: Optional[int] = None,
        candidates: Optional[int] = None,
        horizon: Optional[int] = None,
        weights: Optional[Mapping[str, float]] = None,
        constraints: Optional[Mapping[str, Any]] = None,
        budget_ms: Optional[float] = None,
        seed: Optional[int] = None,
        timeout: Optional[float] = None,
        *,
        goal_frame: str = "robot",
        omit_candidates: bool = False,
    ) -> Plan:
        """Plan toward a goal (Discrete Latent Planning, or the CEM/MPPI baselines).

        Args:
            history: observations oldest first, strictly increasing stamps; the last one is "now"
                (``observation()`` results or dicts stamp/image/pose/last_action).
            goal_xy: (x, y[, yaw]) metres/radians in ``goal_frame`` ("robot" = robot frame at the
                newest observation, "odom" = odometry frame).
            goal_image: goal view (uint8 RGB (H, W, 3), JPEG/PNG bytes); C_img only if goal_visible.
            planner: a name in :data:`hydra_client.planners.PLANNERS`: "dlp", or the "cem" / "mppi"
                baselines.
            iterations, candidates, horizon, weights, constraints, budget_ms, seed: see
                :func:`hydra_client.requests.options_proto`; None = server default.
            timeout: deadline in seconds (default: the client's); it also bounds the search.
        """
        req = pb.PlanRequest(
            history=history_to_proto(history),
            goal=rq.goal_proto(goal_xy, goal_image, goal_visible, goal_frame),
            options=rq.options_proto(planner, iterations, candidates, horizon, weights, constraints,
                                     budget_ms, seed, omit_candidates),
            robot_id=self.robot_id,
        )
        self._count_observations(req.history)
        return plan_from_proto(self._unary(self._stub.Plan, req, timeout, "Plan"))

    def follow_path(
        self,
        history: Sequence[Any],
        path: Optional[Any] = None,
        subgoal: Optional[Sequence[float]] = None,
        frame: str = "robot",
        mode: str = "sampling",
        omega: Optional[float] = None,
        horizon: Optional[int] = None,
        candidates: Optional[int] = None,
        constraints: Optional[Mapping[str, Any]] = None,
        budget_ms: Optional[float] = None,
        seed: Optional[int] = None,
        timeout: Optional[float] = None,
        *,
        omit_candidates: bool = False,
    ) -> Plan:
        """Local path following of an external global planner's path (or one lookahead subgoal).

        Args:
            path: (N, 2) waypoints in metres, nearest first, in ``frame``; or None with ``subgoal``.
            subgoal: (x, y) metres in ``frame`` (used when ``path`` is None).
            frame: "robot" (robot frame at the newest observation) or "odom".
            mode: a name in :data:`hydra_client.planners.FOLLOW_MODES`: "sampling" (prior
                candidates, truncated Chamfer cost) or "cfg" (classifier-free guidance toward the
                subgoal).
            omega: guidance scale (> 0; > 1 allowed); None = server default (1.0).
        """
        if (path is None) == (subgoal is None):
            raise ValueError("path: give exactly one of path (N, 2) or subgoal (x, y)")
        req = pb.FollowPathRequest(
            history=history_to_proto(history),
            frame=rq.frame_enum(frame),
            mode=rq.follow_mode_enum(mode),
            omega=rq.omega_value(omega),
            options=rq.options_proto(None, None, candidates, horizon, None, constraints, budget_ms, seed,
                                     omit_candidates),
            robot_id=self.robot_id,
        )
        if path is not None:
            req.path.extend(rq.path_points(path, "path"))
        else:
            x, y = rq._finite_vector(subgoal, 2, "subgoal", "(x, y) in metres")
            req.subgoal.CopyFrom(pb.Point2D(x=x, y=y))
        self._count_observations(req.history)
        return plan_from_proto(self._unary(self._stub.FollowPath, req, timeout, "FollowPath"))

    def imagine(
        self,
        history: Sequence[Any],
        actions: Any,
        steps: Optional[int] = None,
        nfe: Optional[int] = None,
        format: str = "jpeg",
        timeout: Optional[float] = None,
        *,
        seed: Optional[int] = None,
    ) -> Iterator[ImaginedFrame]:
        """World-model rollout for commanded actions; yields one :class:`ImaginedFrame` per step
        as the server computes it.

        Args:
            actions: (S, 2) commands (v m/s, w rad/s), a_t first.
            steps: frames to predict (1..S); None = S.
            nfe: visual flow-head Euler steps; None = server default (50).
            format: image format of the frames: "jpeg", "png" or "raw".
            timeout: deadline of the WHOLE stream, seconds (rollouts take longer than plans;
                pass a larger one).

        The arguments are checked and the call is started before the first ``next()``; breaking
        out of the loop cancels the stream.
        """
        vels = rq.velocities(actions, "actions")
        req = pb.ImagineRequest(history=history_to_proto(history), actions=vels,
                                format=rq.image_format_enum(format))
        if steps is not None:
            req.steps = rq._positive_int(steps, "steps", len(vels))
        if nfe is not None:
            req.nfe = rq._positive_int(nfe, "nfe")
        if seed is not None and seed != 0:
            req.seed = rq._positive_int(seed, "seed", rq._UINT64_MAX)
        t = self._deadline(timeout)
        self._count_observations(req.history)
        try:
            call = self._stub.Imagine(req, timeout=t)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        return self._frames(call, self.metrics)

    @staticmethod
    def _frames(call, metrics: Any = None) -> Iterator[ImaginedFrame]:
        t0 = time.perf_counter()
        try:
            for msg in call:
                if metrics is not None and msg.step == 1:  # Imagine's RTT: the first frame's arrival
                    metrics.rtt.labels(rpc="Imagine").observe(time.perf_counter() - t0)
                yield imagined_frame_from_proto(msg)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        finally:
            call.cancel()  # no-op when the stream already finished; stops it when abandoned

    def model_info(self, timeout: Optional[float] = None) -> ModelInfo:
        """What the served model is (preset, dt, K, H, image size, codebooks, planners, device)."""
        return model_info_from_proto(self._unary(self._stub.GetModelInfo, pb.GetModelInfoRequest(), timeout,
                                                 "GetModelInfo"))

    # ----------------------------------------------------------------------------------------
    def drive(self, **kwargs: Any) -> DriveSession:
        """Start a :class:`hydra_client.DriveSession` (background bidirectional Drive stream).

        Keyword arguments are those of :class:`DriveSession` (``target``, ``options``, ``link``,
        ``blend``, ``record`` as :mod:`hydra_client.drive_options` dataclasses; deadman, clock,
        ...), or the flat keywords those group: goal/path (``goal_xy=``, ``path=``, ...), planner
        options (``planner=``, ``iterations=``, ...), reconnect (``backoff_initial=``,
        ``stall_timeout=``, ...), blending (``m=``, ``max_chunks=``) and ``record="run.mcap"``
        with ``record_max_mb=`` ... (an MCAP recording of the session, :mod:`hydra_client.recording`).
        """
        if self._closed:
            raise HydraError(grpc.StatusCode.CANCELLED, "client is closed")
        kwargs = drive_settings(kwargs)
        kwargs.setdefault("robot_id", self.robot_id)
        kwargs.setdefault("metrics", self.metrics)
        session = DriveSession(self._stub, **kwargs)
        with self._lock:
            self._sessions.add(session)
        return session

    def wait_ready(self, timeout: Optional[float] = None) -> None:
        """Block until a server of the target is connected and, with the default health checking,
        reports SERVING (after its warm-up); raises HydraError DEADLINE_EXCEEDED otherwise."""
        t = self._deadline(timeout)
        try:
            grpc.channel_ready_future(self._channel).result(timeout=t)
        except grpc.FutureTimeoutError:
            raise HydraError(grpc.StatusCode.DEADLINE_EXCEEDED, f"channel to {self.target} not ready after {t} s") from None

    def close(self) -> None:
        """Close Drive sessions started here, then the channel. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            sessions = list(self._sessions)
        for s in sessions:
            s.close()
        self._channel.close()

    def __enter__(self) -> "HydraClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"HydraClient({self.target!r}, timeout={self.timeout})"
