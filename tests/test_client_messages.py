"""numpy <-> hydra.v1 conversion (hydra_client.messages / requests) and the no-torch guarantee."""
import subprocess
import sys
import textwrap

import grpc
import numpy as np
import pytest

from hydra_client import HydraError, decode_image, encode_image, observation, pack_array, unpack_array
from hydra_client._proto import hydra_pb2 as pb
from hydra_client.errors import from_rpc_error
from hydra_client.messages import (
    history_to_proto,
    imagined_frame_from_proto,
    model_info_from_proto,
    plan_from_proto,
)
from hydra_client import requests as rq


def rgb_image(h=48, w=64):
    y, x = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 255  # pure red: a BGR/RGB mix-up would show up as blue
    img[..., 1] = (x * 255 // max(w - 1, 1)).astype(np.uint8)
    img[..., 2] = (y * 255 // max(h - 1, 1)).astype(np.uint8) // 4
    return img


# --- images -----------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["png", "raw"])
def test_lossless_image_round_trip_is_exact_and_rgb(fmt):
    img = rgb_image()
    msg = encode_image(img, fmt)
    assert msg.WhichOneof("data") == ("raw" if fmt == "raw" else "encoded")
    out = decode_image(msg)
    assert out.shape == img.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out, img)


def test_jpeg_round_trip_shape_and_channel_order():
    img = rgb_image(60, 80)
    msg = encode_image(img, "jpeg", quality=95)
    assert msg.encoded[:3] == b"\xff\xd8\xff"
    out = decode_image(msg)
    assert out.shape == (60, 80, 3) and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img.astype(int)).mean() < 4
    assert out[..., 0].mean() > 240 and out[..., 2].mean() < 80  # red stays in channel 0
    # also decodes plain file bytes
    assert decode_image(msg.encoded).shape == (60, 80, 3)


def test_image_errors_name_the_argument():
    with pytest.raises(ValueError, match="rgb"):
        encode_image(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="rgb"):
        encode_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="format"):
        encode_image(rgb_image(), "gif")
    with pytest.raises(ValueError, match="quality"):
        encode_image(rgb_image(), "jpeg", quality=0)
    with pytest.raises(ValueError, match="image"):
        decode_image(pb.Image(encoded=b"not an image"))
    with pytest.raises(ValueError, match="image"):
        decode_image(pb.Image(raw=pb.RawImage(height=2, width=2, rgb=b"\x00" * 11)))
    with pytest.raises(ValueError, match="image"):
        decode_image(pb.Image())


# --- observations -----------------------------------------------------------------------------
def test_observation_fields_and_missing_modalities():
    obs = observation(12.5, rgb_image(), (1.0, 2.0, 0.5), (0.4, -0.1))
    assert obs.stamp == 12.5 and obs.HasField("image") and obs.HasField("pose") and obs.HasField("last_action")
    assert (obs.pose.x, obs.pose.y, obs.pose.yaw) == (1.0, 2.0, 0.5)
    assert obs.last_action.v == pytest.approx(0.4) and obs.last_action.w == pytest.approx(-0.1)
    bare = observation(13.0)
    assert not bare.HasField("image") and not bare.HasField("pose") and not bare.HasField("last_action")
    raw = observation(1.0, rgb_image(), image_format="raw")
    assert raw.image.WhichOneof("data") == "raw"
    with pytest.raises(ValueError, match="pose"):
        observation(0.0, pose=(1.0, 2.0))
    with pytest.raises(ValueError, match="last_action"):
        observation(0.0, last_action=(float("nan"), 0.0))
    with pytest.raises(ValueError, match="stamp"):
        observation(float("inf"))


def test_history_accepts_dicts_and_checks_stamps():
    hist = history_to_proto([{"stamp": 0.0, "pose": (0, 0, 0)}, observation(0.25), {"stamp": 0.5, "image": rgb_image()}])
    assert [o.stamp for o in hist] == [0.0, 0.25, 0.5]
    with pytest.raises(ValueError, match=r"history\[1\]\.stamp"):
        history_to_proto([observation(1.0), observation(1.0)])
    with pytest.raises(ValueError, match="history"):
        history_to_proto([])
    with pytest.raises(ValueError, match=r"history\[0\]"):
        history_to_proto([{"stamp": 0.0, "velocity": (1, 0)}])
    with pytest.raises(ValueError, match="history"):
        history_to_proto(observation(0.0))


# --- FloatArray -------------------------------------------------------------------------------
def test_float_array_round_trip_little_endian():
    a = np.arange(24, dtype=np.float64).reshape(2, 3, 4) / 7
    msg = pack_array(a)
    assert list(msg.shape) == [2, 3, 4] and len(msg.data) == 24 * 4
    assert msg.data[:8] == np.array([0, 1 / 7], dtype="<f4").tobytes()
    out = unpack_array(msg)
    assert out.dtype == np.float32 and out.shape == (2, 3, 4)
    np.testing.assert_allclose(out, a.astype(np.float32))
    out[0, 0, 0] = 5.0  # writable copy, not a view of the message bytes
    assert unpack_array(pb.FloatArray()).shape == (0,)


def test_float_array_bad_length_names_the_field():
    bad = pb.FloatArray(shape=[3, 2], data=b"\x00" * 20)
    with pytest.raises(ValueError, match=r"actions: data has 20 bytes but shape \[3, 2\] needs 24"):
        unpack_array(bad, "actions")
    with pytest.raises(ValueError, match="array"):
        pack_array(np.array(["a"]))


# --- replies ----------------------------------------------------------------------------------
def plan_message(h=12, m=5, omit=False):
    acts = np.stack([np.linspace(0.2, 0.8, h), np.linspace(-0.1, 0.1, h)], 1)
    poses = np.cumsum(np.stack([np.full(h, 0.1), np.zeros(h), np.zeros(h)], 1), 0)
    msg = pb.PlanResponse(
        actions=pack_array(acts), poses=pack_array(poses), dt=0.25, observation_stamp=100.0,
        valid_until=100.0 + h * 0.25, cost_terms={"geo": 1.5, "total": 2.0}, iterations_done=2,
        iterations_requested=3, timing=pb.Timing(queue_ms=1.0, search_ms=20.0, total_ms=30.0), planner="dlp",
        request_id="abc123", pose_codes=list(range(h)), action_codes=list(range(h, 2 * h)))
    if not omit:
        msg.candidate_poses.CopyFrom(pack_array(np.zeros((m, h, 3))))
        msg.candidate_costs.CopyFrom(pack_array(np.arange(m)))
    return msg, acts, poses


def test_plan_response_to_plan():
    msg, acts, poses = plan_message()
    p = plan_from_proto(msg)
    np.testing.assert_allclose(p.actions, acts, rtol=1e-6)
    np.testing.assert_allclose(p.poses, poses, rtol=1e-6)
    assert p.actions.shape == (12, 2) and p.poses.shape == (12, 3) and p.horizon == 12
    assert p.dt == 0.25 and p.observation_stamp == 100.0 and p.valid_until == 103.0
    assert p.cost_terms == {"geo": 1.5, "total": 2.0}
    assert p.candidate_poses.shape == (5, 12, 3) and p.candidate_costs.shape == (5,)
    assert (p.iterations_done, p.iterations_requested) == (2, 3)
    assert p.timing["search_ms"] == 20.0 and p.timing["total_ms"] == 30.0 and "vae_ms" in p.timing
    assert p.planner == "dlp" and p.request_id == "abc123"
    assert list(p.pose_codes) == list(range(12)) and list(p.action_codes) == list(range(12, 24))
    assert p.expired(103.0) and not p.expired(102.9)
    omitted = plan_from_proto(plan_message(omit=True)[0])
    assert omitted.candidate_poses.shape == (0, 12, 3) and omitted.candidate_costs.shape == (0,)


def test_malformed_plans_are_refused_naming_the_field():
    msg, _, _ = plan_message()
    msg.actions.CopyFrom(pack_array(np.zeros((12, 3))))
    with pytest.raises(ValueError, match="actions"):
        plan_from_proto(msg)
    msg, _, _ = plan_message()
    msg.ClearField("actions")
    with pytest.raises(ValueError, match="actions"):
        plan_from_proto(msg)  # never an empty success
    msg, _, _ = plan_message()
    msg.dt = 0.0
    with pytest.raises(ValueError, match="dt"):
        plan_from_proto(msg)
    msg, _, _ = plan_message()
    msg.candidate_costs.CopyFrom(pack_array(np.arange(3)))
    with pytest.raises(ValueError, match="candidate_costs"):
        plan_from_proto(msg)


def test_imagined_frame_and_model_info():
    img = rgb_image(32, 32)
    f = imagined_frame_from_proto(pb.ImaginedFrame(step=2, stamp=10.5, image=encode_image(img, "png"),
                                                   pose=pb.Pose2D(x=0.5, y=0.1, yaw=0.2), c_vq=0.3, c_ent=1.2))
    assert f.step == 2 and f.stamp == 10.5 and f.c_vq == pytest.approx(0.3) and f.c_ent == pytest.approx(1.2)
    np.testing.assert_array_equal(f.image, img)
    np.testing.assert_allclose(f.pose, [0.5, 0.1, 0.2])
    info = model_info_from_proto(pb.ModelInfo(preset="tiny", trainable_parameters=123, rate_hz=4.0, dt=0.25,
                                              context_length=8, horizon=12, image_size=64, planners=["dlp", "cem"],
                                              follow_modes=["cfg"], proto_version="hydra.v1",
                                              checkpoint_metadata={"k": "v"}))
    assert info.preset == "tiny" and info.planners == ("dlp", "cem") and info.checkpoint_metadata == {"k": "v"}
    assert info.context_length == 8 and info.horizon == 12 and not info.trained


# --- request builders -------------------------------------------------------------------------
def test_request_builders_validate_arguments():
    g = rq.goal_proto((1.0, 2.0), frame="odom")
    assert g.frame == pb.FRAME_ODOM and g.pose.x == 1.0 and not g.HasField("image")
    g = rq.goal_proto(goal_image=rgb_image(), goal_visible=True)
    assert g.visible and g.HasField("image") and not g.HasField("pose")
    with pytest.raises(ValueError, match="goal_xy"):
        rq.goal_proto()
    with pytest.raises(ValueError, match="goal_xy"):
        rq.goal_proto((1.0,))
    with pytest.raises(ValueError, match="frame"):
        rq.goal_proto((1.0, 2.0), frame="map")
    o = rq.options_proto("cem", 2, 10, 6, {"img": 0.5, "gamma": 0.9}, {"max_speed": 1.0, "no_left_turns": True},
                         150.0, 7, True)
    assert o.planner == pb.PLANNER_CEM and (o.iterations, o.candidates, o.horizon) == (2, 10, 6)
    assert o.weights.HasField("img") and not o.weights.HasField("prior") and o.weights.gamma == pytest.approx(0.9)
    assert o.constraints.max_speed == 1.0 and o.constraints.no_left_turns and o.budget_ms == 150.0
    assert o.seed == 7 and o.omit_candidates
    for kwargs, name in [({"planner": "rrt"}, "planner"), ({"iterations": 0}, "iterations"),
                         ({"horizon": 2.5}, "horizon"), ({"weights": {"foo": 1}}, "weights"),
                         ({"weights": {"gamma": 1.0}}, "weights.gamma"), ({"constraints": {"max_speed": -1}}, "max_speed"),
                         ({"budget_ms": 0}, "budget_ms"), ({"seed": -3}, "seed")]:
        with pytest.raises(ValueError, match=name):
            rq.options_proto(**kwargs)
    assert len(rq.path_points([[0, 0], [1, 0.5]])) == 2
    with pytest.raises(ValueError, match="path"):
        rq.path_points(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="actions"):
        rq.velocities([])


# --- errors -----------------------------------------------------------------------------------
class _FakeRpcError(grpc.RpcError, grpc.Call):
    def __init__(self, code, details, trailing=()):
        self._c, self._d, self._t = code, details, trailing

    def code(self):
        return self._c

    def details(self):
        return self._d

    def trailing_metadata(self):
        return self._t

    def initial_metadata(self):
        return ()

    def is_active(self):
        return False

    def time_remaining(self):
        return None

    def cancel(self):
        return False

    def add_callback(self, cb):
        return False


def test_hydra_error_wraps_status_details_and_request_id():
    e = from_rpc_error(_FakeRpcError(grpc.StatusCode.INVALID_ARGUMENT, "history[2].stamp: not increasing"))
    assert isinstance(e, HydraError) and e.code == grpc.StatusCode.INVALID_ARGUMENT
    assert e.code_name == "INVALID_ARGUMENT" and "history[2].stamp" in e.details and e.request_id is None
    assert "INVALID_ARGUMENT" in str(e) and not e.retryable
    e = from_rpc_error(_FakeRpcError(grpc.StatusCode.INTERNAL, "internal error", (("request-id", "r-42"),)))
    assert e.request_id == "r-42" and "r-42" in str(e)
    e = from_rpc_error(_FakeRpcError(grpc.StatusCode.INTERNAL, "internal error (request id 9f8e7d)"))
    assert e.request_id == "9f8e7d"
    assert from_rpc_error(_FakeRpcError(grpc.StatusCode.UNAVAILABLE, "draining")).retryable


# --- no torch ---------------------------------------------------------------------------------
def test_exercising_the_client_does_not_import_torch():
    """Building messages, converting replies, blending, the deadman, a client and a session (with
    no server) must never pull torch (or hydra_server) in."""
    code = textwrap.dedent("""
        import sys, numpy as np
        import hydra_client as hc
        from hydra_client._proto import hydra_pb2 as pb
        from hydra_client.messages import plan_from_proto, imagined_frame_from_proto
        img = np.zeros((48, 64, 3), np.uint8); img[..., 0] = 200
        hist = [hc.observation(0.25 * i, img, (0.1 * i, 0.0, 0.0), (0.4, 0.0)) for i in range(8)]
        assert hc.decode_image(hc.encode_image(img, "jpeg")).shape == img.shape
        assert hc.decode_image(hc.encode_image(img, "png")).shape == img.shape
        acts = np.full((12, 2), 0.5)
        msg = pb.PlanResponse(actions=hc.pack_array(acts), poses=hc.pack_array(np.zeros((12, 3))), dt=0.25,
                              observation_stamp=1.75, valid_until=4.75)
        plan = plan_from_proto(msg)
        imagined_frame_from_proto(pb.ImaginedFrame(step=1, image=hc.encode_image(img, "raw")))
        b = hc.ChunkBlender(); b.add(plan); b.add(hc.Chunk(acts * 2, 2.0, 0.25, 5.0))
        assert hc.ensemble(b.chunks, 2.1) is not None
        dm = hc.Deadman(); dm.step(2.1, b.command(2.1)); dm.step(9.0, b.command(9.0))
        with hc.HydraClient("127.0.0.1:1", timeout=0.2) as c:
            try:
                c.plan(hist, goal_xy=(1.0, 0.0))
            except hc.HydraError as e:
                assert e.code_name in ("UNAVAILABLE", "DEADLINE_EXCEEDED"), e
            s = c.drive(goal_xy=(1.0, 0.0), backoff_initial=0.01, backoff_max=0.05)
            s.send_observation(hist[-1]); s.command(); s.stats()
        bad = [m for m in ("torch", "hydra_server") if m in sys.modules]
        assert not bad, bad
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr + out.stdout
