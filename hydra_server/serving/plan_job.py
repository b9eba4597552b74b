"""A plan's work on the model worker's thread: alone, or in a batch with other robots' plans
whose model passes it shares (``planning.batching``); first, when the pipeline hands it the
request undecoded, its decoding and validation."""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable

import torch

from ..planning.batching import run_batched
from ..planning.types import Deadline
from . import wire
from .planners import PlannerChoice
from .status import validation

__all__ = ["PlanJob", "run_batch"]


class PlanJob:
    """One plan's inputs on their way to the worker, run alone or in a batch. ``record``: the plan
    is recorded, so its draws must be replayable (``start_state``). ``frame_cache``: the robot's
    (.frame_caches), None = every frame encoded. ``decode``: in place of ``entries`` and ``goal``
    (then None), the request's ``() -> (entries, goal)``, run on the worker as the job starts; a
    ValueError from it is the client's (INVALID_ARGUMENT)."""

    def __init__(self, entries, goal, choice: PlannerChoice, deadline: Deadline, config, autocast, *,
                 record: bool = False, frame_cache=None, decode: Callable[[], tuple] | None = None):
        self.entries, self.goal, self.choice, self.deadline = entries, goal, choice, deadline
        self.frame_cache = frame_cache
        self._decode = decode
        self.decode_seconds = 0.0  # the time ``decode`` took on the worker
        self.config, self.autocast = config, autocast  # the model's config; the precision's context
        self.plan_end = 0.0  # time.monotonic() when the search and its decode ended
        self.record = record
        self.generator = choice.generator
        if record and self.generator is None:
            # A fresh seeded CPU generator (what a seeded request has) instead of torch's global
            # RNG, whose state other work moves.
            self.generator = torch.Generator().manual_seed(secrets.randbits(63))
        self.start_state = None  # the generator's state when the plan started (recorded plans)

    def _decoded(self) -> None:
        if self._decode is None:
            return
        t0 = time.perf_counter()
        with validation():
            self.entries, self.goal = self._decode()
        self._decode = None
        self.decode_seconds = time.perf_counter() - t0

    def _history(self):
        self._decoded()
        if self.record:  # here, on the worker: a Drive session's generator moves on plan by plan
            self.start_state = self.generator.get_state()
        c = self.config
        return wire.build_history(self.entries, c.image_size, c.context_length)

    def plan(self, job=None):
        """Alone, on the worker thread (``job``: the worker's :class:`~.worker.Job`, unused)."""
        history, ch = self._history(), self.choice
        with self.autocast():  # thread-local: entered on the worker thread
            out = ch.planner.plan(history, self.goal, constraints=ch.constraints, deadline=self.deadline,
                                  generator=self.generator, frame_cache=self.frame_cache)
        self.plan_end = time.monotonic()
        return out

    def steps(self):
        """The same plan as a generator of model calls, for a batch."""
        ch = self.choice
        return ch.planner.plan_steps(self._history(), self.goal, constraints=ch.constraints,
                                     deadline=self.deadline, generator=self.generator, frame_cache=self.frame_cache)


def run_batch(model, autocast, jobs) -> list:
    """Worker thread: several robots' batchable plans (each job's ``batch.payload`` a
    :class:`PlanJob`), their model passes shared; a value or an exception per job, in order."""
    works = [j.batch.payload for j in jobs]
    results: list = [None] * len(jobs)
    steps, index, alive = [], [], []
    for i, (job, w) in enumerate(zip(jobs, works)):
        try:
            steps.append(w.steps())
        except Exception as e:  # noqa: BLE001 -- this request's bad history, reported to it alone
            results[i] = e
            continue
        index.append(i)
        alive.append(lambda job=job: not job.cancelled())
    with autocast():
        out = run_batched(model, steps, alive)
    end = time.monotonic()
    for i, r in zip(index, out):
        results[i] = r
        works[i].plan_end = end
    return results
