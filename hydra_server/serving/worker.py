"""The model worker: one thread owns the model and its device; RPC handlers hand it work.

Why one thread: a GPU runs one model pass at a time anyway, torch calls block, and a single owner
means no locking around the model and no contention between requests for device memory. The
asyncio event loop stays free to accept, decode and answer while the worker computes. The queue
is bounded (:class:`QueueFull`), jobs whose caller left or whose deadline passed are skipped, and
batchable jobs of one key may run together (cross-robot batching). Torch compute stays on this
thread alone, since every extra OpenMP team slows a CPU plan (benchmarks/results/
runtime_options.md): the model is loaded with :func:`run_in_fresh_thread`. Details:
docs/serving.md §2.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Batchable",
    "DeadlineExpired",
    "Done",
    "Job",
    "ModelWorker",
    "QueueFull",
    "WorkerStopped",
    "run_in_fresh_thread",
]

log = logging.getLogger(__name__)


def run_in_fresh_thread(fn: Callable[..., Any], *args, **kwargs) -> Any:
    """``fn(*args, **kwargs)`` on a new thread that ends when it returns; its value or exception.

    For start-up compute (loading, converting, exporting a model) done before the model worker
    exists: the OpenMP team such work creates ends with its thread instead of outliving it beside
    the worker's (docs/serving.md §2)."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as e:  # re-raised in the caller
            out["error"] = e

    t = threading.Thread(target=run, name="hydra-load", daemon=True)
    t.start()
    while t.is_alive():
        t.join(0.2)  # a timed join leaves the main thread able to take Ctrl-C
    if "error" in out:
        raise out["error"]
    return out["value"]


class QueueFull(Exception):
    """The worker's queue holds ``max_queue`` jobs already."""


class WorkerStopped(Exception):
    """The worker is stopping or stopped: no new work is accepted (the servicer's UNAVAILABLE)."""


class DeadlineExpired(Exception):
    """The job's deadline passed before the worker could start it."""


@dataclass
class Done:
    value: Any
    queue_seconds: float  # submit -> start on the worker
    run_seconds: float  # start -> end of fn


@dataclass(frozen=True)
class Batchable:
    """How a job may share its run with others: jobs of equal ``key`` run as one call of
    ``run(jobs) -> [value or exception per job]`` (the first job's ``run``); ``payload`` is this
    job's own input for it. A batch of one runs the job's plain ``fn`` instead."""

    key: Hashable
    run: Callable[[list[Job]], list[Any]]
    payload: Any = None


@dataclass
class Job:
    fn: Callable[[Job], Any]
    deadline: float | None  # time.monotonic() seconds; None = none
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future
    batch: Batchable | None = None
    submitted: float = field(default_factory=time.perf_counter)
    _cancel: threading.Event = field(default_factory=threading.Event)

    def remaining(self) -> float:
        """Seconds until the deadline (``inf`` without one; <= 0 once passed)."""
        return math.inf if self.deadline is None else self.deadline - time.monotonic()

    def cancelled(self) -> bool:
        """Whether the caller has gone away (set from the event loop, read here thread-safely)."""
        return self._cancel.is_set()


def _resolve(fut: asyncio.Future, value=None, exc: BaseException | None = None) -> None:
    # Runs on the loop thread; the caller may have been cancelled in the meantime.
    if fut.done():
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(value)


class ModelWorker:
    """A single thread executing submitted functions in FIFO order.

    Args:
        max_queue: jobs allowed to wait (>= 1).
        on_depth: optional callback ``(waiting_jobs: int)``, called from either thread whenever
            the depth changes (a Prometheus gauge is thread-safe).
        batch_max: most jobs one batch runs (1 = never batch).
        batch_window: seconds a batch waits for more jobs after its first (0 = only queued ones).
        on_batch: optional callback ``(jobs_in_batch: int, wait_seconds: float)`` per batchable run.
    """

    def __init__(self, max_queue: int = 8, *, on_depth: Callable[[int], None] | None = None,
                 name: str = "hydra-model-worker", batch_max: int = 1, batch_window: float = 0.0,
                 on_batch: Callable[[int, float], None] | None = None):
        if not (isinstance(max_queue, int) and max_queue >= 1):
            raise ValueError(f"max_queue={max_queue!r} is invalid: expected an integer >= 1")
        if not (isinstance(batch_max, int) and batch_max >= 1):
            raise ValueError(f"batch_max={batch_max!r} is invalid: expected an integer >= 1")
        if not (isinstance(batch_window, (int, float)) and 0 <= batch_window < math.inf):
            raise ValueError(f"batch_window={batch_window!r} is invalid: expected seconds >= 0")
        self.max_queue = max_queue
        self.batch_max, self.batch_window = batch_max, float(batch_window)
        self._on_depth, self._on_batch = on_depth, on_batch
        # A deque under a condition rather than a queue.Queue: a batch takes compatible jobs from
        # anywhere in the line, and waits for new ones, without reordering the rest.
        self._q: collections.deque[Job | None] = collections.deque()
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._waiting = 0
        self._busy = False  # a job (or batch) is running
        self._accepting = True
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def depth(self) -> int:
        """Jobs waiting (not counting the one running)."""
        return self._waiting

    @property
    def idle(self) -> bool:
        """Nothing running and nothing waiting: a job submitted now starts at once (a hint, read
        without the lock; another job may arrive a moment later)."""
        return self._waiting == 0 and not self._busy

    def _depth_changed(self, delta: int) -> None:
        with self._lock:
            self._waiting += delta
            n = self._waiting
        if self._on_depth is not None:
            self._on_depth(n)

    def submit(self, fn: Callable[[Job], Any], *, deadline: float | None = None,
               batch: Batchable | None = None) -> asyncio.Future:
        """Queue ``fn``; must be called from a running event loop. ``deadline``: absolute
        ``time.monotonic()`` seconds after which the job is skipped if it has not started.
        ``batch``: how it may run together with others (used when ``batch_max > 1``).
        Returns an awaitable resolving to :class:`Done` (or raising fn's exception,
        :class:`DeadlineExpired`, :class:`WorkerStopped`). Raises :class:`QueueFull` and
        :class:`WorkerStopped` immediately."""
        loop = asyncio.get_running_loop()
        with self._lock:
            if not self._accepting:
                raise WorkerStopped("the model worker is stopping")
            if self._waiting >= self.max_queue:
                raise QueueFull(f"the model worker's queue is full ({self.max_queue} requests waiting)")
            self._waiting += 1
            n = self._waiting
        if self._on_depth is not None:
            self._on_depth(n)
        fut = loop.create_future()
        job = Job(fn, deadline, loop, fut, batch if self.batch_max > 1 else None)
        fut.add_done_callback(lambda f: job._cancel.set() if f.cancelled() else None)
        self._put(job)
        return fut

    def _put(self, job: Job | None) -> None:
        with self._arrived:
            self._q.append(job)
            self._arrived.notify()

    def _take(self) -> Job | None:
        with self._arrived:
            while not self._q:
                self._arrived.wait()
            return self._q.popleft()

    def _take_batch(self, first: Job) -> list[Job]:
        """``first`` and up to batch_max - 1 queued jobs of its key, waiting up to batch_window
        for more; the jobs left behind keep their order. Never reaches past the stop sentinel."""
        jobs, key = [first], first.batch.key
        until = time.monotonic() + self.batch_window
        with self._arrived:
            while True:
                kept: collections.deque[Job | None] = collections.deque()
                stopping = False
                while self._q:
                    j = self._q.popleft()
                    if j is None:
                        stopping = True
                    if (not stopping and len(jobs) < self.batch_max and j.batch is not None
                            and j.batch.key == key):
                        jobs.append(j)
                    else:
                        kept.append(j)
                self._q = kept
                left = until - time.monotonic()
                if stopping or len(jobs) >= self.batch_max or left <= 0:
                    break
                self._arrived.wait(left)
        return jobs

    def _run(self) -> None:
        while True:
            job = self._take()
            if job is None:
                return
            self._busy = True
            try:
                self._run_jobs(job)
            finally:
                self._busy = False

    def _run_jobs(self, job: Job) -> None:
        """``job`` and, if it is batchable, the jobs that join its batch."""
        taken = time.perf_counter()
        jobs = self._take_batch(job) if job.batch is not None else [job]
        for _ in jobs:
            self._depth_changed(-1)
        start = time.perf_counter()
        live = []
        for j in jobs:
            waited = start - j.submitted
            if j.cancelled():
                continue
            if j.remaining() <= 0:
                self._post(j, exc=DeadlineExpired(f"deadline passed after {waited * 1e3:.0f} ms in the queue"))
                continue
            live.append(j)
        if job.batch is not None and self._on_batch is not None and live:
            self._on_batch(len(live), start - taken)
        if len(live) == 1:
            self._run_one(live[0], start)
        elif live:
            self._run_many(live, start)

    def _run_one(self, job: Job, start: float) -> None:
        try:
            value = job.fn(job)
        except BaseException as e:  # delivered to the awaiting handler, which maps it to a status
            self._post(job, exc=e)
        else:
            self._post(job, value=Done(value, start - job.submitted, time.perf_counter() - start))

    def _run_many(self, jobs: list[Job], start: float) -> None:
        try:
            values = jobs[0].batch.run(jobs)
            if len(values) != len(jobs):
                raise RuntimeError(f"a batch of {len(jobs)} jobs returned {len(values)} results")
        except BaseException as e:  # the batch itself failed: every job hears of it
            for j in jobs:
                self._post(j, exc=e)
            return
        run = time.perf_counter() - start
        for j, v in zip(jobs, values):
            if isinstance(v, BaseException):
                self._post(j, exc=v)
            else:
                self._post(j, value=Done(v, start - j.submitted, run))

    @staticmethod
    def _post(job: Job, value=None, exc: BaseException | None = None) -> None:
        try:
            job.loop.call_soon_threadsafe(_resolve, job.future, value, exc)
        except RuntimeError:  # the loop is closed: nobody is waiting any more
            pass

    async def stop(self, timeout: float | None = None, *, drain: bool = True) -> None:
        """Stop accepting work; with ``drain`` finish what is queued, else fail it with
        WorkerStopped; then end the thread (waited for without blocking the loop)."""
        with self._lock:
            self._accepting = False
        if not drain:
            with self._arrived:
                dropped, self._q = [j for j in self._q if j is not None], collections.deque()
            for job in dropped:
                self._depth_changed(-1)
                self._post(job, exc=WorkerStopped("the server is shutting down"))
        self._put(None)
        await asyncio.to_thread(self._thread.join, timeout)
        if self._thread.is_alive():
            log.warning("model worker still busy after %.1f s; leaving it (daemon thread)", timeout or 0)

    def stop_nowait(self) -> None:
        """Synchronous variant for tear-down paths without a loop: no new work, thread ends after the queue."""
        with self._lock:
            self._accepting = False
        self._put(None)
