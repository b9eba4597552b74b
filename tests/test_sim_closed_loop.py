"""Closed-loop smoke run: the simulated robot plans through hydra_client against a real server."""

import asyncio
import json
import threading

import pytest

pytest.importorskip("pybullet")
torch = pytest.importorskip("torch")

from hydra_client import HydraClient  # noqa: E402
from hydra_server.model import HydraModel, get_preset  # noqa: E402
from hydra_server.serving.server import create_server  # noqa: E402
from hydra_sim.evaluate import run_trial  # noqa: E402


@pytest.fixture(scope="module")
def server_port():
    torch.manual_seed(0)
    model = HydraModel(get_preset("tiny")).eval()
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    server, port = asyncio.run_coroutine_threadsafe(create_server(model, port=0, reflection=False), loop).result(60)
    yield port
    asyncio.run_coroutine_threadsafe(server.stop(grace=0.5), loop).result(30)
    loop.call_soon_threadsafe(loop.stop)
    thread.join(10)


def test_closed_loop_smoke(server_port):
    with HydraClient(f"127.0.0.1:{server_port}", timeout=30.0) as client:
        info = client.model_info()
        r = run_trial(client, "obstructed", 3, 0.35, image_size=info.image_size, context_length=info.context_length,
                      max_plans=4)
    assert r.plans == 4 or r.success or r.collided
    assert len(r.plan_time_ms) == r.plans and all(t > 0 for t in r.plan_time_ms)
    # Simulated time advanced by at least one control period per plan plus the measured latency.
    assert r.time_s >= 0.25 * r.plans
    assert r.final_distance_m > 0 and len(r.path) == r.plans


def test_eval_cli_writes_json(server_port, tmp_path, capsys):
    from hydra_sim.cli import main

    out = tmp_path / "eval.json"
    assert main(["eval", "--server", f"127.0.0.1:{server_port}", "--scenario", "unobstructed", "--trials", "2",
                 "--max-time", "2", "--json", str(out), "--ablate", "vq"]) == 0
    summary = json.loads(out.read_text())
    for key in ("success_rate", "collisions", "traversal_time_s", "plan_time_p50_ms", "per_trial"):
        assert key in summary
    assert len(summary["per_trial"]) == 2 and summary["ablate"] == "vq"
    assert summary["per_trial"][1]["start_yaw_offset_deg"] == pytest.approx(-20.0)
    assert "success" in capsys.readouterr().out


def test_hydra_demo_writes_png(tmp_path, capsys):
    import cv2

    from hydra_sim.demo import main

    out = tmp_path / "demo.png"
    assert main(["--checkpoint", "preset:tiny", "--out", str(out), "--max-time", "3", "--tree-plan", "1"]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 400
    text = capsys.readouterr().out
    assert "UNTRAINED" in text and "wrote" in text


@pytest.mark.parametrize("follow,via", [("cfg", "unary"), ("sampling", "drive"), ("dlp", "unary")])
def test_path_following_trial_smoke(server_port, follow, via):
    from hydra_sim.evaluate import run_trial

    with HydraClient(f"127.0.0.1:{server_port}", timeout=30.0) as client:
        info = client.model_info()
        r = run_trial(client, "corridor", 3, 0.0, image_size=info.image_size, context_length=info.context_length,
                      max_plans=3, follow=follow, waypoint_spacing=2.0, via=via, charge_latency=0.3)
    assert r.plans == 3 or r.success or r.collided
    assert len(r.route) >= 4 and r.time_s >= 0.55 * (r.plans - 1)  # 0.3 s charged + one control period each
    with pytest.raises(ValueError, match="via="):
        run_trial(None, "corridor", 3, 0.0, follow="dlp", via="drive")
