"""Time (and count the FLOPs of) the model calls a planner makes, from outside the planner.

The planners are not instrumented, so what is timed is what the server runs: :class:`ModelProbe`
shadows a few :class:`HydraModel` methods *on the instance* with recording wrappers and removes
them again (``del model.<name>`` brings back the class's method); nested calls are recorded once,
at the outermost, and on CUDA each wrapper synchronises around its call. :func:`dlp_stages` turns
one DLP plan's calls into its stages (VAE encode, history encode, prior decode, each search
iteration, flow decode) and raises when the call pattern changes, rather than mislabel a stage.
Each stage's model calls and boundaries: docs/benchmarking.md §2.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from ..timing import sync
from .flops import counting

__all__ = ["Call", "ModelProbe", "dlp_stages", "PROBED_METHODS"]

PROBED_METHODS = ("encode_images", "encode_history", "memory_kv", "intent_queries", "decode_intents",
                  "decode_deterministic", "flow_decode_pose", "flow_decode_action", "flow_decode_image",
                  "decode_latents")


@dataclass
class Call:
    name: str
    t0: float  # perf_counter seconds
    t1: float
    flops: int | None  # counted FLOPs of the call (None unless the probe counts)
    batch: int | None  # leading dimension of the first tensor argument

    @property
    def seconds(self) -> float:
        return self.t1 - self.t0


def _batch(args) -> int | None:
    for a in args:
        if isinstance(a, torch.Tensor):
            return int(a.shape[0]) if a.dim() else None
    return None


class ModelProbe:
    """``with ModelProbe(model, count_flops=False) as probe: planner.plan(...)``; then ``probe.calls``.

    ``count_flops=True`` runs a :func:`.flops.counting` FlopCounterMode for the whole block and
    reads its running total around each call (``probe.total_flops()`` is the block's total, model
    calls or not). Do not time with it on: the counter slows every op.
    """

    def __init__(self, model, methods=PROBED_METHODS, count_flops: bool = False):
        self.model, self.methods, self.count = model, tuple(methods), count_flops
        self.device = next(model.parameters()).device
        self.calls: list[Call] = []
        self._depth = 0
        self._counter = None

    def _flops_now(self) -> int:
        return int(self._counter.get_total_flops()) if self._counter is not None else 0

    def _wrap(self, name: str, fn):
        def probed(*args, **kwargs):
            if self._depth:
                return fn(*args, **kwargs)
            self._depth += 1
            try:
                sync(self.device)
                f0, t0 = self._flops_now(), time.perf_counter()
                out = fn(*args, **kwargs)
                sync(self.device)
                t1, f1 = time.perf_counter(), self._flops_now()
            finally:
                self._depth -= 1
            self.calls.append(Call(name, t0, t1, f1 - f0 if self._counter is not None else None, _batch(args)))
            return out
        return probed

    def total_flops(self) -> int | None:
        return self._flops_now() if self._counter is not None else None

    def reset(self) -> None:
        self.calls = []

    def __enter__(self) -> "ModelProbe":
        for name in self.methods:
            if name in vars(self.model):
                raise RuntimeError(f"model.{name} is already shadowed on the instance (nested probe?)")
            setattr(self.model, name, self._wrap(name, getattr(self.model, name)))
        if self.count:
            self._counter = counting()
            self._counter.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self._counter is not None:
                self._counter.__exit__(*exc)
        finally:
            for name in self.methods:
                vars(self.model).pop(name, None)


def _sum(calls, names, t0: float, t1: float, attr: str = "seconds") -> float | int:
    sel = [c for c in calls if c.name in names and t0 <= c.t0 < t1]
    if attr == "flops":
        return sum(c.flops or 0 for c in sel)
    return sum(c.seconds for c in sel)


def dlp_stages(calls: list[Call], t_start: float, t_end: float, iterations: int) -> dict:
    """Stage times (ms) and, when the calls were counted, FLOPs of one DLP plan that ran from
    ``t_start`` to ``t_end`` (perf_counter) and did ``iterations`` search iterations."""
    queries = [c for c in calls if c.name == "intent_queries"]
    flows = [c for c in calls if c.name in ("flow_decode_pose", "flow_decode_action")]
    rollouts = [c for c in calls if c.name == "decode_deterministic" and queries and c.t0 > queries[0].t0]
    # The prior's query, one per iteration after the first (Site 1), and with DLPConfig's
    # safety_from="executed" one more per iteration (its candidates' rollouts decoded again).
    per_iter = 2 if len(queries) == 2 * iterations else 1
    if len(queries) != per_iter * iterations or not rollouts:
        raise RuntimeError(f"DLP call pattern changed: expected {iterations} or {2 * iterations} intent_queries "
                           f"calls (prior + one per iteration after the first [+ one per iteration]) and the "
                           f"prior's rollout, got {len(queries)} and {len(rollouts)}; update "
                           f"hydra_server.benchmarking.call_timing.dlp_stages")
    queries = [queries[0]] + queries[per_iter::per_iter]  # the prior's, then each iteration's first
    prior_end = rollouts[0].t1
    if flows:
        f0, f1 = flows[0].t0, max(c.t1 for c in flows)
    else:
        f0 = f1 = max(c.t1 for c in calls)
    everything = tuple({c.name for c in calls})
    ms = lambda s: s * 1e3  # noqa: E731
    vae = _sum(calls, ("encode_images",), t_start, queries[0].t0)
    hist = _sum(calls, ("encode_history", "memory_kv"), t_start, queries[0].t0)
    out = {
        "setup": {"ms": ms(queries[0].t0 - t_start - vae - hist)},
        "vae_encode": {"ms": ms(vae)},
        "history_encode": {"ms": ms(hist)},
        "prior_decode": {"ms": ms(prior_end - queries[0].t0)},
    }
    counted = calls and calls[0].flops is not None
    if counted:
        out["vae_encode"]["flops"] = _sum(calls, ("encode_images",), t_start, queries[0].t0, "flops")
        out["history_encode"]["flops"] = _sum(calls, ("encode_history", "memory_kv"), t_start, queries[0].t0, "flops")
        out["setup"]["flops"] = _sum(calls, everything, t_start, queries[0].t0, "flops") \
            - out["vae_encode"]["flops"] - out["history_encode"]["flops"]
        out["prior_decode"]["flops"] = _sum(calls, everything, queries[0].t0, prior_end, "flops")
    starts = [prior_end] + [q.t0 for q in queries[1:]]  # iteration 0 starts when the prior's rollout ends
    iters = []
    for i in range(iterations):
        a = starts[i]
        b = starts[i + 1] if i + 1 < iterations else f0
        dec = _sum(calls, ("decode_intents",), a, b)
        row = {"ms": ms(b - a), "decoder_ms": ms(dec), "scoring_ms": ms(b - a - dec)}
        if counted:
            row["flops"] = _sum(calls, everything, a, b, "flops")
            row["decoder_flops"] = _sum(calls, ("decode_intents",), a, b, "flops")
        iters.append(row)
    out["search"] = {"ms": sum(r["ms"] for r in iters), "decoder_ms": sum(r["decoder_ms"] for r in iters),
                     "scoring_ms": sum(r["scoring_ms"] for r in iters), "iterations": iters}
    out["flow_decode"] = {"ms": ms(f1 - f0)}
    out["finish"] = {"ms": ms(t_end - f1)}
    if counted:
        out["search"]["flops"] = sum(r["flops"] for r in iters)
        out["flow_decode"]["flops"] = _sum(calls, everything, f0, f1 + 1e-9, "flops")
    out["total"] = {"ms": ms(t_end - t_start)}
    return out
