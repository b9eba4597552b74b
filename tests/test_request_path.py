"""A Plan request's path reads top to bottom (docs/DESIGN.md, Serving): client, servicer,
pipeline, worker, planner, model, and no call climbs back into a file it already left.

Traced on a real server (tiny model) and a real client: every call into the project's code, on
every thread, records the chain of project files on its stack. A planner's steps generator,
resumed by the driver that answers its model calls (planning/batching.py), is the one allowed
return: the generator protocol is how one code path serves both a lone and a batched plan. The
job the worker runs (serving/plan_job.py) sits below the worker, so the worker thread's stack
reads downward too.
"""
import inspect
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")

import torch  # noqa: E402

from hydra_client import HydraClient, observation  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tuple(str(ROOT / p) + "/" for p in ("hydra_server", "hydra_client"))
RESUMABLE = inspect.CO_GENERATOR | inspect.CO_COROUTINE | inspect.CO_ASYNC_GENERATOR
# The stages of the path, in order; each file belongs to the first stage whose prefix it has.
STAGES = (("client", "hydra_client/"), ("servicer", "hydra_server/serving/service.py"),
          ("pipeline", "hydra_server/serving/pipeline.py"), ("worker", "hydra_server/serving/worker.py"),
          ("plan job", "hydra_server/serving/plan_job.py"), ("planner", "hydra_server/planning/"),
          ("model", "hydra_server/model/"))
# Where a return into a file already left is looked for: the path's upper part. Inside a planner
# and the model, a subclass calling its base class's helpers is not a climb back up the path.
CHECKED = ("hydra_client/", "hydra_server/serving/")


class Tracer:
    def __init__(self):
        self.on = False
        self.chains: set[tuple[str, ...]] = set()  # file chains, outermost first
        self.returns: dict[tuple[str, ...], str] = {}  # chain -> the function that climbed back

    def __call__(self, frame, event, arg):
        if not self.on or event != "call" or not frame.f_code.co_filename.startswith(PROJECT):
            return
        chain: list[tuple[str, bool]] = []  # (file, entered by a resumed generator), innermost first
        f = frame
        while f is not None:
            name = f.f_code.co_filename
            if name.startswith(PROJECT):
                rel = name[len(str(ROOT)) + 1:]
                if not chain or chain[-1][0] != rel:
                    chain.append((rel, bool(f.f_code.co_flags & RESUMABLE)))
            f = f.f_back
        chain.reverse()
        files = tuple(c[0] for c in chain)
        self.chains.add(files)
        seen = set()
        for rel, resumed in chain:
            if rel in seen and not resumed and rel.startswith(CHECKED):
                self.returns.setdefault(files, frame.f_code.co_name)
            seen.add(rel)


@pytest.fixture(scope="module")
def traced():
    tracer = Tracer()
    threading.setprofile(tracer)  # before the server's threads start
    torch.manual_seed(0)
    srv = ServerThread(HydraModel(get_preset("tiny")).eval())
    client = HydraClient(srv.address, timeout=60.0)
    info = client.model_info()
    rng = np.random.default_rng(0)
    hist = [observation(10.0 + 0.25 * i, rng.integers(0, 255, (info.image_size,) * 2 + (3,), dtype=np.uint8),
                        (0.1 * i, 0.0, 0.0), (0.4, 0.0)) for i in range(info.context_length)]
    sys.setprofile(tracer)
    tracer.on = True
    try:
        client.plan(hist, goal_xy=(2.0, 0.5), iterations=2, candidates=4, seed=1)
        client.plan(hist, goal_xy=(2.0, 0.5), planner="mppi", candidates=4, seed=1)
        client.follow_path(hist, path=np.array([[0.5, 0.0], [1.5, 0.2]]), mode="cfg", candidates=4)
    finally:
        tracer.on = False
        sys.setprofile(None)
        threading.setprofile(None)
        client.close()
        srv.stop()
    return tracer


# Torch-free modules both sides share: the wire's generated code and the planner table.
SHARED = ("hydra_client/_proto/", "hydra_client/planners.py")


def stage(rel: str) -> int | None:
    if rel.startswith(SHARED):
        return None
    for i, (_, prefix) in enumerate(STAGES):
        if rel.startswith(prefix):
            return i
    return None


def test_no_call_climbs_back_into_a_file_it_left(traced):
    bad = [f"{fn}: {' -> '.join(chain)}" for chain, fn in sorted(traced.returns.items())]
    assert not bad, "\n".join(bad[:20])


def test_the_stages_are_entered_in_order(traced):
    """On every thread's stack, the path's stages only go down: a planner never calls back into
    the pipeline or the servicer, the model never into a planner."""
    out_of_order = []
    for chain in traced.chains:
        stages = [s for s in map(stage, chain) if s is not None]
        if any(b < a for a, b in zip(stages, stages[1:])):
            out_of_order.append(" -> ".join(chain))
    assert not out_of_order, "\n".join(sorted(out_of_order)[:20])
    reached = {STAGES[s][0] for chain in traced.chains for s in map(stage, chain) if s is not None}
    assert reached == {name for name, _ in STAGES}


def test_the_tracer_sees_a_return():
    tracer = Tracer()
    here = str(ROOT / "hydra_server" / "serving" / "x.py")
    there = str(ROOT / "hydra_server" / "planning" / "y.py")
    ns_here, ns_there = {}, {}
    exec(compile("def up(f):\n    return f()\ndef call_down(g):\n    return g(leaf)\ndef leaf():\n    return 1\n",
                 here, "exec"), ns_here)
    exec(compile("def g(cb):\n    return cb()\n", there, "exec"), ns_there)
    sys.setprofile(tracer)
    tracer.on = True
    ns_here["call_down"](ns_there["g"])
    sys.setprofile(None)
    assert list(tracer.returns.values()) == ["leaf"]
