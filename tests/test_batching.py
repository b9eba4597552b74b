"""Cross-robot batching: batched plans equal the same requests planned alone, each request keeps
its own deadline, constraints, generator and failures; the worker batches only compatible jobs."""

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from hydra_client._proto import hydra_pb2 as pb
from hydra_server.planning import CodeConstraints, Deadline, Goal, History
from hydra_server.planning.batching import Cancelled, run_batched
from hydra_server.planning.dlp import DiscreteLatentPlanner, DLPConfig
from hydra_server.serving.worker import Batchable, DeadlineExpired, ModelWorker

from test_server import FAST, ServerThread, floats, goal, history, slow, patched, tiny_model as make_tiny


def _request(config, r: int) -> tuple[History, Goal]:
    g = torch.Generator().manual_seed(100 + r)
    K, S = config.context_length, config.image_size
    hist = History(poses=torch.randn(K, 3, generator=g) * 0.3, actions=torch.rand(K, 2, generator=g),
                   images=(torch.rand(K, 3, S, S, generator=g) * 255).to(torch.uint8))
    return hist, Goal(position=torch.tensor([2.0, r - 1.5]))


def _same_plan(a, b) -> None:
    # Codes and iteration counts exactly; floats to fp32 round-off (the encoder's batch of R and
    # the stacked memories change the matmul shapes; on the tiny preset they come out bit-identical).
    assert np.array_equal(a.pose_codes, b.pose_codes) and np.array_equal(a.action_codes, b.action_codes)
    assert a.iterations_done == b.iterations_done
    np.testing.assert_allclose(a.poses, b.poses, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.candidate_costs, b.candidate_costs, rtol=1e-4, atol=1e-5)


def test_batched_plans_equal_plans_made_alone(tiny_model):
    c = tiny_model.config
    planner = DiscreteLatentPlanner(tiny_model, DLPConfig(iterations=3, candidates=6))
    wide = DiscreteLatentPlanner(tiny_model, DLPConfig(iterations=2, candidates=9))  # another setting
    # Per request: its own goal, seed, constraints (other code masks), deadline (an anytime
    # cut-off to iteration 0) and planner settings.
    kwargs = [dict(generator=torch.Generator().manual_seed(1)),
              dict(generator=torch.Generator().manual_seed(2), constraints=CodeConstraints(max_speed=0.3)),
              dict(generator=torch.Generator().manual_seed(3), deadline=Deadline(0.0)),
              dict(generator=None),
              dict(generator=torch.Generator().manual_seed(1))]
    planners = [planner, planner, planner, planner, wide]
    reqs = [_request(c, r) for r in range(len(kwargs))]

    def fresh(kw):  # a new generator in the same state: alone and batched draw the same stream
        out = dict(kw)
        if kw.get("generator") is not None:
            out["generator"] = torch.Generator().set_state(kw["generator"].get_state())
        return out

    torch.manual_seed(7)  # the request without a generator draws from the global one
    alone = [p.plan(h, g, **fresh(kw)) for p, (h, g), kw in zip(planners, reqs, kwargs)]
    torch.manual_seed(7)
    batched = run_batched(tiny_model, [p.plan_steps(h, g, **fresh(kw)) for p, (h, g), kw in zip(planners, reqs, kwargs)])
    # (The global generator is shared: with it, only one request per batch reproduces alone.)
    assert [b.iterations_done for b in batched] == [3, 3, 1, 3, 2]
    for a, b in zip(alone[:3] + alone[4:], batched[:3] + batched[4:]):
        _same_plan(a, b)
    # The plans differ from one another: nothing leaked between the requests' slices.
    assert not np.allclose(batched[0].poses, batched[1].poses)


def test_bad_or_cancelled_request_fails_alone(tiny_model):
    c = tiny_model.config
    planner = DiscreteLatentPlanner(tiny_model, DLPConfig(iterations=2, candidates=4))
    good = _request(c, 0)
    bad = History(poses=torch.zeros(c.context_length + 1, 3), actions=torch.zeros(c.context_length + 1, 2),
                  latents=torch.zeros(c.context_length + 1, c.latent_channels, c.latent_size, c.latent_size))
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    steps = [planner.plan_steps(*good, generator=gen()), planner.plan_steps(bad, good[1], generator=gen()),
             planner.plan_steps(*good, generator=gen())]
    out = run_batched(tiny_model, steps, alive=[lambda: True, lambda: True, lambda: False])
    assert isinstance(out[1], ValueError) and "expected 3 observations" in str(out[1])
    assert isinstance(out[2], Cancelled)
    _same_plan(planner.plan(*good, generator=gen()), out[0])


# --- the worker ------------------------------------------------------------------------------
def _scenario(worker, jobs, gate_first=True):
    """Submit ``jobs`` = [(name, batch_key or None)] while the worker is held busy by a gate job,
    then release it; returns (the order fn/run saw, results by name, batches seen)."""
    seen, batches = [], []
    gate = threading.Event()

    def run_many(js):
        names = [j.batch.payload for j in js]
        batches.append(names)
        seen.extend(names)
        return [f"{n}!" if n != "boom" else ValueError("boom alone") for n in names]

    async def go():
        futs = {}
        if gate_first:
            futs["gate"] = worker.submit(lambda job: gate.wait(5))
        for name, key in jobs:
            b = None if key is None else Batchable(key=key, run=run_many, payload=name)
            futs[name] = worker.submit(lambda job, n=name: (seen.append(n), f"{n}.")[1], batch=b)
        await asyncio.sleep(0.05)
        gate.set()
        out = {}
        for n, f in futs.items():
            try:
                out[n] = (await f).value
            except Exception as e:  # noqa: BLE001
                out[n] = e
        await worker.stop()
        return out

    return seen, asyncio.run(go()), batches


def test_worker_batches_compatible_queued_jobs_and_keeps_the_rest_in_order():
    w = ModelWorker(max_queue=16, batch_max=3, batch_window=0.0)
    jobs = [("a", "plan"), ("x", None), ("b", "plan"), ("y", "other"), ("c", "plan"), ("d", "plan"), ("boom", "plan")]
    seen, out, batches = _scenario(w, jobs)
    # a takes b and c (batch_max 3) past x; x and y then run in their places; d and boom batch.
    assert batches == [["a", "b", "c"], ["d", "boom"]]
    assert seen == ["a", "b", "c", "x", "y", "d", "boom"]
    assert out["a"] == "a!" and out["x"] == "x." and out["y"] == "y." and out["d"] == "d!"
    assert isinstance(out["boom"], ValueError)  # one job's exception is its own


def test_worker_without_batching_runs_each_job_alone():
    w = ModelWorker(max_queue=16)  # batch_max 1: Batchable is ignored
    seen, out, batches = _scenario(w, [("a", "plan"), ("b", "plan")])
    assert batches == [] and out == {"gate": True, "a": "a.", "b": "b."}


def test_batch_window_waits_for_late_jobs_and_skips_expired_ones():
    sizes = []
    w = ModelWorker(max_queue=16, batch_max=4, batch_window=0.3, on_batch=lambda n, s: sizes.append((n, s)))

    async def go():
        got = []

        def run_many(js):
            got.append([j.batch.payload for j in js])
            return [j.batch.payload for j in js]

        mk = lambda n: Batchable(key="plan", run=run_many, payload=n)  # noqa: E731
        f1 = w.submit(lambda job: "alone", batch=mk("first"))
        await asyncio.sleep(0.1)  # arrives inside the first one's window
        f2 = w.submit(lambda job: "alone", batch=mk("late"))
        r = [(await f1).value, (await f2).value]
        # A job whose deadline passes while the batch waits is failed, not run.
        f3 = w.submit(lambda job: "alone", batch=mk("ok"))
        f4 = w.submit(lambda job: "alone", batch=mk("expired"), deadline=time.monotonic() + 0.05)
        r.append((await f3).value)
        with pytest.raises(DeadlineExpired):
            await f4
        await w.stop()
        return got, r

    got, r = asyncio.run(go())
    assert got == [["first", "late"]] and r == ["first", "late", "alone"]
    assert sizes[0][0] == 2 and 0.05 < sizes[0][1] < 0.5 and sizes[1][0] == 1


# --- end to end ------------------------------------------------------------------------------
def test_server_batches_concurrent_robots_and_answers_each_its_own_plan():
    model = make_tiny()
    reference = ServerThread(model)
    batched = ServerThread(model, batch_max_robots=4, batch_window_ms=200)
    try:
        reqs = [pb.PlanRequest(history=history(t0=10.0 + r), goal=goal(x=2.0, y=r - 1.5), robot_id=f"r{r}",
                               options=pb.PlanOptions(iterations=2, candidates=4, seed=11 + r)) for r in range(4)]
        want = [reference.stub.Plan(q, timeout=20) for q in reqs]
        with patched(model, "encode_history", slow(0.2)), ThreadPoolExecutor(4) as pool:
            got = list(pool.map(lambda q: batched.stub.Plan(q, timeout=20), reqs))
        for a, b in zip(want, got):
            assert a.planner == b.planner == "dlp"
            np.testing.assert_allclose(floats(a.poses), floats(b.poses), rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(floats(a.actions), floats(b.actions), rtol=1e-5, atol=1e-6)
        reg = batched.server.metrics.registry
        runs, plans = reg.get_sample_value("hydra_batch_robots_count"), reg.get_sample_value("hydra_batch_robots_sum")
        assert plans >= 4 + 1 and runs < plans  # warm-up + 4, and at least one run shared by several
        # Unbatched servers never observe a batch.
        assert reference.server.metrics.registry.get_sample_value("hydra_batch_robots_count") == 0
    finally:
        reference.close()
        batched.close()
