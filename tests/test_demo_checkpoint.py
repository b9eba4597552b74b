"""The shipped demo checkpoint: ``--checkpoint demo`` loads a trained small Hydra with its
provenance, and plans toward a goal in a simulated scene through the real server and client."""
import asyncio
import json
import math
import threading

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
pytest.importorskip("pybullet", reason="the scene renderer needs the [sim] extra")

from hydra_client import HydraClient, observation  # noqa: E402
from hydra_server.model import loading  # noqa: E402
from hydra_server.serving.server import create_server  # noqa: E402
from hydra_sim.scene import generate_scenario  # noqa: E402
from hydra_sim.world import SimWorld  # noqa: E402


@pytest.fixture(scope="module")
def demo():
    return loading.load_model("demo", "cpu")


def test_demo_is_shipped_small_and_trained(demo):
    assert loading.DEMO_CHECKPOINT.stat().st_size < 40 * 2**20
    assert demo.trained is True and demo.model.config.name == "small"
    meta = demo.metadata
    assert meta["stored_dtype"] == "float16"
    # How to rebuild it from nothing: record the data, train, pack.
    assert meta["reproduce"].startswith("hydra-sim record") and "hydra-train" in meta["reproduce"]
    assert int(meta["steps"]) >= 1000
    val = json.loads(meta["val_losses"])
    assert val["loss"] < 0.6 * 7.38  # well below the untrained validation loss of this data
    stats = json.loads(meta["target_statistics"])
    assert 0.05 < stats["pose_deltas"]["mean"][0] < 0.5  # ~0.16 m per 0.25 s step


def test_demo_plans_toward_the_goal(demo):
    """From rest in an unobstructed scene, with the goal 8 m ahead and 3 m to the left, the plan
    drives forward and turns left."""
    scenario = generate_scenario("unobstructed", 100, start_yaw_offset=0.0)
    world = SimWorld(scenario, image_size=demo.model.config.image_size)
    world.reset()
    hist = [observation(0.0, world.render(), pose=tuple(world.pose()), last_action=(0.0, 0.0))]
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    server, port = asyncio.run_coroutine_threadsafe(
        create_server(demo.model, port=0, reflection=False, trained=demo.trained), loop).result(120)
    try:
        with HydraClient(f"127.0.0.1:{port}", timeout=60) as client:
            info = client.model_info()
            assert info.trained and info.preset == "small"
            gx, gy = world.goal_robot()
            left = client.plan(hist, goal_xy=(gx, gy + 3.0), seed=1)
            right = client.plan(hist, goal_xy=(gx, gy - 3.0), seed=1)
    finally:
        asyncio.run_coroutine_threadsafe(server.stop(grace=0), loop).result(60)
        loop.call_soon_threadsafe(loop.stop)
    for p in (left, right):
        assert np.all(np.isfinite(p.actions)) and p.actions[:, 0].mean() > 0.2  # drives forward
        assert p.poses[-1, 0] > 0.5
    # The search steers: the goal on the left gives a plan ending further left than the goal on the right.
    assert left.poses[-1, 1] > right.poses[-1, 1] + 0.05, (left.poses[-1], right.poses[-1])
    assert math.isfinite(left.cost_terms["geo"])
