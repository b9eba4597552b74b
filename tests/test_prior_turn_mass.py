"""benchmarks/prior_turn_mass.py: the prior's probability mass on turning codes."""

import importlib.util
from pathlib import Path

import pytest
import torch

from hydra_server.planning.context import PlanningContext
from hydra_server.planning.motion import CodeMotionTable
from hydra_server.planning.types import History

spec = importlib.util.spec_from_file_location(
    "prior_turn_mass", Path(__file__).resolve().parents[1] / "benchmarks" / "prior_turn_mass.py")
ptm = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ptm)


def test_turn_mass_is_the_prior_probability_of_turning_codes(tiny_model, tiny_batch):
    b = tiny_batch
    history = History(poses=b["hist_poses"][0], actions=b["hist_actions"][0], latents=b["hist_latents"][0])
    V = tiny_model.config.pose_codebook_size
    with torch.inference_mode():
        assert ptm.turn_mass(tiny_model, history, torch.ones(V, dtype=torch.bool), 2) == pytest.approx(1.0, abs=1e-5)
        assert ptm.turn_mass(tiny_model, history, torch.zeros(V, dtype=torch.bool), 2) == 0.0
        turning = CodeMotionTable(tiny_model).pose_yaw_rate.abs() > 0.05
        logits = PlanningContext(tiny_model, history, tiny_model.config.horizon).prior.pose.logits[0]  # (h, V)
        expected = torch.softmax(logits[:3].float(), -1)[:, turning].sum(-1).mean()
        got = ptm.turn_mass(tiny_model, history, turning, 3)
    assert 0 < got < 1 and got == pytest.approx(float(expected), rel=1e-6)
