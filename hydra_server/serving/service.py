"""The ``hydra.v1.HydraPlanner`` servicer (grpc.aio): Plan, FollowPath, Imagine, Drive, GetModelInfo.

How a request flows: the handler validates and decodes it (images on a small CPU thread pool, so
the event loop never waits on a JPEG decoder), builds the planner for its options, and submits
one function to the :class:`~.worker.ModelWorker`, which owns the model; the handler awaits the
result and packs the reply. Nothing on the event loop touches the model or blocks.

A failure becomes a status in :mod:`.status`; a success always carries a plan (never an empty
reply). Every call, whatever its status, carries its request id in the trailing metadata
(``hydra-request-id``); tracebacks and internal details stay in the server log.

Time budget of a plan: ``min(options.budget_ms from receipt, the call's deadline)``, less a
reserve for the winner's flow decode and the reply: 10 % of the call's time (at most 50 ms), or
1.5x what that tail took in recent plans of the same planner when more (at most half the call),
so a slow or loaded device stops its search early enough to still answer in time. The planner
stops at an iteration boundary near it and returns its best plan so far
(``iterations_done < iterations_requested``).

Drive sessions run in :mod:`.drive`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import secrets
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import torch

from hydra_client._proto import hydra_pb2, hydra_pb2_grpc

from ..model.precision import autocast_context, resolve_precision
from ..planning.batching import batchable_model, run_batched
from ..planning.types import Deadline
from . import wire
from .auth import authenticated_robot
from .config import ServerConfig
from .drive import DriveSession, run_session
from .limits import StreamSlots
from .metrics import ServerMetrics
from .planners import FOLLOW_MODES, PLANNERS, PlannerChoice, PlannerFactory
from .plan_input import capture as capture_input
from .recorder import plan_record
from .status import (ROBOT_ID_MAX, Draining, NonFinitePlan, PermissionDenied, decoded, grpc_status, robot_label,
                     validation)
from .wire import WireError
from .worker import Batchable, ModelWorker

__all__ = ["HydraPlannerService", "MAX_IMAGINE_STEPS", "MAX_IMAGINE_NFE", "PROTO_VERSION"]

log = logging.getLogger(__name__)

PROTO_VERSION = "hydra.v1"
# Imagine limits: 64 frames = 16 s of rollout at 4 Hz, already past where a world model's frames
# mean much; 200 Euler steps = 4x the paper's visual NFE.
MAX_IMAGINE_STEPS = 64
MAX_IMAGINE_NFE = 200
# Reserve of the call's time for the winner's decode and the reply: 10 %, at most 50 ms.
_RESERVE_FRACTION, _RESERVE_MAX_S = 0.1, 0.05
# ... or this multiple of the measured tail (flow decode + packing + hand-off): the slowest recent
# one, decaying toward faster ones with weight _TAIL_EMA.
_TAIL_MARGIN, _TAIL_EMA = 1.5, 0.3



def _check_finite_plan(plan) -> None:
    """Last line of defence: a plan with NaN/inf actions, poses or cost terms never leaves the
    server (the request fails with INTERNAL and the traceback is logged)."""
    bad = [name for name, a in (("actions", plan.actions), ("poses", plan.poses)) if not np.isfinite(a).all()]
    if not all(math.isfinite(float(v)) for v in plan.cost_terms.values()):
        bad.append("cost terms")
    if bad:
        raise NonFinitePlan(f"planner {plan.planner!r} produced non-finite {', '.join(bad)}")


def _call_deadline(context) -> float | None:
    """The call's deadline on the monotonic clock, or None without one."""
    remaining = context.time_remaining()
    if remaining is None or not math.isfinite(remaining) or remaining > 1e8:
        return None
    return time.monotonic() + remaining


def _planner_deadline(received: float, call_deadline: float | None, budget_s: float | None,
                      tail_s: float = 0.0) -> Deadline:
    """The planner's anytime deadline (monotonic): the request's budget from receipt, bounded by the
    call's deadline less the reply reserve; ``tail_s`` = the recent search-end-to-reply time."""
    ends = []
    if budget_s is not None:
        ends.append(received + budget_s)
    if call_deadline is not None:
        span = max(0.0, call_deadline - received)
        reserve = max(min(_RESERVE_MAX_S, _RESERVE_FRACTION * span), min(_TAIL_MARGIN * tail_s, 0.5 * span))
        ends.append(call_deadline - reserve)
    return Deadline(None) if not ends else Deadline(at=min(ends))


class _PlanWork:
    """One plan's inputs on their way to the worker, run alone or in a batch. ``record``: the plan
    is recorded, so its draws must be replayable (``start_state``)."""

    def __init__(self, entries, goal, choice: PlannerChoice, deadline: Deadline, *, record: bool = False):
        self.entries, self.goal, self.choice, self.deadline = entries, goal, choice, deadline
        self.plan_end = 0.0  # time.monotonic() when the search and its decode ended
        self.record = record
        self.generator = choice.generator
        if record and self.generator is None:
            # A fresh seeded CPU generator (what a seeded request has) instead of torch's global
            # RNG, whose state other work moves.
            self.generator = torch.Generator().manual_seed(secrets.randbits(63))
        self.start_state = None  # the generator's state when the plan started (recorded plans)

    def _history(self, config):
        if self.record:  # here, on the worker: a Drive session's generator moves on plan by plan
            self.start_state = self.generator.get_state()
        return wire.build_history(self.entries, config.image_size, config.context_length)

    def plan(self, config, autocast):
        """Alone, on the worker thread."""
        history, ch = self._history(config), self.choice
        with autocast():  # thread-local: entered on the worker thread
            out = ch.planner.plan(history, self.goal, constraints=ch.constraints, deadline=self.deadline,
                                  generator=self.generator)
        self.plan_end = time.monotonic()
        return out

    def steps(self, config):
        """The same plan as a generator of model calls, for a batch."""
        ch = self.choice
        return ch.planner.plan_steps(self._history(config), self.goal, constraints=ch.constraints,
                                     deadline=self.deadline, generator=self.generator)


class HydraPlannerService(hydra_pb2_grpc.HydraPlannerServicer):
    """Args:
        model: a HydraModel in eval mode on its device (owned by ``worker`` from now on).
        worker: the model worker every model call goes through.
        metrics: this server's metrics.
        server_config: what GetModelInfo reports (trained, checkpoint_metadata, device), the
            bearer tokens (here they tie a request's robot_id to its token), the stream and
            observation-rate limits, the precision every model call runs under, and compile.
        decode_threads: CPU threads for image decoding (OpenCV releases the GIL).
        recorder: a :class:`~.recorder.Recorder` every answered plan is handed to (None = off).
    """

    def __init__(self, model, worker: ModelWorker, metrics: ServerMetrics,
                 server_config: ServerConfig | None = None, *, decode_threads: int = 2, recorder=None):
        sc = server_config if server_config is not None else ServerConfig()
        self.model = model
        self.tokens = sc.tokens
        self.limits = sc.limits
        self._slots = StreamSlots(self.limits)
        self._tail_s: dict[str, float] = {}  # planner class -> EMA of search-end-to-reply seconds
        self.config = model.config
        self.worker = worker
        self.metrics = metrics
        self.recorder = recorder
        self.factory = PlannerFactory(model)
        self.draining = False
        self.sessions: set[DriveSession] = set()  # open Drive sessions (drained on shutdown)
        self._decode_pool = ThreadPoolExecutor(max_workers=decode_threads, thread_name_prefix="hydra-decode")
        c = self.config
        self.device = sc.device or str(next(model.parameters()).device)
        self.precision = resolve_precision(sc.precision, self.device)
        self._autocast = autocast_context(self.precision, self.device)
        # Cross-robot batching: the worker batches only when told to, and only torch models can.
        self.batching = worker.batch_max > 1 and batchable_model(model)
        # Compiled for the shapes warm_up reaches, eager for any other (see .compile).
        self.compiled = None
        if sc.compile:
            from .compile import compile_decoder

            self.compiled = compile_decoder(model)
        self.model_info = hydra_pb2.ModelInfo(
            preset=c.name, trainable_parameters=int(model.trainable_parameters()), rate_hz=1.0 / c.dt, dt=c.dt,
            context_length=c.context_length, horizon=c.horizon, image_size=c.image_size,
            image_codebook_size=c.image_codebook_size, pose_codebook_size=c.pose_codebook_size,
            action_codebook_size=c.action_codebook_size, planners=list(PLANNERS), follow_modes=list(FOLLOW_MODES),
            trained=bool(sc.trained), proto_version=PROTO_VERSION, device=self.device,
            checkpoint_metadata=dict(sc.checkpoint_metadata))
        metrics.set_device(self.device)
        metrics.set_model_info({"preset": c.name, "device": self.device, "trained": str(bool(sc.trained)).lower(),
                                "proto_version": PROTO_VERSION, "precision": self.precision,
                                "compile": self.compiled.mode if self.compiled is not None else "off",
                                "context_length": c.context_length,
                                "horizon": c.horizon, "image_size": c.image_size, "dt": c.dt,
                                "trainable_parameters": self.model_info.trainable_parameters})

    def begin_drain(self) -> None:
        """New calls get UNAVAILABLE; open Drive sessions end (UNAVAILABLE) after their current
        plan, so robots reconnect elsewhere at once instead of at the end of the grace period."""
        self.draining = True
        for session in self.sessions:
            session.wake.set()

    def close(self) -> None:
        self._decode_pool.shutdown(wait=False, cancel_futures=True)

    # --- plumbing --------------------------------------------------------------------------------
    async def decode(self, fn, *args):
        """Run a decoding/validation function on the CPU pool (off the event loop)."""
        with validation():
            return await asyncio.get_running_loop().run_in_executor(self._decode_pool, fn, *args)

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

    def authorize(self, claimed: str, context, field: str = "robot_id") -> str:
        """The robot a request acts for: with tokens, its token's robot (a different non-empty
        ``claimed`` id is PERMISSION_DENIED); without, what it claims."""
        if self.tokens is None:
            return claimed
        robot = authenticated_robot(self.tokens, context)
        if robot is None:  # the interceptor lets no such call through; never trust a claim
            raise PermissionDenied("authorization: no valid bearer token")
        if claimed and claimed != robot:
            raise PermissionDenied(f"{field}: {claimed[:ROBOT_ID_MAX]!r} is not the robot this token belongs to")
        return robot

    def _client_key(self, context) -> str:
        """Whom a stream counts against: the token's robot, else the peer's address (no port)."""
        robot = authenticated_robot(self.tokens, context)
        if robot is not None:
            return "robot:" + robot
        peer = context.peer() or "?"
        return "peer:" + peer.rsplit(":", 1)[0]

    @contextlib.asynccontextmanager
    async def _stream_slot(self, context):
        key = self._client_key(context)
        self._slots.acquire(key)
        try:
            yield
        finally:
            self._slots.release(key)

    def _timing_ms(self, plan, *, queue_s: float, run_s: float, decode_s: float,
                   received: float) -> dict[str, float]:
        t = plan.timing
        return {"queue": queue_s * 1e3, "image_decode": decode_s * 1e3, "model": run_s * 1e3,
                "vae": t.get("vae", 0.0) * 1e3,
                "encode": t.get("encode", 0.0) * 1e3, "search": t.get("search", 0.0) * 1e3,
                "decode": t.get("decode", 0.0) * 1e3, "total": (time.perf_counter() - received) * 1e3}

    async def run_plan(self, rpc: str | None, choice: PlannerChoice, entries: list[wire.ObservationEntry],
                        goal, *, received: float, received_mono: float, call_deadline: float | None,
                        decode_s: float, rid: str, omit_candidates: bool,
                        robot_id: str = "") -> hydra_pb2.PlanResponse:
        """Plan on the worker and pack the reply (shared by Plan, FollowPath, Drive and the warm-up,
        whose ``rpc`` None keeps it out of the metrics)."""
        c = self.config
        kind = type(choice.planner).__name__
        deadline = _planner_deadline(received_mono, call_deadline, choice.budget_s, self._tail_s.get(kind, 0.0))
        recording = rpc is not None and self.recorder is not None and self.recorder.enabled
        request = _PlanWork(entries, goal, choice, deadline, record=recording)
        batch = None
        if self.batching and choice.planner.batchable:
            batch = Batchable(key="plan", run=self._plan_batch, payload=request)
        done = await self.worker.submit(lambda job: request.plan(c, self._autocast), deadline=call_deadline,
                                        batch=batch)
        plan = done.value
        _check_finite_plan(plan)
        timing = self._timing_ms(plan, queue_s=done.queue_seconds, run_s=done.run_seconds, decode_s=decode_s,
                                 received=received)
        resp = wire.plan_response(plan, observation_stamp=entries[-1].stamp, request_id=rid, timing_ms=timing,
                                  omit_candidates=omit_candidates)
        # The tail this reply needed after the search ended: the winner's decode, then packing.
        tail = plan.timing.get("decode", 0.0) + (time.monotonic() - request.plan_end)
        prev = self._tail_s.get(kind)
        # Rise at once, decay slowly: one slow tail (a loaded device) must protect the next call.
        self._tail_s[kind] = tail if prev is None or tail > prev else prev + _TAIL_EMA * (tail - prev)
        if rpc is not None:
            self.metrics.observe_plan(rpc, plan, {k: v / 1e3 for k, v in timing.items()}, timing["total"] / 1e3,
                                      robot_id=robot_id)
            if recording:
                inputs = capture_input(rpc, rid, entries, goal, choice, generator_state=request.start_state,
                                       precision=self.precision, model_config=c)
                self.recorder.submit(plan_record(rpc, rid, robot_id, entries, goal, plan, timing, inputs))
        return resp

    def _plan_batch(self, jobs) -> list:
        """Worker thread: several robots' batchable plans, their model passes shared
        (``planning.batching``); a value or an exception per job, in order."""
        c, works = self.config, [j.batch.payload for j in jobs]
        results: list = [None] * len(jobs)
        steps, index, alive = [], [], []
        for i, (job, w) in enumerate(zip(jobs, works)):
            try:
                steps.append(w.steps(c))
            except Exception as e:  # noqa: BLE001 -- this request's bad history, reported to it alone
                results[i] = e
                continue
            index.append(i)
            alive.append(lambda job=job: not job.cancelled())
        with self._autocast():
            out = run_batched(self.model, steps, alive)
        end = time.monotonic()
        for i, r in zip(index, out):
            results[i] = r
            works[i].plan_end = end
        return results

    def _decode_plan_request(self, request: hydra_pb2.PlanRequest):
        t0 = time.perf_counter()
        c = self.config
        entries = wire.decode_history(request.history, c.image_size, c.context_length)
        if not request.HasField("goal"):
            raise WireError("goal", "expected a goal pose, a goal image, or both")
        goal = wire.goal_spec(request.goal, c.image_size).resolve(entries[-1].pose)
        return entries, goal, time.perf_counter() - t0

    def _decode_follow_request(self, request: hydra_pb2.FollowPathRequest):
        t0 = time.perf_counter()
        c = self.config
        entries = wire.decode_history(request.history, c.image_size, c.context_length)
        spec = wire.path_spec(request.path, request.subgoal if request.HasField("subgoal") else None, request.frame)
        return entries, spec.resolve(entries[-1].pose), time.perf_counter() - t0

    # --- unary RPCs ------------------------------------------------------------------------------
    async def Plan(self, request: hydra_pb2.PlanRequest, context) -> hydra_pb2.PlanResponse:
        received, received_mono = time.perf_counter(), time.monotonic()
        async with self._rpc("Plan", context) as rid:
            request = decoded(request)
            robot = self.authorize(request.robot_id, context)
            call_deadline = _call_deadline(context)
            with validation():
                choice = self.factory.for_plan(request.options)
            entries, goal, decode_s = await self.decode(self._decode_plan_request, request)
            resp = await self.run_plan("Plan", choice, entries, goal, received=received, received_mono=received_mono,
                                        call_deadline=call_deadline, decode_s=decode_s, rid=rid,
                                        omit_candidates=request.options.omit_candidates, robot_id=robot)
            log.debug("Plan %s robot=%s planner=%s %.1f ms", rid, robot_label(robot), resp.planner,
                      resp.timing.total_ms)
            return resp

    async def FollowPath(self, request: hydra_pb2.FollowPathRequest, context) -> hydra_pb2.PlanResponse:
        received, received_mono = time.perf_counter(), time.monotonic()
        async with self._rpc("FollowPath", context) as rid:
            request = decoded(request)
            robot = self.authorize(request.robot_id, context)
            call_deadline = _call_deadline(context)
            with validation():
                choice = self.factory.for_follow(request.mode, request.omega, request.options)
            entries, goal, decode_s = await self.decode(self._decode_follow_request, request)
            resp = await self.run_plan("FollowPath", choice, entries, goal, received=received,
                                        received_mono=received_mono, call_deadline=call_deadline, decode_s=decode_s,
                                        rid=rid, omit_candidates=request.options.omit_candidates,
                                        robot_id=robot)
            log.debug("FollowPath %s robot=%s mode=%s %.1f ms", rid, robot_label(robot), resp.planner,
                      resp.timing.total_ms)
            return resp

    async def GetModelInfo(self, request: hydra_pb2.GetModelInfoRequest, context) -> hydra_pb2.ModelInfo:
        async with self._rpc("GetModelInfo", context):
            decoded(request)
            return self.model_info

    # --- Imagine (server streaming) ----------------------------------------------------------------
    def _decode_imagine_request(self, request: hydra_pb2.ImagineRequest):
        c = self.config
        entries = wire.decode_history(request.history, c.image_size, c.context_length)
        n = len(request.actions)
        if n == 0:
            raise WireError("actions", "expected at least one commanded action")
        steps = request.steps or n
        if steps > n:
            raise WireError("steps", f"{steps} frames requested but only {n} actions given")
        if steps > MAX_IMAGINE_STEPS:
            raise WireError("steps", f"{steps} exceeds the limit of {MAX_IMAGINE_STEPS} frames")
        if request.nfe > MAX_IMAGINE_NFE:
            raise WireError("nfe", f"{request.nfe} exceeds the limit of {MAX_IMAGINE_NFE}")
        wire.check_enum("format", request.format, hydra_pb2.ImageFormat)
        actions = torch.tensor([[wire.finite(f"actions[{i}].v", a.v, wire.MAX_SPEED, " m/s"),
                                 wire.finite(f"actions[{i}].w", a.w, wire.MAX_SPEED, " rad/s")]
                                for i, a in enumerate(request.actions[:steps])], dtype=torch.float32)
        return entries, actions

    async def Imagine(self, request: hydra_pb2.ImagineRequest, context):
        async with self._rpc("Imagine", context) as rid, self._stream_slot(context):
            request = decoded(request)
            async with contextlib.aclosing(self._imagine(request, context, rid)) as frames:
                async for frame in frames:
                    yield frame

    async def _imagine(self, request: hydra_pb2.ImagineRequest, context, rid: str):
        from ..planning.imagine import imagine  # lazily: the planning package may still grow

        c, model = self.config, self.model
        call_deadline = _call_deadline(context)
        entries, actions = await self.decode(self._decode_imagine_request, request)
        nfe, fmt = request.nfe or None, request.format
        generator = torch.Generator().manual_seed(int(request.seed)) if request.seed else None
        stamp0 = entries[-1].stamp
        frames: asyncio.Queue = asyncio.Queue()

        def work(job):
            history = wire.build_history(entries, c.image_size, c.context_length)
            sent = 0
            with self._autocast():  # the rollout is lazy: every frame is computed inside
                for f in imagine(model, history, actions, nfe=nfe, generator=generator):
                    pose = f.pose.detach().double().cpu().tolist()
                    if not all(math.isfinite(v) for v in (*pose, float(f.c_vq), float(f.c_ent))):
                        raise NonFinitePlan(f"imagined frame {f.step} is not finite")
                    msg = hydra_pb2.ImaginedFrame(
                        step=f.step, stamp=stamp0 + f.step * c.dt, image=wire.encode_image(f.image, fmt),
                        pose=hydra_pb2.Pose2D(x=pose[0], y=pose[1], yaw=pose[2]), c_vq=f.c_vq, c_ent=f.c_ent)
                    # Each frame goes out as soon as it exists, not when the rollout ends.
                    job.loop.call_soon_threadsafe(frames.put_nowait, msg)
                    sent += 1
                    if job.cancelled() or job.remaining() <= 0:
                        break  # nobody is listening any more: free the model
            return sent

        fut = self.worker.submit(work, deadline=call_deadline)
        try:
            while True:
                if not frames.empty():
                    yield frames.get_nowait()
                    continue
                if fut.done():
                    fut.result()  # raises the worker's exception, if any
                    # Frames are posted before the result, so the queue holds them all by now.
                    while not frames.empty():
                        yield frames.get_nowait()
                    return
                getter = asyncio.ensure_future(frames.get())
                await asyncio.wait({getter, fut}, return_when=asyncio.FIRST_COMPLETED)
                if getter.done():
                    yield getter.result()
                else:
                    getter.cancel()
        finally:
            if not fut.done():
                fut.cancel()  # the worker sees job.cancelled() and stops after the current frame

    # --- Drive (bidirectional) -----------------------------------------------------------------------
    async def Drive(self, request_iterator, context):
        async with self._rpc("Drive", context) as rid, self._stream_slot(context):
            self.metrics.drive_sessions.inc()
            try:
                session = run_session(self, request_iterator, context, rid, _call_deadline(context))
                async with contextlib.aclosing(session) as responses:
                    async for resp in responses:
                        yield resp
            finally:
                self.metrics.drive_sessions.dec()

    # --- warm-up -----------------------------------------------------------------------------------
    async def warm_up(self) -> float:
        """One tiny plan through the whole path (worker, planner, packing): the first call pays for
        lazy initialisation (kernels, allocator) here instead of on a robot's first request.
        Returns its duration in seconds."""
        t0 = time.perf_counter()
        entries = [wire.ObservationEntry(0.0, None, np.zeros(3), None)]
        goal = wire.TargetSpec(np.array([[1.0, 0.0]]), False, hydra_pb2.FRAME_ROBOT).resolve(np.zeros(3))

        async def plan(options: hydra_pb2.PlanOptions) -> None:
            await self.run_plan(None, self.factory.for_plan(options), entries, goal, received=time.perf_counter(),
                                 received_mono=time.monotonic(), call_deadline=None, decode_s=0.0, rid="warmup",
                                 omit_candidates=True)

        await plan(hydra_pb2.PlanOptions(iterations=1, candidates=2))
        if self.compiled is not None:
            # The default request's shapes (DLP N x B x H: the prior pass and the candidates'),
            # twice: compiled now, not on a robot's first call; CUDA graphs record on the second.
            with self.compiled.warming():
                for _ in range(2):
                    await plan(hydra_pb2.PlanOptions())
            if self.compiled.failed:
                log.warning("serving the eager decoder: %s", self.compiled.failed)
            else:
                log.info("intent decoder compiled (%s) for %d shape(s)", self.compiled.mode, self.compiled.graphs)
        return time.perf_counter() - t0
