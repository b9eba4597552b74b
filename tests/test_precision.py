"""bf16 autocast serving (hydra_server.model.precision): resolution per device, tolerance
against fp32, and every RPC's planner running under it."""

import numpy as np
import pytest
import torch

from hydra_client._proto import hydra_pb2 as pb
from hydra_server.model.precision import autocast_context, fast_bf16, resolve_precision
from test_server import FAST, TIMEOUT, ServerThread, floats, goal, history, tiny_model


def test_resolution():
    assert resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu") == "bf16"
    assert resolve_precision("auto", "cpu") == ("bf16" if fast_bf16("cpu") else "fp32")
    with pytest.raises(ValueError, match="precision='fp16' is invalid"):
        resolve_precision("fp16", "cpu")


def _rel(a, b):
    return float((a.float() - b.float()).abs().max() / b.float().abs().max().clamp_min(1e-6))


def test_bf16_stays_within_tolerance_of_fp32():
    model = tiny_model(5)
    c = model.config
    g = torch.Generator().manual_seed(0)
    K, H = c.context_length, c.horizon
    lat = torch.randn(1, K, c.latent_channels, c.latent_size, c.latent_size, generator=g)
    poses = torch.randn(1, K, 3, generator=g) * 0.3
    actions = torch.randn(1, K, 2, generator=g) * 0.3
    codes = torch.randint(0, c.pose_codebook_size, (1, H), generator=g)
    bf16 = autocast_context("bf16", "cpu")
    with torch.inference_mode():
        ctx32 = model.encode_history(lat, poses, actions)
        q = model.intent_queries(None, None, torch.zeros(1, H, dtype=torch.bool), torch.zeros(1, H, dtype=torch.bool))
        it32 = model.decode_intents(ctx32, q)
        det32 = model.decode_deterministic(model.pose_codebook.lookup(codes), model.action_codebook.lookup(codes))
        with bf16():
            ctx16 = model.encode_history(lat, poses, actions)
            it16 = model.decode_intents(ctx16, q)
            det16 = model.decode_deterministic(model.pose_codebook.lookup(codes), model.action_codebook.lookup(codes))
    assert not torch.equal(ctx16.float(), ctx32)  # autocast really ran the matmuls in bf16
    assert _rel(ctx16, ctx32) < 0.05
    assert _rel(it16.pose.logits, it32.pose.logits) < 0.05
    assert _rel(det16.pose_deltas, det32.pose_deltas) < 0.05 and _rel(det16.actions, det32.actions) < 0.05


def test_executed_commands_are_flow_decoded_in_fp32_under_bf16():
    from hydra_server.planning import History
    from hydra_server.planning.context import PlanningContext

    model = tiny_model(7)
    c = model.config
    g = torch.Generator().manual_seed(1)
    K, H = c.context_length, c.horizon
    hist = History(poses=torch.zeros(K, 3), actions=torch.zeros(K, 2),
                   latents=torch.randn(K, c.latent_channels, c.latent_size, c.latent_size, generator=g))
    codes = torch.randint(0, c.pose_codebook_size, (1, H), generator=g)
    acodes = torch.randint(0, c.action_codebook_size, (1, H), generator=g)
    with torch.inference_mode():
        ctx = PlanningContext(model, hist, H)
        ref = ctx.flow_decode(codes, acodes, torch.Generator().manual_seed(2))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = ctx.flow_decode(codes, acodes, torch.Generator().manual_seed(2))
    for a, b in zip(out, ref):  # the same fp32 computation: bit for bit, not merely close
        assert a.dtype == torch.float32 and torch.equal(a, b)


@pytest.fixture(scope="module")
def bf16_server():
    s = ServerThread(tiny_model(6), precision="bf16")
    yield s
    s.close()


@pytest.mark.parametrize("planner", [pb.PLANNER_DLP, pb.PLANNER_CEM, pb.PLANNER_MPPI])
def test_every_planner_serves_under_bf16(bf16_server, planner):
    opts = pb.PlanOptions(planner=planner, iterations=2, candidates=4)
    r = bf16_server.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=opts), timeout=TIMEOUT)
    assert np.isfinite(floats(r.actions)).all() and np.isfinite(floats(r.poses)).all()


@pytest.mark.parametrize("mode", [pb.FOLLOW_MODE_CFG, pb.FOLLOW_MODE_SAMPLING])
def test_path_following_and_imagine_under_bf16(bf16_server, mode):
    path = [pb.Point2D(x=0.5 * i, y=0.1 * i) for i in range(1, 6)]
    r = bf16_server.stub.FollowPath(pb.FollowPathRequest(history=history(), path=path, mode=mode, options=FAST),
                                    timeout=TIMEOUT)
    assert np.isfinite(floats(r.actions)).all()
    frames = list(bf16_server.stub.Imagine(pb.ImagineRequest(history=history(), actions=[pb.Velocity(v=0.5)] * 2,
                                                             nfe=2), timeout=TIMEOUT))
    assert len(frames) == 2 and all(np.isfinite([f.pose.x, f.c_vq, f.c_ent]).all() for f in frames)


def test_bf16_on_a_gpu_without_it_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    with pytest.raises(ValueError, match="no bf16 support"):
        resolve_precision("bf16", "cuda")
    assert resolve_precision("auto", "cuda") == "fp32"
