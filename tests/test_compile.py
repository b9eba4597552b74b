"""torch.compile of the intent decoder (hydra_server.serving.compile): compiled only for warmed
shapes, the same plans as eager, eager for anything else, and served by hydra-server --compile."""

import asyncio

import numpy as np
import pytest
import torch

from hydra_server.planning import Goal, History
from hydra_server.planning.dlp import DiscreteLatentPlanner, DLPConfig
from hydra_server.serving.compile import compile_decoder


def _plan(model, batch, candidates):
    hist = History(poses=batch["hist_poses"][0], actions=batch["hist_actions"][0], latents=batch["hist_latents"][0])
    return DiscreteLatentPlanner(model, DLPConfig(iterations=2, candidates=candidates)).plan(
        hist, Goal(position=[1.0, 0.5]), generator=torch.Generator().manual_seed(0))


def test_compiled_decoder_plans_like_eager_and_only_for_warmed_shapes(tiny_model, tiny_batch):
    eager = _plan(tiny_model, tiny_batch, 4)
    state = {k: v.clone() for k, v in tiny_model.state_dict().items()}
    cd = compile_decoder(tiny_model)
    try:
        warmed = cd.warm(lambda: _plan(tiny_model, tiny_batch, 4))
        if cd.failed:
            pytest.skip(f"no working torch.compile here: {cd.failed}")
        assert cd.graphs == 2  # the prior pass (B=1) and the candidates' (B=4)
        for plan in (warmed, _plan(tiny_model, tiny_batch, 4)):  # compiling, then served compiled
            np.testing.assert_allclose(plan.actions, eager.actions, atol=1e-4)
            np.testing.assert_allclose(plan.candidate_costs, eager.candidate_costs, rtol=1e-4, atol=1e-4)
        calls = []
        compiled_fn = cd._compiled
        cd._compiled = lambda *a: calls.append(1) or compiled_fn(*a)
        other = _plan(tiny_model, tiny_batch, 3)  # B=3 never warmed: eager, no compile on a robot's clock
        # The prior pass (B=1, warmed) ran compiled; both B=3 candidate passes ran eager.
        assert cd.graphs == 2 and len(calls) == 1
    finally:
        cd.remove()
    assert "forward" not in tiny_model.decoder.__dict__
    assert all(torch.equal(v, state[k]) for k, v in tiny_model.state_dict().items())  # weights untouched
    np.testing.assert_allclose(other.actions, _plan(tiny_model, tiny_batch, 3).actions, atol=1e-5)


def test_server_compile_warms_the_default_request_and_serves_it():
    from hydra_client._proto import hydra_pb2 as pb
    from test_server import TIMEOUT, ServerThread, floats, goal, history, tiny_model

    model = tiny_model(2)
    s = ServerThread(model, compile=True, start_timeout=300)
    try:
        cd = s.server.service.compiled
        if cd.failed:
            pytest.skip(f"no working torch.compile here: {cd.failed}")
        assert cd.graphs == 2  # warm-up compiled the default DLP request's two decoder shapes
        r = s.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=pb.PlanOptions()), timeout=TIMEOUT)
        assert np.isfinite(floats(r.actions)).all() and cd.graphs == 2  # served compiled, nothing new compiled
        small = pb.PlanOptions(iterations=1, candidates=3)  # another shape: eager, no compile
        s.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=small), timeout=TIMEOUT)
        assert cd.graphs == 2
    finally:
        s.close()
        model.decoder.__dict__.pop("forward", None)
