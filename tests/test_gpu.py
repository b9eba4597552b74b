"""CUDA only (``pytest -m gpu``; skipped without a CUDA device): a DLP plan on the GPU matches the
same plan on the CPU, bf16 autocast on the GPU gives finite plans, and a server on the GPU answers
Plan over gRPC. benchmarks/gpu_check.py runs these first."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def _model_and_history(preset="tiny", seed=0):
    from hydra_server.benchmarking.workloads import random_history
    from hydra_server.model.config import get_preset
    from hydra_server.model.hydra import HydraModel

    config = get_preset(preset)
    torch.manual_seed(seed)
    model = HydraModel(config).eval()
    history = random_history(config, "cpu", torch.Generator().manual_seed(seed), images=True)
    return model, history


def _to(history, device):
    from hydra_server.planning.types import History

    return History(poses=history.poses.to(device), actions=history.actions.to(device),
                   images=history.images.to(device))


def test_greedy_dlp_plan_on_cuda_matches_cpu():
    from hydra_server.planning.dlp import DiscreteLatentPlanner, DLPConfig
    from hydra_server.planning.types import Goal

    model, history = _model_and_history()
    # Noise-free search: the plan is a function of the model alone, so both devices must agree
    # up to float reassociation (TF32 off: torch's default for matmuls).
    cfg = DLPConfig(iterations=2, candidates=4, sigma0=0.0, gumbel=False, momentum=0.0)
    goal = Goal(position=[2.0, 0.5])
    cpu = DiscreteLatentPlanner(model, cfg).plan(history, goal)
    model_cuda = model.to("cuda")
    gpu = DiscreteLatentPlanner(model_cuda, cfg).plan(_to(history, "cuda"), goal)
    assert np.array_equal(gpu.pose_codes, cpu.pose_codes)
    np.testing.assert_allclose(gpu.poses, cpu.poses, atol=1e-3, rtol=1e-3)
    np.testing.assert_allclose(gpu.actions, cpu.actions, atol=1e-3, rtol=1e-3)
    assert gpu.cost_terms["total"] == pytest.approx(cpu.cost_terms["total"], rel=1e-3, abs=1e-4)


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_bf16_autocast_on_cuda_gives_finite_plans(preset):
    from hydra_server.model.precision import autocast_context
    from hydra_server.planning.dlp import DiscreteLatentPlanner, DLPConfig
    from hydra_server.planning.types import Goal

    model, history = _model_and_history(preset, seed=1)
    model = model.to("cuda")
    planner = DiscreteLatentPlanner(model, DLPConfig(iterations=3, candidates=18))
    with autocast_context("bf16", "cuda")():
        assert torch.is_autocast_enabled("cuda")
        plan = planner.plan(_to(history, "cuda"), Goal(position=[6.0, 1.0]),
                            generator=torch.Generator().manual_seed(0))
    assert plan.iterations_done == 3 and not plan.partial
    assert np.isfinite(plan.actions).all() and np.isfinite(plan.poses).all()
    assert np.isfinite(plan.candidate_costs).all() and np.isfinite(plan.cost_terms["total"])


def test_server_on_cuda_answers_plan_over_grpc():
    from hydra_client import HydraClient
    from hydra_server.benchmarking.serving import GOAL_XY, LoopbackServer, synthetic_observations

    model, _ = _model_and_history()
    model = model.to("cuda")
    with LoopbackServer(model, precision="bf16") as srv, HydraClient(srv.target, timeout=120.0) as client:
        plan = client.plan(synthetic_observations(model.config), goal_xy=GOAL_XY, iterations=2, candidates=6, seed=1)
    assert np.isfinite(np.asarray(plan.actions)).all() and plan.timing["total_ms"] > 0
