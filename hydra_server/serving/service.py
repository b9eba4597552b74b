"""The ``hydra.v1.HydraPlanner`` servicer (grpc.aio): a thin adapter from the five RPCs to the
plan pipeline (:mod:`.pipeline`), the Imagine stream (:mod:`.imagine_stream`) and the Drive
sessions (:mod:`.drive`).

Per call it keeps the bookkeeping: request id, in-flight gauge, draining, the robot the call acts
for, stream slots, and the mapping of a failure to a status (:mod:`.status`). A success always
carries a plan (never an empty reply). Every call, whatever its status, carries its request id in
the trailing metadata (``hydra-request-id``); tracebacks and internal details stay in the server
log. Nothing on the event loop touches the model or blocks.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid

import grpc

from hydra_client._proto import hydra_pb2, hydra_pb2_grpc

from .config import ServerConfig
from .deadline import call_deadline
from .drive import DriveSessions
from .imagine_stream import MAX_IMAGINE_NFE, MAX_IMAGINE_STEPS, imagine_frames
from .limits import StreamSlots
from .metrics import ServerMetrics
from .pipeline import PlanCall, PlanPipeline
from .planners import FOLLOW_MODES, PLANNERS
from .robots import RobotAuthorizer
from .status import Draining, decoded, grpc_status, robot_label
from .worker import ModelWorker

__all__ = ["HydraPlannerService", "MAX_IMAGINE_STEPS", "MAX_IMAGINE_NFE", "PROTO_VERSION"]

log = logging.getLogger(__name__)

PROTO_VERSION = "hydra.v1"


class HydraPlannerService(hydra_pb2_grpc.HydraPlannerServicer):
    """Args:
        model: a HydraModel in eval mode on its device (owned by ``worker`` from now on).
        worker: the model worker every model call goes through.
        metrics: this server's metrics.
        server_config: what GetModelInfo reports (trained, checkpoint_metadata, device), the
            bearer tokens (here they tie a request's robot_id to its token), the stream and
            observation-rate limits, the precision every model call runs under, and compile.
        decode_threads: CPU threads for image decoding (OpenCV releases the GIL).
        recorder: a :class:`~.recording.recorder.Recorder` every answered plan is handed to (None = off).
    """

    def __init__(self, model, worker: ModelWorker, metrics: ServerMetrics,
                 server_config: ServerConfig | None = None, *, decode_threads: int = 2, recorder=None):
        sc = server_config if server_config is not None else ServerConfig()
        self.pipeline = PlanPipeline(model, worker, metrics, sc, decode_threads=decode_threads, recorder=recorder)
        self.metrics = metrics
        self.limits = sc.limits
        self.robots = RobotAuthorizer(sc.tokens)
        self._slots = StreamSlots(self.limits)
        self.drive = DriveSessions(self.pipeline, self.robots, self.limits)
        self.draining = False
        self.model_info = self._model_info(model, sc)
        p = self.pipeline
        metrics.set_device(p.device)
        metrics.set_model_info({"preset": model.config.name, "device": p.device,
                                "trained": str(bool(sc.trained)).lower(), "proto_version": PROTO_VERSION,
                                "precision": p.precision,
                                "compile": p.compiled.mode if p.compiled is not None else "off",
                                "context_length": model.config.context_length,
                                "horizon": model.config.horizon, "image_size": model.config.image_size,
                                "dt": model.config.dt,
                                "trainable_parameters": self.model_info.trainable_parameters})

    def _model_info(self, model, sc: ServerConfig) -> hydra_pb2.ModelInfo:
        c = model.config
        return hydra_pb2.ModelInfo(
            preset=c.name, trainable_parameters=int(model.trainable_parameters()), rate_hz=1.0 / c.dt, dt=c.dt,
            context_length=c.context_length, horizon=c.horizon, image_size=c.image_size,
            image_codebook_size=c.image_codebook_size, pose_codebook_size=c.pose_codebook_size,
            action_codebook_size=c.action_codebook_size, planners=list(PLANNERS), follow_modes=list(FOLLOW_MODES),
            trained=bool(sc.trained), proto_version=PROTO_VERSION, device=self.pipeline.device,
            checkpoint_metadata=dict(sc.checkpoint_metadata))

    # What the server, the CLI and the benchmarks read of the pipeline.
    precision = property(lambda self: self.pipeline.precision)
    compiled = property(lambda self: self.pipeline.compiled)
    recorder = property(lambda self: self.pipeline.recorder,
                        lambda self, value: setattr(self.pipeline, "recorder", value))

    def begin_drain(self) -> None:
        """New calls get UNAVAILABLE; open Drive sessions end (UNAVAILABLE) after their current
        plan, so robots reconnect elsewhere at once instead of at the end of the grace period."""
        self.draining = True
        self.drive.begin_drain()

    def close(self) -> None:
        self.pipeline.close()

    async def warm_up(self) -> float:
        """One tiny plan through the pipeline before the first robot's (see PlanPipeline.warm_up)."""
        return await self.pipeline.warm_up()

    # --- per-call bookkeeping ----------------------------------------------------------------------
    @contextlib.asynccontextmanager
    async def _rpc(self, rpc: str, context):
        """Per-RPC bookkeeping: request id, in-flight gauge, status mapping, duration metric."""
        t0 = time.perf_counter()
        rid = uuid.uuid4().hex[:12]
        code = grpc.StatusCode.OK
        gauge = self.metrics.in_flight.labels(rpc=rpc)
        gauge.inc()
        with contextlib.suppress(Exception):  # a call already cancelled cannot take metadata
            context.set_trailing_metadata((("hydra-request-id", rid),))
        try:
            if self.draining:
                raise Draining()
            yield rid
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
            raise
        except grpc.aio.AbortError:
            raise
        except Exception as e:  # noqa: BLE001 -- every failure becomes a status, never a crash
            code, message = grpc_status(e, rpc, rid)
            await context.abort(code, message)
        finally:
            gauge.dec()
            self.metrics.observe_request(rpc, code.name, time.perf_counter() - t0)

    @contextlib.asynccontextmanager
    async def _stream_slot(self, context):
        key = self.robots.client_key(context)
        self._slots.acquire(key)
        try:
            yield
        finally:
            self._slots.release(key)

    def _call(self, rpc: str, rid: str, request, context, received: float, received_mono: float) -> PlanCall:
        robot = self.robots.authorize(request.robot_id, context)
        return PlanCall(rpc, rid, received, received_mono, call_deadline(context),
                        omit_candidates=request.options.omit_candidates, robot_id=robot)

    # --- the RPCs ----------------------------------------------------------------------------------
    async def Plan(self, request: hydra_pb2.PlanRequest, context) -> hydra_pb2.PlanResponse:
        received, received_mono = time.perf_counter(), time.monotonic()
        async with self._rpc("Plan", context) as rid:
            request = decoded(request)
            call = self._call("Plan", rid, request, context, received, received_mono)
            resp = await self.pipeline.plan(request, call)
            log.debug("Plan %s robot=%s planner=%s %.1f ms", rid, robot_label(call.robot_id), resp.planner,
                      resp.timing.total_ms)
            return resp

    async def FollowPath(self, request: hydra_pb2.FollowPathRequest, context) -> hydra_pb2.PlanResponse:
        received, received_mono = time.perf_counter(), time.monotonic()
        async with self._rpc("FollowPath", context) as rid:
            request = decoded(request)
            call = self._call("FollowPath", rid, request, context, received, received_mono)
            resp = await self.pipeline.follow(request, call)
            log.debug("FollowPath %s robot=%s mode=%s %.1f ms", rid, robot_label(call.robot_id), resp.planner,
                      resp.timing.total_ms)
            return resp

    async def GetModelInfo(self, request: hydra_pb2.GetModelInfoRequest, context) -> hydra_pb2.ModelInfo:
        async with self._rpc("GetModelInfo", context):
            decoded(request)
            return self.model_info

    async def Imagine(self, request: hydra_pb2.ImagineRequest, context):
        async with self._rpc("Imagine", context), self._stream_slot(context):
            request = decoded(request)
            async with contextlib.aclosing(imagine_frames(self.pipeline, request, context)) as frames:
                async for frame in frames:
                    yield frame

    async def Drive(self, request_iterator, context):
        async with self._rpc("Drive", context) as rid, self._stream_slot(context):
            self.metrics.drive_sessions.inc()
            try:
                session = self.drive.run(request_iterator, context, rid, call_deadline(context))
                async with contextlib.aclosing(session) as responses:
                    async for resp in responses:
                        yield resp
            finally:
                self.metrics.drive_sessions.dec()
