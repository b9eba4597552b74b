"""The plan pipeline every plan takes (Plan, FollowPath, Drive and the warm-up): decode the request,
choose the planner, set its deadline, run it on the model worker, pack the reply, record it.

Decoding runs off the event loop, so it never waits on a JPEG decoder: on the model worker itself
when the worker is idle (two thread hand-offs fewer on the reply's path), else on a small CPU
thread pool, so queued plans never wait on it either; only the :class:`~.worker.ModelWorker`
touches the model. A plan with a non-finite action, pose or cost never leaves: it fails with
INTERNAL.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from hydra_client._proto import hydra_pb2

from ..model.precision import autocast_context, resolve_precision
from ..planning.batching import batchable_model
from ..planning.frame_cache import FrameCache
from ..planning.frame_latents import batch_invariant
from . import wire
from .config import ServerConfig
from .deadline import ReplyTail, planner_deadline
from .frame_caches import FrameCaches
from .metrics import ServerMetrics
from .plan_job import PlanJob, run_batch
from .planners import PlannerChoice, PlannerFactory
from .recording.plan_input import capture as capture_input
from .recording.recorder import plan_record
from .status import NonFinitePlan, validation
from .worker import Batchable, ModelWorker

__all__ = ["PlanCall", "PlanPipeline", "check_finite_plan"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanCall:
    """Who asked for one plan, and when: what its deadline, metrics and recording need."""

    rpc: str | None  # "Plan", "FollowPath", "Drive"; None = the warm-up, kept out of metrics
    rid: str  # request id (the trailing metadata's hydra-request-id)
    received: float  # time.perf_counter() at receipt: the reply's total_ms counts from here
    received_mono: float  # the same instant on the monotonic clock, which deadlines use
    deadline: float | None  # the call's deadline (monotonic), None without one
    omit_candidates: bool = False
    robot_id: str = ""
    frame_cache: FrameCache | None = None  # the robot's latents of frames seen before (.frame_caches)


def check_finite_plan(plan) -> None:
    """Last line of defence: a plan with NaN/inf actions, poses or cost terms never leaves the
    server (the request fails with INTERNAL and the traceback is logged)."""
    bad = [name for name, a in (("actions", plan.actions), ("poses", plan.poses)) if not np.isfinite(a).all()]
    if not all(math.isfinite(float(v)) for v in plan.cost_terms.values()):
        bad.append("cost terms")
    if bad:
        raise NonFinitePlan(f"planner {plan.planner!r} produced non-finite {', '.join(bad)}")


def _timed(fn):
    """``(fn(), seconds it took)``, timed on the thread that runs it (the hops around it excluded)."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


class PlanPipeline:
    """Args:
        model: a HydraModel in eval mode on its device (owned by ``worker`` from now on).
        worker: the model worker every model call goes through.
        metrics: this server's metrics.
        server_config: the precision every model call runs under, compile, and the device.
        decode_threads: CPU threads for image decoding (OpenCV releases the GIL).
        recorder: a :class:`~.recording.recorder.Recorder` every answered plan is handed to (None = off).
    """

    def __init__(self, model, worker: ModelWorker, metrics: ServerMetrics,
                 server_config: ServerConfig | None = None, *, decode_threads: int = 2, recorder=None):
        sc = server_config if server_config is not None else ServerConfig()
        self.model, self.config = model, model.config
        self.worker, self.metrics, self.recorder = worker, metrics, recorder
        self.factory = PlannerFactory(model)
        self.frame_caches = FrameCaches(sc.frame_cache)
        self.tail = ReplyTail()
        self._decode_pool = ThreadPoolExecutor(max_workers=decode_threads, thread_name_prefix="hydra-decode")
        self.device = sc.device or str(next(model.parameters()).device)
        self.precision = resolve_precision(sc.precision, self.device)
        self.autocast = autocast_context(self.precision, self.device)
        # Cross-robot batching: the worker batches only when told to, and only torch models can.
        self.batching = worker.batch_max > 1 and batchable_model(model)
        # Compiled for the shapes warm_up reaches, eager for any other (see .compile).
        self.compiled = None
        if sc.compile:
            from .compile import compile_decoder

            self.compiled = compile_decoder(model)

    def close(self) -> None:
        self._decode_pool.shutdown(wait=False, cancel_futures=True)

    async def decode(self, fn, *args):
        """Run a decoding/validation function on the CPU pool (off the event loop)."""
        with validation():
            return await asyncio.get_running_loop().run_in_executor(self._decode_pool, fn, *args)

    # --- planner choice ---------------------------------------------------------------------------
    def choose_plan(self, options: hydra_pb2.PlanOptions, field: str = "options") -> PlannerChoice:
        with validation():
            return self.factory.for_plan(options, field=field)

    def choose_follow(self, mode: int, omega: float, options: hydra_pb2.PlanOptions, **fields) -> PlannerChoice:
        with validation():
            return self.factory.for_follow(mode, omega, options, **fields)

    # --- the unary requests -----------------------------------------------------------------------
    def _robot_call(self, call: PlanCall) -> PlanCall:
        """A unary call with its robot's frame cache (after the request decoded: a bad frame
        never reaches a cache)."""
        return dataclasses.replace(call, frame_cache=self.frame_caches.for_robot(call.robot_id))

    async def plan(self, request: hydra_pb2.PlanRequest, call: PlanCall) -> hydra_pb2.PlanResponse:
        """A PlanRequest: options checked first (before a queue slot or a decode), then the history."""
        choice = self.choose_plan(request.options)
        return await self._decode_and_run(call, choice, wire.decode_plan_request, request)

    async def follow(self, request: hydra_pb2.FollowPathRequest, call: PlanCall) -> hydra_pb2.PlanResponse:
        choice = self.choose_follow(request.mode, request.omega, request.options)
        return await self._decode_and_run(call, choice, wire.decode_follow_request, request)

    async def _decode_and_run(self, call: PlanCall, choice: PlannerChoice, decode, request) -> hydra_pb2.PlanResponse:
        """``decode(request, S, K) -> (entries, goal)``, then the plan. An idle worker decodes the
        request as its job starts, where the hops to the pool and back would only delay it; a busy
        one gets it decoded, so the plans queued before it never wait on a JPEG decoder."""
        fn = functools.partial(decode, request, self.config.image_size, self.config.context_length)
        call = self._robot_call(call)
        if self.worker.idle:
            return await self.run(call, choice, decode=fn)
        (entries, goal), decode_s = await self.decode(_timed, fn)
        return await self.run(call, choice, entries, goal, decode_s)

    # --- the plan itself --------------------------------------------------------------------------
    def _timing_ms(self, plan, *, queue_s: float, run_s: float, decode_s: float,
                   received: float) -> dict[str, float]:
        t = plan.timing
        return {"queue": queue_s * 1e3, "image_decode": decode_s * 1e3, "model": run_s * 1e3,
                "vae": t.get("vae", 0.0) * 1e3,
                "encode": t.get("encode", 0.0) * 1e3, "search": t.get("search", 0.0) * 1e3,
                "decode": t.get("decode", 0.0) * 1e3, "total": (time.perf_counter() - received) * 1e3}

    async def run(self, call: PlanCall, choice: PlannerChoice, entries: list[wire.ObservationEntry] | None = None,
                  goal=None, decode_s: float = 0.0, *, decode=None) -> hydra_pb2.PlanResponse:
        """Plan on the worker under the deadline policy (:mod:`.deadline`), pack the reply, observe
        its metrics and hand it to the recorder. ``decode``: instead of ``entries`` and ``goal``,
        the request's decoding, run on the worker (:class:`~.plan_job.PlanJob`)."""
        c = self.config
        kind = type(choice.planner).__name__
        deadline = planner_deadline(call.received_mono, call.deadline, choice.budget_s, self.tail.get(kind))
        recording = call.rpc is not None and self.recorder is not None and self.recorder.enabled
        request = PlanJob(entries, goal, choice, deadline, c, self.autocast, record=recording,
                          frame_cache=call.frame_cache, decode=decode)
        batch = None
        if self.batching and choice.planner.batchable:
            batch = Batchable(key="plan", run=functools.partial(run_batch, self.model, self.autocast),
                              payload=request)
        done = await self.worker.submit(request.plan, deadline=call.deadline, batch=batch)
        plan, entries, goal = done.value, request.entries, request.goal
        check_finite_plan(plan)
        timing = self._timing_ms(plan, queue_s=done.queue_seconds, run_s=done.run_seconds - request.decode_seconds,
                                 decode_s=decode_s + request.decode_seconds, received=call.received)
        resp = wire.plan_response(plan, observation_stamp=entries[-1].stamp, request_id=call.rid, timing_ms=timing,
                                  omit_candidates=call.omit_candidates)
        # The tail this reply needed after the search ended: the winner's decode, then packing.
        self.tail.observe(kind, plan.timing.get("decode", 0.0) + (time.monotonic() - request.plan_end))
        if call.rpc is not None:
            self.metrics.observe_plan(call.rpc, plan, {k: v / 1e3 for k, v in timing.items()},
                                      timing["total"] / 1e3, robot_id=call.robot_id)
            if recording:
                inputs = capture_input(call.rpc, call.rid, entries, goal, choice, generator_state=request.start_state,
                                       precision=self.precision, model_config=c)
                self.recorder.submit(plan_record(call.rpc, call.rid, call.robot_id, entries, goal, plan, timing,
                                                 inputs))
        return resp

    # --- warm-up ----------------------------------------------------------------------------------
    async def warm_up(self) -> float:
        """One tiny plan through the whole path (worker, planner, packing): the first call pays for
        lazy initialisation (kernels, allocator) here instead of on a robot's first request.
        Returns its duration in seconds."""
        t0 = time.perf_counter()
        entries = [wire.ObservationEntry(0.0, None, np.zeros(3), None)]
        goal = wire.TargetSpec(np.array([[1.0, 0.0]]), False, hydra_pb2.FRAME_ROBOT).resolve(np.zeros(3))

        async def plan(options: hydra_pb2.PlanOptions) -> None:
            call = PlanCall(None, "warmup", time.perf_counter(), time.monotonic(), None, omit_candidates=True)
            await self.run(call, self.factory.for_plan(options), entries, goal, 0.0)

        await plan(hydra_pb2.PlanOptions(iterations=1, candidates=2))

        def frames_check(job) -> bool:  # once per encoder scope: here, not in a robot's first plan
            with torch.inference_mode(), self.autocast():
                return batch_invariant(self.model, self.device)

        batched = (await self.worker.submit(frames_check)).value
        log.info("history frames VAE-encoded %s", "together (batch-invariant)" if batched else "one per call")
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
