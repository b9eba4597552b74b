"""Imagine: a world-model rollout along commanded actions, each frame streamed as soon as the
worker has it; a client that goes away frees the model after the current frame."""

from __future__ import annotations

import asyncio
import math

import torch

from hydra_client._proto import hydra_pb2

from ..planning.imagine import imagine
from . import wire
from .deadline import call_deadline
from .status import NonFinitePlan
from .wire import WireError

__all__ = ["imagine_frames", "MAX_IMAGINE_STEPS", "MAX_IMAGINE_NFE"]

# 64 frames = 16 s of rollout at 4 Hz, already past where a world model's frames mean much;
# 200 Euler steps = 4x the paper's visual NFE.
MAX_IMAGINE_STEPS = 64
MAX_IMAGINE_NFE = 200


def decode_imagine_request(request: hydra_pb2.ImagineRequest, config):
    """The request's history entries and its (steps, 2) commanded actions, checked."""
    entries = wire.decode_history(request.history, config.image_size, config.context_length)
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


def _rollout(pipeline, entries, actions, request, frames: asyncio.Queue):
    """The worker's job: the rollout, each frame posted to ``frames`` on the event loop."""
    c = pipeline.config
    nfe, fmt = request.nfe or None, request.format
    generator = torch.Generator().manual_seed(int(request.seed)) if request.seed else None
    stamp0 = entries[-1].stamp

    def work(job):
        history = wire.build_history(entries, c.image_size, c.context_length)
        sent = 0
        with pipeline.autocast():  # the rollout is lazy: every frame is computed inside
            for f in imagine(pipeline.model, history, actions, nfe=nfe, generator=generator):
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
    return work


async def imagine_frames(pipeline, request: hydra_pb2.ImagineRequest, context):
    """The ImaginedFrames of one request, in order, as the worker produces them."""
    deadline = call_deadline(context)
    entries, actions = await pipeline.decode(decode_imagine_request, request, pipeline.config)
    frames: asyncio.Queue = asyncio.Queue()
    fut = pipeline.worker.submit(_rollout(pipeline, entries, actions, request, frames), deadline=deadline)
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
