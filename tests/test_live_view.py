"""``--foxglove-port``: the recorder's channels served live over Foxglove's WebSocket protocol.

A real server (tiny model) answers a real HydraClient Plan call while a real WebSocket client,
speaking the protocol by hand, subscribes to ``/hydra/plan_stats`` and reads the message back.
"""

import json
import socket
import struct
import time

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="live view needs foxglove-sdk (the [server] extra)")
ws_client = pytest.importorskip("websockets.sync.client", reason="the test client needs websockets (the [dev] extra)")

import torch  # noqa: E402

from hydra_client import HydraClient, observation  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
from hydra_server.serving import cli  # noqa: E402
from hydra_server.serving.auth import AuthError  # noqa: E402
from hydra_server.serving.config import ServerConfig  # noqa: E402
from hydra_server.serving.recording.recorder import Recorder  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

TIMEOUT = 20.0
SCHEMAS = {"/hydra/camera": "foxglove.CompressedImage", "/hydra/robot": "foxglove.SceneUpdate",
           "/hydra/candidates": "foxglove.SceneUpdate", "/hydra/plan_stats": "hydra.PlanStats"}
MESSAGE_DATA = 1  # binary opcode of a subscribed channel's message


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return HydraModel(get_preset("tiny")).eval()


def history(n=3, size=16):
    rng = np.random.default_rng(0)
    t = time.monotonic()
    return [observation(t - (n - 1 - i) * 0.25, rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                        (0.1 * i, 0.05 * i, 0.1 * i), (0.4, 0.0)) for i in range(n)]


def advertised(ws, deadline):
    """serverInfo, then the channels advertised: {topic: channel}."""
    ops, channels = set(), {}
    while time.monotonic() < deadline and not (len(channels) >= len(SCHEMAS) and "serverInfo" in ops):
        msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(msg, str):
            m = json.loads(msg)
            ops.add(m["op"])
            if m["op"] == "advertise":
                channels.update({c["topic"]: c for c in m["channels"]})
    assert "serverInfo" in ops
    return channels


def test_live_view_streams_plan_stats(model, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # live view only: nothing may be written anywhere
    srv = ServerThread(model, foxglove_port=0)
    live_port = srv.server.recorder.live_port
    assert live_port and srv.server.recorder.directory is None
    client = HydraClient(srv.address, timeout=TIMEOUT, robot_id="live")
    try:
        with ws_client.connect(f"ws://127.0.0.1:{live_port}",
                               subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
            assert ws.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
            deadline = time.monotonic() + TIMEOUT
            channels = advertised(ws, deadline)
            assert {t: channels[t]["schemaName"] for t in SCHEMAS} == SCHEMAS
            ws.send(json.dumps({"op": "subscribe",
                                "subscriptions": [{"id": 1, "channelId": channels["/hydra/plan_stats"]["id"]}]}))
            time.sleep(0.2)  # the subscription is handled before the plan is logged
            plan = client.plan(history(), goal_xy=(2.0, 0.5), iterations=2, candidates=4, seed=1)
            stats = None
            while stats is None and time.monotonic() < deadline:
                msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
                if isinstance(msg, bytes) and msg[0] == MESSAGE_DATA:
                    sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                    assert sub_id == 1 and log_time > 0
                    stats = json.loads(msg[13:])
            assert stats is not None, "no message for the /hydra/plan_stats subscription"
            assert stats["rpc"] == "Plan" and stats["robot_id"] == "live" and stats["candidates"] >= 1
            assert stats["cost"] and all(np.isfinite(list(stats["cost"].values())))
            assert stats["timing_ms"] and stats["v0"] == pytest.approx(float(plan.actions[0][0]), abs=1e-5)
    finally:
        client.close()
        srv.stop(grace=1.0)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OSError):  # graceful shutdown stopped the WebSocket server
        ws_client.connect(f"ws://127.0.0.1:{live_port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2).close()


@pytest.mark.parametrize("field, value", [("foxglove_port", -1), ("foxglove_port", 65536), ("foxglove_port", "8765"),
                                          ("foxglove_port", True), ("foxglove_host", ""), ("foxglove_host", None)])
def test_bad_live_view_options_name_the_field_and_value(field, value):
    with pytest.raises(ValueError, match=f"{field}={value!r} is invalid"):
        ServerConfig(**{field: value})


def config_from(*argv):
    return cli._config(cli._parser().parse_args(["--checkpoint", "demo", *argv]))


def test_non_loopback_live_view_needs_insecure(tmp_path):
    tokens = tmp_path / "tokens.txt"
    tokens.write_text("r1 " + "t" * 32 + "\n")
    tokens.chmod(0o600)
    assert config_from("--foxglove-port", "8765").foxglove_host == "127.0.0.1"
    for extra in ((), ("--tokens", str(tokens))):
        with pytest.raises(AuthError, match="live view on '0.0.0.0'.*no authentication"):
            config_from("--foxglove-port", "8765", "--foxglove-host", "0.0.0.0", *extra)
    with pytest.raises(AuthError, match="protect the gRPC port only"):
        config_from("--foxglove-port", "8765", "--foxglove-host", "0.0.0.0", "--tokens", str(tokens))
    cfg = config_from("--foxglove-port", "8765", "--foxglove-host", "0.0.0.0", "--insecure")
    assert (cfg.foxglove_port, cfg.foxglove_host) == (8765, "0.0.0.0")
    assert config_from().foxglove_port is None


def test_live_view_port_in_use_is_an_os_error():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(OSError, match="live view on 127.0.0.1:"):
            Recorder(None, live_port=taken.getsockname()[1])
