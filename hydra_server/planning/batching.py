"""Cross-robot batching: several requests' plans share each model pass.

A batchable planner is written as a generator of model calls (:meth:`Planner.plan_steps`): it
yields an :class:`EncodeCall` (its history) or a :class:`DecodeCall` (queries against its
memory) and is sent the result. :func:`run_alone` answers each call at once, with the very model
calls a plain :meth:`Planner.plan` makes; :func:`run_batched` advances R such generators in
lock-step and answers the calls that arrive together in one pass per compatible group, then
hands each request its own slice. Everything that makes a request itself (its memory, deadline,
constraints, planner settings and random generator) stays inside its generator, so a batched
plan draws the same numbers in the same order as the plan made alone.

Compatible: encodes always (each robot's frames VAE-encoded together, those its frame cache
lacks, :mod:`.frame_latents`; one encoder pass of batch R); decodes of the same candidate count,
horizon, forbidden-code masks and ``image`` flag (each memory then serves its own candidates,
folded into its query axis as a batch-1 memory is, ``CrossAttention``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Generator

import torch

from ..model.hydra import HydraModel, Intents
from .frame_cache import FrameCache
from .frame_latents import FrameCounts, history_latents

__all__ = ["EncodeCall", "DecodeCall", "Steps", "run_alone", "run_batched", "Cancelled", "batchable_model"]

Memory = list  # per decoder layer (k, v), each (1, heads, L, hd)


@dataclass
class EncodeCall:
    """One history -> its memory K/V. ``latents`` (1, K, C, h, w), or ``images`` (1, K, 3, S, S)
    as the :class:`~.types.History` holds them, for the model's VAE (``image_digests`` and
    ``frame_cache`` as :func:`.frame_latents.history_latents` takes them); poses (1, K, 3),
    actions (1, K, 2), masks (1, K) or None. Answered with ``(memory, vae_seconds, FrameCounts)``."""

    poses: torch.Tensor
    actions: torch.Tensor
    latents: torch.Tensor | None = None
    images: torch.Tensor | None = None
    image_valid: torch.Tensor | None = None
    pose_valid: torch.Tensor | None = None
    action_valid: torch.Tensor | None = None
    image_digests: tuple | None = None
    frame_cache: FrameCache | None = None


@dataclass
class DecodeCall:
    """Queries (B, h, d) against one request's memory, quantised with its masks (and through the
    visual codebook unless ``image`` is False). Answered with the :class:`Intents` that
    ``model.decode_intents`` would return."""

    memory: Memory
    queries: torch.Tensor
    forbidden_pose: torch.Tensor | None = None
    forbidden_action: torch.Tensor | None = None
    image: bool = True


Steps = Generator[Any, Any, Any]  # yields EncodeCall | DecodeCall, returns the request's result


class Cancelled(Exception):
    """The request's caller went away; its generator was closed between two passes."""


def batchable_model(model: HydraModel) -> bool:
    """Whether batched passes are available: the torch model (an ONNX Runtime session serves
    batch-1 memories only)."""
    return getattr(model, "runtime", "torch") == "torch"


def _stack(ts: list[torch.Tensor]) -> torch.Tensor:
    """torch.cat along the batch axis; a single tensor as it is (a plan alone copies nothing)."""
    return ts[0] if len(ts) == 1 else torch.cat(ts)


def _encode(model: HydraModel, calls: list[EncodeCall]) -> list[tuple[Memory, float, FrameCounts]]:
    """Each call's frames VAE-encoded (those its cache lacks), one encoder pass of batch R."""
    latents, vae = [], []
    for c in calls:
        if c.latents is not None:
            latents.append(c.latents)
            vae.append((0.0, FrameCounts()))
            continue
        t0 = time.perf_counter()
        valid = None if c.image_valid is None else c.image_valid[0]
        lat, counts = history_latents(model, c.images[0], valid, c.poses.device, c.image_digests, c.frame_cache)
        latents.append(lat[None])  # (1, K, C, h, w)
        vae.append((time.perf_counter() - t0, counts))
    R, K = len(calls), calls[0].poses.shape[1]

    def mask(name: str) -> torch.Tensor | None:
        ms = [getattr(c, name) for c in calls]
        if all(m is None for m in ms):
            return None
        return _stack([torch.ones(1, K, dtype=torch.bool, device=c.poses.device) if m is None else m
                       for c, m in zip(calls, ms)])  # (R, K)

    ctx = model.encode_history(_stack(latents), _stack([c.poses for c in calls]),
                               _stack([c.actions for c in calls]), mask("image_valid"), mask("pose_valid"),
                               mask("action_valid"))  # (R, H*P, d)
    kv = model.memory_kv(ctx)  # per layer (R, heads, L, hd)
    if R == 1:  # as the model returned it (an ONNX Runtime session's memory is its own type)
        return [(kv, *vae[0])]
    return [([(k[r:r + 1], v[r:r + 1]) for k, v in kv], *vae[r]) for r in range(R)]


def _slice(x: Any, a: int, b: int) -> Any:
    """Rows a:b of every batched tensor of an Intents / VQOutput (scalars such as the
    commitment loss are kept as they are)."""
    if x is None:  # a modality the pass did not quantise
        return None
    if isinstance(x, torch.Tensor):
        return x[a:b] if x.dim() > 0 else x
    return type(x)(**{f.name: _slice(getattr(x, f.name), a, b) for f in dataclasses.fields(x)})


def _same_mask(a: torch.Tensor | None, b: torch.Tensor | None) -> bool:
    return a is b or (a is not None and b is not None and torch.equal(a, b))


def _decode(model: HydraModel, calls: list[DecodeCall]) -> list[Intents]:
    """One decoder pass for calls of equal (B, h) and masks: memories stacked (R, ...) and
    queries (R*B, h, d), robot r's candidates in rows r*B..(r+1)*B."""
    if len(calls) == 1:
        c = calls[0]
        return [model.decode_intents(c.memory, c.queries, c.forbidden_pose, c.forbidden_action, image=c.image)]
    B = calls[0].queries.shape[0]
    memory = [(torch.cat([c.memory[l][0] for c in calls]), torch.cat([c.memory[l][1] for c in calls]))
              for l in range(len(calls[0].memory))]  # per layer (R, heads, L, hd)
    out = model.decode_intents(memory, torch.cat([c.queries for c in calls]),  # (R*B, h, d)
                               calls[0].forbidden_pose, calls[0].forbidden_action, image=calls[0].image)
    return [_slice(out, r * B, (r + 1) * B) for r in range(len(calls))]


def _answer(model: HydraModel, calls: list[Any]) -> list[Any]:
    """One pass for calls of one kind (a group from :func:`_groups`, or a single call)."""
    if isinstance(calls[0], EncodeCall):
        return _encode(model, calls)
    if isinstance(calls[0], DecodeCall):
        return _decode(model, calls)
    raise TypeError(f"a planner yielded {type(calls[0]).__name__}: expected EncodeCall or DecodeCall")


def _answer_alone(model: HydraModel, call: Any) -> Any:
    return _answer(model, [call])[0]


def run_alone(model: HydraModel, steps: Steps) -> Any:
    """Drive one request's generator, answering each call with its own model pass."""
    with torch.inference_mode():
        try:
            call = next(steps)
            while True:
                call = steps.send(_answer_alone(model, call))
        except StopIteration as stop:
            return stop.value


def _groups(calls: dict[int, Any]) -> list[list[int]]:
    """Request indices whose pending calls can share one pass (first-come order kept)."""
    groups: list[list[int]] = []
    for i, call in calls.items():
        for g in groups:
            other = calls[g[0]]
            if isinstance(call, EncodeCall) and isinstance(other, EncodeCall):
                g.append(i)
                break
            if (isinstance(call, DecodeCall) and isinstance(other, DecodeCall)
                    and call.queries.shape == other.queries.shape and call.image == other.image
                    and _same_mask(call.forbidden_pose, other.forbidden_pose)
                    and _same_mask(call.forbidden_action, other.forbidden_action)):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def run_batched(model: HydraModel, steps: list[Steps],
                alive: list[Callable[[], bool]] | None = None) -> list[Any]:
    """Drive R generators in lock-step; each round answers every pending call, one model pass
    per compatible group. Returns, per request, its result or the exception it raised
    (:class:`Cancelled` for one whose ``alive()`` turned False). A batched pass that fails is
    retried call by call, so a bad request fails alone."""
    results: list[Any] = [None] * len(steps)
    pending: dict[int, Any] = {}

    def advance(i: int, value: Any = None, first: bool = False) -> None:
        try:
            pending[i] = next(steps[i]) if first else steps[i].send(value)
        except StopIteration as stop:
            results[i] = stop.value
        except Exception as e:  # noqa: BLE001 -- this request's own failure, delivered to it alone
            results[i] = e

    with torch.inference_mode():
        for i in range(len(steps)):
            advance(i, first=True)
        while pending:
            calls, pending = pending, {}
            for i in list(calls):
                if alive is not None and not alive[i]():
                    steps[i].close()
                    results[i] = Cancelled("the caller went away")
                    del calls[i]
            for group in _groups(calls):
                batch = [calls[i] for i in group]
                try:
                    answers = _answer(model, batch)
                except Exception:  # noqa: BLE001 -- find out whose call it was
                    answers = None
                for j, i in enumerate(group):
                    if answers is not None:
                        advance(i, answers[j])
                        continue
                    try:
                        answer = _answer_alone(model, calls[i])
                    except Exception as e:  # noqa: BLE001
                        steps[i].close()
                        results[i] = e
                        continue
                    advance(i, answer)
    return results
