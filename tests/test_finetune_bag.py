"""The bag-to-robot recipe end to end: a real ROS 2 MCAP bag -> ``hydra-data convert-bag`` -> a base
checkpoint fine-tuned on it with ``init`` -> loaded as ``hydra-server --checkpoint`` loads it ->
served on a free port and asked for a plan by the real HydraClient, with the bag's own frames."""

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("torch", reason="training and serving need torch (the [server] extra)")

from bagfactory import write_bag  # noqa: E402
from safetensors import safe_open  # noqa: E402

from hydra_client import HydraClient, observation  # noqa: E402
from hydra_server.model.checkpoint import read_checkpoint_metadata  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.loading import load_model  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402
from hydra_server.training import cli as train_cli  # noqa: E402
from hydra_server.training import data_cli
from hydra_server.training.bags import convert_bags  # noqa: E402
from hydra_server.training.gnm import load_trajectories  # noqa: E402
from hydra_server.training.provenance import digest_of  # noqa: E402
from hydra_server.training.synthetic import write_synthetic_gnm  # noqa: E402
from hydra_server.training.trainer import train  # noqa: E402

TIMEOUT = 30.0


def _weights(path):
    with safe_open(str(path), "pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


def test_a_converted_bag_fine_tunes_a_base_checkpoint_that_then_serves(tmp_path):
    size = get_preset("tiny").image_size
    write_bag(tmp_path / "robot", "mcap", duration=18.0, size=size)
    summary = convert_bags([tmp_path / "robot"], tmp_path / "data")
    assert summary["segments"] == 1 and summary["frames"] == 73  # 18 s at 4 Hz, both ends
    # The CLI converts the same bag to the same folders.
    assert data_cli.main(["convert-bag", str(tmp_path / "robot"), "--out", str(tmp_path / "cli")]) == 0
    assert json.loads((tmp_path / "cli" / "dataset.json").read_text())["frames"] == 73
    assert sorted(p.name for p in (tmp_path / "cli").iterdir()) == ["dataset.json", "robot_0"]
    np.testing.assert_array_equal(np.load(tmp_path / "cli" / "robot_0" / "actions.npy"),
                                  np.load(tmp_path / "data" / "robot_0" / "actions.npy"))

    # A base model from simulated demonstrations, as the shipped demo is; then the robot's fine-tune.
    write_synthetic_gnm(tmp_path / "sim", n_trajectories=4, length=30, seed=0)
    quiet = dict(progress=False, log=lambda m: None)
    base, robot = tmp_path / "base.safetensors", tmp_path / "robot.safetensors"
    train("tiny", [tmp_path / "sim"], base, steps=3, vae_steps=2, **quiet)
    # The recipe's second command (--steps for --minutes, to keep the test short).
    assert train_cli.main(["--data", str(tmp_path / "data"), "--init", str(base), "--out", str(robot),
                           "--steps", "3", "--no-progress"]) == 0

    loaded = load_model(str(robot), "cpu")
    meta = loaded.metadata
    assert loaded.trained and meta["preset"] == "tiny" and meta["steps"] == "3"  # a fresh step count
    raw = read_checkpoint_metadata(robot)  # unredacted, as the trainer wrote it: no path of this machine
    assert str(tmp_path) not in "".join(raw.values())
    assert json.loads(raw["init_from"]) == {"name": "base.safetensors", "digest": digest_of(base)}
    (data_ref,) = json.loads(raw["data"])["dirs"]
    assert data_ref["name"] == "data" and data_ref["trajectories"] == 1
    assert raw["command"].startswith("hydra-train --data DATA/data ")
    assert "--init RUNS/base.safetensors" in raw["reproduce"] and "--data DATA/sim " in raw["reproduce"]
    # Started from the base: its VAE as is (a fresh run fits its own); the model's weights moved.
    w_base, w_robot = _weights(base), _weights(robot)
    assert w_base.keys() == w_robot.keys() and any(k.startswith("vae.") for k in w_base)
    changed = {k for k in w_base if not np.array_equal(w_base[k].float().numpy(), w_robot[k].float().numpy())}
    assert changed and not any(k.startswith("vae.") for k in changed)

    (traj,) = load_trajectories([tmp_path / "data"], dt=0.25)
    srv = ServerThread(loaded.model, trained=loaded.trained, checkpoint_metadata=loaded.metadata)
    client = HydraClient(srv.address, timeout=TIMEOUT, robot_id="finetune")
    try:
        info = client.model_info()
        assert info.trained and info.preset == "tiny"
        assert info.checkpoint_metadata["steps"] == "3" and "init_from" in info.checkpoint_metadata
        k, now = info.context_length, 30
        hist = [observation(i * 0.25, cv2.cvtColor(cv2.imread(str(traj.images[i])), cv2.COLOR_BGR2RGB),
                            traj.poses[i], traj.actions[i - 1]) for i in range(now - k + 1, now + 1)]
        goal = traj.poses[now + 12, :2]  # where the robot was 3 s later, in odometry coordinates
        plan = client.plan(hist, goal_xy=tuple(goal), goal_frame="odom", iterations=2, candidates=4, seed=0)
        assert plan.actions.shape == (info.horizon, 2) and np.all(np.isfinite(plan.actions))
        assert plan.poses.shape == (info.horizon, 3) and np.all(np.isfinite(plan.poses))
        assert plan.observation_stamp == pytest.approx(now * 0.25)
    finally:
        client.close()
        srv.stop()
