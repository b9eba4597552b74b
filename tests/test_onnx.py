"""ONNX export (encoder, decoder, deterministic heads; dynamic batch) and the ONNX Runtime
serving path: parity with torch, every planner on it, the manifest check, the CLI."""

import numpy as np
import pytest
import torch

pytest.importorskip("onnxscript")
pytest.importorskip("onnxruntime")

from hydra_client._proto import hydra_pb2 as pb  # noqa: E402
from hydra_server.benchmarking.workloads import build_planners, random_history  # noqa: E402
from hydra_server.model.onnx_runtime import OnnxModelError, export_onnx, main, use_onnxruntime  # noqa: E402
from hydra_server.planning.types import Goal  # noqa: E402
from test_server import TIMEOUT, ServerThread, floats, goal, history, tiny_model  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx")
    export_onnx(tiny_model(7), d)
    return d


def test_encoder_decoder_heads_match_torch_at_any_batch(exported):
    ref, ort = tiny_model(7), use_onnxruntime(tiny_model(7), exported, threads=1)
    c = ref.config
    K, H = c.context_length, c.horizon
    g = torch.Generator().manual_seed(0)
    for B in (1, 3):
        lat = torch.randn(B, K, c.latent_channels, c.latent_size, c.latent_size, generator=g)
        poses, actions = torch.randn(B, K, 3, generator=g), torch.randn(B, K, 2, generator=g)
        valid = torch.rand(B, K, generator=g) > 0.3
        with torch.inference_mode():
            torch.testing.assert_close(ort.encode_history(lat, poses, actions, valid, valid, valid),
                                       ref.encode_history(lat, poses, actions, valid, valid, valid),
                                       atol=1e-4, rtol=1e-4)
    ctx = ref.encode_history(lat[:1], poses[:1], actions[:1]).detach()
    for n, h in ((18, H), (5, 2)):  # candidates and horizon are dynamic too
        q = torch.randn(n, h, c.d_model, generator=g)
        with torch.inference_mode():
            a, b = ort.decode_intents(ort.memory_kv(ctx), q), ref.decode_intents(ref.memory_kv(ctx), q)
        torch.testing.assert_close(a.tokens, b.tokens, atol=1e-4, rtol=1e-4)
        assert torch.equal(a.pose.codes, b.pose.codes) and torch.equal(a.image.codes, b.image.codes)
    codes = torch.randn(4, H, c.code_dim, generator=g)
    torch.testing.assert_close(ort.pose_det(codes), ref.pose_det(codes), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(ort.action_det(codes), ref.action_det(codes), atol=1e-5, rtol=1e-4)


def test_planners_give_the_same_plan_on_onnxruntime(exported):
    ref, ort = tiny_model(7), use_onnxruntime(tiny_model(7), exported, threads=1)
    c = ref.config
    hist = random_history(c, "cpu", torch.Generator().manual_seed(1))
    for name in ("dlp", "mppi"):
        plans = []
        for m in (ref, ort):
            planner = build_planners(m, [name], 3, 8, c.horizon)[name]
            with torch.inference_mode():
                plans.append(planner.plan(hist, Goal(position=[2.0, 0.5]), generator=torch.Generator().manual_seed(2)))
        assert plans[0].pose_codes.tolist() == plans[1].pose_codes.tolist(), name
        np.testing.assert_allclose(plans[0].actions, plans[1].actions, atol=1e-3)


def test_files_from_another_model_are_refused(exported, tmp_path):
    from hydra_server.model.config import get_preset
    from hydra_server.model.hydra import HydraModel

    other = HydraModel(get_preset("small"))
    with pytest.raises(OnnxModelError, match="different model config"):
        use_onnxruntime(other, exported)
    with pytest.raises(OnnxModelError, match="manifest"):
        use_onnxruntime(tiny_model(7), tmp_path)


def test_server_serves_on_onnxruntime(exported):
    s = ServerThread(use_onnxruntime(tiny_model(7), exported, threads=1))
    try:
        for planner in (pb.PLANNER_DLP, pb.PLANNER_CEM, pb.PLANNER_MPPI):
            r = s.stub.Plan(pb.PlanRequest(history=history(), goal=goal(),
                                           options=pb.PlanOptions(planner=planner, iterations=2, candidates=4)),
                            timeout=TIMEOUT)
            assert np.isfinite(floats(r.actions)).all()
        r = s.stub.FollowPath(pb.FollowPathRequest(history=history(), path=[pb.Point2D(x=1.0), pb.Point2D(x=2.0)],
                                                   mode=pb.FOLLOW_MODE_CFG), timeout=TIMEOUT)
        assert np.isfinite(floats(r.actions)).all()
    finally:
        s.close()


def test_export_cli(tmp_path, capsys):
    assert main(["--checkpoint", "preset:tiny", "--out", str(tmp_path / "x")]) == 0
    assert {p.name for p in (tmp_path / "x").iterdir()} == {"encoder.onnx", "decoder.onnx", "heads.onnx",
                                                             "manifest.json"}
    assert main(["--checkpoint", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "y")]) == 2
